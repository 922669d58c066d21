"""The safety state machine against an independent model of its docstring (mutation run, issue #14).

``controller.safety``'s docstring defines the hysteresis (bad_count / good_run, degrade, fail-safe,
recover, INIT ignoring timeouts, LISTEN_ONLY never left, a contested id going FAIL_SAFE at once), the
fault bits (sensor bits cleared on recovery, bus bits cleared by the next good transmission) and the
time accounting per state. :class:`Model` re-implements that from the text, with its own table of
which fault bit each reason sets, and both are driven by the same seeded random event sequences;
every observable (state, faults, counts, transitions, time per state) must agree after every event.
"""

from __future__ import annotations

import random

import pytest

from bridge.vocab import Fault, NodeState
from controller.config import ControllerConfig
from controller.safety import BUS_EVENT_BITS, SENSOR_BITS, Reason, Safety, State


def fault_of(reason: Reason) -> int:
    """The fault bit a reason sets, from the reason's meaning (the module docstring): frame integrity
    (CRC, DLC, counters, unknown) is E2E_ERROR, an implausible value (range, stroke, step, velocity) is
    RANGE_ERROR. A new reason that fits neither fails here until it is placed."""
    name = reason.name
    if name in ("TIMEOUT", "NOT_FINITE", "CONTESTED"):
        return int({"TIMEOUT": Fault.SENSOR_TIMEOUT, "NOT_FINITE": Fault.NOT_FINITE,
                    "CONTESTED": Fault.CONTESTED}[name])
    if any(w in name for w in ("CRC", "DLC", "COUNTER", "UNKNOWN")):
        return int(Fault.E2E_ERROR)
    assert any(w in name for w in ("RANGE", "STROKE", "STEP", "VELOCITY")), f"place {name} in a fault class"
    return int(Fault.RANGE_ERROR)


class Model:
    """The docstring's machine, written independently of :class:`controller.safety.Safety`."""

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.state = "LISTEN_ONLY" if cfg.listen_only else "INIT"
        self.faults = self.bad_count = self.good_run = self.transitions = self.bus_events = 0
        self.reasons = {r.name: 0 for r in Reason}
        self.time_ns = {s.name: 0 for s in State}
        self.last_ns: int | None = None

    def tick(self, t: int) -> None:
        if self.last_ns is None or t > self.last_ns:
            if self.last_ns is not None:
                self.time_ns[self.state] += t - self.last_ns
            self.last_ns = t

    def go(self, state: str) -> None:
        if state != self.state:
            self.state, self.transitions = state, self.transitions + 1

    def bad(self, reason: Reason, t: int) -> None:
        self.tick(t)
        self.reasons[reason.name] += 1
        if self.state == "INIT" and reason.name == "TIMEOUT":
            return  # waiting for a first sensor is not a fault
        self.faults |= fault_of(reason)
        self.good_run, self.bad_count = 0, self.bad_count + 1
        if self.state == "LISTEN_ONLY":
            return
        if self.bad_count >= self.cfg.fail_safe_after:
            self.go("FAIL_SAFE")
        elif self.bad_count >= self.cfg.degrade_after and self.state == "ACTIVE":
            self.go("DEGRADED")

    def contested(self, t: int) -> None:
        self.bad(Reason.CONTESTED, t)
        if self.state != "LISTEN_ONLY":
            self.bad_count = max(self.bad_count, self.cfg.fail_safe_after)
            self.go("FAIL_SAFE")

    def good(self, t: int) -> None:
        self.tick(t)
        self.good_run += 1
        sensor = int(Fault.SENSOR_TIMEOUT | Fault.E2E_ERROR | Fault.RANGE_ERROR | Fault.NOT_FINITE
                     | Fault.CONTESTED)
        if self.bad_count > 0:
            if self.good_run >= self.cfg.recover_after:
                self.bad_count = 0
                self.faults &= ~sensor
                if self.state != "LISTEN_ONLY":
                    self.go("ACTIVE")
        elif self.state == "INIT" and self.good_run >= self.cfg.init_frames:
            self.go("ACTIVE")

    def bus_event(self, bits: int, t: int) -> None:
        self.tick(t)
        self.bus_events += 1
        self.faults |= bits & int(Fault.BUS_OFF | Fault.BUS_ERROR)

    def tx_ok(self) -> None:
        self.faults &= ~int(Fault.BUS_OFF | Fault.BUS_ERROR)


