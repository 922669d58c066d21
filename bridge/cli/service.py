"""Service-operation options shared by the node commands (``mrhil control``, ``plant``, ``hil``).

* ``--log-format text|json`` (:func:`add_log_format_arg`, :func:`start_logging`): JSON lines on
  stdout through ``bridge.logfmt`` (strict JSON, one object per line: ts, level, source, event,
  fields), or the text lines on stderr;
* ``--rotate-mb`` / ``--rotate-s`` (:func:`rotation_from_args`): MCAP rotation
  (``bridge.mcap_log.rotate``), the flags winning over the configuration's ``[record]``;
* SIGHUP (:func:`install_sighup`): a callback (e.g. ``controller.corners.GainReloader.trigger``)
  run from the signal handler - it must only set an Event.
"""

from __future__ import annotations

import argparse
import math
import signal
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bridge.logfmt import LogSetup
    from bridge.settings import RecordSettings

__all__ = ["add_log_format_arg", "add_rotation_args", "install_sighup", "rotation_from_args", "start_logging"]


def add_log_format_arg(p: argparse.ArgumentParser) -> None:
    """``--log-format text|json`` (default text)."""
    p.add_argument("--log-format", choices=("text", "json"), default="text",
                   help="service log lines: json = one strict JSON object per line on stdout (ts, level, "
                        "source, event, fields; the result is the last line), text = lines on stderr "
                        "(default: text)")


def start_logging(args: argparse.Namespace) -> LogSetup | None:
    """Install the ``mrhil`` log handler for ``--log-format`` (json: stdout); None for text output
    of a command that prints its own lines (the loggers then stay quiet below warnings)."""
    from bridge.logfmt import setup_logging

    fmt = getattr(args, "log_format", "text") or "text"
    if fmt != "json":
        return None
    return setup_logging("json")


def add_rotation_args(p: argparse.ArgumentParser, what: str = "recording", clock: str = "") -> None:
    """``--rotate-mb MB`` / ``--rotate-s S`` (read by :func:`rotation_from_args`); ``what`` names the
    file split in the help, ``clock`` qualifies its seconds (e.g. "wall ")."""
    p.add_argument("--rotate-mb", type=float, default=None, metavar="MB",
                   help=f"split the {what} into STEM-000.mcap, STEM-001.mcap, ... of about MB megabytes "
                        "(default: the config's [record] rotate_bytes, else one file)")
    p.add_argument("--rotate-s", type=float, default=None, metavar="S",
                   help=f"split the {what} every S {clock}seconds (default: the config's [record] rotate_s, "
                        "else one file)")


def rotation_from_args(args: argparse.Namespace, record: RecordSettings | None = None
                       ) -> tuple[int | None, float | None]:
    """``(rotate_bytes, rotate_s)`` from ``--rotate-mb`` / ``--rotate-s``, else ``[record]``.
    Raises bridge.cli.UsageError naming a bad value."""
    from bridge.cli import UsageError

    mb = getattr(args, "rotate_mb", None)
    secs = getattr(args, "rotate_s", None)
    if mb is not None and not (math.isfinite(mb) and mb * 1e6 >= 4096):
        raise UsageError(f"--rotate-mb must be a number of megabytes >= 0.004096, got {mb!r}")
    if secs is not None and not (math.isfinite(secs) and secs > 0):
        raise UsageError(f"--rotate-s must be a finite number of seconds > 0, got {secs!r}")
    rb = round(mb * 1e6) if mb is not None else (record.rotate_bytes if record is not None else None)
    rs = secs if secs is not None else (record.rotate_s if record is not None else None)
    return rb, rs


def install_sighup(callback: Callable[[], None]) -> Callable[[], None]:
    """Run ``callback`` on SIGHUP (main thread only; elsewhere nothing is installed); returns the
    function that puts the previous handler back."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGHUP"):
        return lambda: None
    old = signal.signal(signal.SIGHUP, lambda *_: callback())

    def restore() -> None:
        signal.signal(signal.SIGHUP, old)

    return restore
