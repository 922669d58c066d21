"""Receiver-side gating, unit by unit: the damper ECU's command gate, the actuator's di/dt limit, the
controller's counter adoption, plausibility and one-command-per-period rule (docs/safety.md)."""

from __future__ import annotations

import math

import can
import pytest

from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder, Reject
from bridge.contract import load_contract
from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.core import Controller
from controller.errors import ConfigError
from controller.safety import Reason, State
from plant_sim.actuator import Actuator, ActuatorConfig, ActuatorError
from plant_sim.gate import CommandGate, GateConfig, GateError, GateVerdict
from plant_sim.node import PlantConfig
from plant_sim.plant_core import FAULT_CONTESTED, PlantCore

CONTRACT = load_contract()
M = CONTRACT.counter_modulo("SENSOR")
T = 10_000_000


def cmd(echo: int, mode: DamperMode = DamperMode.ACTIVE, alive: int = 0) -> DamperCommandFrame:
    return DamperCommandFrame(0, echo, 0.1, 0.2, mode, alive)


# ----------------------------------------------------------------------------- the command gate
def test_gate_applies_one_fresh_command_per_sample_and_refuses_the_rest() -> None:
    g = CommandGate(GateConfig(), M)
    g.begin_period(5)
    assert g.check(Reject.OK, cmd(5)) is GateVerdict.APPLIED
    assert g.check(Reject.OK, cmd(5)) is GateVerdict.DUPLICATE  # a second answer to sample 5
    assert g.conflicts == 1
    g.begin_period(6)
    assert g.check(Reject.OK, cmd(6)) is GateVerdict.SUSPENDED  # a conflict in the last period
    g.begin_period(7)
    assert g.check(Reject.OK, cmd(8)) is GateVerdict.FUTURE  # a sample not sent yet
    assert g.check(Reject.OK, cmd(5)) is GateVerdict.STALE  # two periods old (max_echo_age 1)
    assert g.check(Reject.OK, cmd(6)) is GateVerdict.APPLIED  # one period late: still newer
    assert g.check(Reject.OK, cmd(6, DamperMode.TEST)) is GateVerdict.WRONG_MODE
    assert g.check(Reject.OK, cmd(6, DamperMode.PASSIVE)) is GateVerdict.FAIL_SAFE
    assert g.check(Reject.OK, cmd(6, DamperMode.LISTEN_ONLY)) is GateVerdict.FAIL_SAFE
    assert g.check(Reject.BAD_CRC, None) is GateVerdict.REJECTED and g.conflicts == 1  # noise, no conflict
    assert g.counts[GateVerdict.APPLIED] == 2


def test_gate_is_contested_by_two_sequences_and_recovers_after_clean_periods() -> None:
    cfg = GateConfig(contest_after=2, recover_periods=4)
    g = CommandGate(cfg, M)
    for k in range(3):
        g.begin_period(k)
        g.check(Reject.OK, cmd(k))
        g.check(Reject.COUNTER_REPEATED, None)  # the other sender's frame took the alive counter
    assert g.contested and g.contested_events == 1
    g.begin_period(3)
    assert g.check(Reject.OK, cmd(3)) is GateVerdict.CONTESTED
    for k in range(4, 3 + cfg.recover_periods):  # periods 3.. are clean; recover_periods of them clear it
        g.begin_period(k)
        assert g.contested, k
        g.check(Reject.OK, cmd(k))
    g.begin_period(3 + cfg.recover_periods)
    assert not g.contested and g.conflicts == 0
    assert g.check(Reject.OK, cmd(3 + cfg.recover_periods)) is GateVerdict.APPLIED


def test_gate_test_mode_only_when_expected() -> None:
    g = CommandGate(GateConfig(expected_mode="TEST"), M)
    assert g.check(Reject.OK, cmd(0, DamperMode.TEST)) is GateVerdict.APPLIED
    assert g.check(Reject.OK, cmd(0, DamperMode.ACTIVE)) is GateVerdict.WRONG_MODE


