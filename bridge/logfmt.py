"""Service logs of the ``mrhil`` nodes: text or JSON lines, through ``logging``, off the hot paths.

``--log-format json`` (``mrhil control``, ``mrhil plant``, ``mrhil hil``) writes one strict JSON object
per line to stdout (for journald, ``jq``, a log shipper)::

    {"ts": "2026-12-15T10:00:00.123456Z", "level": "info", "source": "controller",
     "event": "state", "fields": {"corner": "FL", "from": "INIT", "to": "ACTIVE"}}

``ts``: UTC wall time of the event, ISO 8601 with microseconds; ``level``: debug | info | warning |
error | critical; ``source``: the node (``controller``, ``plant``, ``hil``, ...); ``event``: a short
stable name; ``fields``: its data (strict JSON: a non-finite number is ``null``, see
``bridge.strict_json``). ``--log-format text`` (the default) writes ``source: event k=v ...`` lines to
stderr, as the commands' progress lines always were.

The loops never wait for the terminal: :func:`setup_logging` puts a ``QueueHandler`` on the
``mrhil`` logger, and a ``QueueListener`` thread formats and writes. :func:`log_event` is the one
call the nodes make (from their cold paths: start, state changes, reloads, link events, stop).
"""

from __future__ import annotations

import logging
import logging.handlers
import queue
import sys
from collections.abc import Mapping
from datetime import datetime, timezone
from typing import Any, TextIO

from bridge.strict_json import dumps

__all__ = [
    "LOG_FORMATS",
    "JsonLineFormatter",
    "LogSetup",
    "TextLineFormatter",
    "json_line",
    "log_event",
    "setup_logging",
]

LOG_FORMATS = ("text", "json")
ROOT = "mrhil"
logging.getLogger(ROOT).addHandler(logging.NullHandler())  # a library: silent until setup_logging


def _fields(record: logging.LogRecord) -> dict[str, Any]:
    fields = getattr(record, "fields", None)
    return dict(fields) if isinstance(fields, Mapping) else {}


def _event(record: logging.LogRecord) -> str:
    event = getattr(record, "event", None)
    return event if isinstance(event, str) else "message"


def _source(record: logging.LogRecord) -> str:
    name = record.name
    return name[len(ROOT) + 1 :] if name.startswith(ROOT + ".") else name


class JsonLineFormatter(logging.Formatter):
    """One strict JSON object per record: ts, level, source, event, fields (module docstring)."""

    def format(self, record: logging.LogRecord) -> str:
        fields = _fields(record)
        if _event(record) == "message" or record.getMessage() != _event(record):
            fields.setdefault("message", record.getMessage())
        if record.exc_info:
            fields["exception"] = self.formatException(record.exc_info)
        ts = datetime.fromtimestamp(record.created, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        obj = {
            "ts": ts,
            "level": record.levelname.lower(),
            "source": _source(record),
            "event": _event(record),
            "fields": fields,
        }
        return dumps(obj, default=str, separators=(",", ":"))


class TextLineFormatter(logging.Formatter):
    """``mrhil SOURCE: EVENT k=v ...`` (the message when the record carries no event)."""

    def format(self, record: logging.LogRecord) -> str:
        fields = _fields(record)
        head = f"mrhil {_source(record)}:"
        if _event(record) == "message":
            text = f"{head} {record.getMessage()}"
        else:
            text = f"{head} {_event(record)}" + "".join(f" {k}={v}" for k, v in fields.items())
        if record.levelno >= logging.WARNING:
            text = f"{text} [{record.levelname.lower()}]"
        return text


class LogSetup:
    """What :func:`setup_logging` installed; :meth:`close` flushes and removes it."""

    def __init__(
        self,
        logger: logging.Logger,
        handler: logging.Handler,
        listener: logging.handlers.QueueListener,
        fmt: str,
    ) -> None:
        self.logger = logger
        self.handler = handler
        self.listener = listener
        self.format = fmt

    @property
    def json(self) -> bool:
        return self.format == "json"

    def close(self) -> None:
        """Write what is queued, stop the listener thread and remove the handler."""
        self.listener.stop()
        self.logger.removeHandler(self.handler)


def setup_logging(fmt: str = "text", stream: TextIO | None = None, level: int = logging.INFO) -> LogSetup:
    """Route the ``mrhil`` loggers to ``stream`` (default: stdout for json, stderr for text) through a
    queue and a listener thread. Raises ValueError naming a format not in :data:`LOG_FORMATS`."""
    if fmt not in LOG_FORMATS:
        raise ValueError(f"log format must be one of {', '.join(LOG_FORMATS)}, got {fmt!r}")
    out = stream if stream is not None else (sys.stdout if fmt == "json" else sys.stderr)
    sink = logging.StreamHandler(out)
    sink.setFormatter(JsonLineFormatter() if fmt == "json" else TextLineFormatter())
    q: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    handler = logging.handlers.QueueHandler(q)
    listener = logging.handlers.QueueListener(q, sink, respect_handler_level=False)
    logger = logging.getLogger(ROOT)
    logger.setLevel(level)
    logger.propagate = False
    logger.addHandler(handler)
    listener.start()
    return LogSetup(logger, handler, listener, fmt)


_LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}


def log_event(source: str, event: str, level: str | int = "info", /, **fields: Any) -> None:
    """Log ``event`` of node ``source`` with ``fields`` (non-blocking once :func:`setup_logging` ran;
    without it, Python's last-resort handler shows warnings and above on stderr). Never raises."""
    try:
        lvl = _LEVELS.get(level.lower(), logging.INFO) if isinstance(level, str) else int(level)
        logging.getLogger(f"{ROOT}.{source}").log(lvl, event, extra={"event": event, "fields": fields})
    except Exception:  # a log line must never stop a node
        pass


def json_line(source: str, event: str, level: str = "info", /, **fields: Any) -> str:
    """One JSON log line (no newline) stamped now, as :class:`JsonLineFormatter` writes it - for a
    command's final result, printed after the log listener has stopped."""
    record = logging.makeLogRecord(
        {
            "name": f"{ROOT}.{source}",
            "levelname": level.upper(),
            "msg": event,
            "event": event,
            "fields": fields,
        }
    )
    return JsonLineFormatter().format(record)
