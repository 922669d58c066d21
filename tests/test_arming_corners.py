"""Arming a loop that serves four corners (issue #12, commissioning): one gate per corner.

- On the virtual bus, one ControlLoop serves FL, FR, RL, RR, armed at start: each corner ramps from
  its own fail-safe currents to the law's output at (DBC current range) / ramp_s per sample, its ramp
  as long as its own distance needs; FR's sensor fails mid-ramp (bad CRCs): FR commands its fail-safe
  currents at once and ramps again from them when it recovers, the other three ramp on untouched.
- A hold output (a sensor timeout) during a ramp repeats the ramp's current and does not end it (it
  used to: the next law output then jumped to the target unlimited).
- SIGUSR1 arms every corner; the enable frame's corner mask (``data[1]``) arms only the corners named.
- ``mrhil control --corners FL,FR,RL,RR --arm`` runs (it was refused for more than one corner).
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
import uuid
from collections.abc import Sequence
from typing import Any

import can
import pytest
from test_link_loss import EventSink

from bridge.bus import open_bus
from bridge.cli import main
from bridge.codec import Encoder, Reject, SensorFrame
from bridge.contract import load_contract
from bridge.settings import ArmingSettings
from bridge.vocab import DamperMode
from controller.arming import ArmedController, Arming, ArmState
from controller.config import ControllerConfig
from controller.core import Controller
from controller.corners import corner_configs
from controller.loop import ControlLoop

CONTRACT = load_contract()
RATE_HZ = 100.0
RAMP_S = 1.0
Y_M = 0.01  # constant displacement, zero velocity: the law's target is constant (u1 = K1 y)
FAIL_SAFE = {0: (-5.0, -5.0), 1: (-4.0, 3.0), 2: (-3.0, -2.0), 3: (1.0, 4.0)}  # A, per corner
FAILED = 1  # FR
BAD_FRAMES = range(20, 50)  # FR's frames with a corrupted CRC: mid-ramp (its ramp takes 60 samples)


def _base(**kw: Any) -> ControllerConfig:
    return ControllerConfig(K1=100.0, K2=2.0, sensor_rate_hz=RATE_HZ, timeout_periods=20.0,
                            max_velocity_mismatch_mps=8.0, answer_newest=False, **kw)


def _configs() -> tuple[ControllerConfig, ...]:
    per = {c: {"fail_safe_current1_a": i1, "fail_safe_current2_a": i2} for c, (i1, i2) in FAIL_SAFE.items()}
    return corner_configs(_base(), (0, 1, 2, 3), per)


def _step_a() -> tuple[float, float]:
    """The ramp's step per sample of each channel: (I_max - I_min) * T / ramp_s (A)."""
    (lo1, hi1), (lo2, hi2) = CONTRACT.current_range(1), CONTRACT.current_range(2)
    return (hi1 - lo1) / RATE_HZ / RAMP_S, (hi2 - lo2) / RATE_HZ / RAMP_S


def _target(cfg: ControllerConfig) -> tuple[float, float]:
    """The law's output for the constant sensor frame, from a plain (ungated) controller."""
    ctl = Controller(cfg, CONTRACT)
    out = None
    for k in range(5):
        out = ctl.on_sensor(Reject.OK, SensorFrame(cfg.corner, k, Y_M, 0.0, True, k % 16), k * cfg.period_ns)
    assert out is not None and out.mode is DamperMode.ACTIVE, out
    return out.current1_a, out.current2_a


def _send_sensors(spec: str, n: int, bad: Sequence[int], failed: int) -> threading.Thread:
    """Send ``n`` periods of the four corners' SENSOR frames at RATE_HZ; corner ``failed``'s frames of
    the periods ``bad`` go out with a corrupted E2E CRC (byte 0)."""
    bus = open_bus(spec, contract=CONTRACT, kinds=())
    encs = {c: Encoder(CONTRACT, corner=c) for c in range(4)}

    def run() -> None:
        t0 = time.perf_counter()
        try:
            for k in range(n):
                for c, enc in encs.items():
                    msg = enc.sensor(k, Y_M, 0.0)
                    if c == failed and k in bad:
                        data = bytearray(msg.data)
                        data[0] ^= 0x5A
                        msg.data = data
                    bus.send(msg)
                delay = t0 + (k + 1) / RATE_HZ - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        finally:
            bus.shutdown()

    return threading.Thread(target=run, daemon=True)


Pair = tuple[float, float]


def _check_steps(rows: Sequence[dict[str, Any]], start: Pair, step: Pair) -> None:
    """Consecutive ACTIVE commands of a corner, from ``start``, never move a channel by more than its step."""
    last = start
    for r in rows:
        now = (r["current1_a"], r["current2_a"])
        for ch in (0, 1):
            assert abs(now[ch] - last[ch]) <= step[ch] + 1e-9, (r, last)
        last = now


