"""Replay the raw CAN frames of an MCAP log onto a bus, like can-utils' ``canplayer``.

Frames are sent in log-time order. With ``speed > 0`` frame ``i`` is due at
``t_wall_0 + (t_log_i - t_log_0) / speed``; the player sleeps until shortly before that and then
spins, and measures the timing error ``e_i = t_sent_i - t_due_i`` of every frame. ``speed=0`` sends
as fast as the bus accepts. IDs can be remapped (``id_map``), frames can be routed to other buses
by their recorded channel (``channel_map``), and filtered by ID and by a time window relative to
the first frame of the log (``start_s``/``end_s``). A damaged log (no footer) replays as far as it
survived; the report says so.

The log is read ahead: a reader thread decodes the MCAP (chunk decompression, protobuf) and queues
prepared frames (filtered, remapped, routed) up to 64 batches of 256 frames ahead; the queue is
filled before the clock starts, and the thread switch interval is 0.1 ms while replaying, so the
sending loop only waits and sends (``benchmarks/replay.py`` measures it against python-can's
``MessageSync`` and can-utils' ``canplayer``).
"""

from __future__ import annotations

import math
import os
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from bridge.errors import BridgeInitializationError, BridgeOperationError

if TYPE_CHECKING:
    import can

    from bridge.bus import BusEvent
    from bridge.mcap_log import LogReader

    SendFn = Callable[[can.BusABC, can.Message], BusEvent | None]

__all__ = ["ReplayError", "ReplayLogError", "ReplayReport", "replay_onto_bus"]

_SPIN_S = 0.0002  # sleep until this long before a frame is due, then spin (CPU vs jitter)
_STOP_POLL_S = 0.1  # longest sleep between checks of the stop event while waiting for a frame's time
_TX_RETRIES = 20  # retries of a frame the bus refused with a full transmit queue
_TX_RETRY_SLEEP_S = 0.0005
_SWITCH_INTERVAL_S = 0.0001  # the interpreter's thread switch interval while replaying (see _switch_interval)


class ReplayError(BridgeInitializationError):
    """The replay could not start: bad argument, unreadable log, bus that will not open."""


class ReplayLogError(ReplayError):
    """The log cannot be read (not an MCAP file, unreadable): a runtime failure, not a usage error."""


@dataclass(frozen=True)
class ReplayReport:
    """What a replay did. Timing errors are ``t_sent - t_due`` in microseconds (None at speed 0)."""

    log_path: str
    frames_sent: int
    frames_failed: int
    frames_filtered: int
    ids_remapped: int
    speed: float
    log_span_s: float
    wall_s: float
    timing_error_median_us: float | None
    timing_error_p99_us: float | None
    timing_error_max_us: float | None
    in_order: bool  # frames left in non-decreasing log-time order
    log_complete: bool  # False: the log had no footer and was read as far as it survived
    bus_events: dict[str, int] = field(default_factory=dict)
    frames_by_bus: dict[str, int] = field(default_factory=dict)
    lost_bytes: int = 0  # damaged log: bytes that could not be read (truncated tail, bad chunks)
    damaged_chunks: int = 0
    stopped: bool = False  # ended early by the ``stop`` event (SIGTERM/SIGINT)

    def summary(self) -> str:
        rate = self.frames_sent / self.wall_s if self.wall_s > 0 else 0.0
        lines = [
            f"replayed {self.frames_sent} frames from {self.log_path} in {self.wall_s:.3f} s "
            f"({rate:.0f} frames/s; log span {self.log_span_s:.3f} s, speed {self.speed:g})",
            f"filtered {self.frames_filtered}, remapped {self.ids_remapped}, failed {self.frames_failed}"
            + (f" ({self.bus_events})" if self.bus_events else ""),
        ]
        if self.timing_error_median_us is not None:
            lines.append(
                f"timing error vs log: median {self.timing_error_median_us:.1f} us, "
                f"p99 {self.timing_error_p99_us:.1f} us, max {self.timing_error_max_us:.1f} us"
            )
        if self.stopped:
            lines.append("stopped early (signal): the frames after the last one sent were not replayed")
        if not self.log_complete:
            lines.append(
                "the log is damaged or has no footer (still being written): replayed what survived; "
                f"{self.lost_bytes} bytes unreadable ({self.damaged_chunks} damaged chunk(s)); "
                "`mrhil record --recover LOG` says more"
            )
        return "\n".join(lines)


