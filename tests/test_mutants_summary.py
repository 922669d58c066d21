"""The HIL summary's pure parts and its assembly, checked against numpy and the inputs it was given
(mutation run over ``rig/summary.py``, issue #14; no HIL run: each test takes milliseconds).

- ``segment_stats``: rms ``sqrt(mean(v^2))`` and peak ``max|v|`` of x and y, rms of u1 and u2 and the
  fail-safe fraction, recomputed with numpy from a synthetic series whose every column is non-zero;
- ``forcing_periods``: whole forcing periods ``floor((span - transient) / (2π/ω))`` at exact multiples;
- ``build_summary`` in vehicle mode (no plant) on a small recorded MCAP of SENSOR frames: the vehicle
  entry's y figures against numpy, the plant's exponents and the result's blocks passed through, and
  every non-zero fault counter listed under its name.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bridge.codec import SensorFrame
from bridge.mcap_log import Recorder
from controller.config import ControllerConfig
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig
from rig.config import HilConfig
from rig.summary import PlantSeries, build_summary, forcing_periods, segment_stats


def _series(n: int = 257, seed: int = 3) -> PlantSeries:
    rng = np.random.default_rng(seed)
    t = np.arange(1, n + 1) * 0.01
    return PlantSeries(t, rng.normal(0.0, 0.02, n), rng.normal(0.0, 0.3, n), rng.normal(0.01, 0.05, n),
                       rng.normal(0.5, 0.7, n), rng.normal(-0.2, 1.1, n), rng.random(n) < 0.3)


def test_segment_stats_match_numpy() -> None:
    s = _series()
    got = segment_stats(s)
    rms = {k: float(np.sqrt(np.mean(v ** 2))) for k, v in (("x", s.x_m), ("y", s.y_m), ("u1", s.u1),
                                                            ("u2", s.u2))}
    assert got["n"] == s.t_s.size and got["t_start_s"] == s.t_s[0] and got["t_stop_s"] == s.t_s[-1]
    assert got["x_rms_m"] == pytest.approx(rms["x"], rel=1e-12)
    assert got["y_rms_m"] == pytest.approx(rms["y"], rel=1e-12)
    assert got["u1_rms"] == pytest.approx(rms["u1"], rel=1e-12)
    assert got["u2_rms"] == pytest.approx(rms["u2"], rel=1e-12)
    assert got["x_peak_m"] == float(np.abs(s.x_m).max()) and got["y_peak_m"] == float(np.abs(s.y_m).max())
    assert got["fail_safe_fraction"] == pytest.approx(s.fail_safe.sum() / s.t_s.size, rel=1e-12)
    empty = segment_stats(PlantSeries(*(np.zeros(0) for _ in range(6)), np.zeros(0, dtype=bool)))
    assert empty == {"n": 0}


@pytest.mark.parametrize(("periods", "transient_periods"), [(20, 0), (21, 3), (7, 2)])
def test_forcing_periods_counts_whole_periods(periods: int, transient_periods: int) -> None:
    omega = 2.0 * math.pi / 0.5  # T = 0.5 s exactly
    span, transient = 0.5 * periods, 0.5 * transient_periods
    assert forcing_periods(span, omega, transient) == periods - transient_periods
    assert forcing_periods(span - 1e-3, omega, transient) == periods - transient_periods - 1
    assert forcing_periods(transient / 2, omega, transient) == 0  # never negative


def _vehicle_log(path: Path, ys: np.ndarray) -> None:
    with Recorder(path, None) as rec:
        for k, y in enumerate(ys):
            rec.sensor(1_000_000_000 + k * 10_000_000, SensorFrame(0, k, float(y), None, False, k % 16))


def test_vehicle_summary_figures_and_pass_through(tmp_path: Path) -> None:
    ys = np.random.default_rng(5).normal(0.0, 0.01, 50)
    mcap = tmp_path / "veh.mcap"
    _vehicle_log(mcap, ys)
    params = SuspensionParams().replace(q1=0.93, q2=0.87, omega=7.78)
    cfg = HilConfig(plant=PlantConfig(params=params), controller=ControllerConfig(K1=0.5, K2=2.0),
                    no_plant=True, record=str(mcap), rerun="none", before_s=0.0)
    ctrl = {"final_state": "ACTIVE", "deadline_misses": 2, "latency_p50_us": 11.0, "latency_samples": 50,
            "faults": 3, "rejected": {"BAD_CRC": 1}, "timeouts": 4, "rt_applied": ["mlockall"],
            "rt_warnings": []}
    result = {"controllers": [ctrl],
              "plant": {"rejected": {"WRONG_DLC": 2}, "actuator_timeouts": 1, "missing_commands": 5,
                        "round_trip_ns": {"p50": 123}, "deadline_misses": 7},
              "monitor": {"frames": 99, "rejected": {"BAD_CRC": 6}}, "recorder": {"dropped": 8}}
    s = build_summary(cfg, [], result, mcap, wall_s=1.5)
    assert (s["q1"], s["q2"], s["omega"]) == (0.93, 0.87, 7.78)
    (veh,) = s["segments"]
    assert veh["name"] == "vehicle" and (veh["K1"], veh["K2"]) == (0.5, 2.0)
    assert veh["t_stop_s"] == pytest.approx(0.49, abs=1e-9)  # 50 frames 10 ms apart, from the first
    assert veh["stats"]["n"] == 50
    assert veh["stats"]["y_rms_m"] == pytest.approx(float(np.sqrt(np.mean(ys ** 2))), rel=1e-9, abs=1e-12)
    assert veh["stats"]["y_peak_m"] == pytest.approx(float(np.abs(ys).max()), abs=1e-9)
    assert veh["controller"]["final_state"] == "ACTIVE"
    assert s["latency"] == {"p50_us": 11.0, "samples": 50}
    assert s["controller_deadline_misses"] == 2 and s["plant_deadline_misses"] == 7
    assert s["round_trip_ns"] == {"p50": 123}
    assert s["monitor"] == {"frames": 99, "rejected": {"BAD_CRC": 6}} and s["recorder"] == {"dropped": 8}
    assert s["rt"] == {"applied": ["mlockall"], "warnings": []}
    assert s["faults"] == {
        "controller_vehicle_faults": 3, "controller_vehicle_rejected": {"BAD_CRC": 1},
        "controller_vehicle_timeouts": 4, "plant_rejected_commands": {"WRONG_DLC": 2},
        "plant_actuator_timeouts": 1, "plant_missing_commands": 5, "monitor_rejected_frames": {"BAD_CRC": 6},
        "recorder_dropped": 8}


def test_a_segment_shorter_than_its_transient_uses_all_of_it_and_says_so(tmp_path: Path) -> None:
    from rig.config import Segment

    plant = PlantConfig(params=SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78))
    mcap = tmp_path / "short.mcap"
    steps = [plant.sensor_divisor * k for k in range(1, 6)]  # five sensor periods
    ys = [0.001, -0.002, 0.003, -0.001, 0.002]
    with Recorder(mcap, None) as rec:
        for k, (step, y) in enumerate(zip(steps, ys, strict=True)):
            rec.plant_state(1_000 + k, step=step, y_m=y, z_mps=0.0, x_m=2 * y, u1=0.0, u2=0.0,
                            fail_safe=False)
    t_stop = steps[-1] * plant.h
    cfg = HilConfig(plant=plant, controller=ControllerConfig(K2=1.0), record=str(mcap), rerun="none",
                    before_s=0.0, duration_s=t_stop, transient_s=1.0)
    seg = Segment("after", len(steps), ControllerConfig(K2=1.0))
    s = build_summary(cfg, [seg], {"segments": [{"t_start_s": 0.0, "t_stop_s": t_stop}],
                                   "controllers": [{"final_state": "ACTIVE"}]}, mcap, wall_s=0.1)
    (entry,) = s["segments"]
    assert entry["transient_used_s"] == 0.0 and entry["stats_window_s"] == [0.0, t_stop]
    assert entry["stats"]["n"] == 5
    assert entry["stats"]["y_rms_m"] == pytest.approx(float(np.sqrt(np.mean(np.square(ys)))), rel=1e-12)