def _ramp_length(rows: Sequence[dict[str, Any]], target: Pair) -> int:
    """Law answers (holds excluded) up to and including the first at the target, -1 when never."""
    n = 0
    for r in rows:
        if r["z_source"] == "hold":
            continue
        n += 1
        if (r["current1_a"], r["current2_a"]) == target:
            return n
    return -1


def _expected_length(start: Pair, target: Pair, step: Pair) -> int:
    return max(math.ceil(abs(target[ch] - start[ch]) / step[ch] - 1e-9) for ch in (0, 1))


def test_four_corners_ramp_each_on_its_own_and_a_fault_mid_ramp_stops_only_its_corner() -> None:
    spec = f"virtual:arm4-{uuid.uuid4().hex[:8]}"
    cfgs = _configs()
    arming = Arming.from_settings(ArmingSettings(ramp_s=RAMP_S), cfgs, CONTRACT, arm=True)
    assert arming is not None and len(arming.controllers) == 4 and arming.corners == ("FL", "FR", "RL", "RR")
    sink = EventSink()
    for ctl in arming.controllers:
        ctl.sink = sink  # type: ignore[assignment]
    bus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
    loop = ControlLoop(cfgs, CONTRACT, bus, recorder=sink, controller=arming.controllers)  # type: ignore[arg-type]
    loop.warm_up()
    stop = threading.Event()
    runner = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    runner.start()
    time.sleep(0.3)
    sender = _send_sensors(spec, 250, BAD_FRAMES, FAILED)
    sender.start()
    sender.join(30.0)
    time.sleep(0.05)
    stop.set()
    runner.join(30.0)
    bus.shutdown()
    step = _step_a()
    assert step[0] > 0 and step[1] > 0
    for ctl in arming.controllers:
        c = ctl.config.corner
        fs, target = FAIL_SAFE[c], _target(ctl.config)
        rows = [r for r in sink.states if r["corner"] == c]
        i0 = next(i for i, r in enumerate(rows) if r["mode"] == "ACTIVE")
        assert all((r["mode"], r["current1_a"], r["current2_a"]) == ("PASSIVE", *fs) for r in rows[:i0])
        after = rows[i0:]
        expected = _expected_length(fs, target, step)
        assert expected >= 10  # a real ramp, not a jump
        assert ctl.arm_state is ArmState.ARMED, (c, ctl.transitions)
        assert [s for _, s in ctl.transitions] == [ArmState.ARMED], ctl.transitions  # one ramp, not early
        if c != FAILED:
            assert all(r["mode"] == "ACTIVE" for r in after), c  # FR's fault never reached this corner
            _check_steps(after, fs, step)
            n = _ramp_length(after, target)
            assert expected <= n <= expected + 1, (c, n, expected)  # its own distance, as fast as allowed
            continue
        # FR: it was ramping when its sensor failed; fail-safe at once, then a ramp again from it
        j = next(i for i, r in enumerate(after) if r["mode"] == "PASSIVE")
        before = after[:j]
        _check_steps(before, fs, step)
        assert _ramp_length(before, target) == -1, "FR's fault came after its ramp: not mid-ramp"
        assert any(abs(r["current2_a"] - fs[1]) >= 5 * step[1] for r in before)  # well into its ramp
        k = next(i for i in range(j, len(after)) if after[i]["mode"] == "ACTIVE")
        assert all((r["mode"], r["current1_a"], r["current2_a"]) == ("PASSIVE", *fs) for r in after[j:k])
        back = after[k:]
        assert all(r["mode"] == "ACTIVE" for r in back)
        _check_steps(back, fs, step)  # from the fail-safe currents again, rate-limited
        n = _ramp_length(back, target)
        assert expected <= n <= expected + 1, (n, expected)
        t_armed = ctl.transitions[0][0]
        assert t_armed > after[k - 1]["t_ns"]  # armed only after the fault was over
    texts = [t for _, _, t in sink.events]
    for name in ("FL", "FR", "RL", "RR"):
        assert sum(t.startswith(f"corner {name}: ramp done") for t in texts) == 1, texts
    states = {name: s["final_state"] for name, s in loop.metrics.corners.items()}
    assert states == dict.fromkeys(("FL", "FR", "RL", "RR"), "ACTIVE"), states


def _frame(k: int) -> SensorFrame:
    return SensorFrame(0, k, Y_M, 0.0, True, k % 16)