def _wait_until(t_due: float, stop: threading.Event | None = None) -> None:
    """Sleep, then spin, until ``perf_counter() >= t_due`` (s); returns early once ``stop`` is set."""
    while True:
        remaining = t_due - time.perf_counter()
        if remaining <= 0:
            return
        if remaining > _SPIN_S:
            if stop is None:
                time.sleep(remaining - _SPIN_S)
            elif stop.wait(min(remaining - _SPIN_S, _STOP_POLL_S)):
                return


def _send(bus: can.BusABC, msg: can.Message, send: SendFn) -> BusEvent | None:
    """Send with retries while the transmit queue is full; returns None or the last BusEvent."""
    from bridge.bus import BusEventKind

    event = send(bus, msg)
    tries = 0
    while event is not None and event.kind is BusEventKind.TX_QUEUE_FULL and tries < _TX_RETRIES:
        time.sleep(_TX_RETRY_SLEEP_S)
        event = send(bus, msg)
        tries += 1
    return event


def replay_onto_bus(
    log_path: str | os.PathLike[str],
    bus_spec: str,
    speed: float = 1.0,
    id_map: Mapping[int, int] | None = None,
    channel_map: Mapping[str, str] | None = None,
    id_filter: Iterable[int] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    *,
    directions: Iterable[str] = ("rx", "tx"),
    bus: can.BusABC | None = None,
    stop: threading.Event | None = None,
) -> ReplayReport:
    """Send the raw frames of ``log_path`` onto ``bus_spec`` (see :func:`bridge.bus.open_bus`).

    ``speed``: 1.0 real time, 2.0 twice as fast, 0 as fast as possible. ``id_map``: ``{log id:
    sent id}``. ``channel_map``: ``{recorded channel: bus spec}`` routes frames recorded on that
    channel to another bus (the rest go to ``bus_spec``). ``id_filter``: only these (log) ids.
    ``start_s``/``end_s``: window in seconds after the first frame of the log (end exclusive).
    ``directions``: which recorded directions to send. ``bus``: an already open bus to use instead
    of opening ``bus_spec`` (it is not shut down). ``stop``: once set (SIGTERM/SIGINT,
    ``bridge.signals``) no further frame is sent and the report says so (``stopped``).

    Raises
    ------
    ReplayError
        A bad argument, an unreadable log (:class:`ReplayLogError`), or a bus that will not open (the
        message names it).
    BridgeOperationError
        The bus failed in a way that is not a typed bus event.
    """
    from bridge.bus import open_bus, send
    from bridge.mcap_log import LogError, LogReader

    path = os.fspath(log_path)
    if not (speed >= 0 and np.isfinite(speed)):
        raise ReplayError(f"speed must be a finite number >= 0, got {speed!r}")
    if start_s is not None and end_s is not None and end_s <= start_s:
        raise ReplayError(f"end_s ({end_s!r}) must be greater than start_s ({start_s!r})")
    dirs = tuple(directions)
    bad = [d for d in dirs if d not in ("rx", "tx")]
    if bad:
        raise ReplayError(f"directions must be 'rx' and/or 'tx', got {bad!r}")
    wanted = None if id_filter is None else frozenset(int(i) for i in id_filter)
    remap = dict(id_map or {})
    routes = dict(channel_map or {})

    try:
        reader = LogReader(path)
    except LogError as err:
        raise ReplayLogError(str(err)) from err

    buses: dict[str, can.BusABC] = {}
    owned: list[can.BusABC] = []
    try:
        try:
            buses[bus_spec] = bus if bus is not None else open_bus(bus_spec)
            if bus is None:
                owned.append(buses[bus_spec])
            for spec in set(routes.values()) - {bus_spec}:
                buses[spec] = open_bus(spec)
                owned.append(buses[spec])
        except BridgeInitializationError as err:
            raise ReplayError(f"cannot open bus for replay: {err}") from err

        plan = _Plan(bus_spec, remap, routes, wanted, start_s, end_s)
        with reader:
            return _play(reader, path, buses, speed, plan, dirs, send, stop)
    finally:
        for b in owned:
            try:
                b.shutdown()
            except Exception:
                pass


