"""The plant node: ``plant_sim.plant_core.PlantCore`` (quarter-car plus actuator) on a CAN bus.

One node runs 1 to 4 corners (``cores``: one PlantCore per corner, e.g. from
``plant_sim.vehicle.corner_plant_configs``: four independent quarter-cars with per-corner roads and
the front-to-rear delay) on one bus. Per sensor period ``k`` (period ``T = divisor * h``,
``t_k = k * T``) the node sends each corner's SENSOR frame ``k`` (``PlantCore.sensor_message``),
receives DAMPER_CMD frames into each corner's actuator (``PlantCore.apply``, dispatched by frame id)
and steps every corner one period (``PlantCore.advance``). Pacing:

- ``lockstep`` waits (wall clock, up to ``lockstep_wait_s``) for the frames echoing counter ``k`` of
  every corner whose SENSOR frame went out intact; ``lockstep_max_missing`` consecutive periods with
  a missing command end the run (the controller is gone);
- ``realtime`` keeps receiving until the wall-clock deadline ``t_k + T`` and holds the latest command
  (zero-order hold), counting a corner's period whose own echo did not arrive in time as a deadline miss.

So the command computed from sample ``k`` acts over ``[t_k, t_{k+1})``: one sample of delay with a
zero-order hold. PLANT_STATUS frames (one per corner) go out every ``status_every`` periods.
``PlantNode.run`` keeps the per-period path inline; the status frames, the missing-command
bookkeeping, divergence and the final metrics are methods.

Sensor faults (``faults``: ``plant_sim.vehicle.SensorFault``): over a fault's window of simulated
time its corner's SENSOR frames go out with a corrupted E2E CRC (byte 0, ``bridge.e2e``) or not at
all; the node does not wait for the echo of such a frame, and the corner's actuator is on its own
(its command timeout takes it to fail-safe when the controller stops commanding it).

Link loss (interface down, bus-off, a failed send or receive) is ridden through: the node never
raises on it, keeps sending and stepping (realtime: the actuator's own command timeout takes it to
fail-safe; lockstep: periods without a link do not count towards ``lockstep_max_missing``), flags
the fault bits in PLANT_STATUS, and records one event when the link is lost and one when it is back
(``bridge.linkwatch.LinkMonitor``).

Authenticated frames (``PlantConfig.key_file``, docs/security.md): each corner holds a
``bridge.secoc.SecureEndpoint`` (role PLANT). It answers the controller's session handshake, sends
each SENSOR frame behind its authenticator, and verifies every DAMPER_CMD frame before the core
(and its command gate) sees it: one that does not verify is never applied, is counted in
``PlantMetrics.auth_rejected`` and flags E2E_ERROR in the corner's next PLANT_STATUS. When a new
session starts the current SENSOR frame is sent again under it (a lockstep controller that just
started answers it).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

import bridge.bus as _bus
from bridge.linkwatch import LinkMonitor
from bridge.logfmt import log_event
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
    from plant_sim.vehicle import SensorFault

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
                            _bus.BusEventKind.INTERFACE_GONE,
                            _bus.BusEventKind.SEND_FAILED, _bus.BusEventKind.BUS_OFF,
                            _bus.BusEventKind.TX_TIMEOUT})
"""Bus events that mean the link is lost (recorded once per outage; a lockstep run does not give up)."""
_CORNER_NAMES = ("FL", "FR", "RL", "RR")  # bridge.doctor.CORNER_NAMES (the DBC's KIND_FL .. KIND_RR)


@dataclass
class PlantMetrics:
    """What a plant node run counted (JSON-friendly via ``as_dict``; times in s, round trips in ns).

    Counters are summed over the corners; ``rejected``: DAMPER_CMD frames the decoders rejected, by
    reason; ``gated``: the command gates' decisions by verdict (``plant_sim.gate.GateVerdict``);
    ``contested_events``: second senders seen; ``corners``: per corner name (``FL`` ...) its own
    commands, misses, fail-safe periods, faulted SENSOR frames, rejections and gate decisions.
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
    corners: dict[str, dict[str, Any]] = field(default_factory=dict)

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


def _add(into: dict[str, int], counts: dict[str, int]) -> None:
    for k, v in counts.items():
        into[k] = into.get(k, 0) + v


