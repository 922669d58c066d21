"""Rerun views: the blueprint and its data, MCAP -> .rrd, LiveView batching, the Poincaré strobe, the CLI.

``test_every_panel_has_data_in_its_visible_range`` is the check the issue asks for, without a browser:
a fresh lockstep run is converted to an .rrd, the .rrd is read back with Rerun's own chunk reader
(``rerun.chunk.RrdReader``: entity path, static or not, the ``sim_time`` of every row), and every view of
the blueprint ``mcap_to_rrd`` embedded (the same ``LoadedLog.blueprint()`` object; the blueprint is not
parsed back out of the .rrd) is resolved to the entities its contents select and to the rows inside
its visible time range with the time cursor at the end of the run (the blueprint's time panel
follows the end). A view with no visible time range is taken as latest-at (only data at or before
the cursor counts). What is checked: each panel shows at least one row; the phase portrait shows a
window of samples; the Poincaré panel shows every section point of both segments.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.mcap_log import Recorder
from bridge.views import (
    PHASE_PERIODS,
    SIM_TIMELINE,
    LiveView,
    build_blueprint,
    find_viewer,
    open_recording,
    poincare_points,
)
from bridge.views_mcap import load_log, mcap_to_rrd

OMEGA = 8.0
H = 1e-3
N = 3000


def _rerun(*args: str) -> str:
    exe = Path(sys.executable).with_name("rerun")
    out = subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def _chunks(rrd: Path) -> dict[str, dict[str, Any]]:
    """``{entity: {"static": bool, "rows": int, "sim": sim_time ns array, "columns": set}}`` of an .rrd."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, Any]] = {}
    for chunk in RrdReader(str(rrd)).stream():
        rb = chunk.to_record_batch()
        e = out.setdefault(chunk.entity_path, {"static": False, "rows": 0, "sim": [], "columns": set()})
        e["columns"] |= {n for n in rb.schema.names if ":" in n}
        if chunk.is_static:
            e["static"] = True
        elif SIM_TIMELINE in rb.schema.names:
            col = rb.column(SIM_TIMELINE).cast("int64")  # duration in ns
            e["sim"].extend(v for v in col.to_pylist() if v is not None)
        e["rows"] += chunk.num_rows
    for e in out.values():
        e["sim"] = np.asarray(e["sim"], dtype=np.int64)
    return out


def _rows(rrd: Path, column: str) -> Counter[str]:
    """``{entity: rows}`` of the entities that carry ``column`` (temporal rows)."""
    return Counter({k: len(v["sim"]) for k, v in _chunks(rrd).items() if column in v["columns"]})


def _views(container: Any) -> dict[str, Any]:
    """``{view name: view}`` of every view in a blueprint container tree."""
    found: dict[str, Any] = {}
    for part in getattr(container, "contents", None) or []:
        if hasattr(part, "class_identifier"):
            found[str(part.name)] = part
        else:
            found.update(_views(part))
    return found


def _boundary(union: Any) -> tuple[str, int | None]:
    """A time range boundary of the blueprint: (kind, ns) with kind CursorRelative/Absolute/Infinite."""
    code = union.type_codes[0].as_py()
    kind = union.type.field(code).name
    return kind, union.field(code)[union.offsets[0].as_py()].as_py() if kind != "Infinite" else None


def _time_range(view: Any) -> tuple[tuple[str, int | None], tuple[str, int | None]] | None:
    """``(start, end)`` boundaries on ``sim_time`` of a view, None when it sets none (latest-at)."""
    prop = view.properties.get("VisibleTimeRanges")
    if prop is None:
        return None
    arr = prop.ranges.as_arrow_array()
    assert arr.field(0)[0].as_py() == SIM_TIMELINE
    rng = arr.field(1)
    return _boundary(rng.field(0)), _boundary(rng.field(1))


def _resolve(bound: tuple[str, int | None], cursor: int, start: bool) -> float:
    kind, value = bound
    if kind == "Infinite":
        return -math.inf if start else math.inf
    assert value is not None
    return cursor + value if kind == "CursorRelative" else value


