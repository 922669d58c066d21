"""The plant node: ``plant_sim.plant_core.PlantCore`` (quarter-car plus actuator) on a CAN bus.

Per sensor period ``k`` (period ``T = divisor * h``, ``t_k = k * T``) the node sends SENSOR frame ``k``
(``PlantCore.sensor_message``), receives DAMPER_CMD frames into the actuator (``PlantCore.apply``)
and steps the plant one period (``PlantCore.advance``). Pacing:

- ``lockstep`` waits (wall clock, up to ``lockstep_wait_s``) for the frame echoing counter ``k``;
  ``lockstep_max_missing`` consecutive missing commands end the run (the controller is gone);
- ``realtime`` keeps receiving until the wall-clock deadline ``t_k + T`` and holds the latest command
  (zero-order hold), counting a period whose own echo did not arrive in time as a deadline miss.

So the command computed from sample ``k`` acts over ``[t_k, t_{k+1})``: one sample of delay with a
zero-order hold. PLANT_STATUS frames go out every ``status_every`` periods. ``PlantNode.run`` keeps the
per-period path inline; the status frame, the missing-command bookkeeping, divergence and the final
metrics are methods.

Link loss (interface down, bus-off, a failed send or receive) is ridden through: the node never
raises on it, keeps sending and stepping (realtime: the actuator's own command timeout takes it to
fail-safe; lockstep: periods without a link do not count towards ``lockstep_max_missing``), flags
the fault bits in PLANT_STATUS, and records one event when the link is lost and one when it is back
(``bridge.linkwatch.LinkMonitor``).

Authenticated frames (``PlantConfig.key_file``, docs/security.md): the node holds a
``bridge.secoc.SecureEndpoint`` (role PLANT). It answers the controller's session handshake, sends
each SENSOR frame behind its authenticator, and verifies every DAMPER_CMD frame before the core
(and its command gate) sees it: one that does not verify is never applied, is counted in
``PlantMetrics.auth_rejected`` and flags E2E_ERROR in the next PLANT_STATUS. When a new session
starts the current SENSOR frame is sent again under it (a lockstep controller that just started
answers it).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

import bridge.bus as _bus
from bridge.linkwatch import LinkMonitor
from bridge.vocab import Fault
from plant_sim.node_config import (
    PlantConfig,
    PlantNodeError,
    PlantNodeInitializationError,
    PlantNodeOperationError,
    divisor_for_rate,
)
from plant_sim.plant_core import FAULT_BAD_FRAME, FAULT_LATE_CMD, PlantCore

if TYPE_CHECKING:
    import can

    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from bridge.secoc import SecureEndpoint

__all__ = [
    "PlantConfig",
    "PlantMetrics",
    "PlantNode",
    "PlantNodeError",
    "PlantNodeInitializationError",
    "PlantNodeOperationError",
    "divisor_for_rate",
]

Mode = Literal["lockstep", "realtime"]
_LINK_FAILURES = frozenset({_bus.BusEventKind.RECEIVE_FAILED, _bus.BusEventKind.INTERFACE_DOWN,
                            _bus.BusEventKind.SEND_FAILED, _bus.BusEventKind.BUS_OFF,
                            _bus.BusEventKind.TX_TIMEOUT})
"""Bus events that mean the link is lost (recorded once per outage; a lockstep run does not give up)."""


@dataclass
class PlantMetrics:
    """What a plant node run counted (JSON-friendly via ``as_dict``; times in s, round trips in ns).

    ``rejected``: DAMPER_CMD frames the decoder rejected, by reason; ``gated``: the command gate's
    decisions by verdict (``plant_sim.gate.GateVerdict``); ``contested_events``: second senders seen.
    """

    mode: str = "lockstep"
    periods: int = 0
    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    commands_ok: int = 0
    commands_stale: int = 0
    deadline_misses: int = 0
    missing_commands: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    gated: dict[str, int] = field(default_factory=dict)
    contested_events: int = 0
    auth_verified: int = 0
    auth_rejected: dict[str, int] = field(default_factory=dict)
    auth_sessions: int = 0
    fail_safe_periods: int = 0
    actuator_timeouts: int = 0
    overruns: int = 0
    round_trip_ns: dict[str, float] = field(default_factory=dict)
    diverged: bool = False

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _percentiles(values_ns: list[int]) -> dict[str, float]:
    if not values_ns:
        return {}
    a = np.asarray(values_ns, dtype=np.float64)
    return {
        "n": float(a.size),
        "p50_ns": float(np.percentile(a, 50)),
        "p99_ns": float(np.percentile(a, 99)),
        "max_ns": float(a.max()),
    }


class PlantNode:
    """``PlantCore`` on a bus: ``run()`` paces it in ``lockstep`` or ``realtime`` mode.

    bus: an open python-can bus (``bridge.bus.open_bus``) receiving at least DAMPER_CMD frames.
    recorder: optional sink for ``plant_state``/``event`` (``bridge.mcap_log.Recorder`` or a stand-in).
    Raises PlantNodeOperationError when the bus fails or the plant diverges (the run stops first).
    """

    def __init__(self, config: PlantConfig, contract: Contract, bus: can.BusABC, *, mode: Mode = "lockstep",
                 recorder: RecordSink | None = None, core: PlantCore | None = None) -> None:
        if mode not in ("lockstep", "realtime"):
            raise PlantNodeInitializationError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        self.config = config
        self.contract = contract
        self.bus = bus
        self.mode = mode
        self.recorder = recorder
        self.core = core if core is not None else PlantCore(config, contract)
        self.metrics = PlantMetrics(mode=mode)
        self._faults_since_status = Fault(0)
        self._status_overruns = 0
        # sensor send -> matching command receive, ns: the last 2^20 kept for percentiles, max exact
        self._rt: deque[int] = deque(maxlen=1 << 20)
        self._rt_max = 0
        self._sent_ns = 0
        self.secure: SecureEndpoint | None = None
        if config.key_file is not None:  # raises KeyFileError / SecOCError (bridge.secoc) on a bad key
            from bridge.secoc import Role, open_endpoint

            self.secure = open_endpoint(config.key_file, contract, Role.PLANT, config.corner)
            self.secure.extend_filters(bus)
        self._last_sensor: can.Message | None = None
        self._sessions_seen = 0
        self._link = LinkMonitor("plant")  # link loss and recovery, recorded once per outage

    def run(self, *, periods: int | None = None, duration_s: float | None = None,
            stop_event: threading.Event | None = None, first_wait_s: float | None = None) -> PlantMetrics:
        """Run ``periods`` sensor periods (or ``duration_s`` of simulated time) or until ``stop_event``.

        first_wait_s: start-up handshake: the first period waits up to this long (wall clock) for its
        command in either mode (a controller starting up); realtime pacing starts after it.
        Returns the metrics (accumulated over calls). Raises PlantNodeOperationError if the plant
        state becomes non-finite, or in lockstep after ``lockstep_max_missing`` missing commands.
        """
        cfg = self.config
        periods = self._periods(periods, duration_s)
        stop = stop_event.is_set if stop_event is not None else (lambda: False)
        core = self.core
        m = self.metrics
        rec = self.recorder
        lockstep = self.mode == "lockstep"
        period = cfg.period_s
        wait = cfg.lockstep_wait_s
        first_wait = wait if first_wait_s is None else max(first_wait_s, wait)
        clock = time.perf_counter
        t_wall0 = clock()
        next_deadline = t_wall0 + period
        missing_run = 0
        self._event("info", f"plant node start: mode={self.mode} periods={periods} T={period:g}s")
        try:
            for i in range(periods):
                if stop():
                    break
                wanted = core.counter
                msg = core.sensor_message()
                self._last_sensor = msg
                self._sent_ns = time.perf_counter_ns()
                self._send(msg)
                handshake = i == 0 and first_wait_s is not None
                if handshake:
                    got = self._receive(clock() + first_wait, wanted, stop, until_echo=True)
                    next_deadline = clock() + period
                elif lockstep:
                    got = self._receive(clock() + wait, wanted, stop)
                else:
                    got = self._receive(next_deadline, wanted, stop)
                    next_deadline += period
                    if clock() > next_deadline:  # fell a whole period behind: resync
                        m.overruns += 1
                        self._status_overruns += 1
                        next_deadline = clock() + period
                if got:
                    if not handshake:
                        missing_run = 0
                elif lockstep or handshake:  # the one missing-command path
                    if not stop():
                        self._missed(missing=True)
                        if not handshake:
                            missing_run += 0 if self._link.down else 1  # a dead link never ends it
                            if missing_run >= cfg.lockstep_max_missing:
                                self._give_up(missing_run)
                else:
                    self._missed(missing=False)  # realtime: the latest command is held
                try:
                    core.advance()
                except PlantNodeOperationError:
                    m.diverged = True
                    self._status()
                    raise
                m.periods += 1
                if core.actuator.fail_safe:
                    m.fail_safe_periods += 1
                if rec is not None:
                    core.record(rec, time.time_ns())
                if core.diverged:
                    self._stop_diverged()
                if core.k % cfg.status_every == 0:
                    self._status()
        finally:
            self._finish(t_wall0)
        return m

    # -- cold paths: arguments, bus, status, missing commands, divergence, metrics ----------------
    def _periods(self, periods: int | None, duration_s: float | None) -> int:
        """The number of periods to run: ``periods``, else ``duration_s`` (s) over the sensor period."""
        if periods is None:
            if duration_s is None:
                raise PlantNodeInitializationError("give `periods` or `duration_s`")
            periods = round(duration_s / self.config.period_s)
        if periods < 0:
            raise PlantNodeInitializationError(f"`periods` must be >= 0, got {periods!r}")
        return periods

    def _send(self, msg: can.Message) -> bool:
        """Send ``msg`` (behind its authenticator, with SecOC); False if a frame did not go out (a link
        loss is recorded, never raised)."""
        ok = True
        for frame in (msg,) if self.secure is None else self.secure.protect(msg):
            event = _bus.send(self.bus, frame)
            if event is not None:
                self._on_bus_event(event, 0.0)
                ok = False
            elif self._link.down:
                self._link_ok()
        return ok

    def _authentic(self, msg: can.Message) -> can.Message | None:
        """With authentication on: a handshake or authenticator frame is handled (its answers sent;
        a new session resends the current SENSOR frame) and gives None; a DAMPER_CMD frame gives its
        authentic frame, or None when it does not verify (E2E_ERROR in the next status)."""
        secure = self.secure
        assert secure is not None
        fid = msg.arbitration_id
        if fid in secure.rx_ids:
            for frame in secure.handle(msg):
                self._send(frame)
            if secure.sessions != self._sessions_seen:
                self._sessions_seen = secure.sessions
                if self._last_sensor is not None:
                    self._send(self._last_sensor)  # the current sample again, under the new session
            return None
        if fid in secure.data_ids:
            authentic = secure.verify(msg)
            if authentic is None:
                self._faults_since_status |= FAULT_BAD_FRAME
            return authentic
        return msg

    def _on_bus_event(self, event: _bus.BusEvent, remaining_s: float) -> None:
        """A failed send or receive, or an error frame: its fault bits go into the next PLANT_STATUS;
        link loss is recorded once per outage, error frames rate-limited (``LinkMonitor``). After a
        failed receive sleep up to ``min(remaining_s, 10 ms)``: a dead link must not spin the node."""
        self._faults_since_status |= event.fault
        kind = event.kind
        failed = kind in _LINK_FAILURES
        text = self._link.failed(event) if failed else self._link.note(event)
        if text is not None and self.recorder is not None:
            self.recorder.event(event.timestamp_ns, int(event.severity), "plant", text)
        if failed and remaining_s > 0.0:
            time.sleep(min(remaining_s, 0.01))

    def _link_ok(self) -> None:
        """A send or receive worked after a link loss: record the recovery."""
        text = self._link.ok()
        if text is not None:
            self._event("info", text)

    def _event(self, level: str, text: str) -> None:
        if self.recorder is not None:
            self.recorder.event(time.time_ns(), level, "plant", text)

    def _status(self) -> None:
        """Send PLANT_STATUS: the core's state, its faults plus the node's since the last status, and
        the overrun count; a frame that cannot be encoded is an event, never an error."""
        core = self.core
        faults = self._faults_since_status | core.faults
        try:
            msg = core.encoder.status("PLANT_STATUS", int(core.state), int(faults), self._status_overruns)
        except Exception as err:  # a status frame must never stop the plant
            self._event("warning", f"PLANT_STATUS not encoded: {err}")
            return
        if self._send(msg):  # faults seen while the link was down go out once it is back
            self._faults_since_status = Fault(0)

    def _missed(self, *, missing: bool) -> None:
        """A period whose command did not arrive in time: a deadline miss, LOOP_OVERRUN in the next
        status and, when ``missing`` (lockstep and the start-up handshake), a missing command."""
        m = self.metrics
        if missing:
            m.missing_commands += 1
        m.deadline_misses += 1
        self._faults_since_status |= FAULT_LATE_CMD

    def _give_up(self, missing_run: int) -> None:
        """Lockstep: ``missing_run`` consecutive missing commands: send a status and raise."""
        self._status()
        raise PlantNodeOperationError(
            f"lockstep: no command for {missing_run} consecutive periods "
            f"({self.config.lockstep_wait_s:g} s wait each) at t = {self.core.t_s:.6g} s: "
            "is the controller running and transmitting?")

    def _stop_diverged(self) -> None:
        """The plant state is not finite: flag it, send a status (STOPPED, DIVERGED) and raise."""
        core = self.core
        self.metrics.diverged = True
        self._status()
        raise PlantNodeOperationError(
            f"plant state not finite at t = {core.t_s:.6g} s (y = {core.y!r}, z = {core.z!r})"
        )

    def _receive(self, deadline: float, wanted_echo: int, stop: Callable[[], bool],
                 until_echo: bool = False) -> bool:
        """Receive commands until ``wanted_echo`` arrives (lockstep) or ``deadline`` (perf_counter s).

        ``until_echo`` (the start-up handshake): wait for the echo in either mode, and do not count
        its round trip (it measures the controller's start-up, not the loop).
        """
        core = self.core
        bus = self.bus
        cmd_id = core.cmd_id
        got = False
        lockstep = self.mode == "lockstep" or until_echo
        m = self.metrics
        secure = self.secure
        bus_recv = _bus.recv
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0 or stop():
                return got
            msg, event = bus_recv(bus, remaining)
            if event is not None:  # link down, bus-off, an error frame: ride through, never raise
                self._on_bus_event(event, deadline - time.perf_counter())
                continue
            if msg is None:
                continue
            if self._link.down:
                self._link_ok()
            if secure is not None and (msg := self._authentic(msg)) is None:
                continue
            frame = core.apply(msg)
            if frame is None:
                if msg.arbitration_id == cmd_id:
                    self._faults_since_status |= FAULT_BAD_FRAME
                continue
            if frame.counter_echo == wanted_echo:
                m.commands_ok += 1
                if not until_echo:
                    rt = time.perf_counter_ns() - self._sent_ns
                    self._rt.append(rt)
                    if rt > self._rt_max:
                        self._rt_max = rt
                got = True
                if lockstep:
                    return True
            else:
                m.commands_stale += 1

    def _finish(self, t_wall0: float) -> None:
        """Close the run's metrics (``t_wall0``: perf_counter s at the start) and log the stop event."""
        core = self.core
        m = self.metrics
        m.steps = int(core.plant.n)
        m.sim_time_s = core.t_s
        m.wall_time_s = time.perf_counter() - t_wall0
        m.actuator_timeouts = core.actuator.timeouts
        m.rejected = core.reject_counts()
        m.gated = core.gate_counts()
        m.contested_events = core.gate.contested_events
        if self.secure is not None:
            from bridge.secoc import AuthResult

            m.auth_verified = self.secure.counts[AuthResult.OK]
            m.auth_rejected = self.secure.rejected()
            m.auth_sessions = self.secure.sessions
        m.round_trip_ns = _percentiles(list(self._rt))
        if m.round_trip_ns:
            m.round_trip_ns["max_ns"] = float(self._rt_max)
        self._event("info", f"plant node stop: {m.periods} periods, {m.deadline_misses} deadline misses")
