"""``mrhil hil`` end to end on the embedded virtual bus: JSON summary, MCAP, .rrd, chaos control.

Chaos control (the paper's Section 5 case q = 0.98, omega = 7.78): one lockstep run through the bus,
first without feedback (K1 = K2 = 0: the controller's zero commands still cross the bus), then with
K2 = 2.0 on the same continuing plant. Both segments are classified from the recorded MCAP by
``plant_sim.analysis.classify.classify_series``, here in the test itself (independently of the rig's
summary code) and in the summary. The gain K2 = 2.0 is the rig's default; it was picked by our own
search (offline Eq. 12 with continuous feedback: K2 in {0.25, 0.5, 1, 2, 5} and K1 = 1 all gave
period-1, K = 0 chaotic; through the bus at 50 Hz and 100 Hz K2 = 2 gave period-1), not tuned to
this test's outcome: the middle of the working range, with margin on both sides.
"""

from __future__ import annotations

import io
import json
import uuid
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import main
from plant_sim.analysis.classify import classify_series
from rig.summary import read_plant_series

PERIODIC = "period-1"
APERIODIC = ("chaotic", "quasi-periodic")


def _run_json(argv: list[str]) -> dict:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(argv)
    assert rc == 0
    return json.loads(buf.getvalue())


def test_hil_cli_json_summary_mcap_and_rrd(tmp_path: Path) -> None:
    mcap = tmp_path / "run.mcap"
    # 20 s segments: 23 forcing periods after the transient, over the summary's minimum of 20 for a class
    s = _run_json(["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--before", "20", "--duration", "20",
                   "--transient", "1", "--sensor-rate", "100", "--record", str(mcap), "--json"])
    assert mcap.is_file() and mcap.stat().st_size > 0
    assert s["mcap"] == str(mcap)
    rrd = Path(s["rerun"])
    assert rrd == mcap.with_suffix(".rrd") and rrd.is_file() and rrd.stat().st_size > 0
    assert s["mode"] == "lockstep" and s["topology"] == "embedded"
    assert [seg["name"] for seg in s["segments"]] == ["before", "after"]
    for seg in s["segments"]:
        st = seg["stats"]
        assert st["n"] == 1900  # steady-state figures: 20 s segment less the 1 s transient, at 100 Hz
        assert seg["stats_window_s"][1] - seg["stats_window_s"][0] == pytest.approx(19.0, abs=0.011)
        for key in ("x_rms_m", "x_peak_m", "y_rms_m", "y_peak_m"):
            assert np.isfinite(st[key]) and st[key] > 0.0
        assert st["x_peak_m"] >= st["x_rms_m"]
        assert seg["classification"]["class"] is not None
    lat = s["latency"]
    assert lat["samples"] > 0 and lat["p50_us"] > 0 and lat["max_us"] >= lat["p99_us"] >= lat["p50_us"]
    assert s["plant_deadline_misses"] == 0
    assert s["recorder"]["dropped"] == 0
    assert s["sim_time_s"] == 40.0


def test_hil_cli_rejects_bad_values(tmp_path: Path) -> None:
    assert main(["hil", "--sensor-rate", "300", "--record", str(tmp_path / "x.mcap")]) == 2
    assert main(["hil", "--duration", "-1", "--record", str(tmp_path / "x.mcap")]) == 2
    assert main(["hil", "--no-plant", "--record", str(tmp_path / "x.mcap")]) == 2
    assert not (tmp_path / "x.mcap").exists()


def test_chaos_control_through_the_bus(tmp_path: Path) -> None:
    mcap = tmp_path / "chaos.mcap"
    before, after, transient = 120.0, 120.0, 40.0
    s = _run_json(["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--q", "0.98", "--omega", "7.78",
                   "--K1", "0", "--K2", "2.0", "--sensor-rate", "50", "--before", str(before),
                   "--duration", str(after), "--transient", str(transient), "--record", str(mcap),
                   "--rerun", "none", "--json"])
    assert s["before"] in APERIODIC, s["segments"][0]["classification"]
    assert s["after"] == PERIODIC, s["segments"][1]["classification"]

    # the same verdicts straight from the recorded series
    series = read_plant_series(mcap, 0.001)
    assert series.t_s.size == round((before + after) * 50)
    seg1 = series.window(0.0, before)
    seg2 = series.window(before, before + after)
    c1 = classify_series(seg1.t_s - seg1.t_s[0], seg1.y_m, seg1.z_mps, 7.78, transient)
    c2 = classify_series(seg2.t_s - seg2.t_s[0], seg2.y_m, seg2.z_mps, 7.78, transient)
    assert c1.cls in APERIODIC and c1.period is None
    assert c2.cls == PERIODIC and c2.period == 1
    # the feedback went through the bus: zero in the first segment, active in the second
    assert np.all(seg1.u2 == 0.0)
    assert np.mean(np.abs(seg2.u2)) > 0.01
    # and it reduced the body motion
    st = {seg["name"]: seg["stats"] for seg in s["segments"]}
    assert st["after"]["x_rms_m"] < st["before"]["x_rms_m"]


