"""The live control loop: block on the sensor frames with per-corner deadlines, compute, send.

One loop (one thread, one bus) serves 1 to 4 corners: each is a ``controller.corners.CornerSlot``
with its own ``controller.core.Controller`` (ids, gains, limits, state machine, fault bits), Encoder,
deadline, latency ring and counters. Per iteration::

    msg = bus.recv(timeout = min(deadline of each corner) - now)
    slot = slot_of[msg.arbitration_id]                     (a dict lookup: the frame's corner, or None)
    reject, frame = decoder.decode(msg)                    (bridge.codec; never raises)
    out = slot.controller.on_sensor(reject, frame, t_rx)   (controller.core; pure logic)
    bridge.bus.send(bus, slot.encoder.damper_command(...)) (a BusEvent on failure is counted, not raised)
    latency = t_send - t_rx into the corner's int64 ring;  slot.deadline = t_rx + timeout_periods*T
    a corner silent past its deadline -> its controller.on_timeout(now); its next deadline one period on

Frames are answered in the order they arrive, each by its own corner's controller, and each
corner's deadline is its own: a corner whose sensor fails goes to its own fail-safe and costs the
others one decode per bad frame and one hold per period, never a wait.

Falling behind (``answer_newest``): a sensor frame that waited more than a period makes the loop poll
the bus once without blocking; if a newer frame of the same corner is queued, the older one has gone
through the controller (its checks and state updates stand) but is not commanded (a backlog answered
frame by frame is feedback delayed without bound); a queued frame of another corner is handled next.
The output not commanded is recorded as a ``ControllerEventKind.SUPERSEDED`` event (``controller.replay``).

Nothing on that path logs or does I/O other than the bus; recording (a ``bridge.mcap_log.RecordSink``,
non-blocking) happens after the command went out, then the sink's ``wake()`` hint - once a period:
after the last corner's command, or a period after the last hint (a woken writer thread competes for
the GIL with the frames of the period still waiting). With several corners a corner's recording
waits for the end of its period's burst (the other corners' frames are queued behind it: recording
FL first would add to FR's, RL's and RR's latency): it is kept in the slot (``rec_*``) and recorded
after the last corner's command, when the loop polls the bus and finds it idle, before another
record (a state change, bus event, heartbeat, gains) or before the same corner is handled again -
in arrival order, never lost. Recording, state
changes (also logged: ``bridge.logfmt.log_event``), the heartbeat, bus events, gains reloads and the
metrics are methods. Per corner a CTRL_STATUS heartbeat goes out every ``status_period_s`` (when
the loop is idle, or after a burst's last command: not between a period's frames, for half a period
at most; state,
fault bits plus LOOP_OVERRUN after one of its deadline misses, its miss count); under systemd the loop
sends READY=1 once live and the heartbeat pings the watchdog, listen-only too (``bridge.notify``).
Gains reload (``request_gains``, from ``controller.corners.GainReloader`` on SIGHUP): applied between
two frames and recorded (``controller.corners.apply_gain_update``).

Authenticated frames (``config.key_file``, docs/security.md): each corner holds a
``bridge.secoc.SecureEndpoint`` (CONTROLLER; OBSERVER when listen-only); a SENSOR frame that does not
verify never reaches the controller (``LoopMetrics.auth_rejected``, E2E_ERROR in the next status);
commands go out behind their authenticator; the handshake is handled off the per-frame path.

Latency: ``t_rx`` is ``msg.timestamp`` - socketcan's kernel receive timestamp; on python-can's
``virtual`` bus the sender's ``time.time()`` at send; a timestamp more than 1 s off the wall clock is
replaced by the receive time - and ``t_send`` is ``time.time()`` just after ``bus.send`` returned (so
with four corners whose frames arrive together, the frames handled before it count too). A deadline
miss is a latency above one sensor period. Frames stamped before the loop went live are answered
but not counted (``latency_excluded``).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import bridge.bus as _bus
from bridge.bus import BusEvent, BusEventKind
from bridge.codec import Decoder, Encoder
from bridge.linkwatch import LinkMonitor
from bridge.logfmt import log_event
from bridge.notify import NullNotifier, ServiceNotifier
from bridge.vocab import ControllerEventKind, DamperMode, Fault
from controller.config import ControllerConfig
from controller.core import CAUSE_SENSOR, Controller, ControlOutput
from controller.core import warm_up as _warm_up_core
from controller.corners import CornerSlot, GainUpdate, apply_gain_update, check_corners
from controller.errors import ControllerInitializationError
from controller.loop_metrics import LoopMetrics, fill_metrics
from controller.rt import RtDecision, RtGuard
from controller.safety import State

if TYPE_CHECKING:
    import can

    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from bridge.secoc import SecureEndpoint

_STOP_POLL_S = 0.05  # longest a blocked recv waits before checking the stop event
_TS_SANE_S = 1.0  # a frame timestamp further than this from time.time() is not on the wall clock


_FAILED_RECV = (BusEventKind.RECEIVE_FAILED, BusEventKind.INTERFACE_DOWN, BusEventKind.INTERFACE_GONE)


class ControlLoop:
    """The live loop of the module docstring for 1 to 4 corners.

    config: the controller's configuration, or one per corner (``controller.corners.corner_configs``;
    the settings of the loop - rate, heartbeat, listen-only, real time, key file - must agree);
    contract: the loaded CAN contract; bus: an open python-can bus (``bridge.bus.open_bus(spec,
    contract=contract, kinds=("SENSOR",))``), not closed by the loop. recorder: optional sink
    (``bridge.mcap_log.Recorder`` or a stand-in); record_frames: also record raw rx/tx frames (turn
    off when another listener records the bus already); controller: existing Controllers, one per
    corner in the order of ``config`` (e.g. ``controller.arming.ArmedController``; a single one for
    a single corner; default: a new one per corner from its config and the contract);
    fail_safe_on_stop: the stopped loop's last command at each corner that commanded is PASSIVE with
    its fail-safe currents. rt_decision: how the real-time settings in ``config.rt`` were chosen
    (``controller.rt.service_rt``); what was applied and refused, with its reason, goes to the start
    log line and, once at start, to the recorder (``/events``, source ``controller.rt``).

    ``config``/``controller``/``encoder``/``secure`` are the first corner's; ``slots`` every corner's.
    ``run()`` may be called from any thread (once); ``stop()`` and ``request_gains()`` from another.
    Raises ConfigError for corners that do not agree, ControllerInitializationError for a
    controller that does not fit the contract, KeyFileError / SecOCError (``bridge.secoc``) for a bad key.
    """

    def __init__(self, config: ControllerConfig | Sequence[ControllerConfig], contract: Contract,
                 bus: can.BusABC, *, recorder: RecordSink | None = None, record_frames: bool = True,
                 controller: Controller | Sequence[Controller] | None = None,
                 notifier: ServiceNotifier | None = None, fail_safe_on_stop: bool = False,
                 rt_decision: RtDecision | None = None) -> None:
        configs = check_corners((config,) if isinstance(config, ControllerConfig) else tuple(config))
        given = (controller,) if isinstance(controller, Controller) else tuple(controller or ())
        if given and len(given) != len(configs):
            raise ControllerInitializationError(
                f"{len(given)} existing controllers for {len(configs)} corners: give one per corner")
        self.configs = configs
        self.config = configs[0]
        self.fail_safe_on_stop = fail_safe_on_stop  # the last command of a stopped run: PASSIVE
        self.rt_decision = rt_decision  # how the real-time settings were chosen (controller.rt.service_rt)
        self.notifier: ServiceNotifier = notifier if notifier is not None else NullNotifier()
        self.contract = contract
        self.bus = bus
        self.recorder = recorder
        self.record_frames = record_frames
        self.decoder = Decoder(contract)
        cap = self.config.latency_capacity
        self.slots: tuple[CornerSlot, ...] = tuple(
            CornerSlot(i, cfg, contract, given[i] if given else Controller(cfg, contract),
                       self._endpoint(cfg), cap)
            for i, cfg in enumerate(configs))
        first = self.slots[0]
        self.controller = first.controller
        self.encoder = first.encoder
        self.secure: SecureEndpoint | None = first.secure
        self._secure_of: dict[int, SecureEndpoint] = {}
        for s in self.slots:
            if s.secure is not None:
                self._secure_of.update(dict.fromkeys(s.secure.rx_ids, s.secure))
        self._stop = threading.Event()
        self._gains: GainUpdate | None = None
        self.metrics = LoopMetrics()
        self._warm = False
        # per-run state of the cold paths (reset by _begin)
        self._bus_events: dict[str, int] = {}
        self._status_sent = 0
        self._gains_reloaded = 0
        self._link = LinkMonitor("controller")  # link loss and recovery, recorded once per outage
        self._frames_at_loss = 0

    def _endpoint(self, cfg: ControllerConfig) -> SecureEndpoint | None:
        """The corner's SecOC endpoint (None without a key file); its ids are added to the bus filters."""
        if cfg.key_file is None:
            return None
        from bridge.secoc import Role, open_endpoint

        role = Role.OBSERVER if cfg.listen_only else Role.CONTROLLER
        secure = open_endpoint(cfg.key_file, self.contract, role, cfg.corner)
        secure.extend_filters(self.bus)
        return secure

    def stop(self) -> None:
        """Ask a running loop to return (thread-safe)."""
        self._stop.set()

    def request_gains(self, update: GainUpdate) -> None:
        """Apply ``update`` between two frames (thread-safe: the loop picks it up after its next frame
        or within 50 ms). Gains for a corner the loop does not serve are refused at application."""
        self._gains = update

    def warm_up(self) -> None:
        """Compile the numba kernels and exercise encode/decode once, before going live."""
        if self._warm:
            return
        for cfg in self.configs:
            _warm_up_core(self.contract, cfg)
        enc = Encoder(self.contract, corner=self.config.corner)
        Decoder(self.contract).decode(enc.sensor(0, 0.0, None))
        enc.damper_command(0, 0.0, 0.0, self.controller.out.mode)
        self._warm = True

    def run(self, stop_event: threading.Event | None = None, duration_s: float | None = None) -> LoopMetrics:
        """Run until ``stop_event`` is set, ``stop()`` is called or ``duration_s`` elapses.

        The per-frame path (receive, dispatch, decode, law, encode, send, latency) is inlined here;
        the recording, the heartbeat, bus events, gains and the final metrics are methods off that
        path. Returns the LoopMetrics. Bus errors and full TX queues are counted, never raised.
        """
        bus_recv = _bus.recv
        bus_send = _bus.send
        cfg = self.config
        slots = self.slots
        slot_of = {s.sensor_id: s for s in slots}.get
        secure_of = self._secure_of.get
        stop = stop_event if stop_event is not None else self._stop
        own_stop = self._stop
        bus = self.bus
        decode = self.decoder.decode
        rec = self.recorder
        transmit = not cfg.listen_only
        answer_newest = cfg.answer_newest
        period_s = cfg.period_s
        period_ns = cfg.period_ns
        cap = cfg.latency_capacity
        deadlines = [math.inf] * len(slots)  # per corner (slot.index), wall s
        pending_msg: can.Message | None = None
        pending_event: BusEvent | None = None
        slot: CornerSlot | None = None
        stale_t_ns = stale_echo = 0
        last_index = len(slots) - 1  # the corner whose command ends a period's burst (frames come in order)
        woke_at = 0.0  # wall s of the last wake() hint to the recorder
        burst_until = 0.0  # wall s: a period's burst is open (its first corner answered) until then
        burst_s = 0.5 * period_s if len(slots) > 1 else 0.0
        frames = tx_fail = foreign_ts = 0
        held = -1  # the corner whose timeout hold this iteration made
        deferred = 0  # bit per slot.index: an iteration whose recording waits for the burst's end
        flush = self._flush_deferred
        clock = time.time
        guard = self._begin()
        t_start = clock()
        live_ns = int(t_start * 1e9)
        for s in slots:
            s.controller.start(live_ns)
        t_end = math.inf if duration_s is None else t_start + duration_s
        next_status = t_start + cfg.status_period_s
        try:
            while not stop.is_set() and not own_stop.is_set():
                now = clock()
                if now >= t_end:
                    break
                wait = min(deadlines)
                status_at = next_status if next_status > burst_until else burst_until
                if status_at < wait:  # idle at the heartbeat's time: it goes out then, between bursts
                    wait = status_at
                wait -= now
                if wait > _STOP_POLL_S:
                    wait = _STOP_POLL_S
                if now + wait > t_end:
                    wait = t_end - now
                if wait < 0.0:
                    wait = 0.0
                if deferred and pending_msg is None and pending_event is None:
                    pending_msg, pending_event = bus_recv(bus, 0.0)  # the burst's next frame, if queued
                    if pending_msg is None and pending_event is None:  # none: the loop is idle now
                        deferred = flush(rec, deferred)
                        rec.wake()
                        woke_at = clock()
                if pending_msg is not None or pending_event is not None:
                    msg, bus_event = pending_msg, pending_event  # polled while catching up
                    pending_msg = pending_event = None
                else:
                    msg, bus_event = bus_recv(bus, wait)
                out: ControlOutput | None = None
                newer_queued = False
                t_rx_ns = 0
                if bus_event is not None:
                    if deferred:
                        deferred = flush(rec, deferred)
                    self._on_rx_event(bus_event, wait)  # flag it, never raise; do not spin on a dead bus
                elif msg is None:
                    pass
                elif (slot := slot_of(msg.arbitration_id)) is not None and (
                        authentic := msg if slot.verify is None else slot.verify(msg)) is not None:
                    frames += 1
                    ts = msg.timestamp
                    t_wall = clock()
                    if not t_wall - _TS_SANE_S < ts <= t_wall + _TS_SANE_S:
                        ts = t_wall  # a driver clock that is not the wall clock: use the receive time
                        foreign_ts += 1
                    t_rx_ns = int(ts * 1e9)
                    if deferred >> slot.index & 1:  # its last output is not recorded yet
                        deferred = flush(rec, deferred)
                    reject, frame = decode(authentic)
                    out = slot.on_sensor(reject, frame, t_rx_ns)
                    if out is not None:
                        slot.sensors += 1
                        # a frame queued before the loop went live must not start a burst of timeouts
                        deadlines[slot.index] = (ts if ts > t_start else t_start) + slot.timeout_s
                        if answer_newest and t_wall - ts > period_s:
                            pending_msg, pending_event = bus_recv(bus, 0.0)
                            if pending_msg is not None and pending_msg.arbitration_id == slot.sensor_id:
                                newer_queued = True  # this output is superseded by the newer frame's
                                slot.superseded += 1
                                stale_t_ns, stale_echo = out.t_ns, out.counter_echo
                                out = None
                elif (sec := secure_of(msg.arbitration_id)) is not None:
                    frames += 1
                    self._send_security(sec.handle(msg))
                else:
                    frames += 1  # another kind's frame (or one that did not verify): it must not hold
                    # off a timeout
                if out is None and not newer_queued:
                    first = min(deadlines)
                    if first <= clock():  # the corner whose deadline passed first: a timeout hold
                        slot = slots[deadlines.index(first)]
                        if deferred >> slot.index & 1:
                            deferred = flush(rec, deferred)
                        slot.timeouts += 1
                        deadlines[slot.index] = first + period_s
                        held = slot.index
                        out = slot.controller.on_timeout(int(clock() * 1e9))
                cmd = None
                latency_ns = -1
                if out is not None and slot is not None:
                    slot.commands += 1
                    if transmit:
                        cmd = slot.encode_cmd(out.counter_echo, out.current1_a, out.current2_a, out.mode)
                        if slot.secure is None:
                            event = bus_send(bus, cmd)
                        else:
                            cmd, event = self._send_secured(slot.secure, cmd)
                        t_tx = clock()
                        cmd.timestamp = t_tx
                        if event is None:
                            slot.sent += 1
                            slot.controller.on_tx_ok()
                        else:
                            tx_fail += 1
                            self._on_tx_event(event, int(t_tx * 1e9))
                            cmd = None  # not on the bus: not recorded as tx
                        if out.cause is CAUSE_SENSOR and t_rx_ns < live_ns:
                            slot.early += 1  # queued while the loop was starting: not a latency of the loop
                        elif out.cause is CAUSE_SENSOR:
                            latency_ns = int(t_tx * 1e9) - t_rx_ns
                            slot.latency[slot.n_lat % cap] = latency_ns
                            slot.n_lat += 1
                            slot.lat_sum += latency_ns
                            if latency_ns > slot.lat_max:
                                slot.lat_max = latency_ns
                            if latency_ns > period_ns:
                                slot.misses += 1
                if held >= 0:  # a loop a period behind (a hold and its send slower than a period)
                    if deadlines[held] <= clock():  # skips the stale holds: the next one a period
                        deadlines[held] = clock() + period_s  # from now, not a burst that never
                    held = -1  # gives the CPU up (at SCHED_FIFO it would starve every other task)
                # ---- off the critical path: recording, state changes, heartbeat, gains
                if rec is not None and slot is not None:
                    if (out is not None and not newer_queued and slot.index != last_index
                            and out.state is slot.last_state and clock() - woke_at < period_s):
                        # the other corners' frames of the period may be queued behind this one:
                        # their commands first, the recording once the burst is out (or idle)
                        slot.rec_msg, slot.rec_cmd, slot.rec_latency_ns = msg, cmd, latency_ns
                        slot.rec_out = out  # the controller's own object: not changed before the flush
                        deferred |= 1 << slot.index
                    else:
                        if deferred:
                            deferred = flush(rec, deferred)
                        if newer_queued:  # what controller.replay needs to skip this output too
                            self._record_superseded(rec, stale_t_ns, stale_echo)
                        self._record(rec, slot, msg, out, cmd, latency_ns)
                        if out is not None:
                            rec.wake()  # the period's last command is out: the recorder works now,
                            woke_at = clock()  # not while the other corners' frames of the period wait
                if out is not None and slot is not None and out.state is not slot.last_state:
                    self._on_state(slot, out)
                now = clock()
                if transmit and self._secure_of:
                    for s in slots:
                        if s.secure is not None:
                            self._send_security(s.secure.poll(now))
                if out is not None and slot is not None:  # a period's burst: open until its last corner
                    if slot.index == last_index:
                        burst_until = 0.0
                    elif burst_until < now:
                        burst_until = now + burst_s
                if now >= next_status and now >= burst_until:
                    # listen-only too: the heartbeat pings the service watchdog. Not between a
                    # period's frames (its sends would add to the later corners' latency): after
                    # the burst's last command, or when idle (half a period after a burst's first
                    # command at the latest, should its last corner's frame not come)
                    if deferred:
                        deferred = flush(rec, deferred)
                    next_status = self._heartbeat(now, next_status, frames)
                if self._gains is not None:
                    if deferred:
                        deferred = flush(rec, deferred)
                    self._apply_gains()
                slot = None
        finally:
            if deferred:
                self._flush_deferred(rec, deferred)
            guard.restore()
            self.metrics.frames_received, self.metrics.tx_failures = frames, tx_fail
            commanded = [s for s in slots if s.sent]
            if self.fail_safe_on_stop and transmit and commanded:
                self.metrics.fail_safe_on_stop = all([self._send_fail_safe(s) for s in commanded])
            self._finish(t_start, foreign_ts)
        return self.metrics

    # ---- cold paths: set-up, bus events, recording, heartbeat, gains, metrics and shutdown -------
    def _begin(self) -> RtGuard:
        """Warm up, reset the per-run state of the cold paths and apply the real-time settings."""
        self.warm_up()
        self._bus_events = {}
        self._status_sent = 0
        self._gains_reloaded = 0
        for s in self.slots:
            s.reset()
        guard = RtGuard(self.config.rt).apply()
        self.metrics.rt_applied = list(guard.applied)
        self.metrics.rt_warnings = list(guard.warnings)
        mode = "listen-only" if self.config.listen_only else "transmitting"
        names = ",".join(s.name for s in self.slots)
        reason = self.rt_decision.reason if self.rt_decision is not None else None
        log_event("controller", "live", corners=names, mode=mode, rt_applied=list(guard.applied),
                  rt_warnings=list(guard.warnings), **({} if reason is None else {"rt": reason}))
        self._record_rt(guard)
        self.notifier.ready(f"corners {names} live, {mode}")  # warmed up, the loop starts now
        return guard

    def _record_rt(self, guard: RtGuard) -> None:
        """Record what the real-time settings came to, once at start: a JSON record on ``/events``
        from source ``controller.rt`` (``{"record": "rt", "applied", "refused", "profile", "reason"}``;
        WARNING when a setting was refused)."""
        if self.recorder is None:
            return
        from bridge.strict_json import dumps

        d = self.rt_decision
        record = {"record": "rt", "applied": list(guard.applied), "refused": list(guard.warnings),
                  "profile": None if d is None else d.profile, "reason": None if d is None else d.reason}
        self.recorder.event(time.time_ns(), "WARNING" if guard.warnings else "INFO", "controller.rt",
                            dumps(record, sort_keys=True))

    def _send_secured(self, secure: SecureEndpoint, cmd: can.Message) -> tuple[can.Message, BusEvent | None]:
        """Send ``cmd`` behind its authenticator (classical CAN) or as its secured CAN FD frame;
        returns the data frame that went out (recorded as tx by ``_record``) and the send's BusEvent."""
        *companions, data = secure.protect(cmd)
        for frame in companions:
            event = _bus.send(self.bus, frame)
            if event is not None:
                return data, event
        event = _bus.send(self.bus, data)
        for frame in companions:  # recorded after the command went out
            self._record_tx(frame)
        return data, event

    def _send_security(self, frames: tuple[can.Message, ...]) -> None:
        """Send the handshake frames of a SecOC endpoint (a failed send is counted like any)."""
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
        """An error frame or a failed receive: flag the fault in every corner (a recovery clears it);
        after a failed receive sleep up to ``min(wait_s, 10 ms)`` so that a dead bus does not spin."""
        bits = self._count_event(event)
        t_ns = int(time.time() * 1e9)
        for s in self.slots:
            if bits:
                s.controller.on_bus_event(bits, t_ns)
            else:
                s.controller.on_tx_ok()
        self._note_link(event, failed=event.kind in _FAILED_RECV)
        if event.kind in _FAILED_RECV:
            time.sleep(min(max(wait_s, 0.0), 0.01))

    def _on_tx_event(self, event: BusEvent, t_ns: int) -> None:
        """A failed send at ``t_ns`` (ns): count it and flag its fault bits in every corner (one bus)."""
        bits = self._count_event(event)
        for s in self.slots:
            s.controller.on_bus_event(bits, t_ns)
        self._note_link(event, failed=True)

    def _note_link(self, event: BusEvent, *, failed: bool) -> None:
        """Record link loss once per outage (``bridge.linkwatch.LinkMonitor``), and error frames
        (bus-off, restarted, ...) rate-limited, as events."""
        link = self._link
        text = link.failed(event) if failed else link.note(event)
        if failed and text is not None:
            self._frames_at_loss = -1  # the next heartbeat takes the frame count as the baseline
        if text is not None:
            log_event("controller", "link", "warning" if failed else "info", text=text)
            if self.recorder is not None:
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
        if text is not None:
            log_event("controller", "link", "info", text=text)
            if self.recorder is not None:
                self.recorder.event(time.time_ns(), "info", "controller", text)

    def _send_fail_safe(self, slot: CornerSlot) -> bool:
        """The stopped loop's last command at ``slot``'s corner: PASSIVE with its fail-safe currents,
        echoing its last output's counter, so the damper is left in its defined unpowered state
        (docs/safety.md). Recorded as a tx frame with a STOPPED controller event (replay skips it); a
        failed send is counted like any other (``tx_failures``). True when it went out."""
        cfg, rec = slot.config, self.recorder
        echo = int(slot.controller.out.counter_echo)
        cmd = slot.encoder.damper_command(echo, cfg.fail_safe_current1_a, cfg.fail_safe_current2_a,
                                          DamperMode.PASSIVE)
        if slot.secure is None:
            event = _bus.send(self.bus, cmd)
        else:
            cmd, event = self._send_secured(slot.secure, cmd)
        t_ns = time.time_ns()
        cmd.timestamp = t_ns / 1e9
        if event is not None:
            self.metrics.tx_failures += 1
            self._on_tx_event(event, t_ns)
            return False
        if rec is not None:  # not in commands_sent: that counts the law's outputs
            rec.controller_event(t_ns, ControllerEventKind.STOPPED, echo,
                                 f"loop stopped: fail-safe command (PASSIVE) sent, corner {slot.name}")
            if self.record_frames:
                rec.frame(cmd, "tx")
        return True

    def _flush_deferred(self, rec: RecordSink | None, deferred: int) -> int:
        """Record the iterations whose recording waited for the end of their burst (``deferred``: a
        bit per ``slot.index``), in corner order - the order a period's frames come in; returns 0.
        A slot's bit is flushed before that corner is processed again, so its output is intact."""
        if rec is not None:
            for slot in self.slots:
                if deferred >> slot.index & 1:
                    self._record(rec, slot, slot.rec_msg, slot.rec_out, slot.rec_cmd, slot.rec_latency_ns)
                    slot.rec_msg = slot.rec_cmd = slot.rec_out = None
        return 0

    @staticmethod
    def _record_superseded(rec: RecordSink, t_ns: int, counter: int) -> None:
        """Record that the output for sensor counter ``counter`` (input at ``t_ns``, ns) was not sent."""
        rec.controller_event(t_ns, ControllerEventKind.SUPERSEDED, counter,
                             "behind: a newer sensor frame was queued; this output was not commanded")

    def _record(self, rec: RecordSink, slot: CornerSlot, msg: can.Message | None, out: ControlOutput | None,
                cmd: can.Message | None, latency_ns: int) -> None:
        """Record one iteration after its command went out: the controller state of ``slot``'s corner
        (``latency_ns``: -1 when not a latency sample), the received frame and the sent command
        (``cmd``: None when nothing was sent).

        The state goes first: the recorder derives the simulated time of the raw frames after it
        from the samples it has seen (``bridge.mcap_log.timebase``)."""
        frames = self.record_frames
        if out is not None:
            rec.controller_state(out.t_ns, latency_ns=latency_ns, corner=slot.corner, **out.record_fields())
        if frames and msg is not None:
            rec.frame(msg, "rx")
        if frames and out is not None and cmd is not None:
            rec.frame(cmd, "tx")

    def _on_state(self, slot: CornerSlot, out: ControlOutput) -> None:
        """``slot``'s controller changed state: record an event and log it."""
        last = slot.last_state
        slot.last_state = out.state
        faults = Fault(out.faults & 0x1FF)
        level = "WARNING" if out.state is State.FAIL_SAFE else "INFO"
        if self.recorder is not None:
            text = f"corner {slot.name}: state {last.name} -> {out.state.name}, faults {faults!r}"
            self.recorder.event(out.t_ns, level, "controller", text)
        log_event("controller", "state", level, corner=slot.name, previous=last.name, state=out.state.name,
                  faults=int(out.faults))

    def _apply_gains(self) -> None:
        """Apply the pending gains update (``request_gains``) and record it
        (``controller.corners.apply_gain_update``)."""
        update, self._gains = self._gains, None
        if update is not None:
            self._gains_reloaded += apply_gain_update(self.slots, update, self.contract, self.recorder)

    def _heartbeat(self, now: float, next_status: float, frames: int = 0) -> float:
        """Send each corner's CTRL_STATUS (state, fault bits plus LOOP_OVERRUN when one of its
        deadlines was missed since its last one, its deadline-miss count) at wall time ``now`` (s);
        return the next status time (s).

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
        for s in self.slots:
            ctl = s.controller
            faults = ctl.faults
            if s.misses > s.misses_at_status:
                faults |= int(Fault.LOOP_OVERRUN)
                s.misses_at_status = s.misses
            if s.secure is not None:  # frames that did not verify since the last heartbeat
                n_auth = sum(s.secure.rejected().values())
                if n_auth > s.auth_at_status:
                    faults |= int(Fault.E2E_ERROR)
                    s.auth_at_status = n_auth
            smsg = s.encoder.status("CTRL_STATUS", int(ctl.state), faults, min(s.misses, 0xFFFFFF))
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

    def _finish(self, t_start: float, foreign_ts: int) -> None:
        """Close the run: time-in-state accounting, then the metrics (``controller.loop_metrics``).

        t_start: wall time (s) the run went live; foreign_ts: frames whose timestamp was not on the
        wall clock.
        """
        m = self.metrics
        t_stop = time.time()
        self.notifier.stopping("loop stopped")
        for s in self.slots:
            s.controller.finish(int(t_stop * 1e9))
        m.wall_s = t_stop - t_start
        m.status_sent = self._status_sent
        m.bus_events = self._bus_events
        m.gains_reloaded = self._gains_reloaded
        fill_metrics(m, self.slots, self.decoder, self.bus, foreign_ts, self.recorder)
        log_event("controller", "stopped", wall_s=m.wall_s, commands_sent=m.commands_sent,
                  deadline_misses=m.deadline_misses,
                  corners={k: {"final_state": v["final_state"], "deadline_misses": v["deadline_misses"]}
                           for k, v in m.corners.items()})


__all__ = ["ControlLoop", "LoopMetrics"]
