"""One clean stop for every long-running command: SIGTERM and SIGINT end it the same way.

``mrhil hil``, ``control``, ``plant``, ``record``, ``replay --bus`` and ``view --web`` run until a
duration elapses or they are told to stop. Told by a service manager (``systemctl stop``: SIGTERM)
or by Ctrl-C (SIGINT), each does the same: the loop is asked to stop (an Event it polls), the
fail-safe command goes out where the command sends commands, the MCAP is finalized (summary, footer,
rename), the summary is printed - and the exit status says which signal it was::

    with StopSignals("mrhil control") as stop:
        metrics = loop.run(stop_event=stop.event)
    ...print the summary...
    return stop.exit_code()      # 0 after SIGTERM (a normal stop), 130 after SIGINT (128 + 2)

A second signal while the clean stop is still running means "now": it raises KeyboardInterrupt in
the main thread (the dispatcher exits 130; ``finally`` blocks still close the MCAP). Handlers are
installed only in the main thread (``signal.signal`` refuses elsewhere: the caller then owns stops)
and the previous ones are restored on exit. The handler itself only sets flags - it prints nothing
(a print from a signal handler can interrupt a print of the main thread).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import Any

__all__ = ["EXIT_SIGINT", "EXIT_SIGTERM", "StopSignals"]

EXIT_SIGTERM = 0
"""Exit status after a SIGTERM: a service manager's normal stop, the run ended cleanly."""
EXIT_SIGINT = 130
"""Exit status after a SIGINT (Ctrl-C): 128 + 2, the shell's convention."""

_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopSignals:
    """Context manager: SIGTERM / SIGINT set :attr:`event` (and call ``on_stop``) instead of killing.

    Parameters
    ----------
    command:
        The command's name, for :meth:`note` (``"mrhil control"``).
    event:
        The Event the command's loop polls (default: a new ``threading.Event``).
    on_stop:
        Called (in the main thread, from the handler) with the signal number on the first signal:
        for loops that wait on something other than ``event`` (a subprocess, a blocking call). It
        must only set flags or call thread-safe stops.
    """

    def __init__(self, command: str, event: threading.Event | None = None,
                 on_stop: Callable[[int], None] | None = None) -> None:
        self.command = command
        self.event = event if event is not None else threading.Event()
        self.on_stop = on_stop
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    # ------------------------------------------------------------------ handler
    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None:  # a second signal: the clean stop takes too long - stop now
            raise KeyboardInterrupt
        self.signum = signum
        self.event.set()
        if self.on_stop is not None:
            self.on_stop(signum)

    def install(self) -> StopSignals:
        """Install the handlers (main thread only; elsewhere a no-op); returns self."""
        if threading.current_thread() is threading.main_thread() and not self._old:
            for sig in _SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def restore(self) -> None:
        """Put the previous handlers back (idempotent)."""
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    def __enter__(self) -> StopSignals:
        return self.install()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.restore()

    # ------------------------------------------------------------------ outcome
    @property
    def stopped(self) -> bool:
        """True once a signal asked the command to stop."""
        return self.signum is not None

    @property
    def name(self) -> str | None:
        """``"SIGTERM"`` / ``"SIGINT"`` (the signal that stopped the command), or None."""
        return None if self.signum is None else signal.Signals(self.signum).name

    def note(self) -> str | None:
        """``"mrhil control: stopped by SIGTERM"`` for the summary, or None when no signal came."""
        return None if self.signum is None else f"{self.command}: stopped by {self.name}"

    def exit_code(self, status: int = 0) -> int:
        """The command's exit status: ``status`` when it is non-zero (a failure wins: an output that
        was not written), else 130 after SIGINT and 0 after SIGTERM or no signal."""
        if status:
            return status
        return EXIT_SIGINT if self.signum == signal.SIGINT else EXIT_SIGTERM