@dataclass
class _Plan:
    """What to send: the window, id filter, id remap and routes; counts what it filtered and remapped.

    Used by the reader thread only (its counters are read after the thread has ended).
    """

    default_spec: str
    remap: dict[int, int]
    routes: dict[str, str]
    wanted: frozenset[int] | None
    start_s: float | None
    end_s: float | None
    filtered: int = 0
    remapped: int = 0
    in_order: bool = True
    t_log0: float | None = None
    t_prev_log: float = -math.inf

    def prepare(self, msg: can.Message) -> tuple[float, str, can.Message] | None:
        """``(t_log, bus spec, frame to send)``, or None for a frame left out."""
        t_log = msg.timestamp
        if self.t_log0 is None:
            self.t_log0 = t_log
        rel = t_log - self.t_log0
        if ((self.start_s is not None and rel < self.start_s)
                or (self.wanted is not None and msg.arbitration_id not in self.wanted)
                or (self.end_s is not None and rel >= self.end_s)):
            self.filtered += 1
            return None
        if t_log < self.t_prev_log:
            self.in_order = False
        self.t_prev_log = t_log
        new_id = self.remap.get(msg.arbitration_id)
        if new_id is not None:
            msg.arbitration_id = new_id
            if new_id > 0x7FF:
                msg.is_extended_id = True
            self.remapped += 1
        spec = self.routes.get(str(msg.channel), self.default_spec) if msg.channel is not None \
            else self.default_spec
        msg.channel = None
        return t_log, spec, msg


_END = None  # the reader thread's last queue item


class _ReadAhead:
    """The log's frames decoded ahead of the sender, by a reader thread.

    The thread reads the MCAP (decompression, protobuf decoding), applies the :class:`_Plan` and
    queues batches of ``batch`` prepared frames, at most ``depth`` batches ahead (it blocks when the
    queue is full), so the sending loop only takes ready frames: MCAP decoding never delays a send.
    :meth:`prefill` waits until the queue is full (or the log is read) before the clock starts.
    An error of the reader is raised again in the sender when it reaches that point.
    """

    def __init__(self, reader: LogReader, dirs: tuple[str, ...], plan: _Plan, batch: int = 256,
                 depth: int = 64) -> None:
        self.plan = plan
        self.batch = batch
        self.q: queue.Queue[list[tuple[float, str, can.Message]] | None] = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(reader, dirs), name="replay-reader",
                                        daemon=True)
        self._thread.start()

    def _put(self, item: list[tuple[float, str, can.Message]] | None) -> bool:
        while not self._stop.is_set():
            try:
                self.q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, reader: LogReader, dirs: tuple[str, ...]) -> None:
        batch: list[tuple[float, str, can.Message]] = []
        try:
            for _direction, msg in reader.frames(directions=dirs):
                item = self.plan.prepare(msg)
                if item is None:
                    continue
                batch.append(item)
                if len(batch) >= self.batch:
                    if not self._put(batch):
                        return
                    batch = []
            if batch:
                self._put(batch)
        except BaseException as err:  # handed to the sender, raised there
            self.error = err
        finally:
            self._done.set()
            self._put(_END)

    def prefill(self, timeout_s: float = 30.0) -> None:
        """Wait until the queue is full or the whole log is read (at most ``timeout_s``)."""
        tick = threading.Event()  # never set: a real-time wait (``time`` may be a test's simulated clock)
        waited = 0.0
        while not self._done.is_set() and not self.q.full() and waited < timeout_s:
            tick.wait(0.005)
            waited += 0.005

    def __iter__(self) -> Iterator[tuple[float, str, can.Message]]:
        while True:
            batch = self.q.get()
            if batch is _END:
                if self.error is not None:
                    raise self.error
                return
            yield from batch

    def close(self) -> None:
        """Stop the reader thread (it may be blocked on a full queue) and wait for it."""
        self._stop.set()
        while True:
            try:
                self.q.get_nowait()
            except queue.Empty:
                break
        self._thread.join(timeout=5.0)


