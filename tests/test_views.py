"""Rerun views: the blueprint, MCAP -> .rrd, LiveView batching and the Poincaré strobe."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from bridge.mcap_log import Recorder
from bridge.views import LiveView, build_blueprint, mcap_to_rrd, open_recording, poincare_points

OMEGA = 8.0
H = 1e-3
N = 3000


def _rerun(*args: str) -> str:
    exe = Path(sys.executable).with_name("rerun")
    out = subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def _rows(rrd: Path) -> Counter[tuple[str, str]]:
    """``{(entity, first data column): rows}`` from ``rerun rrd print``."""
    rows: Counter[tuple[str, str]] = Counter()
    pattern = re.compile(r"with (\d+) rows .* - (\S+) - data columns: \[(\S+)")
    for line in _rerun("rrd", "print", str(rrd)).splitlines():
        m = pattern.search(line)
        if m:
            rows[(m.group(2), m.group(3).rstrip("]"))] += int(m.group(1))
    return rows


def _views(container: object) -> dict[str, object]:
    """``{view name: view}`` of every view in a blueprint container tree."""
    found: dict[str, object] = {}
    for part in getattr(container, "contents", None) or []:
        if hasattr(part, "class_identifier"):
            found[str(part.name)] = part
        else:
            found.update(_views(part))
    return found


def test_blueprint_has_the_views() -> None:
    import rerun.blueprint as rrb

    bp = build_blueprint(phase_window_s=3.0)
    assert isinstance(bp, rrb.Blueprint)
    views = _views(bp.root_container)
    kinds = {name: type(v).__name__ for name, v in views.items()}
    assert kinds["Phase portrait y-z (trailing 3 s)"] == "Spatial2DView"
    assert kinds["Poincaré section (y, z)"] == "Spatial2DView"
    assert kinds["Loop latency"] == "TimeSeriesView"
    assert kinds["Latency histogram"] == "BarChartView"
    assert kinds["Events"] == "TextLogView"
    series = [v for v in views.values() if type(v).__name__ == "TimeSeriesView"]
    contents = {c for v in series for c in v.contents}  # type: ignore[attr-defined]
    for entity in (
        "/plant/y",
        "/plant/x",
        "/plant/z",
        "/controller/u1",
        "/controller/u2",
        "/controller/current1",
    ):
        assert entity in contents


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
            rec.plant_state(t, step=i, y_m=y, z_mps=z, x_m=y, road_m=0.0, u1=0.0, u2=0.0, fail_safe=False)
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
    assert not list(tmp_path.glob(".view-*"))
    _rerun("rrd", "verify", str(out))
    rows = _rows(out)
    assert rows[("/plant/y", "Scalars:scalars")] == N
    assert rows[("/plant/phase", "Points2D:positions")] == N
    assert rows[("/plant/poincare", "Points2D:positions")] == expected_points
    assert rows[("/controller/latency_us", "Scalars:scalars")] == N
    assert rows[("/controller/latency_hist", "BarChart:abscissa")] == 1
    assert rows[("/events", "TextLog:level")] == 3
    assert rows[("/plant/y", "SeriesLines:colors")] == 1  # styling, once


def test_live_view_batches_and_sends_everything(tmp_path: Path) -> None:
    out = tmp_path / "live.rrd"
    rec = open_recording(str(out), app_id="mrhil_test")
    view = LiveView(rec, batch=100, poincare_period_s=2 * math.pi / OMEGA)
    t0 = 1_000_000_000
    n = 1234
    for i in range(n):
        s = i * H
        t = t0 + int(s * 1e9)
        view.plant(t, y_m=0.05 * math.sin(OMEGA * s), z_mps=0.4 * math.cos(OMEGA * s), x_m=0.0)
        view.controller(t, y_m=0.0, z_mps=0.0, latency_ns=30_000, mode="ACTIVE")
    view.event(t0, "info", "hil", "started")
    view.close()
    rec.flush()
    rec.disconnect()
    assert view.errors == 0
    rows = _rows(out)
    assert rows[("/plant/y", "Scalars:scalars")] == n
    assert rows[("/controller/latency_us", "Scalars:scalars")] == n
    # strobe times 0, T, 2T, ... up to t = (n-1) h; the first batch's t = 0 point is excluded
    assert rows[("/plant/poincare", "Points2D:positions")] == math.floor((n - 1) * H / (2 * math.pi / OMEGA))
    assert rows[("/events", "TextLog:level")] == 1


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


def test_poincare_strobes_simulated_time_when_the_step_is_known(tmp_path: Path) -> None:
    """A run slower than real time (log clock at half speed): the strobe follows step * h_s."""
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
    rows = _rows(tmp_path / "slow.rrd")
    assert rows[("/plant/poincare", "Points2D:positions")] == report.poincare_points
