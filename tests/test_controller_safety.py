"""The safety state machine: each fault -> the right state and fault bits; recovery only after a good run."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.safety import REASON_FAULT, SENSOR_BITS, Reason, Safety, State

CFG = ControllerConfig(degrade_after=2, fail_safe_after=4, recover_after=5, init_frames=1)


def active(cfg: ControllerConfig = CFG) -> Safety:
    s = Safety(cfg)
    assert s.state is State.INIT
    s.good(0)
    assert s.state is State.ACTIVE and s.faults == 0
    return s


@pytest.mark.matrix(
    case="bad event {reason}",
    injected="4 {reason} events on an ACTIVE controller (degrade_after 2, fail_safe_after 4)",
    expected="ACTIVE, then DEGRADED, then FAIL_SAFE with the reason's fault bit",
    data_lost="the bad samples",
)
@pytest.mark.parametrize("reason", list(Reason))
def test_each_reason_degrades_then_fails_safe_with_its_bit(reason: Reason) -> None:
    s = active()
    s.bad(reason, 1)
    assert s.state is State.ACTIVE  # below degrade_after
    assert s.faults == int(REASON_FAULT[reason])
    s.bad(reason, 2)
    assert s.state is State.DEGRADED
    s.bad(reason, 3)
    assert s.state is State.DEGRADED
    s.bad(reason, 4)
    assert s.state is State.FAIL_SAFE
    assert s.faults & int(REASON_FAULT[reason])
    assert s.reason_counts[reason] == 4


def test_fault_bit_mapping_follows_dbc_comment() -> None:
    assert REASON_FAULT[Reason.TIMEOUT] is Fault.SENSOR_TIMEOUT
    assert REASON_FAULT[Reason.BAD_CRC] is Fault.E2E_ERROR
    assert REASON_FAULT[Reason.COUNTER_SKIPPED] is Fault.E2E_ERROR
    assert REASON_FAULT[Reason.OUTSIDE_STROKE] is Fault.RANGE_ERROR
    assert REASON_FAULT[Reason.NOT_FINITE] is Fault.NOT_FINITE
    from bridge.contract import load_contract

    comment = load_contract().cantools_message("CTRL_STATUS", 0).get_signal_by_name("Faults").comment
    for bit in Fault:
        assert f"{bit.bit_length() - 1} {bit.name}" in comment


def test_recovery_needs_a_full_good_run() -> None:
    s = active()
    for t in range(4):
        s.bad(Reason.TIMEOUT, t)
    assert s.state is State.FAIL_SAFE
    for t in range(4):  # not enough
        s.good(10 + t)
    assert s.state is State.FAIL_SAFE
    s.bad(Reason.BAD_CRC, 20)  # a bad frame restarts the run
    for t in range(4):
        s.good(30 + t)
    assert s.state is State.FAIL_SAFE
    assert s.faults & int(Fault.SENSOR_TIMEOUT) and s.faults & int(Fault.E2E_ERROR)
    s.good(40)
    assert s.state is State.ACTIVE and s.faults == 0 and s.bad_count == 0


def test_intermittent_faults_accumulate_hysteresis() -> None:
    s = active()
    for t in range(4):  # bad, good, bad, good ... never forgives
        s.bad(Reason.STEP_TOO_LARGE, 2 * t)
        s.good(2 * t + 1)
    assert s.state is State.FAIL_SAFE


def test_init_ignores_timeouts_but_not_bad_frames() -> None:
    s = Safety(CFG)
    for t in range(10):
        s.bad(Reason.TIMEOUT, t)
    assert s.state is State.INIT and s.faults == 0 and s.bad_count == 0
    for t in range(4):
        s.bad(Reason.BAD_CRC, 20 + t)
    assert s.state is State.FAIL_SAFE


def test_listen_only_is_never_left() -> None:
    s = Safety(CFG.replace(listen_only=True))
    assert s.state is State.LISTEN_ONLY
    for t in range(10):
        s.bad(Reason.TIMEOUT, t)
    assert s.state is State.LISTEN_ONLY and s.faults & int(Fault.SENSOR_TIMEOUT)
    for t in range(10):
        s.good(20 + t)
    assert s.state is State.LISTEN_ONLY and s.faults == 0


def test_bus_events_flag_without_changing_state() -> None:
    s = active()
    s.bus_event(int(Fault.BUS_OFF), 5)
    assert s.state is State.ACTIVE and s.faults == int(Fault.BUS_OFF)
    s.tx_ok()
    assert s.faults == 0


def test_time_in_state() -> None:
    s = Safety(CFG)
    s.good(1_000)
    for t in (2_000, 3_000, 4_000, 5_000):
        s.bad(Reason.TIMEOUT, t)
    s.finish(10_000)
    ts = s.time_in_state_ns
    assert ts[State.ACTIVE] == 2_000  # 1000 -> 3000 (DEGRADED at the 2nd bad event)
    assert ts[State.DEGRADED] == 2_000
    assert ts[State.FAIL_SAFE] == 5_000
    assert sum(ts) == 9_000


@settings(max_examples=100, deadline=None)
@given(events=st.lists(st.one_of(st.none(), st.sampled_from(list(Reason))), max_size=60))
def test_fail_safe_iff_enough_bad_since_last_full_good_run(events: list[Reason | None]) -> None:
    s = active()
    bad, run = 0, 0
    for t, ev in enumerate(events):
        if ev is None:
            s.good(t)
            run += 1
            if bad and run >= CFG.recover_after:
                bad = 0
        else:
            s.bad(ev, t)
            bad, run = bad + 1, 0
        if bad >= CFG.fail_safe_after:
            # only a full good run leaves FAIL_SAFE
            assert s.state is State.FAIL_SAFE
        if bad == 0:
            assert s.state is State.ACTIVE and s.faults & SENSOR_BITS == 0


def test_states_report_the_dbc_node_states() -> None:
    from bridge.vocab import NodeState

    assert {s.name: int(s) for s in State if s is not State.LISTEN_ONLY} == {
        n.name: int(n) for n in NodeState if n.name in State.__members__
    }
    assert State.LISTEN_ONLY == NodeState.READY  # the DBC has no listen-only node state
