"""The hand-over channel between a control process and its recorder process (a pipe).

Each record is ``u16 length`` + a ``marshal`` payload: a queue item of :mod:`bridge.mcap_log.items`
(``(CTRL, t_ns, fields)``, ``(EVENT, t_ns, level, source, text)``, ``(RAW, direction, ts, ...)``) or
one of the channel's own items below. The writer batches records into writes of at most
``PIPE_BUF`` bytes, which a pipe takes whole or not at all, so a full pipe (a stalled recorder) loses
whole records, never half of one; the loss is counted and handed over as a :data:`LOSS` item once
the pipe takes data again.

marshal is used for its speed (~1 us a controller state) and because both ends are the same
interpreter build; it never crosses a machine.
"""

from __future__ import annotations

import marshal
import struct
from typing import Any, Final

__all__ = [
    "FINAL", "KEYS", "LOSS", "MAX_RECORD", "PIPE_BUF", "RECORDER_SCHED", "decode_records", "encode_record",
]

LOSS: Final = 100
"""``(LOSS, total_lost)``: records the writer could not hand over so far (a running total)."""
FINAL: Final = 101
"""``(FINAL, stats)``: the writer's counters (a dict of ints) at close; the last record."""
KEYS: Final = 102
"""``(KEYS, id, names)``: the field names of the states ``(CTRL | PLANT, t_ns, id, values)`` that
follow (sent in the same write as the first of them, and again after any lost write)."""

RECORDER_SCHED: Final = ("idle", "batch")
"""The scheduling policies the control process may start its recorder process at (``SCHED_IDLE``,
``SCHED_BATCH``); the first is the default."""

PIPE_BUF: Final = 4096
MAX_RECORD: Final = PIPE_BUF - 2
_LEN = struct.Struct("<H")


def _plain(value: Any) -> Any:
    """``value`` reduced to what marshal stores (enums by name, numpy scalars as Python numbers)."""
    if isinstance(value, (bool, int, float, str, bytes, type(None))):
        return value
    name = getattr(value, "name", None)
    if isinstance(name, str):
        return name
    item = getattr(value, "item", None)
    if callable(item):
        return item()
    return str(value)


def encode_record(item: tuple[Any, ...]) -> bytes:
    """One length-prefixed record. Raises ValueError when the payload exceeds :data:`MAX_RECORD`."""
    try:
        payload = marshal.dumps(item)
    except ValueError:  # an enum or a numpy scalar somewhere: store them plainly
        payload = marshal.dumps(tuple(
            {k: _plain(v) for k, v in x.items()} if isinstance(x, dict) else _plain(x) for x in item))
    if len(payload) > MAX_RECORD:
        raise ValueError(f"record of {len(payload)} bytes exceeds {MAX_RECORD}")
    return _LEN.pack(len(payload)) + payload


def decode_records(buf: bytes | bytearray) -> tuple[list[tuple[Any, ...]], int, int]:
    """``(items, consumed, bad)``: the whole records at the start of ``buf`` (``consumed`` bytes of
    it; the rest is an incomplete record to keep), ``bad`` undecodable ones (skipped, counted)."""
    items: list[tuple[Any, ...]] = []
    pos, n, bad = 0, len(buf), 0
    view = memoryview(buf)
    while pos + 2 <= n:
        (size,) = _LEN.unpack_from(buf, pos)
        if pos + 2 + size > n:
            break
        try:
            item = marshal.loads(view[pos + 2: pos + 2 + size])
            if isinstance(item, tuple) and item:
                items.append(item)
            else:
                bad += 1
        except (ValueError, EOFError, TypeError):
            bad += 1
        pos += 2 + size
    return items, pos, bad
