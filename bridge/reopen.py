"""A SocketCAN bus that rides through its interface disappearing (a USB CAN adapter unplugged).

When a network interface is unregistered (the adapter unplugged, ``ip link delete vcan0``) the kernel
unbinds every CAN_RAW socket bound to it: the next receive (or send) fails with ENODEV (errno 19),
later sends with ENXIO, and that socket never sees the interface again, even when one of the same name
comes back. :func:`bridge.bus.open_bus` therefore hands out a :class:`ReopeningSocketcanBus` for
``socketcan:NAME``: a python-can bus around the real one that

* passes every receive and send straight through while the interface is there (one Python call more);
* on ENODEV/ENXIO (:data:`GONE_ERRNOS`) closes the dead socket, re-raises that error once (so the node
  sees the failure: :func:`bridge.bus.recv`/:func:`bridge.bus.send` make it a ``BusEventKind.
  INTERFACE_GONE`` event, FATAL with fault BUS_ERROR, recorded once per outage by
  ``bridge.linkwatch.LinkMonitor``; ``bus.recv`` callers such as the tap and ``mrhil record`` see the
  ``CanOperationError``) and logs it (``bridge.logfmt``, event ``interface_gone``);
* while the interface is gone: a receive waits its timeout and returns None (nothing can arrive, and a
  node must not spin), a send fails with ENODEV (the frame did not go out: the node fails safe as with
  the link down); both look for the interface by name (``if_nametoindex``) at most every ``poll_s``
  seconds (0.1 s) and, once it is back, open a new socket with the same options, the current receive
  filters (SecOC's added ids too) and the receive buffer size the old one had, then go on as before
  (logged ``interface_back``). An interface that is back but down is the link-down case: the new
  socket's sends fail with ENETDOWN until it is up.

The node notices the recovery as it does after a link-down: the first send that works, or the first
frame received after the loss (``LinkMonitor.ok``); the controller goes back to ACTIVE through its
normal re-synchronisation (``controller.core``: ``resync_frames``, ``recover_after``).
"""

from __future__ import annotations

import errno
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import can

from bridge.logfmt import log_event

__all__ = ["DEFAULT_POLL_S", "GONE_ERRNOS", "ReopeningSocketcanBus", "error_errno", "interface_exists"]

GONE_ERRNOS = frozenset({errno.ENODEV, errno.ENXIO})
"""The errnos of a socket whose interface was unregistered: ENODEV (the socket's pending error: the
first receive or send after it) and ENXIO (a send on the unbound socket: no device of index 0)."""

DEFAULT_POLL_S = 0.1
"""How often (s) a bus whose interface is gone looks for it again."""


def error_errno(err: BaseException) -> int | None:
    """The OS error number of a python-can or OS error (``CanError.error_code``, ``OSError.errno``)."""
    if isinstance(err, OSError):
        return err.errno
    code = getattr(err, "error_code", None)
    return code if isinstance(code, int) else None


def interface_exists(name: str) -> bool:
    """True when a network interface called ``name`` exists now (``if_nametoindex``; no subprocess)."""
    try:
        socket.if_nametoindex(name)
    except OSError:
        return False
    return True