@pytest.mark.parametrize(("key", "value"), [("max_rate_a_per_s", 0.0), ("max_rate_a_per_s", math.nan),
                                            ("expected_mode", "PASSIVE"), ("max_echo_age", -1),
                                            ("contest_after", 0), ("recover_periods", 1.5)])
def test_gate_config_names_the_bad_value(key: str, value: object) -> None:
    with pytest.raises(GateError, match=key):
        GateConfig(**{key: value})  # type: ignore[arg-type]


def test_plant_core_holds_fail_safe_while_contested_and_reports_it() -> None:
    core = PlantCore(PlantConfig(actuator=ActuatorConfig(time_constant_s=0.0)), CONTRACT)
    a, b = Encoder(CONTRACT, 0), Encoder(CONTRACT, 0)  # two senders, each its own alive sequence
    for _ in range(3):
        k = core.counter
        core.sensor_message()
        core.apply(a.damper_command(k, 1.0, 1.0, DamperMode.ACTIVE))
        core.apply(b.damper_command(k, -1.0, -1.0, DamperMode.ACTIVE))
        core.advance()
    assert core.gate.contested and core.actuator.fail_safe
    assert core.faults & FAULT_CONTESTED and core.state.name == "FAIL_SAFE"
    assert core.gate_counts().get("APPLIED", 0) <= 1


# ----------------------------------------------------------------------------- actuator di/dt
def test_actuator_rate_limit_bounds_di_dt_through_the_lag_and_not_the_fall_to_fail_safe() -> None:
    h, rate = 0.001, 250.0
    act = Actuator(ActuatorConfig(time_constant_s=0.002), (0.5, 5.0), ((-5.0, 5.0), (-5.0, 5.0)), h,
                   max_rate_a_per_s=rate)
    act.command(0.0, 5.0, -5.0, True)
    prev = (act.current1_a, act.current2_a)
    for n in range(40):
        act.advance(n * h)
        assert abs(act.current1_a - prev[0]) <= rate * h + 1e-12
        assert abs(act.current2_a - prev[1]) <= rate * h + 1e-12
        prev = (act.current1_a, act.current2_a)
    assert act.current1_a > 4.0  # it got there: 40 ms at 250 A/s is 10 A
    act.command(0.04, 0.0, 0.0, False)  # PASSIVE: down to the fail-safe current with the coil lag only
    act.advance(0.04)
    assert prev[0] - act.current1_a > rate * h
    with pytest.raises(ActuatorError, match="max_rate_a_per_s"):
        Actuator(ActuatorConfig(), (1.0, 1.0), ((-1.0, 1.0), (-1.0, 1.0)), h, max_rate_a_per_s=0.0)


# ----------------------------------------------------------------------------- controller side
class Sensor:
    def __init__(self, cfg: ControllerConfig) -> None:
        self.enc = Encoder(CONTRACT, 0)
        self.dec = Decoder(CONTRACT)
        self.ctl = Controller(cfg, CONTRACT)

    def feed(self, msg: can.Message, t_ns: int) -> object:
        return self.ctl.on_sensor(*self.dec.decode(msg), t_ns)


def test_a_counter_is_adopted_only_from_a_frame_that_passed_every_check() -> None:
    s = Sensor(ControllerConfig(K2=1.0, max_step_m=0.05))
    for k in range(3):
        s.feed(s.enc.sensor(k, 0.0, 0.0), k * T)
    out = s.feed(s.enc.sensor(3, 0.5, 0.0), 3 * T)  # a 0.5 m step: implausible
    assert out is not None and out.cause == "implausible" and out.counter_echo == 2
    out = s.feed(s.enc.sensor(4, 0.0, 0.0), 4 * T)  # the next sample, against the last adopted y
    assert out.cause == "sensor" and out.counter_echo == 4


