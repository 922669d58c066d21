"""The controller's safety state machine: INIT, ACTIVE, DEGRADED, FAIL_SAFE, LISTEN_ONLY.

Bad events - a sensor timeout, a rejected frame (bad CRC / E2E, repeated or skipped counter, wrong
DLC, out of range, not finite), a stale or jumping sample counter, an implausible value (outside the
stroke or the velocity range, or a displacement or velocity step impossible for the sample rate), a
contested sensor id (a second sender) - are counted per reason, and each sets its fault bit (the
bit layout of the DBC's CTRL_STATUS ``Faults`` signal, :class:`bridge.vocab.Fault`). A contested
id goes FAIL_SAFE at once (:meth:`Safety.contested`).

Hysteresis (counts from :class:`~controller.config.ControllerConfig`)::

    bad event:   bad_count += 1, good_run = 0
                 bad_count >= fail_safe_after  -> FAIL_SAFE   (fail-safe current, mode PASSIVE)
                 bad_count >= degrade_after    -> DEGRADED    (from ACTIVE; control continues)
    good frame:  good_run += 1
                 INIT and good_run >= init_frames                   -> ACTIVE
                 bad_count > 0 and good_run >= recover_after        -> ACTIVE, bad_count = 0,
                                                                       sensor fault bits cleared

A single good frame does not forgive anything: only a run of ``recover_after`` consecutive good
frames does. INIT ignores timeouts (no sensor has been seen; waiting is not a fault). LISTEN_ONLY is
configured, never left: faults are counted and flagged, the state does not change.

Bus events (bus-off, a full TX queue, error frames) set their bits and are counted; they do not
move the state (the damper driver's own command timeout covers a controller that cannot transmit)
and clear on the next successful transmission.

Node states are reported with the DBC's ``NodeState`` values (:class:`bridge.vocab.NodeState`:
INIT 0, ACTIVE 2, DEGRADED 3, FAIL_SAFE 4); the DBC has no listen-only node state, so LISTEN_ONLY
is reported as READY (1) with damper mode LISTEN_ONLY.
"""

from __future__ import annotations

import enum

from bridge.vocab import Fault, NodeState
from controller.config import ControllerConfig


class State(enum.IntEnum):
    """Controller states; the value is what CTRL_STATUS.State carries (:class:`bridge.vocab.NodeState`).

    This is the controller's own machine (it has LISTEN_ONLY, which the DBC has not); each value is
    defined from the DBC's node state that reports it.
    """

    INIT = int(NodeState.INIT)
    LISTEN_ONLY = int(NodeState.READY)  # reported as READY: the DBC has no listen-only node state
    ACTIVE = int(NodeState.ACTIVE)
    DEGRADED = int(NodeState.DEGRADED)
    FAIL_SAFE = int(NodeState.FAIL_SAFE)


class Reason(enum.IntEnum):
    """Why a bad event was counted (finer than the fault bits)."""

    TIMEOUT = 0
    BAD_CRC = 1
    WRONG_DLC = 2
    COUNTER_REPEATED = 3
    COUNTER_SKIPPED = 4
    OUT_OF_RANGE = 5
    NOT_FINITE = 6
    STALE_COUNTER = 7
    COUNTER_JUMP = 8
    OUTSIDE_STROKE = 9
    STEP_TOO_LARGE = 10
    UNKNOWN = 11
    VELOCITY_RANGE = 12
    """|z| above ``max_velocity_mps`` (the frame's z, or the estimate the law would use)."""
    VELOCITY_STEP = 13
    """|z_n - z_{n-1}| of two consecutive frame velocities above ``max_accel_mps2 * T``."""
    CONTESTED = 14
    """Two senders on the SENSOR id (``contest_after`` sequence conflicts without a clean run)."""
    VELOCITY_MISMATCH = 15
    """The frame's z disagrees with its displacement: |z - (D^q y + u1)| above
    ``max_velocity_mismatch_mps`` (Eq. 12; checked when the law uses the frame's z)."""


REASON_FAULT: dict[Reason, Fault] = {
    Reason.TIMEOUT: Fault.SENSOR_TIMEOUT,
    Reason.BAD_CRC: Fault.E2E_ERROR,
    Reason.WRONG_DLC: Fault.E2E_ERROR,
    Reason.COUNTER_REPEATED: Fault.E2E_ERROR,
    Reason.COUNTER_SKIPPED: Fault.E2E_ERROR,
    Reason.OUT_OF_RANGE: Fault.RANGE_ERROR,
    Reason.NOT_FINITE: Fault.NOT_FINITE,
    Reason.STALE_COUNTER: Fault.E2E_ERROR,
    Reason.COUNTER_JUMP: Fault.E2E_ERROR,
    Reason.OUTSIDE_STROKE: Fault.RANGE_ERROR,
    Reason.STEP_TOO_LARGE: Fault.RANGE_ERROR,
    Reason.UNKNOWN: Fault.E2E_ERROR,
    Reason.VELOCITY_RANGE: Fault.RANGE_ERROR,
    Reason.VELOCITY_STEP: Fault.RANGE_ERROR,
    Reason.CONTESTED: Fault.CONTESTED,
    Reason.VELOCITY_MISMATCH: Fault.RANGE_ERROR,
}
_REASON_BITS = [int(REASON_FAULT[r]) for r in Reason]  # indexed by Reason value (hot path)

