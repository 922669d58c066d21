"""A bus tap: every frame on a bus, raw and decoded, into a :class:`~bridge.mcap_log.RecordSink`.

The tap listens on its own bus handle (``bridge.bus.open_bus(spec, kinds=None)``) from its own
thread and records the decoded SENSOR, DAMPER_CMD and CTRL_STATUS signals of each frame it sees,
stamped ``round(msg.timestamp * 1e9)`` ns (wall), then the raw frame as ``rx`` (its point of view):
in that order the recorder gives the raw frame the simulated time of the sample it carries
(``bridge.mcap_log.timebase``). Frames the decoder rejects are counted by reason in
:attr:`BusTap.rejected`, never raised; their raw frame is still recorded.

:func:`enlarge_rx_buffer` raises a SocketCAN socket's receive buffer so that a reader starved of
CPU does not lose frames silently; the tap applies it to its own bus, and any reader may.

Link loss (interface down, adapter gone) never ends the tap's thread: a failed receive is recorded
as one event per outage and the tap keeps receiving; the first frame after it records the recovery
(``bridge.linkwatch.LinkMonitor``). Error frames (bus-off, restarted, ...) are recorded as events too.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import TYPE_CHECKING

import can

from bridge.bus import classify_error_frame
from bridge.codec import DamperCommandFrame, Decoder, Reject, SensorFrame, StatusFrame
from bridge.linkwatch import LinkMonitor

if TYPE_CHECKING:
    from bridge.contract import Contract
    from bridge.mcap_log.sink import RecordSink

__all__ = ["RX_BUFFER_BYTES", "BusTap", "enlarge_rx_buffer"]

RX_BUFFER_BYTES = 8 << 20  # bytes (8 MiB) asked of the kernel for a reader's socket


def enlarge_rx_buffer(bus: can.BusABC, size: int = RX_BUFFER_BYTES) -> int | None:
    """Raise a SocketCAN socket's receive buffer to ``size`` bytes (SO_RCVBUFFORCE, else SO_RCVBUF).

    SO_RCVBUF is capped by the kernel at ``net.core.rmem_max``; SO_RCVBUFFORCE (root) is not. A
    reader starved of CPU (a loaded host, a 1-CPU VM) would otherwise lose frames silently when the
    kernel's default ~200 KiB buffer fills. Returns the resulting size in bytes (as the kernel
    reports it), None for buses without a socket (virtual, udp_multicast, ...). Never raises.
    """
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    force = getattr(socket, "SO_RCVBUFFORCE", 33)
    for opt in (force, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return None


class BusTap:
    """Records every frame on ``bus`` (raw + decoded) into ``recorder``, from its own thread.

    ``lazy=False``: the thread blocks on the bus (``recv`` timeout 0.05 s) and records each frame as
    it arrives. ``lazy=True``: the thread sleeps until :meth:`wake` (e.g. the controller's idle
    hint, given right after it sent a command) or at most ``poll_s`` seconds, then drains every frame
    queued on its bus and wakes the recorder's writer. Same frames, same timestamps
    (``msg.timestamp``), but the tap is not woken by - and does not compete for the GIL with the
    reader of - every sensor frame.

    Counters: :attr:`frames` (frames seen), :attr:`rejected` (decoder rejections by reason name),
    :attr:`rx_buffer_bytes` (the socket's receive buffer, None off SocketCAN).
    """

    def __init__(self, bus: can.BusABC, contract: Contract, recorder: RecordSink, *, lazy: bool = False,
                 poll_s: float = 0.02) -> None:
        self.lazy = lazy
        self.poll_s = poll_s
        self._wake = threading.Event()
        self.bus = bus
        self.rx_buffer_bytes = enlarge_rx_buffer(bus)
        self.contract = contract
        self.recorder = recorder
        self._decoder = Decoder(contract)
        self._resync = False
        self._stop = threading.Event()
        self.frames = 0
        self.rejected: dict[str, int] = {}
        self._link = LinkMonitor("tap")
        self._thread = threading.Thread(target=self._run, name="bus-tap", daemon=True)

    def start(self) -> None:
        """Start the tap's thread."""
        self._thread.start()

    def resync(self) -> None:
        """Forget alive-counter history (a new sender instance starts its counters afresh)."""
        self._resync = True

    def wake(self) -> None:
        """The reader is idle (it just sent its command): record what is queued now (lazy mode)."""
        self._wake.set()

    def _run(self) -> None:
        if not self.lazy:
            while not self._stop.is_set():
                msg = self._recv(0.05)
                if msg is not None:
                    self._record(msg)
            return
        wake = self._wake
        rec_wake = self.recorder.wake
        recv = self._recv
        while True:
            stopping = self._stop.is_set()  # one last drain after stop()
            wake.wait(0.0 if stopping else self.poll_s)
            wake.clear()
            n = 0
            while True:
                msg = recv(0.0)
                if msg is None:
                    break
                self._record(msg)
                n += 1
            if n:
                rec_wake()
            if stopping:
                return

    def _recv(self, timeout: float) -> can.Message | None:
        """``bus.recv`` that rides through link loss: a failure is recorded once per outage and
        gives None after a short sleep; the first frame after it records the recovery."""
        try:
            msg = self.bus.recv(timeout=timeout)
        except (can.CanError, OSError, ValueError) as err:  # ValueError: a closed SocketCAN bus
            if not self._stop.is_set():
                text = self._link.failed(f"{type(err).__name__}: {err}")
                if text is not None:
                    self.recorder.event(time.time_ns(), "error", "tap", text)
                time.sleep(0.01)
            return None
        if msg is not None and self._link.down:
            text = self._link.ok()
            if text is not None:
                self.recorder.event(time.time_ns(), "info", "tap", text)
        return msg

    def _record(self, msg: can.Message) -> None:
        rec = self.recorder
        if msg.is_error_frame and (event := classify_error_frame(msg)) is not None:
            if (text := self._link.note(event)) is not None:
                rec.event(event.timestamp_ns, int(event.severity), "tap", text)
        if self._resync:
            self._decoder.reset()
            self._resync = False
        self.frames += 1
        reject, frame = self._decoder.decode(msg)
        t_ns = round(msg.timestamp * 1e9)
        if reject is not Reject.OK:
            self.rejected[reject.name] = self.rejected.get(reject.name, 0) + 1
        elif isinstance(frame, SensorFrame):
            rec.sensor(t_ns, frame)
        elif isinstance(frame, DamperCommandFrame):
            rec.command(t_ns, frame)
        elif isinstance(frame, StatusFrame):
            rec.status(t_ns, frame)
        rec.frame(msg, direction="rx")  # after its signals: it takes their simulated time

    def drain(self, quiet_s: float = 0.05, max_s: float = 2.0) -> None:
        """Wait until no frame has arrived for ``quiet_s`` seconds (at most ``max_s`` seconds)."""
        t_end = time.monotonic() + max_s
        last = -1
        while time.monotonic() < t_end:
            if self.frames == last:
                return
            last = self.frames
            time.sleep(quiet_s)

    def stop(self) -> None:
        """Stop the thread (lazy mode drains what is still queued first); waits at most 5 s."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)
