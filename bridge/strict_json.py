"""Strict JSON out of every ``mrhil`` command: ``null`` for a non-finite number, never ``NaN``/``Infinity``.

Python's ``json`` writes ``NaN``, ``Infinity`` and ``-Infinity`` by default, which RFC 8259 parsers
(JavaScript's ``JSON.parse``, jq, Foxglove, ``json.loads(..., parse_constant=...)``) reject. Every
JSON the CLIs print or write goes through :func:`dumps` (or :func:`finite` before ``json.dump``):
non-finite floats become ``None`` (``null``), numpy scalars and arrays become Python numbers and
lists, and ``allow_nan=False`` makes any miss an error instead of invalid output.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

__all__ = ["dumps", "finite"]


def finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None, recursively (dicts, lists, tuples).

    numpy scalars (``.item()``) and arrays (``.tolist()``) are converted to Python values first.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (str, int, bool)):
        return value
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if getattr(value, "ndim", None) == 0 and callable(getattr(value, "item", None)):
        return finite(value.item())
    if callable(getattr(value, "tolist", None)):
        return finite(value.tolist())
    return value


def dumps(obj: Any, *, default: Callable[[Any], Any] | None = None, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite` ``(obj)`` with ``allow_nan=False``.

    ``default`` converts objects json cannot (its result is made finite too). Raises ValueError if a
    non-finite number still gets through, TypeError for an object nothing converts.
    """
    hook = None if default is None else (lambda o: finite(default(o)))
    return json.dumps(finite(obj), allow_nan=False, default=hook, **kwargs)
