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
last, which is feedback delayed without bound.

Nothing on that path logs or does I/O other than the bus; recording (``bridge.mcap_log.Recorder``,
non-blocking, bounded queue) happens after the command has gone out, followed by the recorder's
``wake()`` hint (where it has one) so that its writer thread does its work while this loop is idle.
A CTRL_STATUS heartbeat goes out every ``status_period_s`` with the state, fault bits (plus
LOOP_OVERRUN when a deadline was missed since the last heartbeat) and the deadline-miss count.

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
from typing import Any

import numpy as np

from controller.config import ControllerConfig
from controller.core import CAUSE_SENSOR, Controller, ControlOutput
from controller.core import warm_up as _warm_up_core
from controller.rt import RtGuard
from controller.safety import Fault, State

SUPERSEDED_PREFIX = "superseded: behind, a newer sensor frame was queued; no command for counter "
"""Event text (source ``controller``) for an output that was not commanded; ``controller.replay`` reads it."""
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
    rt_applied: list[str] = field(default_factory=list)
    rt_warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


_RECOVERED = ("RESTARTED", "ERROR_ACTIVE")
_FAILED_RECV = ("RECEIVE_FAILED", "INTERFACE_DOWN")


def _event_bits(event: Any) -> tuple[int, str]:
    """Fault bits and a name for a ``bridge.bus.BusEvent``: BUS_OFF -> BUS_OFF; RESTARTED and
    ERROR_ACTIVE (the controller recovered) -> 0; anything else (queue full, error frames) -> BUS_ERROR."""
    kind = getattr(event, "kind", event)
    name = getattr(kind, "name", None) or str(kind)
    upper = name.upper()
    if "BUS_OFF" in upper:
        return int(Fault.BUS_OFF), name
    if upper in _RECOVERED:
        return 0, name
    return int(Fault.BUS_ERROR), name


