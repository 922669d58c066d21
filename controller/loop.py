"""The live control loop: block on the sensor frame with a deadline, compute, send.

Per iteration::

    msg = bus.recv(timeout = deadline - now)         deadline = t_rx(last sensor frame) + timeout_periods*T
    reject, frame = decoder.decode(msg)               (bridge.codec; never raises)
    out = controller.on_sensor(reject, frame, t_rx)   (controller.core; pure logic)
    bridge.bus.send(bus, encoder.damper_command(...)) (a BusEvent on failure is counted, not raised)
    latency = t_send - t_rx                           into a preallocated int64 ring
    no frame by the deadline -> controller.on_timeout(now); the next deadline is one period later

Falling behind (``answer_newest``): a sensor frame that waited more than a period makes the loop poll
the bus once without blocking; if a newer frame of this corner is queued, the older one has gone
through the controller (its checks and state updates stand) but is not commanded - the newer one
is handled next. Without it a backlog would be answered frame by frame, each command later than the
last, which is feedback delayed without bound. The output not commanded is recorded as a typed
``ControllerEventKind.SUPERSEDED`` event carrying its counter echo, which ``controller.replay`` reads.

Nothing on that path logs or does I/O other than the bus; recording (a ``bridge.mcap_log.RecordSink``,
non-blocking, bounded queue) happens after the command has gone out, followed by the sink's
``wake()`` hint so that the recorder's writer thread does its work while this loop is idle.
``ControlLoop.run`` holds that per-frame path inline; recording, the heartbeat, bus events and the
final metrics are its methods. A CTRL_STATUS heartbeat goes out every ``status_period_s`` with the
state, fault bits (plus LOOP_OVERRUN when a deadline was missed since the last heartbeat) and the
deadline-miss count. Under systemd (``notifier``, ``bridge.notify``) the loop sends READY=1 once warmed
up and live, and the heartbeat - listen-only too - pings the watchdog (WATCHDOG=1).

Authenticated frames (``config.key_file``, docs/security.md): the loop holds a
``bridge.secoc.SecureEndpoint`` (role CONTROLLER; OBSERVER when listen-only). A SENSOR frame is
verified before it is decoded - one that does not verify (forged, replayed, unauthenticated, another
session) never reaches the controller and is counted in ``LoopMetrics.auth_rejected`` (and
E2E_ERROR in the next CTRL_STATUS); a command goes out behind its authenticator. The handshake
frames (``SecureEndpoint.handle`` / ``poll``) are handled off the per-frame path.

What the latency measures: ``t_rx`` is ``msg.timestamp`` of the received frame - on socketcan the
kernel's receive timestamp; on python-can's ``virtual`` bus the *sender's* ``time.time()`` when it
called ``send`` (the virtual bus stamps frames on send); a driver timestamp more than 1 s from the
wall clock (a hardware clock) is replaced by the receive time - and ``t_send`` is ``time.time()``
just after ``bus.send`` returned. So on the virtual bus it is sensor-send to command-send: the queue hand-off,
the wake-up of this thread, decode, law and encode. A deadline miss is a latency above one sensor
period. Frames stamped before the loop went live (queued during warm-up and the real-time setup)
are answered but not counted as latency samples (``latency_excluded``).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

import bridge.bus as _bus
from bridge.bus import BusEvent, BusEventKind
from bridge.codec import Decoder, Encoder
from bridge.linkwatch import LinkMonitor
from bridge.notify import NullNotifier, ServiceNotifier
from bridge.vocab import ControllerEventKind, DamperMode, Fault
from controller.config import ControllerConfig
from controller.core import CAUSE_SENSOR, Controller, ControlOutput
from controller.core import warm_up as _warm_up_core
from controller.rt import RtGuard
from controller.safety import State

if TYPE_CHECKING:
    import can

    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from bridge.secoc import SecureEndpoint

_STOP_POLL_S = 0.05  # longest a blocked recv waits before checking the stop event
_TS_SANE_S = 1.0  # a frame timestamp further than this from time.time() is not on the wall clock


@dataclass
class LoopMetrics:
    """What a run of :class:`ControlLoop` measured (``as_dict`` gives a JSON-friendly dict)."""

    wall_s: float = 0.0
    frames_received: int = 0
    sensor_frames: int = 0
    commands: int = 0
    commands_sent: int = 0
    tx_failures: int = 0
    status_sent: int = 0
    timeouts: int = 0
    deadline_misses: int = 0
    latency_samples: int = 0
    latency_p50_us: float = math.nan
    latency_p99_us: float = math.nan
    latency_max_us: float = math.nan
    latency_mean_us: float = math.nan
    latency_source: str = ""
    latency_excluded: int = 0
    superseded: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    bad_events: dict[str, int] = field(default_factory=dict)
    bus_events: dict[str, int] = field(default_factory=dict)
    time_in_state_s: dict[str, float] = field(default_factory=dict)
    final_state: str = "INIT"
    faults: int = 0
    transitions: int = 0
    recorder_dropped: int = 0
    fail_safe_on_stop: bool = False  # the stopped loop sent the fail-safe command (PASSIVE) last
    auth_verified: int = 0
    auth_rejected: dict[str, int] = field(default_factory=dict)
    auth_sessions: int = 0
    rt_applied: list[str] = field(default_factory=list)
    rt_warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


_FAILED_RECV = (BusEventKind.RECEIVE_FAILED, BusEventKind.INTERFACE_DOWN)


class ControlLoop:
    """The live loop of the module docstring for one corner.

    config: the controller's configuration; contract: the loaded CAN contract; bus: an open python-can
    bus (``bridge.bus.open_bus(spec, contract=contract, kinds=("SENSOR",))``), not closed by the loop.
    recorder: optional sink (``bridge.mcap_log.Recorder`` or a stand-in); record_frames: also record raw
    rx/tx frames (turn off when another listener records the bus already); controller: an existing
    Controller (default: a new one from config and contract).

    ``run()`` may be called from any thread (once); ``stop()`` ends it from another thread.
    """

    def __init__(self, config: ControllerConfig, contract: Contract, bus: can.BusABC, *,
                 recorder: RecordSink | None = None, record_frames: bool = True,
                 controller: Controller | None = None, notifier: ServiceNotifier | None = None,
                 fail_safe_on_stop: bool = False) -> None:
        self.config = config
        self.fail_safe_on_stop = fail_safe_on_stop  # the last command of a stopped run: PASSIVE
        self.notifier: ServiceNotifier = notifier if notifier is not None else NullNotifier()
        self.contract = contract
        self.bus = bus
        self.recorder = recorder
        self.record_frames = record_frames
        self.controller = controller if controller is not None else Controller(config, contract)
        self.decoder = Decoder(contract)
        self.encoder = Encoder(contract, corner=config.corner)
        self.secure: SecureEndpoint | None = None
        if config.key_file is not None:  # raises KeyFileError / SecOCError (bridge.secoc) on a bad key
            from bridge.secoc import Role, open_endpoint

            role = Role.OBSERVER if config.listen_only else Role.CONTROLLER
            self.secure = open_endpoint(config.key_file, contract, role, config.corner)
            self.secure.extend_filters(bus)
        self._auth_at_status = 0
        self._stop = threading.Event()
        self._latency = np.zeros(config.latency_capacity, dtype=np.int64)
        self.metrics = LoopMetrics()
        self._warm = False
        # per-run state of the cold paths (reset by _begin)
        self._bus_events: dict[str, int] = {}
        self._status_sent = 0
        self._misses_at_status = 0
        self._last_state = self.controller.state
        self._link = LinkMonitor("controller")  # link loss and recovery, recorded once per outage
        self._frames_at_loss = 0

    def stop(self) -> None:
        """Ask a running loop to return (thread-safe)."""
        self._stop.set()

    def warm_up(self) -> None:
        """Compile the numba kernels and exercise encode/decode once, before going live."""
        if self._warm:
            return
        _warm_up_core(self.contract, self.config)
        enc = Encoder(self.contract, corner=self.config.corner)
        Decoder(self.contract).decode(enc.sensor(0, 0.0, None))
        enc.damper_command(0, 0.0, 0.0, self.controller.out.mode)
        self._warm = True

    def run(self, stop_event: threading.Event | None = None, duration_s: float | None = None) -> LoopMetrics:
        """Run until ``stop_event`` is set, ``stop()`` is called or ``duration_s`` elapses.

        The per-frame path (receive, decode, law, encode, send, latency) is inlined here; the
        recording, the heartbeat, bus events and the final metrics are methods off that path.
        Returns the LoopMetrics. Bus errors and full TX queues are counted, never raised.
        """
        bus_recv = _bus.recv
        bus_send = _bus.send
        cfg = self.config
        ctl = self.controller
        stop = stop_event if stop_event is not None else self._stop
        own_stop = self._stop
        bus = self.bus
        decode = self.decoder.decode
        encode_cmd = self.encoder.damper_command
        rec = self.recorder
        secure = self.secure
        verify = secure.verify if secure is not None else None
        secure_ids = secure.rx_ids if secure is not None else frozenset()
        transmit = not cfg.listen_only
        answer_newest = cfg.answer_newest
        sensor_id = ctl.sensor_id
        period_s = cfg.period_s
        period_ns = cfg.period_ns
        timeout_s = cfg.timeout_periods * period_s
        lat = self._latency
        cap = lat.shape[0]
        pending_msg: can.Message | None = None
        pending_event: BusEvent | None = None
        stale_t_ns = stale_echo = superseded = 0
        n_lat = lat_max = lat_sum = misses = early = foreign_ts = 0
        frames = sensors = commands = sent = tx_fail = timeouts = 0
        clock = time.time
        guard = self._begin()
        t_start = clock()
        live_ns = int(t_start * 1e9)
        ctl.start(live_ns)
        t_end = math.inf if duration_s is None else t_start + duration_s
        deadline = math.inf
        next_status = t_start + cfg.status_period_s
        try:
            while not stop.is_set() and not own_stop.is_set():
                now = clock()
                if now >= t_end:
                    break
                wait = deadline - now
                if wait > _STOP_POLL_S:
                    wait = _STOP_POLL_S
                if now + wait > t_end:
                    wait = t_end - now
                if wait < 0.0:
                    wait = 0.0
                if pending_msg is not None or pending_event is not None:
                    msg, bus_event = pending_msg, pending_event  # polled while catching up
                    pending_msg = pending_event = None
                else:
                    msg, bus_event = bus_recv(bus, wait)
                out: ControlOutput | None = None
                newer_queued = False
                t_rx_ns = 0
                if bus_event is not None:
                    self._on_rx_event(bus_event, wait)  # flag it, never raise; do not spin on a dead bus
                elif msg is None:
                    pass
                elif msg.arbitration_id == sensor_id and (
                        authentic := msg if verify is None else verify(msg)) is not None:
                    frames += 1
                    ts = msg.timestamp
                    t_wall = clock()
                    if not t_wall - _TS_SANE_S < ts <= t_wall + _TS_SANE_S:
                        ts = t_wall  # a driver clock that is not the wall clock: use the receive time
                        foreign_ts += 1
                    t_rx_ns = int(ts * 1e9)
                    reject, frame = decode(authentic)
                    out = ctl.on_sensor(reject, frame, t_rx_ns)
                    if out is not None:
                        sensors += 1
                        # a frame queued before the loop went live must not start a burst of timeouts
                        deadline = (ts if ts > t_start else t_start) + timeout_s
                        if answer_newest and t_wall - ts > period_s:
                            pending_msg, pending_event = bus_recv(bus, 0.0)
                            if pending_msg is not None and pending_msg.arbitration_id == sensor_id:
                                newer_queued = True  # this output is superseded by the newer frame's
                                superseded += 1
                                stale_t_ns, stale_echo = out.t_ns, out.counter_echo
                                out = None
                elif msg.arbitration_id in secure_ids:
                    frames += 1
                    self._send_security(secure.handle(msg))  # type: ignore[union-attr]
                else:
                    frames += 1  # another corner's or kind's frame (or one that did not verify): it
                    # must not hold off the timeout
                if out is None and not newer_queued and deadline <= clock():
                    timeouts += 1
                    deadline += period_s
                    out = ctl.on_timeout(int(clock() * 1e9))
                cmd = None
                latency_ns = -1
                if out is not None:
                    commands += 1
                    if transmit:
                        cmd = encode_cmd(out.counter_echo, out.current1_a, out.current2_a, out.mode)
                        if secure is None:
                            event = bus_send(bus, cmd)
                        else:
                            cmd, event = self._send_secured(cmd)
                        t_tx = clock()
                        cmd.timestamp = t_tx
                        if event is None:
                            sent += 1
                            ctl.on_tx_ok()
                        else:
                            tx_fail += 1
                            self._on_tx_event(event, int(t_tx * 1e9))
                            cmd = None  # not on the bus: not recorded as tx
                        if out.cause is CAUSE_SENSOR and t_rx_ns < live_ns:
                            early += 1  # queued while the loop was starting: not a latency of the loop
                        elif out.cause is CAUSE_SENSOR:
                            latency_ns = int(t_tx * 1e9) - t_rx_ns
                            lat[n_lat % cap] = latency_ns
                            n_lat += 1
                            lat_sum += latency_ns
                            if latency_ns > lat_max:
                                lat_max = latency_ns
                            if latency_ns > period_ns:
                                misses += 1
                # ---- off the critical path: recording, heartbeat
                if rec is not None:
                    if newer_queued:  # what controller.replay needs to skip this output too
                        self._record_superseded(rec, stale_t_ns, stale_echo)
                    self._record(rec, msg, out, cmd, latency_ns)
                    if out is not None:
                        rec.wake()  # the command is out: the recorder works now, not when a frame is due
                now = clock()
                if transmit and secure is not None:
                    self._send_security(secure.poll(now))
                if now >= next_status:  # listen-only too: the heartbeat pings the service watchdog
                    next_status = self._heartbeat(now, next_status, misses, frames)
        finally:
            guard.restore()
            m = self.metrics
            m.frames_received, m.sensor_frames, m.commands, m.commands_sent = frames, sensors, commands, sent
            m.tx_failures, m.timeouts, m.deadline_misses = tx_fail, timeouts, misses
            m.latency_samples, m.latency_excluded, m.superseded = n_lat, early, superseded
            if self.fail_safe_on_stop and transmit and sent:
                self._send_fail_safe()
            self._finish(t_start, lat_sum, lat_max, foreign_ts)
        return self.metrics

    # ---- cold paths: set-up, bus events, recording, heartbeat, metrics and shutdown ----------------
    def _begin(self) -> RtGuard:
        """Warm up, reset the per-run state of the cold paths and apply the real-time settings."""
        self.warm_up()
        self._bus_events = {}
        self._status_sent = 0
        self._misses_at_status = 0
        self._last_state = self.controller.state
        guard = RtGuard(self.config.rt).apply()
        self.metrics.rt_applied = list(guard.applied)
        self.metrics.rt_warnings = list(guard.warnings)
        mode = "listen-only" if self.config.listen_only else "transmitting"
        self.notifier.ready(f"corner {self.config.corner} live, {mode}")  # warmed up, the loop starts now
        return guard

    def _send_secured(self, cmd: can.Message) -> tuple[can.Message, BusEvent | None]:
        """Send ``cmd`` behind its authenticator (classical CAN) or as its secured CAN FD frame;
        returns the data frame that went out (recorded as tx by ``_record``) and the send's BusEvent."""
        assert self.secure is not None
        *companions, data = self.secure.protect(cmd)
        for frame in companions:
            event = _bus.send(self.bus, frame)
            if event is not None:
                return data, event
        event = _bus.send(self.bus, data)
        for frame in companions:  # recorded after the command went out
            self._record_tx(frame)
        return data, event

    def _send_security(self, frames: tuple[can.Message, ...]) -> None:
        """Send the handshake frames of the SecOC endpoint (a failed send is counted like any)."""
        for frame in frames:
            event = _bus.send(self.bus, frame)
            if event is None:
                self._record_tx(frame)
            else:
                self._on_tx_event(event, time.time_ns())

    def _record_tx(self, frame: can.Message) -> None:
        if self.recorder is not None and self.record_frames:
            frame.timestamp = time.time()
            self.recorder.frame(frame, "tx")

    def _count_event(self, event: BusEvent) -> int:
        """Count ``event`` by its kind's name; return its fault bits (``BusEvent.fault``: BUS_OFF,
        BUS_ERROR, or 0 for a recovery)."""
        name = event.kind.name
        self._bus_events[name] = self._bus_events.get(name, 0) + 1
        return int(event.fault)

    def _on_rx_event(self, event: BusEvent, wait_s: float) -> None:
        """An error frame or a failed receive: flag the fault (a recovery clears it); after a failed
        receive sleep up to ``min(wait_s, 10 ms)`` so that a dead bus does not spin the loop."""
        bits = self._count_event(event)
        if bits:
            self.controller.on_bus_event(bits, int(time.time() * 1e9))
        else:
            self.controller.on_tx_ok()
        self._note_link(event, failed=event.kind in _FAILED_RECV)
        if event.kind in _FAILED_RECV:
            time.sleep(min(max(wait_s, 0.0), 0.01))

    def _on_tx_event(self, event: BusEvent, t_ns: int) -> None:
        """A failed send at ``t_ns`` (ns): count it and flag its fault bits in the controller."""
        self.controller.on_bus_event(self._count_event(event), t_ns)
        self._note_link(event, failed=True)

    def _note_link(self, event: BusEvent, *, failed: bool) -> None:
        """Record link loss once per outage (``bridge.linkwatch.LinkMonitor``), and error frames
        (bus-off, restarted, ...) rate-limited, as events."""
        link = self._link
        text = link.failed(event) if failed else link.note(event)
        if failed and text is not None:
            self._frames_at_loss = -1  # the next heartbeat takes the frame count as the baseline
        if text is not None and self.recorder is not None:
            self.recorder.event(event.timestamp_ns, int(event.severity), "controller", text)

    def _link_back(self, frames: int, sent_ok: bool) -> None:
        """After a link loss: a send that worked, or frames received since the first heartbeat after
        the loss, end the outage (recorded)."""
        if not sent_ok:
            if self._frames_at_loss < 0:
                self._frames_at_loss = frames
                return
            if frames <= self._frames_at_loss:
                return
        text = self._link.ok()
        if text is not None and self.recorder is not None:
            self.recorder.event(time.time_ns(), "info", "controller", text)

    def _send_fail_safe(self) -> None:
        """The stopped loop's last command: PASSIVE with the fail-safe currents, echoing the last
        output's counter, so the damper is left in its defined unpowered state (docs/safety.md).
        Recorded as a tx frame with a STOPPED controller event (replay skips it); a failed send is
        counted like any other (``tx_failures``)."""
        cfg, rec = self.config, self.recorder
        echo = int(self.controller.out.counter_echo)
        cmd = self.encoder.damper_command(echo, cfg.fail_safe_current1_a, cfg.fail_safe_current2_a,
                                          DamperMode.PASSIVE)
        if self.secure is None:
            event = _bus.send(self.bus, cmd)
        else:
            cmd, event = self._send_secured(cmd)
        t_ns = time.time_ns()
        cmd.timestamp = t_ns / 1e9
        if event is not None:
            self.metrics.tx_failures += 1
            self._on_tx_event(event, t_ns)
            return
        self.metrics.fail_safe_on_stop = True  # not in commands_sent: that counts the law's outputs
        if rec is not None:
            rec.controller_event(t_ns, ControllerEventKind.STOPPED, echo,
                                 "loop stopped: fail-safe command (PASSIVE) sent")
            if self.record_frames:
                rec.frame(cmd, "tx")

    @staticmethod
    def _record_superseded(rec: RecordSink, t_ns: int, counter: int) -> None:
        """Record that the output for sensor counter ``counter`` (input at ``t_ns``, ns) was not sent."""
        rec.controller_event(t_ns, ControllerEventKind.SUPERSEDED, counter,
                             "behind: a newer sensor frame was queued; this output was not commanded")

    def _record(self, rec: RecordSink, msg: can.Message | None, out: ControlOutput | None,
                cmd: can.Message | None, latency_ns: int) -> None:
        """Record one iteration after its command went out: the controller state (``latency_ns``: -1
        when not a latency sample; ``corner``: this loop's), the received frame, the sent command
        (``cmd``: None when nothing was sent) and a state transition event.

        The state goes first: the recorder derives the simulated time of the raw frames after it
        from the samples it has seen (``bridge.mcap_log.timebase``)."""
        frames = self.record_frames
        if out is not None:
            rec.controller_state(out.t_ns, latency_ns=latency_ns, corner=self.config.corner,
                                 **out.record_fields())
        if frames and msg is not None:
            rec.frame(msg, "rx")
        if out is None:
            return
        if frames and cmd is not None:
            rec.frame(cmd, "tx")
        last = self._last_state
        if out.state is not last:
            rec.event(out.t_ns, "WARNING" if out.state is State.FAIL_SAFE else "INFO", "controller",
                      f"state {last.name} -> {out.state.name}, faults {Fault(out.faults & 0x1FF)!r}")
        self._last_state = out.state

    def _heartbeat(self, now: float, next_status: float, misses: int, frames: int = 0) -> float:
        """Send CTRL_STATUS (state, fault bits plus LOOP_OVERRUN when a deadline was missed since the
        last one, the deadline-miss count) at wall time ``now`` (s); return the next status time (s).

        Pings the service watchdog first (``bridge.notify``; listen-only too, which sends no status):
        only a loop that gets here pings, so a hung loop is restarted by systemd. ``frames``: frames
        received so far (after a link loss, new ones mean the link is back)."""
        period = self.config.status_period_s
        next_status += period
        if next_status < now:
            next_status = now + period
        self.notifier.watchdog()
        if self.config.listen_only:
            if self._link.down:
                self._link_back(frames, sent_ok=False)
            return next_status
        ctl = self.controller
        faults = ctl.faults
        if misses > self._misses_at_status:
            faults |= int(Fault.LOOP_OVERRUN)
            self._misses_at_status = misses
        if self.secure is not None:  # frames that did not verify since the last heartbeat
            n_auth = sum(self.secure.rejected().values())
            if n_auth > self._auth_at_status:
                faults |= int(Fault.E2E_ERROR)
                self._auth_at_status = n_auth
        smsg = self.encoder.status("CTRL_STATUS", int(ctl.state), faults, min(misses, 0xFFFFFF))
        event = _bus.send(self.bus, smsg)
        if event is None:
            if self._link.down:
                self._link_back(frames, sent_ok=True)
            self._status_sent += 1
            if self.recorder is not None and self.record_frames:
                smsg.timestamp = time.time()
                self.recorder.frame(smsg, "tx")
        else:
            self._on_tx_event(event, int(now * 1e9))
        return next_status

    def _finish(self, t_start: float, lat_sum: int, lat_max: int, foreign_ts: int) -> None:
        """Close the run: time-in-state accounting, latency percentiles and the remaining metrics.

        t_start: wall time (s) the run went live; lat_sum / lat_max: sum and maximum of the latency
        samples (ns); foreign_ts: frames whose timestamp was not on the wall clock.
        """
        ctl = self.controller
        m = self.metrics
        t_stop = time.time()
        self.notifier.stopping("loop stopped")
        ctl.finish(int(t_stop * 1e9))
        m.wall_s = t_stop - t_start
        m.status_sent = self._status_sent
        n_lat = m.latency_samples
        if n_lat:
            kept = self._latency[: min(n_lat, self._latency.shape[0])]
            p50, p99 = np.percentile(kept, [50.0, 99.0])
            m.latency_p50_us = float(p50) / 1e3
            m.latency_p99_us = float(p99) / 1e3
            m.latency_max_us = lat_max / 1e3
            m.latency_mean_us = lat_sum / n_lat / 1e3
        m.latency_source = _latency_source(self.bus)
        if foreign_ts:
            m.latency_source += f" ({foreign_ts} frames off the wall clock: receive time used)"
        m.rejected = {k.name: int(v) for k, v in self.decoder.counts.items()
                      if getattr(k, "name", "") != "OK" and v}
        m.bad_events = ctl.safety.counts_by_reason()
        m.bus_events = self._bus_events
        if self.secure is not None:
            from bridge.secoc import AuthResult

            m.auth_verified = self.secure.counts[AuthResult.OK]
            m.auth_rejected = self.secure.rejected()
            m.auth_sessions = self.secure.sessions
        m.time_in_state_s = ctl.safety.time_in_state_s()
        m.final_state = ctl.state.name
        m.faults = int(ctl.faults)
        m.transitions = ctl.safety.transitions
        if self.recorder is not None:
            m.recorder_dropped = int(self.recorder.dropped)


def _latency_source(bus: can.BusABC) -> str:
    kind = type(bus).__name__.lower()
    if "virtual" in kind:
        return "virtual bus: sender's time.time() at send -> time.time() after our send returned"
    if "socketcan" in kind:
        return "socketcan kernel rx timestamp -> time.time() after our send returned"
    return f"{type(bus).__name__} msg.timestamp -> time.time() after our send returned"


__all__ = ["ControlLoop", "LoopMetrics"]