def _same(s: Safety, m: Model, what: str) -> None:
    assert s.state.name == m.state, what
    assert (s.faults, s.bad_count, s.good_run, s.transitions, s.bus_events) == (
        m.faults, m.bad_count, m.good_run, m.transitions, m.bus_events), what
    assert s.counts_by_reason() == {k: v for k, v in m.reasons.items() if v}, what
    assert s.time_in_state_s() == {k: v / 1e9 for k, v in m.time_ns.items()}, what
    assert s.controlling == (m.state in ("ACTIVE", "DEGRADED")), what


def test_state_values_are_the_dbc_node_states() -> None:
    assert [int(State[n]) for n in ("INIT", "ACTIVE", "DEGRADED", "FAIL_SAFE")] == [
        int(NodeState[n]) for n in ("INIT", "ACTIVE", "DEGRADED", "FAIL_SAFE")]
    assert int(State.LISTEN_ONLY) == int(NodeState.READY)
    assert BUS_EVENT_BITS == int(Fault.BUS_OFF | Fault.BUS_ERROR)
    assert SENSOR_BITS & int(Fault.LOOP_OVERRUN | Fault.BUS_OFF) == 0


@pytest.mark.parametrize("seed", range(12))
def test_safety_matches_the_model_on_random_event_sequences(seed: int) -> None:
    rng = random.Random(seed)
    degrade = rng.randint(1, 4)
    cfg = ControllerConfig(degrade_after=degrade, fail_safe_after=degrade + rng.randint(0, 4),
                           recover_after=rng.randint(1, 6), init_frames=rng.randint(1, 3),
                           listen_only=seed % 6 == 5)
    s, m = Safety(cfg), Model(cfg)
    t = 1_000
    if rng.random() < 0.5:
        s.start(t)
        m.tick(t)
    bus_bits = [int(Fault.BUS_OFF), int(Fault.BUS_ERROR), int(Fault.BUS_OFF | Fault.LOOP_OVERRUN), 0]
    for step in range(600):
        t += rng.choice([0, 1, 7, 1000, -5])  # equal and earlier stamps must add no time
        kind = rng.random()
        if kind < 0.45:
            s.good(t)
            m.good(t)
            what = "good"
        elif kind < 0.80:
            r = rng.choice(list(Reason))
            assert s.bad(r, t) is s.state
            m.bad(r, t)
            what = f"bad {r.name}"
        elif kind < 0.85:
            assert s.contested(t) is s.state
            m.contested(t)
            what = "contested"
        elif kind < 0.93:
            bits = rng.choice(bus_bits)
            s.bus_event(bits, t)
            m.bus_event(bits, t)
            what = f"bus {bits}"
        else:
            s.tx_ok()
            m.tx_ok()
            what = "tx_ok"
        _same(s, m, f"seed {seed} step {step}: {what}")
    s.finish(t + 5)
    m.tick(t + 5)
    _same(s, m, "finish")


def test_loop_overrun_is_set_and_survives_recovery_and_tx() -> None:
    s = Safety(ControllerConfig(recover_after=1))
    s.set_fault(int(Fault.LOOP_OVERRUN))
    s.bad(Reason.BAD_CRC, 1)
    s.good(2)
    s.tx_ok()
    assert s.faults == int(Fault.LOOP_OVERRUN)  # not a sensor bit, not a bus bit