class ControlLoop:
    """The live loop of the module docstring for one corner.

    config: ControllerConfig; contract: bridge.contract.Contract; bus: an open python-can bus
    (``bridge.bus.open_bus(spec, contract=contract, kinds=("SENSOR",))``), not closed by the loop.
    recorder: optional ``bridge.mcap_log.Recorder``; record_frames: also record raw rx/tx frames
    (turn off when another listener records the bus already); controller: an existing Controller
    (default: a new one from config and contract).

    ``run()`` may be called from any thread (once); ``stop()`` ends it from another thread.
    """

    def __init__(self, config: ControllerConfig, contract: Any, bus: Any, *, recorder: Any = None,
                 record_frames: bool = True, controller: Controller | None = None) -> None:
        from bridge.codec import Decoder, Encoder

        self.config = config
        self.contract = contract
        self.bus = bus
        self.recorder = recorder
        self.record_frames = record_frames
        self.controller = controller if controller is not None else Controller(config, contract)
        self.decoder = Decoder(contract)
        self.encoder = Encoder(contract, corner=config.corner)
        self._stop = threading.Event()
        self._latency = np.zeros(config.latency_capacity, dtype=np.int64)
        self.metrics = LoopMetrics()
        self._warm = False

    def stop(self) -> None:
        """Ask a running loop to return (thread-safe)."""
        self._stop.set()

    def warm_up(self) -> None:
        """Compile the numba kernels and exercise encode/decode once, before going live."""
        if self._warm:
            return
        _warm_up_core(self.contract, self.config)
        from bridge.codec import Decoder, Encoder
        enc = Encoder(self.contract, corner=self.config.corner)
        Decoder(self.contract).decode(enc.sensor(0, 0.0, None))
        enc.damper_command(0, 0.0, 0.0, self.controller.out.mode)
        self._warm = True

    def run(self, stop_event: threading.Event | None = None, duration_s: float | None = None) -> LoopMetrics:
        """Run until ``stop_event`` is set, ``stop()`` is called or ``duration_s`` elapses.

        Returns the LoopMetrics. Bus errors and full TX queues are counted, never raised.
        """
        from bridge.bus import recv as bus_recv
        from bridge.bus import send

        self.warm_up()
        cfg = self.config
        ctl = self.controller
        stop = stop_event if stop_event is not None else self._stop
        own_stop = self._stop
        bus = self.bus
        decode = self.decoder.decode
        encode_cmd = self.encoder.damper_command
        rec = self.recorder
        rec_frames = rec is not None and self.record_frames
        # the recorder's "caller is idle" hint (bridge.mcap_log.Recorder.wake), given after each command
        rec_wake = getattr(rec, "wake", None) if rec is not None else None
        transmit = not cfg.listen_only
        answer_newest = cfg.answer_newest
        pending_msg: Any = None
        pending_event: Any = None
        superseded = 0
        stale_t_ns = stale_echo = 0
        sensor_id = ctl.sensor_id
        period_s = cfg.period_s
        period_ns = cfg.period_ns
        timeout_s = cfg.timeout_periods * period_s
        status_period_s = cfg.status_period_s
        lat = self._latency
        cap = lat.shape[0]
        m = self.metrics
        n_lat = 0
        lat_max = 0
        lat_sum = 0
        misses = 0
        misses_at_status = 0
        frames = 0
        sensors = 0
        commands = 0
        sent = 0
        tx_fail = 0
        timeouts = 0
        status_sent = 0
        foreign_ts = 0
        bus_events: dict[str, int] = {}
        last_state = ctl.state
        guard = RtGuard(cfg.rt).apply()
        m.rt_applied = list(guard.applied)
        m.rt_warnings = list(guard.warnings)
        clock = time.time
        t_start = clock()
        live_ns = int(t_start * 1e9)
        early = 0
        ctl.start(live_ns)
        t_end = math.inf if duration_s is None else t_start + duration_s
        deadline = math.inf
        next_status = t_start + status_period_s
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
                    # an error frame or a failed receive: flag it, never raise; do not spin on a dead bus
                    bits, name = _event_bits(bus_event)
                    bus_events[name] = bus_events.get(name, 0) + 1
                    if bits:
                        ctl.on_bus_event(bits, int(clock() * 1e9))
                    else:
                        ctl.on_tx_ok()
                    if name in _FAILED_RECV:
                        time.sleep(min(max(wait, 0.0), 0.01))
                elif msg is None:
                    pass
                elif msg.arbitration_id == sensor_id:
                    frames += 1
                    ts = msg.timestamp
                    t_wall = clock()
                    if not t_wall - _TS_SANE_S < ts <= t_wall + _TS_SANE_S:
                        ts = t_wall  # a driver clock that is not the wall clock: use the receive time
                        foreign_ts += 1
                    t_rx_ns = int(ts * 1e9)
                    reject, frame = decode(msg)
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
                else:
                    frames += 1  # another corner's or kind's frame: it must not hold off the timeout
                if out is None and not newer_queued and deadline <= clock():
                    timeouts += 1
                    deadline += period_s
                    out = ctl.on_timeout(int(clock() * 1e9))
                cmd = None
                event = None
                latency_ns = -1
                if out is not None:
                    commands += 1
                    if transmit:
                        cmd = encode_cmd(out.counter_echo, out.current1_a, out.current2_a, out.mode)
                        event = send(bus, cmd)
                        t_tx = clock()
                        cmd.timestamp = t_tx
                        if event is None:
                            sent += 1
                            ctl.on_tx_ok()
                        else:
                            tx_fail += 1
                            bits, name = _event_bits(event)
                            ctl.on_bus_event(bits, int(t_tx * 1e9))
                            bus_events[name] = bus_events.get(name, 0) + 1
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
                        rec.event(stale_t_ns, "INFO", "controller", f"{SUPERSEDED_PREFIX}{stale_echo}")
                    if rec_frames and msg is not None:
                        rec.frame(msg, "rx")
                    if out is not None:
                        if rec_frames and cmd is not None and event is None:
                            rec.frame(cmd, "tx")
                        rec.controller_state(out.t_ns, latency_ns=latency_ns, **out.record_fields())
                        if out.state is not last_state:
                            rec.event(out.t_ns, "WARNING" if out.state is State.FAIL_SAFE else "INFO",
                                      "controller", f"state {last_state.name} -> {out.state.name}, "
                                      f"faults {Fault(out.faults & 0x1FF)!r}")
                if out is not None:
                    last_state = out.state
                    if rec_wake is not None:
                        rec_wake()  # the command is out: the recorder works now, not when a frame is due
                now = clock()
                if transmit and now >= next_status:
                    next_status += status_period_s
                    if next_status < now:
                        next_status = now + status_period_s
                    faults = ctl.faults
                    if misses > misses_at_status:
                        faults |= int(Fault.LOOP_OVERRUN)
                        misses_at_status = misses
                    smsg = self.encoder.status("CTRL_STATUS", int(ctl.state), faults, min(misses, 0xFFFFFF))
                    sevent = send(bus, smsg)
                    if sevent is None:
                        status_sent += 1
                        if rec_frames:
                            smsg.timestamp = clock()
                            rec.frame(smsg, "tx")
                    else:
                        bits, name = _event_bits(sevent)
                        ctl.on_bus_event(bits, int(now * 1e9))
                        bus_events[name] = bus_events.get(name, 0) + 1
        finally:
            guard.restore()
            t_stop = clock()
            ctl.finish(int(t_stop * 1e9))
            m.wall_s = t_stop - t_start
            m.frames_received = frames
            m.sensor_frames = sensors
            m.commands = commands
            m.commands_sent = sent
            m.tx_failures = tx_fail
            m.status_sent = status_sent
            m.timeouts = timeouts
            m.deadline_misses = misses
            m.latency_samples = n_lat
            m.latency_excluded = early
            m.superseded = superseded
            if n_lat:
                kept = lat[: min(n_lat, cap)]
                p50, p99 = np.percentile(kept, [50.0, 99.0])
                m.latency_p50_us = float(p50) / 1e3
                m.latency_p99_us = float(p99) / 1e3
                m.latency_max_us = lat_max / 1e3
                m.latency_mean_us = lat_sum / n_lat / 1e3
            m.latency_source = _latency_source(bus)
            if foreign_ts:
                m.latency_source += f" ({foreign_ts} frames off the wall clock: receive time used)"
            m.rejected = {k.name: int(v) for k, v in self.decoder.counts.items()
                          if getattr(k, "name", "") != "OK" and v}
            m.bad_events = ctl.safety.counts_by_reason()
            m.bus_events = bus_events
            m.time_in_state_s = ctl.safety.time_in_state_s()
            m.final_state = ctl.state.name
            m.faults = int(ctl.faults)
            m.transitions = ctl.safety.transitions
            if rec is not None:
                m.recorder_dropped = int(getattr(rec, "dropped", 0))
        return m

    def latencies_ns(self) -> np.ndarray:
        """The latency samples kept (the last ``latency_capacity``), in ns, in ring order."""
        n = min(self.metrics.latency_samples, self._latency.shape[0])
        return self._latency[:n].copy()


def _latency_source(bus: Any) -> str:
    kind = type(bus).__name__.lower()
    if "virtual" in kind:
        return "virtual bus: sender's time.time() at send -> time.time() after our send returned"
    if "socketcan" in kind:
        return "socketcan kernel rx timestamp -> time.time() after our send returned"
    return f"{type(bus).__name__} msg.timestamp -> time.time() after our send returned"


def run(config: ControllerConfig, contract: Any, bus: Any, *, stop_event: threading.Event | None = None,
        duration_s: float | None = None, recorder: Any = None, record_frames: bool = True) -> LoopMetrics:
    """Build a :class:`ControlLoop` and run it (see ``ControlLoop.run``)."""
    loop = ControlLoop(config, contract, bus, recorder=recorder, record_frames=record_frames)
    return loop.run(stop_event=stop_event, duration_s=duration_s)


__all__ = ["SUPERSEDED_PREFIX", "ControlLoop", "LoopMetrics", "run"]
