"""The deterministic Controller: frames in (through the real codec), commands out, faults to fail-safe."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.codec import DamperMode, Decoder, Encoder
from bridge.contract import load_contract
from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.core import Controller, ControlOutput
from controller.errors import ControllerInitializationError
from controller.safety import State

CONTRACT = load_contract()
G1, G2 = CONTRACT.actuator_gain(1), CONTRACT.actuator_gain(2)
CFG = ControllerConfig(K1=1.0, K2=2.0, sensor_rate_hz=100.0, degrade_after=1, fail_safe_after=3,
                       recover_after=4, fail_safe_current1_a=0.1, fail_safe_current2_a=0.2, stroke_m=0.5,
                       max_step_m=0.05)
T = 10_000_000  # ns per period


class Rig:
    """A sensor encoder and the controller's decoder, as on a bus."""

    def __init__(self, cfg: ControllerConfig = CFG) -> None:
        self.enc = Encoder(CONTRACT, corner=cfg.corner)
        self.dec = Decoder(CONTRACT)
        self.ctl = Controller(cfg, CONTRACT)
        self.k = 0

    def feed_msg(self, msg: can.Message) -> ControlOutput | None:
        reject, frame = self.dec.decode(msg)
        out = self.ctl.on_sensor(reject, frame, self.k * T)
        return None if out is None else out.copy()

    def good(self, y: float = 0.01, z: float | None = 0.1,
             counter: int | None = None) -> ControlOutput | None:
        out = self.feed_msg(self.enc.sensor(self.k if counter is None else counter, y, z))
        self.k += 1
        return out


def test_law_through_the_codec_and_counter_echo() -> None:
    r = Rig()
    for _ in range(3):
        out = r.good(0.02, 0.3)
        assert out is not None and out.state is State.ACTIVE and out.mode is DamperMode.ACTIVE
        assert out.counter_echo == r.k - 1
        assert out.z_source == "frame"
        assert out.current1_a == pytest.approx(1.0 * 0.02 / G1, abs=1e-5)  # y is quantised to 10 µm
        assert out.current2_a == pytest.approx(2.0 * 0.3 / G2, abs=1e-4)
    # the command encodes and decodes to the same values (0.2 mA resolution)
    msg = r.ctl.encode(r.ctl.out, Encoder(CONTRACT, corner=0))
    _, cmd = Decoder(CONTRACT).decode(msg)
    assert cmd.counter_echo == 2 and cmd.mode is DamperMode.ACTIVE
    assert cmd.current2_a == pytest.approx(r.ctl.out.current2_a, abs=2e-4)


def test_estimator_used_when_velocity_invalid() -> None:
    r = Rig(CFG.replace(q=1.0, fractional_scheme="gl"))
    r.good(0.0, None)
    out = r.good(0.01, None)
    assert out.z_source == "fractional"
    # z = dy/dt + u1_applied, u1_applied = I1(prev) * G1 = K1 * y_prev = 0
    assert out.z_mps == pytest.approx(0.01 / 0.01, rel=1e-3)


def test_bad_crc_frames_to_fail_safe_then_recover() -> None:
    r = Rig()
    r.good()
    for _ in range(3):
        msg = r.enc.sensor(r.k, 0.01, 0.1)
        msg.data[0] ^= 0xFF
        out = r.feed_msg(msg)
        r.k += 1
    assert out.state is State.FAIL_SAFE and out.mode is DamperMode.PASSIVE
    assert (out.current1_a, out.current2_a) == (0.1, 0.2)
    assert out.faults & Fault.E2E_ERROR and out.cause == "reject"
    assert out.counter_echo == 0  # the last good counter
    # the first intact frame after them is an E2E alive-counter skip (the decoder is strict): rejected
    out = r.good()
    assert out.cause == "reject" and r.ctl.safety.reason_counts[4] == 1  # COUNTER_SKIPPED
    for _ in range(3):
        out = r.good()
        assert out.state is State.FAIL_SAFE and out.mode is DamperMode.PASSIVE
    out = r.good()
    assert out.state is State.ACTIVE and out.faults == 0 and out.mode is DamperMode.ACTIVE