@contextmanager
def _switch_interval(interval_s: float) -> Iterator[None]:
    """``sys.setswitchinterval(interval_s)`` for the block: the reader thread then hands the GIL back
    to a sender that woke up within ``interval_s`` (CPython's default 5 ms would delay a frame by as
    much). Restored afterwards."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(min(old, interval_s))
    try:
        yield
    finally:
        sys.setswitchinterval(old)


def _play(
    reader: LogReader,
    path: str,
    buses: dict[str, can.BusABC],
    speed: float,
    plan: _Plan,
    dirs: tuple[str, ...],
    send: SendFn,
    stop: threading.Event | None = None,
) -> ReplayReport:
    """Send the frames the reader thread prepares at their recorded offsets (see the module docstring)."""
    errors: list[float] = []
    events: Counter[str] = Counter()
    by_bus: Counter[str] = Counter()
    sent = failed = 0
    t_first_sent_log: float | None = None
    t_last_sent_log = 0.0
    wall0 = 0.0
    ahead = _ReadAhead(reader, dirs, plan)
    try:
        ahead.prefill()
        with _switch_interval(_SWITCH_INTERVAL_S):
            wall_start = time.perf_counter()
            for t_log, spec, msg in ahead:
                if stop is not None and stop.is_set():
                    break
                if t_first_sent_log is None:
                    t_first_sent_log = t_log
                    wall0 = time.perf_counter()
                t_due = wall0 + (t_log - t_first_sent_log) / speed if speed > 0 else 0.0
                if speed > 0:
                    _wait_until(t_due, stop)
                    if stop is not None and stop.is_set():
                        break
                try:
                    event = _send(buses[spec], msg, send)
                except Exception as err:
                    raise BridgeOperationError(
                        f"replay onto {spec!r} failed at frame {sent + failed}: {err}"
                    ) from err
                if speed > 0:
                    errors.append(time.perf_counter() - t_due)
                if event is None:
                    sent += 1
                    by_bus[spec] += 1
                else:
                    failed += 1
                    events[event.kind.value] += 1
                t_last_sent_log = t_log
            wall = time.perf_counter() - wall_start
    finally:
        ahead.close()
    stats = getattr(reader, "scan_stats", None)
    err_us = np.abs(np.asarray(errors)) * 1e6
    have = err_us.size > 0
    return ReplayReport(
        log_path=path,
        frames_sent=sent,
        frames_failed=failed,
        frames_filtered=plan.filtered,
        ids_remapped=plan.remapped,
        speed=speed,
        log_span_s=0.0 if t_first_sent_log is None else t_last_sent_log - t_first_sent_log,
        wall_s=wall,
        timing_error_median_us=float(np.median(err_us)) if have else None,
        timing_error_p99_us=float(np.percentile(err_us, 99)) if have else None,
        timing_error_max_us=float(err_us.max()) if have else None,
        in_order=plan.in_order,
        log_complete=bool(reader.complete),
        bus_events=dict(events),
        frames_by_bus=dict(by_bus),
        lost_bytes=0 if stats is None else stats.truncated_tail_bytes + stats.skipped_bytes,
        damaged_chunks=0 if stats is None else stats.damaged_chunks,
        stopped=stop is not None and stop.is_set(),
    )