BUS_EVENT_BITS = int(Fault.BUS_ERROR | Fault.BUS_OFF)
SENSOR_BITS = int(Fault.SENSOR_TIMEOUT | Fault.E2E_ERROR | Fault.RANGE_ERROR | Fault.NOT_FINITE
                  | Fault.CONTESTED)


class Safety:
    """The state machine of the module docstring. All methods are O(1) and allocate nothing."""

    def __init__(self, config: ControllerConfig) -> None:
        self._degrade_after = config.degrade_after
        self._fail_safe_after = config.fail_safe_after
        self._recover_after = config.recover_after
        self._init_frames = config.init_frames
        self.listen_only = config.listen_only
        self.state = State.LISTEN_ONLY if config.listen_only else State.INIT
        self.faults = 0
        self.bad_count = 0
        self.good_run = 0
        self.reason_counts = [0] * len(Reason)
        self.bus_events = 0
        self.transitions = 0
        self.time_in_state_ns = [0] * len(State)
        self._t_state_ns: int | None = None
        self._t_last_ns: int | None = None

    # -- time accounting -------------------------------------------------------------------
    def _tick(self, t_ns: int) -> None:
        if self._t_last_ns is not None and t_ns > self._t_last_ns:
            self.time_in_state_ns[self.state] += t_ns - self._t_last_ns
        if self._t_last_ns is None or t_ns > self._t_last_ns:
            self._t_last_ns = t_ns

    def _enter(self, state: State) -> None:
        if state is not self.state:
            self.state = state
            self.transitions += 1

    def start(self, t_ns: int) -> None:
        """Start the time accounting at ``t_ns`` (else it starts at the first event)."""
        if self._t_last_ns is None:
            self._t_last_ns = t_ns

    def finish(self, t_ns: int) -> None:
        """Close the time accounting at ``t_ns`` (end of a run)."""
        self._tick(t_ns)

    # -- events ----------------------------------------------------------------------------
    def bad(self, reason: Reason, t_ns: int) -> State:
        """Count a bad event; returns the new state."""
        self._tick(t_ns)
        self.reason_counts[reason] += 1
        if self.state is State.INIT and reason is Reason.TIMEOUT:
            return self.state
        self.faults |= _REASON_BITS[reason]
        self.good_run = 0
        self.bad_count += 1
        if self.state is State.LISTEN_ONLY:
            return self.state
        if self.bad_count >= self._fail_safe_after:
            self._enter(State.FAIL_SAFE)
        elif self.bad_count >= self._degrade_after and self.state is State.ACTIVE:
            self._enter(State.DEGRADED)
        return self.state

    def contested(self, t_ns: int) -> State:
        """A second sender on the sensor id: count ``Reason.CONTESTED`` (``Fault.CONTESTED``) and go
        FAIL_SAFE at once, whatever the count; leaving it takes a full run of ``recover_after`` good
        frames like any other fault (LISTEN_ONLY flags it and stays)."""
        self.bad(Reason.CONTESTED, t_ns)
        if self.state is not State.LISTEN_ONLY:
            if self.bad_count < self._fail_safe_after:
                self.bad_count = self._fail_safe_after
            self._enter(State.FAIL_SAFE)
        return self.state

    def good(self, t_ns: int) -> State:
        """Count a good frame; returns the new state."""
        self._tick(t_ns)
        self.good_run += 1
        if self.bad_count > 0:
            if self.good_run >= self._recover_after:
                self.bad_count = 0
                self.faults &= ~SENSOR_BITS
                if self.state is not State.LISTEN_ONLY:
                    self._enter(State.ACTIVE)
        elif self.state is State.INIT and self.good_run >= self._init_frames:
            self._enter(State.ACTIVE)
        return self.state

    def bus_event(self, bits: int, t_ns: int) -> None:
        """A bus event (``Fault.BUS_OFF`` or ``Fault.BUS_ERROR``): flag and count, keep the state."""
        self._tick(t_ns)
        self.bus_events += 1
        self.faults |= bits & BUS_EVENT_BITS

    def tx_ok(self) -> None:
        """A transmission succeeded: clear the bus fault bits."""
        if self.faults & BUS_EVENT_BITS:
            self.faults &= ~BUS_EVENT_BITS

    def set_fault(self, bits: int) -> None:
        """Set fault bits not owned by the sensor path (e.g. ``Fault.LOOP_OVERRUN``)."""
        self.faults |= bits

    @property
    def controlling(self) -> bool:
        """True when the law's currents are commanded (ACTIVE or DEGRADED)."""
        return self.state is State.ACTIVE or self.state is State.DEGRADED

    def counts_by_reason(self) -> dict[str, int]:
        return {r.name: self.reason_counts[r] for r in Reason if self.reason_counts[r]}

    def time_in_state_s(self) -> dict[str, float]:
        return {s.name: self.time_in_state_ns[s] / 1e9 for s in State}


# ``Fault`` is bridge.vocab's, re-exported here only for callers not yet importing it from there.
__all__ = ["BUS_EVENT_BITS", "REASON_FAULT", "SENSOR_BITS", "Fault", "Reason", "Safety", "State"]