class _Corner:
    """One corner of the node: its core, SecOC endpoint, faults and per-period bookkeeping."""

    __slots__ = ("commands_ok", "core", "deadline_misses", "expect", "fail_safe_periods", "faulted",
                 "faults", "faults_since_status", "got", "last_sensor", "missing", "name", "secure",
                 "sessions_seen", "wanted")

    def __init__(self, core: PlantCore, secure: SecureEndpoint | None, faults: Sequence[SensorFault]) -> None:
        self.core = core
        c = core.config.corner
        self.name = _CORNER_NAMES[c] if 0 <= c < len(_CORNER_NAMES) else str(c)
        self.secure = secure
        self.faults = tuple(f for f in faults if f.corner == c)
        self.faults_since_status = Fault(0)
        self.last_sensor: can.Message | None = None
        self.sessions_seen = 0
        self.wanted = 0
        self.expect = self.got = False
        self.commands_ok = self.missing = self.deadline_misses = self.fail_safe_periods = self.faulted = 0

    def fault_at(self, t_s: float) -> str | None:
        """The kind of the sensor fault active at simulated time ``t_s`` (s), or None."""
        for f in self.faults:
            if f.active(t_s):
                return f.kind
        return None

    def metrics(self) -> dict[str, Any]:
        core = self.core
        return {"corner": core.config.corner, "name": self.name, "commands_ok": self.commands_ok,
                "missing_commands": self.missing, "deadline_misses": self.deadline_misses,
                "fail_safe_periods": self.fail_safe_periods, "faulted_sensor_frames": self.faulted,
                "actuator_timeouts": core.actuator.timeouts, "rejected": core.reject_counts(),
                "gated": core.gate_counts(), "state": core.state.name}