def _selected(view: Any, entities: dict[str, Any]) -> list[str]:
    """The logged entities a view's contents select (``/**`` = the path and everything under it)."""
    contents = view.contents
    exprs = [contents] if isinstance(contents, str) else [str(e) for e in contents or []]
    out = []
    for name in entities:
        for expr in exprs:
            expr = expr.replace("$origin", str(view.origin)).rstrip()
            if expr.endswith("/**"):
                base = expr[:-3]
                if name == base or name.startswith(base + "/"):
                    out.append(name)
            elif name == expr:
                out.append(name)
    return sorted(set(out))


def _visible_rows(view: Any, entities: dict[str, Any], cursor: int) -> dict[str, int]:
    """Rows of each selected entity the view shows with the time cursor at ``cursor`` (ns)."""
    rng = _time_range(view)
    out: dict[str, int] = {}
    for name in _selected(view, entities):
        e = entities[name]
        sim = e["sim"]
        if e["static"] and len(sim) == 0:
            out[name] = e["rows"]
        elif rng is None:  # latest-at
            out[name] = int(np.any(sim <= cursor))
        else:
            lo, hi = _resolve(rng[0], cursor, True), _resolve(rng[1], cursor, False)
            out[name] = int(np.count_nonzero((sim >= lo) & (sim <= hi)))
    return out


@pytest.fixture(scope="module")
def fresh_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Any]:
    """A short lockstep run (uncontrolled, then controlled) and its .rrd: (mcap, rrd, ViewReport)."""
    from controller.config import ControllerConfig
    from plant_sim.model import SuspensionParams
    from plant_sim.node import PlantConfig
    from rig.config import HilConfig
    from rig.run import run_hil

    folder = tmp_path_factory.mktemp("views")
    mcap, rrd = folder / "run.mcap", folder / "run.rrd"
    plant = PlantConfig(params=SuspensionParams(), h=0.001, sensor_divisor=10)
    run_hil(HilConfig(plant=plant, controller=ControllerConfig(K1=0.0, K2=2.0),
                      bus=f"virtual:{uuid.uuid4().hex}", mode="lockstep", before_s=4.0, duration_s=4.0,
                      transient_s=0.5, record=str(mcap), rerun="none"))
    return mcap, rrd, mcap_to_rrd(mcap, rrd)


def test_every_panel_has_data_in_its_visible_range(fresh_run: tuple[Path, Path, Any]) -> None:
    mcap, rrd, report = fresh_run
    entities = _chunks(rrd)
    views = _views(load_log(mcap).blueprint().root_container)
    cursor = max(int(e["sim"].max()) for e in entities.values() if len(e["sim"]))
    assert abs(cursor - 8e9) <= 10_000_000  # the time panel follows the end: 8 s of simulated time
    assert len(views) == 9
    for name, view in views.items():
        rows = _visible_rows(view, entities, cursor)
        assert sum(rows.values()) > 0, f"panel {name!r} shows no data: {rows}"
    (phase,) = (v for n, v in views.items() if n.startswith("Phase portrait"))
    shown = _visible_rows(phase, entities, cursor)["/corner0/plant/phase"]
    window_s = PHASE_PERIODS * 2 * math.pi / OMEGA
    assert shown == pytest.approx(window_s / 0.01, abs=2)  # the window's samples, not one point
    (section,) = (v for n, v in views.items() if n.startswith("Poincaré"))
    section_rows = _visible_rows(section, entities, cursor)
    assert section_rows["/corner0/poincare/before"] == report.poincare_by_segment["before"] >= 4
    assert section_rows["/corner0/poincare/after"] == report.poincare_by_segment["after"] >= 4
    assert report.poincare_points == sum(report.poincare_by_segment.values())


