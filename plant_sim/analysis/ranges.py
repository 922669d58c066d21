"""Parameter-range finder: the intervals of each motion class along one parameter.

Given the class of each value of an evenly spaced sweep, consecutive values of one class form an
interval ``[lo, hi]`` (the first and last swept values of that class). A class boundary therefore lies
in the open gap between two neighbouring values, so every boundary is known to ± ``resolution/2``
(the sweep step), which is reported with the intervals. This is the paper's "ranges to avoid chaos".

``group=True`` merges all ``period-N`` into ``periodic`` (the paper's "period-doubling motion").
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from plant_sim.analysis.bifurcation import bifurcation, linspace_values
from plant_sim.analysis.sweep import SweepSettings
from plant_sim.errors import PlantSimInitializationError


@dataclass(frozen=True)
class Interval:
    """Values ``lo``..``hi`` (inclusive, swept values) of class ``cls``; ``n`` values."""

    cls: str
    lo: float
    hi: float
    n: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def group_class(cls: str) -> str:
    return "periodic" if cls.startswith("period-") else cls


def class_intervals(values: Sequence[float], classes: Sequence[str], group: bool = False) -> list[Interval]:
    """Runs of equal class along ``values`` (sorted ascending).

    Raises PlantSimInitializationError (a ValueError) on length mismatch."""
    if len(values) != len(classes):
        raise PlantSimInitializationError(
            f"values ({len(values)}) and classes ({len(classes)}) differ in length")
    out: list[Interval] = []
    order = sorted(range(len(values)), key=lambda i: values[i])
    for i in order:
        c = group_class(classes[i]) if group else classes[i]
        v = float(values[i])
        if out and out[-1].cls == c:
            last = out[-1]
            out[-1] = Interval(c, last.lo, v, last.n + 1)
        else:
            out.append(Interval(c, v, v, 1))
    return out


def transitions(intervals: Sequence[Interval]) -> list[dict[str, Any]]:
    """Each class change: between which swept values, from which class to which."""
    return [
        {"between": [a.hi, b.lo], "estimate": 0.5 * (a.hi + b.lo), "from": a.cls, "to": b.cls}
        for a, b in itertools.pairwise(intervals)
    ]


def coverage(intervals: Sequence[Interval]) -> dict[str, int]:
    """Number of swept values per class."""
    out: dict[str, int] = {}
    for iv in intervals:
        out[iv.cls] = out.get(iv.cls, 0) + iv.n
    return out


def format_intervals(param: str, intervals: Sequence[Interval], resolution: float) -> str:
    lines = [f"{param}: class intervals (sweep step {resolution:.6g}; boundaries ± {resolution / 2:.3g})"]
    for iv in intervals:
        span = f"[{iv.lo:.6g}, {iv.hi:.6g}]" if iv.n > 1 else f"{iv.lo:.6g}"
        lines.append(f"  {iv.cls:<15} {span}  ({iv.n} values)")
    return "\n".join(lines)


def find_ranges(
    param: str,
    start: float,
    stop: float,
    num: int,
    base: Any,
    settings: SweepSettings,
    out_dir: Path | str,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    resume: bool = True,
) -> dict[str, Any]:
    """Sweep and return ``{"param", "resolution", "intervals", "grouped", "transitions", ...}``.

    Also writes ``ranges.json`` (and the bifurcation outputs) into ``out_dir``.
    """
    values = linspace_values(start, stop, num)
    res = bifurcation(param, values, base, settings, out_dir, workers, scheduler, resume, progress,
                      title=f"{param} sweep")
    classes = res.classes()
    iv = class_intervals(values, classes)
    grouped = class_intervals(values, classes, group=True)
    resolution = (stop - start) / (num - 1) if num > 1 else 0.0
    doc: dict[str, Any] = {
        "param": param,
        "start": start,
        "stop": stop,
        "num": num,
        "resolution": resolution,
        "intervals": [i.to_dict() for i in iv],
        "grouped": [i.to_dict() for i in grouped],
        "transitions": transitions(grouped),
        "coverage": coverage(iv),
        "settings": settings.to_dict(),
        "files": res.files,
    }
    out = Path(out_dir) / "ranges.json"
    tmp = out.with_name("ranges.json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out)
    files = dict(res.files)
    files["ranges"] = str(out)
    doc["files"] = files
    return doc