def test_the_step_limit_is_not_scaled_by_a_counter_jump() -> None:
    s = Sensor(ControllerConfig(K2=1.0, max_step_m=0.05, resync_frames=1))
    s.feed(s.enc.sensor(0, 0.0, 0.0), 0)
    out = s.feed(s.enc.sensor(1000, 0.04, 0.0), T)  # re-sync at once (resync_frames=1), step 0.04 ok
    assert out.cause == "sensor"
    s2 = Sensor(ControllerConfig(K2=1.0, max_step_m=0.05))
    s2.feed(s2.enc.sensor(0, 0.0, 0.0), 0)
    s2.feed(s2.enc.sensor(1, 0.0, 0.0), T)
    bad = s2.enc.sensor(2, 0.0, 0.0)
    bad.data[0] ^= 0xFF  # sample 2 lost to a bad CRC; sample 3 is then an alive-counter skip
    for k, msg in ((2, bad), (3, s2.enc.sensor(3, 0.0, 0.0))):
        s2.feed(msg, k * T)
    out = s2.feed(s2.enc.sensor(4, 0.09, 0.0), 4 * T)  # 3 samples on: 0.09 m < 3 x 0.05, but > 0.05
    assert out.cause == "implausible" and s2.ctl.safety.reason_counts[Reason.STEP_TOO_LARGE] == 1


def test_velocity_range_and_step() -> None:
    cfg = ControllerConfig(K2=1.0, max_velocity_mps=8.0, max_accel_mps2=100.0)
    s = Sensor(cfg)
    s.feed(s.enc.sensor(0, 0.0, 0.1), 0)
    assert s.feed(s.enc.sensor(1, 0.0, 9.0), T).cause == "implausible"  # range
    assert s.feed(s.enc.sensor(2, 0.0, 1.5), 2 * T).cause == "implausible"  # step 1.4 > 1.0 m/s
    assert s.feed(s.enc.sensor(3, 0.0, 0.6), 3 * T).cause == "sensor"  # step 0.5 from the adopted 0.1
    counts = s.ctl.safety.reason_counts
    assert counts[Reason.VELOCITY_RANGE] == 1 and counts[Reason.VELOCITY_STEP] == 1
    assert s.ctl.faults & Fault.RANGE_ERROR


def test_second_sensor_sender_is_contested_and_fails_safe() -> None:
    cfg = ControllerConfig(K2=1.0, contest_after=3)
    s = Sensor(cfg)
    other = Encoder(CONTRACT, 0)
    for k in range(20):
        s.feed(s.enc.sensor(k, 0.0, 0.0), k * T)
        s.feed(other.sensor(5000 + k, 0.0, 0.0), k * T + T // 2)  # a second sequence interleaved
    assert s.ctl.faults & Fault.CONTESTED and s.ctl.state is State.FAIL_SAFE
    assert s.ctl.contested_events >= 1


def test_rejected_frames_add_no_command_to_a_period_and_holds_keep_the_period_rate() -> None:
    s = Sensor(ControllerConfig(K2=1.0))
    sid = CONTRACT.frame_id("SENSOR", 0)
    first = s.feed(s.enc.sensor(0, 0.0, 0.0), 0)
    assert first is not None
    junk = can.Message(arbitration_id=sid, is_extended_id=False, data=bytes(8))
    times = range(T // 10, 10 * T, T // 10)  # 99 rejects over 10 periods
    held = []
    for t in times:
        out = s.feed(junk, t)
        if out is not None:
            held.append(out.t_ns)
    due = {(t + T // 2) // T for t in times if t >= 3 * T // 2}  # the period slots whose sample is overdue
    assert len(held) == len(due) == 9  # one hold per overdue period, none before 1.5 T
    assert sorted({(t + T // 2) // T for t in held}) == sorted(due)  # each in its own period slot
    assert s.ctl.suppressed == len(times) - len(due)


def test_new_controller_keys_are_validated() -> None:
    for key in ("max_velocity_mps", "max_accel_mps2", "max_velocity_mismatch_mps"):
        with pytest.raises(ConfigError, match=key):
            ControllerConfig().replace(**{key: 0.0})
    for key in ("resync_frames", "contest_after"):
        with pytest.raises(ConfigError, match=key):
            ControllerConfig().replace(**{key: 0})
