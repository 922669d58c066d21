"""Four corners on one controller process and one plant node, over python-can's virtual bus.

- corner configurations: each error class named;
- a four-corner lockstep run in which the front-right sensor fails mid-run (bad CRCs): that corner
  goes to fail-safe, the other three stay ACTIVE and period-1, and their deadlines hold
  (tests/corners_scenario.py; the same scenario runs on vcan0 in tests/test_hil_corners_vcan.py);
- four-corner lockstep determinism: two runs record the same payloads, and each corner reproduces
  the offline reference loop (rig.reference) of its own quarter-car bit for bit;
- the live loop alone, realtime: a corner whose sensor falls silent times out into its own
  fail-safe while the others keep every deadline.
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from corners_scenario import CORNERS, FAILED, HEALTHY, check_failed_corner_scenario, corner_config

from bridge.bus import open_bus
from bridge.codec import Encoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader
from controller.config import ControllerConfig
from controller.corners import check_corners, corner_configs, parse_corners
from controller.errors import ConfigError
from controller.loop import ControlLoop
from rig.config import corner_plants, plan_segments
from rig.reference import run_reference
from rig.run import run_hil

CONTRACT = load_contract()


def _bus() -> str:
    return f"virtual:corners-{uuid.uuid4().hex[:8]}"


# ------------------------------------------------------------------------------------------ configs
def test_corner_configs_give_each_corner_its_ids_and_gains() -> None:
    cfgs = corner_configs(ControllerConfig(K2=2.0), parse_corners("FL,FR,RL,RR"), {2: {"K2": 1.5}})
    assert [c.corner for c in cfgs] == [0, 1, 2, 3]
    assert [c.K2 for c in cfgs] == [2.0, 2.0, 1.5, 2.0]
    ids = {CONTRACT.frame_id("SENSOR", c.corner) for c in cfgs}
    assert len(ids) == 4


@pytest.mark.parametrize(
    ("corners", "per", "text"),
    [
        ((), None, "no corner"),
        ((0, 0), None, "distinct"),
        ((0, 5), None, "0..3"),
        ((0, 1), {2: {"K1": 1.0}}, "corner RL, which is not served"),
        ((0, 1), {1: {"sensor_rate_hz": 500.0}}, "sensor_rate_hz is a setting of the loop"),
        ((0, 1), {1: {"K2": float("nan")}}, "K2"),
    ],
)
def test_corner_config_errors_are_named(
    corners: tuple[int, ...], per: dict[int, Any] | None, text: str
) -> None:
    with pytest.raises(ConfigError, match=text):
        corner_configs(ControllerConfig(), corners, per)


def test_corners_that_disagree_on_a_loop_setting_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"status_period_s .* differs"):
        check_corners([ControllerConfig(corner=0), ControllerConfig(corner=1, status_period_s=0.5)])
    with pytest.raises(ValueError, match="'XX'"):
        parse_corners("FL,XX")


# ---------------------------------------------------------------------------------- the must-show
def test_four_corners_one_sensor_fails_the_others_stay_active_and_period1(tmp_path: Path) -> None:
    mcap = tmp_path / "corners.mcap"
    summary = run_hil(corner_config(mcap, _bus()))
    check_failed_corner_scenario(summary, mcap, CONTRACT)
    for c in HEALTHY:  # on the virtual bus the healthy corners' own deadlines hold outright
        e = summary["corners"][("FL", "FR", "RL", "RR")[c]]
        assert e["controller_deadline_misses"] <= max(2, e["latency"]["samples"] // 200), e["latency"]


# ---------------------------------------------------------------------------------- determinism
def _payloads(mcap: Path) -> dict[str, Any]:
    """Per corner: the SENSOR and DAMPER_CMD payloads and the plant states (step, y, z, x, u1, u2)."""
    ids = {CONTRACT.frame_id(k, c): (k, c) for k in ("SENSOR", "DAMPER_CMD") for c in CORNERS}
    out: dict[str, Any] = {f"{k}{c}": [] for k, c in ids.values()}
    states: dict[int, list[tuple[float, ...]]] = {c: [] for c in CORNERS}
    with LogReader(mcap) as reader:
        for _d, msg in reader.frames():
            key = ids.get(msg.arbitration_id)
            if key is not None:
                out[f"{key[0]}{key[1]}"].append(bytes(msg.data))
        for m in reader.messages(topics=["/plant/state"]):
            p = m.message
            states[int(p.corner)].append((p.step, p.y_m, p.z_mps, p.x_m, p.u1, p.u2))
    for c in CORNERS:
        out[f"state{c}"] = sorted(states[c])
    return out


def test_four_corner_lockstep_is_deterministic_and_each_corner_matches_its_reference(tmp_path: Path) -> None:
    runs = []
    for i in range(2):
        cfg = corner_config(
            tmp_path / f"det{i}.mcap", _bus(), duration_s=3.0, before_s=1.0, faults=(), seed=3, noise_m=1e-4
        )
        run_hil(cfg)
        runs.append(_payloads(Path(cfg.record)))
    assert runs[0] == runs[1]
    segs = plan_segments(cfg)
    n = sum(s.periods for s in segs)
    plants = corner_plants(cfg)
    for i, c in enumerate(CORNERS):
        ref = run_reference(plants[i], [(s.periods, s.corners[i]) for s in segs], CONTRACT)
        got = runs[0]
        assert len(got[f"SENSOR{c}"]) == n
        assert got[f"SENSOR{c}"] == ref.sensor_data, f"corner {c}"
        assert got[f"DAMPER_CMD{c}"] == ref.command_data, f"corner {c}"
        assert [s[1] for s in got[f"state{c}"]] == ref.y_m
    # the corners are not copies of one another: the rear wheels see the delayed road, and each
    # corner its own sensor noise
    assert runs[0]["SENSOR0"] != runs[0]["SENSOR2"] and runs[0]["SENSOR0"] != runs[0]["SENSOR1"]


# ---------------------------------------------------------------------------------- the loop alone
def _sensor_thread(
    bus_spec: str,
    corners: tuple[int, ...],
    silent: int,
    t_silent: tuple[float, float],
    rate_hz: float,
    duration_s: float,
    out: dict[str, Any],
) -> threading.Thread:
    """Send SENSOR frames of ``corners`` at ``rate_hz`` (a smooth sine; corner ``silent`` stops over
    ``t_silent`` s of the run) for ``duration_s``."""
    bus = open_bus(bus_spec, contract=CONTRACT)
    encs = {c: Encoder(CONTRACT, corner=c) for c in corners}

    def run() -> None:
        period = 1.0 / rate_hz
        t0 = time.perf_counter()
        k = 0
        try:
            while (t := time.perf_counter() - t0) < duration_s:
                y = 0.01 * np.sin(2 * np.pi * k * period)
                z = 0.01 * 2 * np.pi * np.cos(2 * np.pi * k * period)
                for c, enc in encs.items():
                    if c == silent and t_silent[0] <= t < t_silent[1]:
                        continue
                    bus.send(enc.sensor(k % 65536, y, z))
                k += 1
                delay = t0 + k * period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        finally:
            out["sent"] = k
            bus.shutdown()

    return threading.Thread(target=run, daemon=True)


def test_a_silent_corner_times_out_alone_and_the_others_keep_their_deadlines() -> None:
    spec = _bus()
    rate = 100.0
    cfgs = corner_configs(
        ControllerConfig(
            K1=0.0, K2=1.0, sensor_rate_hz=rate, timeout_periods=10.0, max_velocity_mismatch_mps=8.0
        ),
        CORNERS,
    )
    ctl_bus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
    loop = ControlLoop(cfgs, CONTRACT, ctl_bus)
    loop.warm_up()
    out: dict[str, Any] = {}
    sender = _sensor_thread(spec, CORNERS, FAILED, (1.0, 2.0), rate, 3.0, out)
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    th.start()
    time.sleep(0.2)
    sender.start()
    sender.join(10.0)
    time.sleep(0.015)  # the last frames answered, before any corner's 100 ms timeout
    stop.set()
    th.join(10.0)
    ctl_bus.shutdown()
    m = loop.metrics
    per = m.corners
    failed = per["FR"]
    assert failed["timeouts"] >= 50  # ~1 s of silence at 100 Hz, less the 10-period timeout
    assert failed["time_in_state_s"]["FAIL_SAFE"] > 0.0, failed
    for c in HEALTHY:
        e = per[("FL", "FR", "RL", "RR")[c]]
        assert e["timeouts"] == 0, e
        assert e["final_state"] == "ACTIVE" and e["transitions"] == 1, e
        assert e["time_in_state_s"]["FAIL_SAFE"] == 0.0
        assert e["commands_sent"] >= out["sent"] - 2
        # latency per corner: measured, within the 10 ms period (a stall of the shared host may cost one)
        assert e["deadline_misses"] <= max(1, out["sent"] // 100), e
        assert e["latency_samples"] >= out["sent"] - 2
    assert m.commands_sent == sum(e["commands_sent"] for e in per.values())