def test_a_timeout_hold_during_the_ramp_does_not_end_it() -> None:
    cfg = _base(fail_safe_current1_a=-5.0, fail_safe_current2_a=-5.0)
    gated = ArmedController(cfg, CONTRACT, ramp_s=RAMP_S, armed=True)
    step = _step_a()
    target = _target(cfg)
    last = (-5.0, -5.0)
    currents = []
    for k in range(40):
        out = gated.on_sensor(Reject.OK, _frame(k), k * cfg.period_ns)
        assert out is not None and out.mode is DamperMode.ACTIVE
        currents.append((out.current1_a, out.current2_a))
        if k == 10:  # a late frame: the core holds the ramp's current
            hold = gated.on_timeout(k * cfg.period_ns + cfg.period_ns // 2 * 3)
            assert hold is not None and hold.z_source == "hold"
            assert (hold.current1_a, hold.current2_a) == currents[-1]
            assert gated.arm_state is ArmState.RAMPING  # a hold is no "ramp done"
    for now in currents:
        assert all(abs(now[ch] - last[ch]) <= step[ch] + 1e-9 for ch in (0, 1)), (now, last)
        last = now
    assert currents[-1] != target and gated.arm_state is ArmState.RAMPING  # 40 of the 70 steps


def _four(armed: bool = False) -> Arming:
    arming = Arming.from_settings(ArmingSettings(require_enable=True, ramp_s=RAMP_S, enable_frame_id=0x7E0),
                                  _configs(), CONTRACT, arm=armed)
    assert arming is not None
    return arming


def _tick(arming: Arming, k: int) -> None:
    for ctl in arming.controllers:
        ctl.on_sensor(Reject.OK, SensorFrame(ctl.config.corner, k, Y_M, 0.0, True, k % 16),
                      k * ctl.config.period_ns)


def test_sigusr1_arms_every_corner_and_the_enable_frame_mask_arms_the_named_ones() -> None:
    arming = _four()
    assert "corners FL,FR,RL,RR, each its own ramp" in arming.describe() and "DISARMED" in arming.describe()
    arming.start(open_bus_settings())
    try:
        _tick(arming, 0)
        assert set(arming.states().values()) == {ArmState.DISARMED}
        assert arming.on_enable_frame(bytes([1, 0b0100]))  # RL only
        _tick(arming, 1)
        assert arming.states() == {"FL": ArmState.DISARMED, "FR": ArmState.DISARMED,
                                   "RL": ArmState.RAMPING, "RR": ArmState.DISARMED}
        assert not arming.on_enable_frame(bytes([1, 0b10000]))  # no served corner: ignored
        assert not arming.on_enable_frame(bytes([7]))
        assert arming.ignored_frames == 2
        os.kill(os.getpid(), signal.SIGUSR1)  # every corner
        time.sleep(0.05)
        _tick(arming, 2)
        assert set(arming.states().values()) == {ArmState.RAMPING}
        assert arming.on_enable_frame(bytes([0, 0b0011]))  # disarm FL and FR
        _tick(arming, 3)
        assert arming.states() == {"FL": ArmState.DISARMED, "FR": ArmState.DISARMED,
                                   "RL": ArmState.RAMPING, "RR": ArmState.RAMPING}
        assert arming.on_enable_frame(bytes([0]))  # all
        _tick(arming, 4)
        assert set(arming.states().values()) == {ArmState.DISARMED}
    finally:
        arming.stop()


def open_bus_settings() -> Any:
    from bridge.bus import settings_of

    return settings_of(f"virtual:armmask-{uuid.uuid4().hex[:8]}")


def test_the_enable_frame_on_the_bus_arms_one_corner_of_four() -> None:
    channel = f"virtual:armframe-{uuid.uuid4().hex[:8]}"
    from bridge.bus import settings_of

    arming = _four()
    arming.start(settings_of(channel))
    try:
        with open_bus(channel) as operator:
            operator.send(can.Message(arbitration_id=0x7E0, data=[1, 0b1000], is_extended_id=False))
            deadline = time.monotonic() + 5
            while arming.enable_frames < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
        _tick(arming, 0)
        assert arming.states() == {"FL": ArmState.DISARMED, "FR": ArmState.DISARMED,
                                   "RL": ArmState.DISARMED, "RR": ArmState.RAMPING}
    finally:
        arming.stop()


def test_arming_refuses_a_corner_twice() -> None:
    cfg = _base()
    with pytest.raises(ValueError, match="distinct"):
        Arming([ArmedController(cfg, CONTRACT, 1.0), ArmedController(cfg, CONTRACT, 1.0)], ArmingSettings())


def test_control_cli_arms_four_corners(tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    bus = f"virtual:{uuid.uuid4().hex}"
    assert main(["control", "--corners", "FL,FR,RL,RR", "--arm", "--bus", bus, "--duration", "0.1"]) == 0
    err = capsys.readouterr().err
    assert "corners FL,FR,RL,RR, each its own ramp" in err and "armed at start" in err
    f = tmp_path / "car.toml"
    f.write_text('[corners]\nactive = ["FL", "RR"]\n[arming]\nrequire_enable = true\nramp_s = 2.0\n')
    bus = f"virtual:{uuid.uuid4().hex}"
    assert main(["control", "--config", str(f), "--bus", bus, "--duration", "0.1"]) == 0
    err = capsys.readouterr().err
    assert "corners FL,RR, each its own ramp" in err and "DISARMED" in err and "ramp 2 s" in err