def test_blueprint_panels_axes_and_corners() -> None:
    import rerun.blueprint as rrb

    bp = build_blueprint(forcing_period_s=0.5)
    assert isinstance(bp, rrb.Blueprint)
    views = _views(bp.root_container)
    kinds = Counter(type(v).__name__ for v in views.values())
    assert kinds == {"TimeSeriesView": 5, "Spatial2DView": 2, "BarChartView": 1, "TextLogView": 1}
    for name, view in views.items():  # axis units in every plot's title
        if type(view).__name__ != "TextLogView":
            assert re.search(r"\[(m|m/s|A|µs|m/s²)\]", name), name
    (phase,) = (v for n, v in views.items() if n.startswith("Phase portrait"))
    assert _time_range(phase) == (("CursorRelative", -PHASE_PERIODS * 500_000_000), ("CursorRelative", 0))
    (section,) = (v for n, v in views.items() if n.startswith("Poincaré"))
    assert _time_range(section) == (("Infinite", None), ("Infinite", None))
    four = _views(build_blueprint(corners=(0, 1, 2, 3)).root_container)
    assert len(four) == 4 * 8 + 1
    contents = {str(c) for v in four.values() for c in v.contents}
    assert {"/corner3/plant/phase", "/corner3/axes/phase/**", "/corner0/plant/phase"} <= contents
    with pytest.raises(ValueError, match="-1"):
        build_blueprint(forcing_period_s=-1.0)


def test_poincare_strobe_of_a_periodic_orbit_is_one_point() -> None:
    t = np.arange(0, 20, 1e-3)
    y, z = 0.05 * np.sin(OMEGA * t + 0.3), 0.4 * np.cos(OMEGA * t + 0.3)
    tk, pts = poincare_points(t, y, z, 2 * math.pi / OMEGA)
    assert len(tk) == math.floor(20 / (2 * math.pi / OMEGA)) + 1
    assert np.allclose(pts, [0.05 * math.sin(0.3), 0.4 * math.cos(0.3)], atol=1e-6)
    with pytest.raises(ValueError, match="period_s"):
        poincare_points(t, y, z, 0.0)


def _write_log(path: Path) -> int:
    t0 = time.time_ns()
    with Recorder(path, None, metadata={"params": {"omega": OMEGA, "m": 240.0}}) as rec:
        for i in range(N):
            t = t0 + int(i * H * 1e9)
            s = i * H
            y, z = 0.05 * math.sin(OMEGA * s), 0.4 * math.cos(OMEGA * s)
            rec.plant_state(t, step=i, y_m=y, z_mps=z, x_m=y, road_m=0.0, u1=0.0, u2=0.0, fail_safe=False,
                            sim_time_ns=i * 1_000_000)
            rec.controller_state(t, counter=i, y_m=y, z_mps=z, current1_a=0.1, latency_ns=40_000 + i)
            if i % 1000 == 0:
                rec.event(t, "warning", "test", f"event {i}")
    return t0