class ReopeningSocketcanBus(can.BusABC):
    """The bus of the module docstring around ``inner`` (an open SocketCAN bus on ``channel``).

    ``opener`` opens a new bus with the same options (``bridge.bus.open_bus`` passes its own
    recipe); ``exists``: how to tell that the interface is back (default :func:`interface_exists`);
    ``clock``: monotonic seconds. Counters: :attr:`losses` (outages), :attr:`reopens`,
    :attr:`polls` (looks for the interface while gone); :attr:`gone`: the interface is gone now.
    Thread-safe for one receiving and one sending thread.
    """

    def __init__(self, inner: can.BusABC, opener: Callable[[], can.BusABC], channel: str, *,
                 poll_s: float = DEFAULT_POLL_S, exists: Callable[[str], bool] = interface_exists,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not poll_s > 0:
            raise ValueError(f"poll_s must be > 0 s, got {poll_s!r}")
        self._inner: can.BusABC | None = inner
        self._opener = opener
        self._exists = exists
        self._clock = clock
        self._lock = threading.Lock()
        self._shut = threading.Event()
        self.poll_s = poll_s
        self.channel = channel
        self.channel_info = str(getattr(inner, "channel_info", f"socketcan channel '{channel}'"))
        self._can_protocol = inner.protocol
        self.losses = 0
        self.reopens = 0
        self.polls = 0
        self.last_error = ""
        self._gone_since = 0.0
        self._next_poll = 0.0
        self._rcvbuf: int | None = None
        self._reopen_failed = False
        super().__init__(channel=channel, can_filters=inner.filters)

    # ---- what a node calls --------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Receive one frame (python-can's ``recv``). Raises the ENODEV/ENXIO error once when the
        interface goes away; while it is gone, waits up to ``timeout`` s (None: until it is back) for
        it to return and returns None if it did not."""
        inner = self._inner
        if inner is None:
            inner, timeout = self._await_interface(timeout)
            if inner is None:
                return None
        try:
            return inner.recv(timeout)
        except (can.CanError, OSError) as err:
            if error_errno(err) in GONE_ERRNOS:
                self._lose(inner, err)
            raise

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` (python-can's ``send``). Raises ``CanOperationError`` with ENODEV while the
        interface is gone (after a look for it, at most every ``poll_s``)."""
        inner = self._inner
        if inner is None:
            inner = self._try_reopen(self._clock())
            if inner is None:
                if self._shut.is_set():
                    raise can.CanOperationError("Failed to transmit: the bus is shut down", errno.EBADF)
                raise can.CanOperationError(
                    f"Failed to transmit: interface {self.channel!r} is gone (No such device); "
                    "reopening when it is back", errno.ENODEV)
        try:
            inner.send(msg, timeout)
        except (can.CanError, OSError) as err:
            if error_errno(err) in GONE_ERRNOS:
                self._lose(inner, err)
            raise

    @property
    def gone(self) -> bool:
        """True while the interface is gone (the socket closed, not yet reopened)."""
        return self._inner is None and not self._shut.is_set()

    @property
    def socket(self) -> socket.socket | None:
        """The current SocketCAN socket (None while the interface is gone)."""
        sock = getattr(self._inner, "socket", None)
        return sock if isinstance(sock, socket.socket) else None

    @property
    def _is_filtered(self) -> bool:
        """python-can's SocketCAN flag, of the current socket: its receive filters are in the kernel."""
        return bool(getattr(self._inner, "_is_filtered", False))

    def fileno(self) -> int:
        inner = self._inner
        return inner.fileno() if inner is not None else -1

    def flush_tx_buffer(self) -> None:
        inner = self._inner
        if inner is not None:
            inner.flush_tx_buffer()

    def _apply_filters(self, filters: Any) -> None:
        """``set_filters`` (python-can's bookkeeping keeps them in ``filters``): on the current socket;
        a reopened one gets them too."""
        inner = self._inner
        if inner is not None:
            inner.set_filters(filters)

    def shutdown(self) -> None:
        """Close the socket (and stop looking for the interface); safe to call twice."""
        if self._is_shutdown:
            return
        self._shut.set()
        with self._lock:
            inner, self._inner = self._inner, None
        if inner is not None:
            inner.shutdown()
        super().shutdown()

    # ---- the cold paths: losing and reopening -------------------------------------------------
    def _lose(self, inner: can.BusABC, err: BaseException) -> None:
        """The interface of ``inner`` is gone: close its dead socket and start looking for it."""
        with self._lock:
            if self._inner is not inner:
                return  # the other thread saw it first
            self._inner = None
            self.losses += 1
            self._gone_since = self._next_poll = self._clock()
            self._reopen_failed = False
            self.last_error = f"{type(err).__name__}: {err}"
            sock = getattr(inner, "socket", None)
            if isinstance(sock, socket.socket):
                try:
                    self._rcvbuf = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
                except OSError:
                    pass
        try:
            inner.shutdown()
        except Exception:  # a dead socket may fail to close: it is dropped anyway
            pass
        log_event("bus", "interface_gone", "warning", channel=self.channel, error=self.last_error,
                  text=f"interface {self.channel!r} gone ({self.last_error}): socket closed, looking for "
                       f"it every {self.poll_s:g} s")

    def _await_interface(self, timeout: float | None) -> tuple[can.BusABC | None, float | None]:
        """While gone: wait up to ``timeout`` s for the interface, looking every ``poll_s``; returns
        (the reopened bus or None, the time left of ``timeout``)."""
        t_end = None if timeout is None else self._clock() + max(timeout, 0.0)
        while True:
            if self._shut.is_set():
                raise can.CanOperationError("Failed to receive: the bus is shut down", errno.EBADF)
            now = self._clock()
            inner = self._try_reopen(now)
            left = None if t_end is None else t_end - now
            if inner is not None:
                return inner, None if left is None else max(left, 0.0)
            if left is not None and left <= 0.0:
                return None, 0.0
            wait = max(self._next_poll - now, 0.001)
            self._shut.wait(wait if left is None else min(wait, left))

    def _try_reopen(self, now: float) -> can.BusABC | None:
        """Look for the interface (at most every ``poll_s``) and reopen the socket when it is back."""
        if now < self._next_poll or self._shut.is_set():
            return self._inner
        with self._lock:
            if self._inner is not None or self._shut.is_set():
                return self._inner
            self._next_poll = now + self.poll_s
            self.polls += 1
            if not self._exists(self.channel):
                return None
            try:
                new = self._opener()
                new.set_filters(self.filters)
            except Exception as err:  # back, but not usable yet (a race with its set-up): next poll
                if not self._reopen_failed:
                    self._reopen_failed = True
                    log_event("bus", "reopen_failed", "warning", channel=self.channel,
                              error=f"{type(err).__name__}: {err}")
                return None
            self._keep_rx_buffer(new)
            self._inner = new
            self.reopens += 1
            gone_s = now - self._gone_since
        log_event("bus", "interface_back", "info", channel=self.channel, gone_s=round(gone_s, 3),
                  text=f"interface {self.channel!r} back after {gone_s:.3f} s: socket reopened")
        return new

    def _keep_rx_buffer(self, new: can.BusABC) -> None:
        """Give the new socket the receive buffer the old one had (``bridge.tap.enlarge_rx_buffer``
        may have raised it; the kernel reports twice the size asked for)."""
        sock = getattr(new, "socket", None)
        if self._rcvbuf is None or not isinstance(sock, socket.socket):
            return
        try:
            if int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)) >= self._rcvbuf:
                return
        except OSError:
            return
        for opt in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, self._rcvbuf // 2)
                return
            except OSError:
                continue