def test_garbage_frames_counted_not_raised() -> None:
    r = Rig()
    r.good()
    sid = CONTRACT.frame_id("SENSOR", 0)
    for data in (b"", b"\x00" * 3, bytes(range(8)), b"\xff" * 8):
        r.feed_msg(can.Message(arbitration_id=sid, data=data, is_extended_id=False))
    assert r.ctl.state is State.FAIL_SAFE
    assert r.ctl.safety.reason_counts[2] >= 1  # WRONG_DLC
    # unknown ids are ignored entirely
    assert r.feed_msg(can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False)) is None


def test_timeouts_to_fail_safe_and_init_ignores_them() -> None:
    r = Rig()
    for t in range(5):
        assert r.ctl.on_timeout(t) is None  # INIT: nothing to echo, not a fault
    assert r.ctl.state is State.INIT and r.ctl.faults == 0
    r.good()
    outs = [r.ctl.on_timeout(10 * T + i * T).copy() for i in range(3)]
    assert [o.state for o in outs] == [State.DEGRADED, State.DEGRADED, State.FAIL_SAFE]
    assert outs[0].mode is DamperMode.ACTIVE and outs[-1].mode is DamperMode.PASSIVE
    assert outs[-1].faults == Fault.SENSOR_TIMEOUT


@pytest.mark.parametrize("case", ["stroke", "step", "stale"])
def test_implausible_values_and_stale_counter(case: str) -> None:
    r = Rig()
    r.good(0.0)
    for i in range(3):
        if case == "stroke":
            out = r.good(0.6)  # stroke is 0.5 m
        elif case == "step":
            out = r.good(0.2 * (1 - 2 * (i % 2)))  # +-0.2 m jumps, max step 0.05 m
        else:
            # the same sample counter again: no new sample, so it is answered (a hold) only once the
            # next sample is overdue - never in the period that sample is still due in
            if i == 0:
                assert r.good(0.0, counter=0) is None and r.ctl.suppressed == 1
            out = r.good(0.0, counter=0)
        assert out.cause == "implausible"
    assert out.state is State.FAIL_SAFE
    expected = Fault.E2E_ERROR if case == "stale" else Fault.RANGE_ERROR
    assert out.faults & expected


def test_counter_jump_is_not_adopted_until_a_run_resynchronises() -> None:
    r = Rig()
    r.good(0.0, counter=0)
    assert r.good(0.0, counter=5) is None  # unexplained jump of 5 samples: no new sample of this stream
    assert r.ctl.faults & Fault.E2E_ERROR and r.ctl.safety.reason_counts[8] == 1  # COUNTER_JUMP
    assert r.ctl.state is State.DEGRADED
    # the old sequence goes on: adopted and commanded at once, the jump is forgotten
    out = r.good(0.0, counter=1)
    assert out.cause == "sensor" and out.counter_echo == 1
    # a new sequence alone: CFG.resync_frames consecutive plausible frames re-synchronise to it
    outs = [r.good(0.0, counter=1000 + i) for i in range(CFG.resync_frames)]
    assert all(o is None or o.z_source == "hold" for o in outs[:-1])
    assert outs[-1].cause == "sensor" and outs[-1].counter_echo == 1000 + CFG.resync_frames - 1
    assert r.ctl.safety.reason_counts[8] == 2


def test_determinism_same_inputs_same_commands() -> None:
    def run() -> list[bytes]:
        r = Rig(CFG.replace(velocity_source="fractional", q=0.98, rate_limit_a_per_s=20.0))
        enc = Encoder(CONTRACT, corner=0)
        out = []
        for k in range(200):
            o = r.good(0.1 * __import__("math").sin(0.05 * k), None)
            out.append(bytes(r.ctl.encode(o, enc).data))
        return out

    a, b = run(), run()
    assert a == b and len(set(a)) > 100


