"""systemd service notification (the ``sd_notify`` protocol), for ``Type=notify`` units with a watchdog.

The protocol is one datagram per notification to the AF_UNIX socket named by ``$NOTIFY_SOCKET``
(a path, or ``@name`` for the abstract namespace), carrying newline-separated ``KEY=VALUE`` lines:
``READY=1`` (start-up done), ``WATCHDOG=1`` (still alive), ``STOPPING=1``, ``STATUS=text``.
systemd sets ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``) when the unit has ``WatchdogSec=``; a
service that does not ping within that interval is killed (SIGABRT) and, with
``Restart=on-failure``, restarted.

Who pings matters: the controller pings from its loop's heartbeat (``controller.loop.ControlLoop``),
never from a thread of its own, so a loop that hangs stops the pings and systemd restarts it.

:func:`notifier_from_env` is the one place that reads those variables; the command line
(``mrhil control``) calls it and hands the notifier to the loop, which only sees the
:class:`ServiceNotifier` protocol. Nothing here raises: a failed send is counted in
:attr:`SystemdNotifier.errors`.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Mapping
from typing import Protocol

__all__ = ["NullNotifier", "ServiceNotifier", "SystemdNotifier", "notifier_from_env"]


class ServiceNotifier(Protocol):
    """What a service's main loop tells its supervisor."""

    def ready(self, status: str = "") -> None:
        """Start-up is done and the service works (``READY=1``)."""

    def watchdog(self) -> None:
        """The main loop is alive (``WATCHDOG=1``); call it from the loop itself."""

    def stopping(self, status: str = "") -> None:
        """The service is shutting down (``STOPPING=1``)."""


class NullNotifier:
    """A :class:`ServiceNotifier` that tells no one (not under systemd, tests, ``mrhil hil``)."""

    def ready(self, status: str = "") -> None:
        return None

    def watchdog(self) -> None:
        return None

    def stopping(self, status: str = "") -> None:
        return None


class SystemdNotifier:
    """Sends notifications to ``socket_path`` (``@name``: abstract namespace).

    ``watchdog_usec``: the unit's watchdog interval (us); :meth:`watchdog` sends at most one
    ``WATCHDOG=1`` per quarter interval (so at least three land in every interval), and nothing when
    it is None (the unit has no ``WatchdogSec``). ``clock``: seconds, monotonic. Counters:
    :attr:`sent` (datagrams), :attr:`pings` (``WATCHDOG=1`` sent), :attr:`errors` (failed sends).
    """

    def __init__(self, socket_path: str, watchdog_usec: int | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not socket_path or not (socket_path.startswith("/") or socket_path.startswith("@")):
            raise ValueError(f"NOTIFY_SOCKET must be an absolute path or @abstract name, got {socket_path!r}")
        self.address = "\0" + socket_path[1:] if socket_path.startswith("@") else socket_path
        self.watchdog_usec = watchdog_usec
        self.min_ping_s = None if watchdog_usec is None else watchdog_usec / 4e6
        self._clock = clock
        self._next_ping = -float("inf")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.sent = 0
        self.pings = 0
        self.errors = 0

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines in one datagram; False (counted in :attr:`errors`) if it failed."""
        try:
            self._sock.sendto("\n".join(lines).encode("utf-8"), self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> None:
        self.notify("READY=1", *((f"STATUS={status}",) if status else ()))

    def watchdog(self) -> None:
        if self.min_ping_s is None:
            return
        now = self._clock()
        if now < self._next_ping:
            return
        self._next_ping = now + self.min_ping_s
        if self.notify("WATCHDOG=1"):
            self.pings += 1

    def stopping(self, status: str = "") -> None:
        self.notify("STOPPING=1", *((f"STATUS={status}",) if status else ()))

    def close(self) -> None:
        self._sock.close()


def notifier_from_env(environ: Mapping[str, str] | None = None) -> SystemdNotifier | NullNotifier:
    """A :class:`SystemdNotifier` for ``$NOTIFY_SOCKET`` (with ``$WATCHDOG_USEC`` when set and
    ``$WATCHDOG_PID`` is unset or this process), else a :class:`NullNotifier`.

    Raises ``ValueError`` naming a malformed ``NOTIFY_SOCKET`` or ``WATCHDOG_USEC``.
    """
    env = os.environ if environ is None else environ
    path = env.get("NOTIFY_SOCKET", "")
    if not path:
        return NullNotifier()
    usec: int | None = None
    raw = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if raw and (not pid or pid == str(os.getpid())):
        try:
            usec = int(raw)
        except ValueError:
            raise ValueError(f"WATCHDOG_USEC must be an integer (us), got {raw!r}") from None
        if usec <= 0:
            raise ValueError(f"WATCHDOG_USEC must be > 0 us, got {raw!r}")
    return SystemdNotifier(path, usec)