def test_replay_mode_2_reproduces_the_hil_commands_and_finds_a_changed_gain(tmp_path: Path) -> None:
    """controller.replay (mode 2) on this rig's MCAP: bit for bit; K2 changed -> first divergence."""
    from controller.replay import replay_through_controller

    mcap = tmp_path / "replay.mcap"
    s = _run_json(["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--before", "0", "--duration", "5",
                   "--transient", "1", "--sensor-rate", "100", "--record", str(mcap), "--rerun", "none",
                   "--json"])
    assert [seg["name"] for seg in s["segments"]] == ["after"]
    same = replay_through_controller(mcap)
    assert same.sensor_frames == 500 and same.recorded_commands == 500
    assert same.identical and same.matched == 500 and same.first_divergence is None
    other = replay_through_controller(mcap, changes={"K2": 2.5})
    assert not other.identical
    div = other.first_divergence
    assert div is not None and div.cause == "sensor"
    assert div.expected_fields is not None and div.got_fields is not None
    assert div.expected_fields["counter_echo"] == div.got_fields["counter_echo"] == div.sensor_index
    assert div.expected_fields["current2_a"] != div.got_fields["current2_a"]
    assert other.matched == div.index  # everything before the first divergence matched


def test_vehicle_mode_controller_and_recorder_only(tmp_path: Path) -> None:
    """--no-plant: the controller answers a vehicle's sensor frames; the recorder logs both ways."""
    import threading
    import time

    from bridge.bus import open_bus
    from bridge.codec import Encoder
    from bridge.contract import load_contract
    from bridge.mcap_log import LogReader
    from controller.config import ControllerConfig
    from plant_sim.node import PlantConfig
    from rig.config import HilConfig
    from rig.run import run_hil

    contract = load_contract()
    spec = f"virtual:{uuid.uuid4().hex}"
    vehicle = open_bus(spec, contract=contract, kinds=("DAMPER_CMD",))
    enc = Encoder(contract, corner=0)
    stop = threading.Event()

    def sensor() -> None:  # a displacement-only vehicle sensor at 100 Hz
        k = 0
        while not stop.is_set():
            vehicle.send(enc.sensor(k, 0.02 * np.sin(0.1 * k)))
            k += 1
            time.sleep(0.01)

    th = threading.Thread(target=sensor, daemon=True)
    mcap = tmp_path / "vehicle.mcap"
    cfg = HilConfig(plant=PlantConfig(sensor_divisor=10), controller=ControllerConfig(K1=1.0, K2=0.0),
                    bus=spec, mode="realtime", before_s=0.0, duration_s=2.0, record=str(mcap), rerun="none",
                    no_plant=True)
    th.start()
    try:
        s = run_hil(cfg)
    finally:
        stop.set()
        th.join(2.0)
        vehicle.shutdown()
    assert s["topology"] == "vehicle"
    seg = s["segments"][0]
    assert seg["name"] == "vehicle" and seg["stats"]["n"] > 100
    assert 0.0 < seg["stats"]["y_peak_m"] <= 0.0201
    assert seg["controller"]["commands_sent"] > 100
    with LogReader(mcap) as reader:
        topics = reader.topics()
    assert topics.get("/decoded/command", 0) > 100 and topics.get("/controller/state", 0) > 100
    assert topics.get("/plant/state", 0) == 0


def test_live_rerun_view_streams_during_the_run(tmp_path: Path, monkeypatch: object) -> None:
    """--rerun spawn streams through bridge.views.LiveView (the viewer replaced by an .rrd sink here)."""
    import pytest

    from bridge import views

    opened: list[str] = []
    real_open = views.open_recording
    live_rrd = tmp_path / "live.rrd"

    def fake_open(target: str, *a: object, **kw: object) -> object:
        opened.append(target)
        return real_open(str(live_rrd))

    mp = pytest.MonkeyPatch()
    mp.setattr(views, "open_recording", fake_open)
    try:
        s = _run_json(["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--before", "1", "--duration", "2",
                       "--record", str(tmp_path / "live.mcap"), "--rerun", "spawn", "--json"])
    finally:
        mp.undo()
    assert opened == ["spawn"]
    assert s["rerun"].startswith("spawn")
    assert live_rrd.is_file() and live_rrd.stat().st_size > 10_000
    assert main(["hil", "--rerun", "bogus", "--record", str(tmp_path / "x.mcap")]) == 2