def test_listen_only_commands_carry_listen_mode() -> None:
    r = Rig(CFG.replace(listen_only=True))
    out = r.good()
    assert out.state is State.LISTEN_ONLY and out.mode is DamperMode.LISTEN_ONLY


def test_fail_safe_current_outside_dbc_range_is_refused() -> None:
    with pytest.raises(ControllerInitializationError, match="fail_safe_current1_a"):
        Controller(CFG.replace(fail_safe_current1_a=100.0), CONTRACT)


def test_other_corner_ignored() -> None:
    r = Rig()
    other = Encoder(CONTRACT, corner=1)
    assert r.feed_msg(other.sensor(0, 0.0, 0.0)) is None
    assert r.ctl.ignored == 1


_EVENTS = ["good", "novel", "crc", "timeout", "stale", "jump", "spike", "garbage"]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(events=st.lists(st.tuples(st.sampled_from(_EVENTS), st.floats(-0.3, 0.3), st.floats(-2.0, 2.0)),
                       min_size=1, max_size=80),
       K1=st.floats(-50.0, 50.0), K2=st.floats(-50.0, 50.0), semi=st.booleans(),
       rate=st.sampled_from([math.inf, 30.0]))
def test_invariants_under_random_fault_sequences(events: list[tuple[str, float, float]], K1: float, K2: float,
                                                 semi: bool, rate: float) -> None:
    """Whatever arrives: currents stay in the DBC range, PASSIVE iff FAIL_SAFE, the rate limit holds
    between controlled commands, and fault bits are DBC bits."""
    cfg = CFG.replace(K1=K1, K2=K2, semi_active=semi, rate_limit_a_per_s=rate, stroke_m=0.25)
    r = Rig(cfg)
    lo1, hi1 = CONTRACT.current_range(1)
    lo2, hi2 = CONTRACT.current_range(2)
    step = rate * cfg.period_s
    prev = None
    all_bits = 0
    for f in Fault:
        all_bits |= int(f)
    for kind, y, z in events:
        suppressed = r.ctl.suppressed
        if kind == "good":
            out = r.good(y, z)
        elif kind == "novel":
            out = r.good(y, None)
        elif kind == "crc":
            msg = r.enc.sensor(r.k, y, z)
            msg.data[0] ^= 0x01
            out = r.feed_msg(msg)
            r.k += 1
        elif kind == "timeout":
            out = r.ctl.on_timeout(r.k * T)
            out = None if out is None else out.copy()
        elif kind == "stale":
            out = r.good(y, z, counter=max(r.k - 1, 0))
        elif kind == "jump":
            r.k += 3
            out = r.good(y, z)
        elif kind == "spike":
            out = r.good(0.29 if y >= 0 else -0.29, z)
        else:
            sid = CONTRACT.frame_id("SENSOR", 0)
            out = r.feed_msg(can.Message(arbitration_id=sid, data=bytes([int(abs(z) * 100) % 256] * 8),
                                         is_extended_id=False))
        if out is None:  # before the first good sample (no counter to echo yet), or a frame that
            # brought no new sample in a period that had its command already (counted as suppressed)
            assert not r.ctl.has_sample or (kind != "timeout" and r.ctl.suppressed == suppressed + 1)
            continue
        assert lo1 <= out.current1_a <= hi1 and lo2 <= out.current2_a <= hi2
        assert (out.mode is DamperMode.PASSIVE) == (out.state in (State.FAIL_SAFE, State.INIT))
        assert out.faults & ~all_bits == 0
        if semi and out.cause == "sensor" and out.state is State.ACTIVE:
            assert out.u1 * out.z_mps >= 0 and out.u2 * out.z_mps >= 0
        if (prev is not None and prev.mode is DamperMode.ACTIVE and out.mode is DamperMode.ACTIVE):
            assert abs(out.current1_a - prev.current1_a) <= step + 1e-12
            assert abs(out.current2_a - prev.current2_a) <= step + 1e-12
        prev = out