def test_mcap_to_rrd_writes_a_verified_recording(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    _write_log(log)
    out = tmp_path / "run.rrd"
    report = mcap_to_rrd(log, out)
    assert report.out_path == str(out) and report.log_complete
    assert report.poincare_period_s == pytest.approx(2 * math.pi / OMEGA)
    expected_points = math.floor((N - 1) * H / (2 * math.pi / OMEGA)) + 1
    assert report.poincare_points == expected_points
    assert report.poincare_by_segment == {"all": expected_points}
    assert not list(tmp_path.glob(".view-*"))
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # the process umask, not mkstemp's 0600
    _rerun("rrd", "verify", str(out))
    ent = _chunks(out)
    assert len(ent["/corner0/plant/y"]["sim"]) == N
    assert np.array_equal(ent["/corner0/plant/y"]["sim"], np.arange(N) * 1_000_000)  # sim_time timeline
    assert len(ent["/corner0/plant/phase"]["sim"]) == N
    assert len(ent["/corner0/poincare/all"]["sim"]) == expected_points
    assert len(ent["/corner0/controller/latency_us"]["sim"]) == N
    assert ent["/corner0/controller/latency_hist"]["static"]
    assert len(ent["/events"]["sim"]) == 3
    assert "SeriesLines:colors" in ent["/corner0/plant/y"]["columns"]  # styling, static


def test_live_view_batches_and_sends_everything(tmp_path: Path) -> None:
    from bridge.mcap_log.timebase import TimeBase

    out = tmp_path / "live.rrd"
    rec = open_recording(str(out), app_id="mrhil_test")
    period = 2 * math.pi / OMEGA
    view = LiveView(rec, batch=100, poincare_period_s=period, time_base=TimeBase.lockstep(1_000_000),
                    segments=[("before", 0.0), ("after", 0.6)])
    t0 = 1_000_000_000
    n = 1234
    for i in range(n):
        s = i * H
        t = t0 + 3 * int(s * 1e9)  # wall runs slower than simulated time
        view.plant(t, y_m=0.05 * math.sin(OMEGA * s), z_mps=0.4 * math.cos(OMEGA * s), x_m=0.0,
                   sim_time_ns=i * 1_000_000, corner=0)
        view.controller(t, counter=i % 65536, y_m=0.0, z_mps=0.0, latency_ns=30_000, mode="ACTIVE", corner=0)
    view.event(t0, "info", "hil", "started")
    view.close()
    rec.flush()
    rec.disconnect()
    assert view.errors == 0
    ent = _chunks(out)
    assert np.array_equal(ent["/corner0/plant/y"]["sim"], np.arange(n) * 1_000_000)
    assert np.array_equal(ent["/corner0/controller/latency_us"]["sim"], np.arange(n) * 1_000_000)
    before = ent["/corner0/poincare/before"]["sim"]
    after = ent["/corner0/poincare/after"]["sim"]
    assert np.all(before < 0.6e9) and np.all(after >= 0.6e9)
    # strobe times 0, T, 2T, ... up to t = (n-1) h, each once although batches overlap by a sample
    assert len(before) + len(after) == math.floor((n - 1) * H / period) + 1
    assert len(np.unique(np.r_[before, after])) == len(before) + len(after)
    assert len(ent["/events"]["sim"]) == 1


def test_open_recording_rejects_unknown_target() -> None:
    with pytest.raises(ValueError, match="nonsense"):
        open_recording("nonsense")


def test_mrhil_view_cli_writes_rrd(tmp_path: Path) -> None:
    from bridge.cli import main

    log = tmp_path / "cli.mcap"
    _write_log(log)
    assert main(["view", str(log), "--out", str(tmp_path / "cli.rrd")]) == 0
    _rerun("rrd", "verify", str(tmp_path / "cli.rrd"))
    (tmp_path / "cli.rrd").unlink()
    assert main(["view", str(log)]) == 0  # default: next to the log
    assert (tmp_path / "cli.rrd").exists()
    assert main(["view", str(tmp_path / "absent.mcap")]) == 2
    assert main(["view", str(log), "--out", str(tmp_path / "x.txt")]) == 2
    assert main(["view", str(log), "--web", "--web-port", "70000"]) == 2


def test_spawn_finds_the_viewer_beside_mrhil_and_needs_a_display(tmp_path: Path) -> None:
    """``mrhil`` by its full path with an empty PATH: the viewer beside it is found; with no display
    ``--spawn`` says so at once (no 18 s gRPC timeout) and points to --web / --out."""
    beside = Path(sys.executable).with_name("rerun")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PATH"] = ""
    code = ("import os, sys; from bridge.views import find_viewer; print(find_viewer())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.stdout.strip() == str(beside)
    assert find_viewer() is not None
    log = tmp_path / "s.mcap"
    _write_log(log)
    mrhil = Path(sys.executable).with_name("mrhil")
    t = time.monotonic()
    run = subprocess.run([str(mrhil), "view", str(log), "--spawn"], capture_output=True, text=True, env=env,
                         timeout=60)
    assert time.monotonic() - t < 15
    assert run.returncode == 1
    assert "no display" in run.stderr and "--web" in run.stderr and "--out" in run.stderr


def test_view_web_serves_the_viewer_on_loopback(tmp_path: Path) -> None:
    """``--web``: the URL printed, the viewer answering on 127.0.0.1, nothing on other addresses."""
    import socket
    import urllib.request

    log = tmp_path / "w.mcap"
    _write_log(log)
    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    mrhil = Path(sys.executable).with_name("mrhil")
    proc = subprocess.Popen([str(mrhil), "view", str(log), "--web", "--web-port", str(ports[0]),
                             "--grpc-port", str(ports[1])], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        url = None
        assert proc.stdout is not None
        for line in proc.stdout:
            m = re.search(r"(http://127\.0\.0\.1:\d+/\?url=\S+)", line)
            if m:
                url = m.group(1)
                break
        assert url is not None and f":{ports[0]}/" in url and f"127.0.0.1%3A{ports[1]}" in url
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(url.split("?")[0], timeout=5) as resp:
                    assert resp.status == 200
                    break
            except OSError:
                assert time.monotonic() < deadline, "web viewer did not answer"
                time.sleep(0.5)
        listening = subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout
        for port in ports:
            addrs = re.findall(rf"(\S+):{port}\s", listening)
            assert addrs and set(addrs) == {"127.0.0.1"}, listening
    finally:
        proc.terminate()  # SIGTERM: mrhil view stops its viewer (a process group) before it exits
        proc.wait(timeout=20)
    time.sleep(1.0)
    listening = subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout
    assert not re.search(rf":({ports[0]}|{ports[1]})\s", listening), "the viewer outlived mrhil view"


def test_poincare_strobes_simulated_time_when_the_step_is_known(tmp_path: Path) -> None:
    """A log without sim_time_ns (an older log), log clock at half speed: the strobe follows step * h_s."""
    log = tmp_path / "slow.mcap"
    t0 = 1_000_000_000_000
    with Recorder(log, None, metadata={"omega": OMEGA, "h_s": H}) as rec:
        for i in range(N):
            s = i * H
            y, z = 0.05 * math.sin(OMEGA * s + 0.3), 0.4 * math.cos(OMEGA * s + 0.3)
            rec.plant_state(t0 + int(2 * s * 1e9), step=i, y_m=y, z_mps=z)
    report = mcap_to_rrd(log, tmp_path / "slow.rrd")
    period = 2 * math.pi / OMEGA
    assert report.poincare_points == math.floor((N - 1) * H / period) + 1  # not twice as many
    rows = _rows(tmp_path / "slow.rrd", "Points2D:positions")
    assert rows["/corner0/poincare/all"] == report.poincare_points


def _layout_paths(obj: Any) -> list[str]:
    """Every message path or topic a Foxglove layout's panels reference."""
    found: list[str] = []
    if isinstance(obj, dict):
        for key, value in obj.items():
            if key in ("value", "topicPath", "topicToRender") and isinstance(value, str) and value:
                found.append(value)
            else:
                found.extend(_layout_paths(value))
    elif isinstance(obj, list):
        for item in obj:
            found.extend(_layout_paths(item))
    return found


def _layout_panels(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _layout_panels(node["first"]) + _layout_panels(node["second"])


def test_foxglove_layout_opens_the_recorded_mcap(fresh_run: tuple[Path, Path, Any]) -> None:
    """docs/foxglove-layout.json parses; its panels are the view's; every topic and field it plots is in
    a recorded lockstep MCAP (the field checked against the channel's protobuf schema)."""
    import json

    from bridge.mcap_log import LogReader
    from bridge.mcap_log import schemas as S

    layout = json.loads((Path(__file__).parent.parent / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert sorted(_layout_panels(layout["layout"])) == sorted(panels)
    kinds = Counter(name.split("!")[0] for name in panels)
    assert kinds["Plot"] >= 4 and kinds["StateTransitions"] == 1 and kinds["RosOut"] == 1
    assert kinds["RawMessages"] == 1
    with LogReader(fresh_run[0]) as reader:
        topics = {t: n for t, n in reader.topics().items() if n > 0}
    paths = _layout_paths(panels)
    assert len(paths) > 10
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in topics, f"{path!r}: topic {topic!r} not in the recording ({sorted(topics)})"
        if field:
            names = {f.name for f in S.TOPICS[topic].DESCRIPTOR.fields}
            assert field.split(".")[0] in names, f"{path!r}: no field {field!r} in {topic}'s schema"
    assert S.TOPICS["/events"].DESCRIPTOR.full_name == "foxglove.Log"  # the schema the Log panel reads