class PlantNode:
    """PlantCores on a bus: ``run()`` paces them in ``lockstep`` or ``realtime`` mode.

    bus: an open python-can bus (``bridge.bus.open_bus``) receiving at least DAMPER_CMD frames.
    recorder: optional sink for ``plant_state``/``event`` (``bridge.mcap_log.Recorder`` or a stand-in).
    core: one existing PlantCore; cores: one PlantCore per corner (distinct corners; default: one
    core from ``config``); faults: sensor faults to inject (``plant_sim.vehicle.SensorFault``).
    ``core`` is the first corner's. Raises PlantNodeInitializationError for a bad mode or corners,
    PlantNodeOperationError when the plant diverges (the run stops first).
    """

    def __init__(self, config: PlantConfig, contract: Contract, bus: can.BusABC, *, mode: Mode = "lockstep",
                 recorder: RecordSink | None = None, core: PlantCore | None = None,
                 cores: Sequence[PlantCore] | None = None, faults: Sequence[SensorFault] = ()) -> None:
        if mode not in ("lockstep", "realtime"):
            raise PlantNodeInitializationError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        if core is not None and cores is not None:
            raise PlantNodeInitializationError("give `core` or `cores`, not both")
        if cores is not None:
            all_cores = tuple(cores)
        else:
            all_cores = (core if core is not None else PlantCore(config, contract),)
        corners = [c.config.corner for c in all_cores]
        if not 1 <= len(all_cores) <= 4 or len(set(corners)) != len(corners):
            raise PlantNodeInitializationError(f"a plant node runs 1 to 4 distinct corners, got {corners!r}")
        if len({c.config.period_s for c in all_cores}) != 1:
            raise PlantNodeInitializationError("the corners of a plant node must share one sensor period")
        self.config = config
        self.contract = contract
        self.bus = bus
        self.mode = mode
        self.recorder = recorder
        self.cores = all_cores
        self.core = all_cores[0]
        self._corners = tuple(_Corner(c, self._endpoint(c.config, contract, bus), faults) for c in all_cores)
        self._by_cmd = {c.core.cmd_id: c for c in self._corners}
        self._by_secure: dict[int, _Corner] = {}
        for c in self._corners:
            if c.secure is not None:
                self._by_secure.update(dict.fromkeys(c.secure.rx_ids | c.secure.data_ids, c))
        self.secure = self._corners[0].secure
        self.metrics = PlantMetrics(mode=mode)
        self._status_overruns = 0
        # sensor send -> matching command receive, ns: the last 2^20 kept for percentiles, max exact
        self._rt: deque[int] = deque(maxlen=1 << 20)
        self._rt_max = 0
        self._sent_ns = 0
        self._link = LinkMonitor("plant")  # link loss and recovery, recorded once per outage
        self._lost_ns = 0  # wall time (ns) the link was lost: frames received before it are no recovery

    @staticmethod
    def _endpoint(cfg: PlantConfig, contract: Contract, bus: can.BusABC) -> SecureEndpoint | None:
        if cfg.key_file is None:
            return None
        from bridge.secoc import Role, open_endpoint  # raises KeyFileError / SecOCError on a bad key

        secure = open_endpoint(cfg.key_file, contract, Role.PLANT, cfg.corner)
        secure.extend_filters(bus)
        return secure

    def run(self, *, periods: int | None = None, duration_s: float | None = None,
            stop_event: threading.Event | None = None, first_wait_s: float | None = None) -> PlantMetrics:
        """Run ``periods`` sensor periods (or ``duration_s`` of simulated time) or until ``stop_event``.

        first_wait_s: start-up handshake: the first period waits up to this long (wall clock) for its
        commands in either mode (a controller starting up); realtime pacing starts after it.
        Returns the metrics (accumulated over calls). Raises PlantNodeOperationError if a plant
        state becomes non-finite, or in lockstep after ``lockstep_max_missing`` missing commands.
        """
        cfg = self.config
        periods = self._periods(periods, duration_s)
        stop = stop_event.is_set if stop_event is not None else (lambda: False)
        corners = self._corners
        m = self.metrics
        rec = self.recorder
        lockstep = self.mode == "lockstep"
        period = self.core.config.period_s
        status_every = cfg.status_every
        wait = cfg.lockstep_wait_s
        first_wait = wait if first_wait_s is None else max(first_wait_s, wait)
        clock = time.perf_counter
        t_wall0 = clock()
        next_deadline = t_wall0 + period
        missing_run = 0
        self._event("info", f"plant node start: mode={self.mode} periods={periods} T={period:g}s "
                            f"corners={','.join(c.name for c in corners)}")
        log_event("plant", "start", "info", mode=self.mode, periods=periods, period_s=period,
                  corners=[c.name for c in corners])
        try:
            for i in range(periods):
                if stop():
                    break
                self._send_sensors()
                handshake = i == 0 and first_wait_s is not None
                if handshake:
                    got = self._receive(clock() + first_wait, stop, until_echo=True)
                    next_deadline = clock() + period
                elif lockstep:
                    got = self._receive(clock() + wait, stop)
                else:
                    got = self._receive(next_deadline, stop)
                    next_deadline += period
                    if clock() > next_deadline:  # fell a whole period behind: resync
                        m.overruns += 1
                        self._status_overruns += 1
                        next_deadline = clock() + period
                if got:
                    if not handshake:
                        missing_run = 0
                elif not stop():  # a corner's command did not arrive in time
                    missing = lockstep or handshake  # realtime: the latest command is held
                    self._missed(missing=missing)
                    if missing and not handshake:
                        missing_run += 0 if self._link.down else 1  # a dead link never ends it
                        if missing_run >= cfg.lockstep_max_missing:
                            self._give_up(missing_run)
                for c in corners:
                    core = c.core
                    try:
                        core.advance()
                    except PlantNodeOperationError:
                        m.diverged = True
                        self._status()
                        raise
                    if core.actuator.fail_safe:
                        c.fail_safe_periods += 1
                    if rec is not None:
                        core.record(rec, time.time_ns())
                    if core.diverged:
                        self._stop_diverged(core)
                m.periods += 1
                if self.core.k % status_every == 0:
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
            periods = round(duration_s / self.core.config.period_s)
        if periods < 0:
            raise PlantNodeInitializationError(f"`periods` must be >= 0, got {periods!r}")
        return periods

    def _send_sensors(self) -> None:
        """Build every corner's SENSOR frame of this period and send it (a faulted one corrupted or
        withheld, and then not waited for)."""
        for c in self._corners:
            core = c.core
            c.wanted = core.counter
            msg = core.sensor_message()
            fault = c.fault_at(core.t_s) if c.faults else None
            c.got = False
            c.expect = fault is None
            if fault is not None:
                c.faulted += 1
                if fault == "silent":
                    continue
                data = bytearray(msg.data)
                data[0] ^= 0x5A  # the E2E CRC (byte 0, bridge.e2e): a receiver rejects it as BAD_CRC
                msg.data = data
            c.last_sensor = msg
            self._send(c, msg)
        self._sent_ns = time.perf_counter_ns()

    def _send(self, c: _Corner | None, msg: can.Message) -> bool:
        """Send ``msg`` (behind corner ``c``'s authenticator, with SecOC); False if a frame did not go out."""
        ok = True
        secure = c.secure if c is not None else None
        for frame in (msg,) if secure is None else secure.protect(msg):
            event = _bus.send(self.bus, frame)
            if event is not None:
                self._on_bus_event(event, 0.0)
                ok = False
            elif self._link.down:
                self._link_ok()
        return ok

    def _on_bus_event(self, event: _bus.BusEvent, remaining_s: float) -> None:
        """A failed send or receive, or an error frame: its fault bits go into every corner's next
        PLANT_STATUS; link loss is recorded once per outage, error frames rate-limited (``LinkMonitor``).
        After a failed receive sleep up to ``min(remaining_s, 10 ms)``: a dead link must not spin the node."""
        for c in self._corners:
            c.faults_since_status |= event.fault
        kind = event.kind
        failed = kind in _LINK_FAILURES
        text = self._link.failed(event) if failed else self._link.note(event)
        if failed and text is not None:
            self._lost_ns = event.timestamp_ns
        if text is not None:
            log_event("plant", "link", "warning" if failed else "info", text=text)
            if self.recorder is not None:
                self.recorder.event(event.timestamp_ns, int(event.severity), "plant", text)
        if failed and remaining_s > 0.0:
            time.sleep(min(remaining_s, 0.01))

    def _link_ok(self) -> None:
        """A send or receive worked after a link loss: record the recovery."""
        text = self._link.ok()
        if text is not None:
            log_event("plant", "link", "info", text=text)
            self._event("info", text)

    def _authentic(self, c: _Corner, msg: can.Message) -> can.Message | None:
        """With authentication on: a handshake or authenticator frame is handled (its answers sent;
        a new session resends the corner's current SENSOR frame) and gives None; a DAMPER_CMD frame
        gives its authentic frame, or None when it does not verify (E2E_ERROR in the next status)."""
        secure = c.secure
        assert secure is not None
        fid = msg.arbitration_id
        if fid in secure.rx_ids:
            for frame in secure.handle(msg):
                self._send(c, frame)
            if secure.sessions != c.sessions_seen:
                c.sessions_seen = secure.sessions
                if c.last_sensor is not None:
                    self._send(c, c.last_sensor)  # the current sample again, under the new session
            return None
        authentic = secure.verify(msg)
        if authentic is None:
            c.faults_since_status |= FAULT_BAD_FRAME
        return authentic

    def _event(self, level: str, text: str) -> None:
        if self.recorder is not None:
            self.recorder.event(time.time_ns(), level, "plant", text)

    def _status(self) -> None:
        """Send each corner's PLANT_STATUS: the core's state, its faults plus the node's since the
        last status, and the overrun count; a frame that cannot be encoded is an event, never an error."""
        for c in self._corners:
            core = c.core
            faults = c.faults_since_status | core.faults
            try:
                msg = core.encoder.status("PLANT_STATUS", int(core.state), int(faults), self._status_overruns)
            except Exception as err:  # a status frame must never stop the plant
                self._event("warning", f"PLANT_STATUS of {c.name} not encoded: {err}")
                continue
            if self._send(c, msg):  # faults seen while the link was down go out once it is back
                c.faults_since_status = Fault(0)

    def _missed(self, *, missing: bool) -> None:
        """This period's command of one or more corners (those expected and not received) did not
        arrive in time: a deadline miss of each, LOOP_OVERRUN in its next status and, when
        ``missing`` (lockstep and the start-up handshake), a missing command."""
        m = self.metrics
        for c in self._corners:
            if c.expect and not c.got:
                if missing:
                    c.missing += 1
                    m.missing_commands += 1
                c.deadline_misses += 1
                m.deadline_misses += 1
                c.faults_since_status |= FAULT_LATE_CMD

    def _give_up(self, missing_run: int) -> None:
        """Lockstep: ``missing_run`` consecutive periods with a missing command: statuses, then raise."""
        self._status()
        late = ", ".join(c.name for c in self._corners if c.expect and not c.got)
        raise PlantNodeOperationError(
            f"lockstep: no command for {missing_run} consecutive periods "
            f"({self.config.lockstep_wait_s:g} s wait each) at t = {self.core.t_s:.6g} s (corners {late}): "
            "is the controller running and transmitting?")

    def _stop_diverged(self, core: PlantCore) -> None:
        """A plant state is not finite: flag it, send the statuses (STOPPED, DIVERGED) and raise."""
        self.metrics.diverged = True
        self._status()
        raise PlantNodeOperationError(
            f"plant state of corner {core.config.corner} not finite at t = {core.t_s:.6g} s "
            f"(y = {core.y!r}, z = {core.z!r})")

    def _receive(self, deadline: float, stop: Callable[[], bool], until_echo: bool = False) -> bool:
        """Receive commands until every expected corner's echo arrived (lockstep) or ``deadline``
        (perf_counter s); True when all arrived.

        ``until_echo`` (the start-up handshake): wait for the echoes in either mode, and do not count
        their round trip (it measures the controller's start-up, not the loop).
        """
        bus = self.bus
        by_cmd = self._by_cmd.get
        by_secure = self._by_secure.get
        waiting = sum(1 for c in self._corners if c.expect)
        lockstep = self.mode == "lockstep" or until_echo
        m = self.metrics
        bus_recv = _bus.recv
        while True:
            if waiting == 0 and lockstep:
                return True
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0 or stop():
                return waiting == 0
            msg, event = bus_recv(bus, remaining)
            if event is not None:  # link down, bus-off, an error frame: ride through, never raise
                self._on_bus_event(event, deadline - time.perf_counter())
                continue
            if msg is None:
                continue
            if self._link.down and msg.timestamp * 1e9 >= self._lost_ns:  # not a frame queued before
                self._link_ok()
            fid = msg.arbitration_id
            sec = by_secure(fid)
            if sec is not None and (msg := self._authentic(sec, msg)) is None:
                continue
            c = by_cmd(fid) if sec is None else sec
            if c is None:
                continue  # another kind's frame (a controller's heartbeat)
            frame = c.core.apply(msg)
            if frame is None:
                if msg.arbitration_id == c.core.cmd_id:
                    c.faults_since_status |= FAULT_BAD_FRAME
                continue
            if frame.counter_echo == c.wanted and not c.got:
                c.got = True
                c.commands_ok += 1
                m.commands_ok += 1
                if c.expect:
                    waiting -= 1
                if not until_echo:
                    rt = time.perf_counter_ns() - self._sent_ns
                    self._rt.append(rt)
                    if rt > self._rt_max:
                        self._rt_max = rt
            else:
                m.commands_stale += 1

    def _finish(self, t_wall0: float) -> None:
        """Close the run's metrics (``t_wall0``: perf_counter s at the start) and log the stop event."""
        core = self.core
        m = self.metrics
        m.steps = int(core.plant.n)
        m.sim_time_s = core.t_s
        m.wall_time_s = time.perf_counter() - t_wall0
        m.actuator_timeouts = sum(c.actuator.timeouts for c in self.cores)
        m.fail_safe_periods = sum(c.fail_safe_periods for c in self._corners)
        m.rejected, m.gated = {}, {}
        for c in self.cores:
            _add(m.rejected, c.reject_counts())
            _add(m.gated, c.gate_counts())
        m.contested_events = sum(c.gate.contested_events for c in self.cores)
        secures = [c.secure for c in self._corners if c.secure is not None]
        if secures:
            from bridge.secoc import AuthResult

            m.auth_verified = sum(s.counts[AuthResult.OK] for s in secures)
            m.auth_rejected = {}
            for s in secures:
                _add(m.auth_rejected, s.rejected())
            m.auth_sessions = sum(s.sessions for s in secures)
        m.round_trip_ns = _percentiles(list(self._rt))
        if m.round_trip_ns:
            m.round_trip_ns["max_ns"] = float(self._rt_max)
        m.corners = {c.name: c.metrics() for c in self._corners}
        self._event("info", f"plant node stop: {m.periods} periods, {m.deadline_misses} deadline misses")
        log_event("plant", "stopped", periods=m.periods, deadline_misses=m.deadline_misses,
                  missing_commands=m.missing_commands)
