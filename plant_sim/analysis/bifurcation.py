"""Bifurcation diagrams in any model parameter (q, ω, k1, k2, c1, c2, K1, K2, A0, ...).

For each parameter value the model is run from the same initial condition, the transient discarded,
the Poincaré section taken once per forcing period and the motion classified (:mod:`classify`). The
outputs in ``out_dir``:

- ``bifurcation.png``: the body displacement x on the section against the parameter, small black dots
  (the style of the paper's Figs 3, 5–9), with a strip of the class of each value underneath;
- ``classes.csv``: one row per value: class, period, Lyapunov exponent, 0–1 K, distinct section points;
- ``points.csv``: the section points kept (value, k, x, z);
- ``bifurcation.json``: all of it with the settings;
- ``bifurcation.rrd`` (optional): a Rerun recording of the same points;
- ``checkpoint.jsonl``: finished points, so an interrupted sweep resumes (see :mod:`sweep`).

Files are written to a temporary name and renamed, so none is ever left half-written.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.analysis.sweep import (
    SweepError,
    SweepSettings,
    check_param,
    make_tasks,
    params_to_dict,
    run_sweep,
)

CLASS_COLOURS = {"period": "#2b83ba", "quasi-periodic": "#fdae61", "chaotic": "#d7191c", "escape": "#777777"}


def class_colour(cls: str) -> str:
    return CLASS_COLOURS["period"] if cls.startswith("period-") else CLASS_COLOURS.get(cls, "#000000")


@dataclass
class BifurcationResult:
    """Sweep results (sorted by value) and where they were written."""

    param: str
    values: list[float]
    results: list[dict[str, Any]]
    settings: SweepSettings
    base: dict[str, float]
    files: dict[str, str]

    def classes(self) -> list[str]:
        return [r["class"] for r in self.results]


def linspace_values(start: float, stop: float, num: int) -> list[float]:
    """``num`` evenly spaced values from start to stop inclusive (rounded to 12 significant digits)."""
    if num < 1:
        raise SweepError(f"num must be >= 1, got {num}")
    return [float(f"{v:.12g}") for v in np.linspace(start, stop, num)]


def _atomic_write(path: Path, text: str | bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(text, bytes):
        tmp.write_bytes(text)
    else:
        tmp.write_text(text)
    os.replace(tmp, path)


def write_tables(param: str, values: Sequence[float], results: list[dict[str, Any]], out_dir: Path,
                 meta: dict[str, Any]) -> dict[str, str]:
    """classes.csv, points.csv and bifurcation.json; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cols = ["class", "period", "lyapunov", "zero_one_K", "section_points", "n_section", "amplitude_m",
            "broadband_fraction", "separation_growth_per_s"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([param, *cols])
    for v, r in zip(values, results, strict=True):
        w.writerow([repr(v), *["" if r.get(c) is None else r.get(c) for c in cols]])
    _atomic_write(out_dir / "classes.csv", buf.getvalue())
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([param, "k", "x_m", "z"])
    for v, r in zip(values, results, strict=True):
        for k, (x, z) in enumerate(zip(r["section_x"], r["section_z"], strict=True)):
            w.writerow([repr(v), k, repr(x), repr(z)])
    _atomic_write(out_dir / "points.csv", buf.getvalue())
    doc = {**meta, "param": param, "values": list(values),
           "results": [{k: val for k, val in r.items() if k != "timing"} for r in results]}
    _atomic_write(out_dir / "bifurcation.json", json.dumps(doc, indent=1))
    return {"classes": str(out_dir / "classes.csv"), "points": str(out_dir / "points.csv"),
            "json": str(out_dir / "bifurcation.json")}


# Section points of the diagram: filled dots ``MARKER_SIZE`` pt^2 (about 2 px at the saved 150 dpi),
# half transparent so that dense bands stay readable; never single pixels.
MARKER_SIZE = 3.0
MARKER_ALPHA = 0.5


def bifurcation_figure(
    param: str, values: Sequence[float], results: list[dict[str, Any]], title: str | None = None,
    coord: str = "x",
) -> Any:
    """The figure of :func:`plot_bifurcation` (matplotlib, Agg), not yet saved."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, strip) = plt.subplots(2, 1, figsize=(7.0, 4.6), sharex=True,
                                    gridspec_kw={"height_ratios": [10, 1], "hspace": 0.05})
    key = "section_x" if coord == "x" else "section_z"
    xs, ys = [], []
    for v, r in zip(values, results, strict=True):
        pts = r[key]
        xs.extend([v] * len(pts))
        ys.extend(pts)
    ax.scatter(xs, ys, s=MARKER_SIZE, c="k", marker="o", linewidths=0, alpha=MARKER_ALPHA,
               rasterized=len(xs) > 20000)
    ax.set_ylabel("x on section (m)" if coord == "x" else "z = D^q1 y on section (m/s^q1)")
    if title:
        ax.set_title(title, fontsize=10)
    v_arr = np.asarray(values, dtype=float)
    width = float(np.min(np.diff(v_arr))) if v_arr.size > 1 else 1.0
    for v, r in zip(values, results, strict=True):
        strip.bar(v, 1.0, width=width, color=class_colour(r["class"]), linewidth=0)
    strip.set_yticks([])
    strip.set_xlabel(param)
    handles = [matplotlib.patches.Patch(color=c, label=n if n != "period" else "period-N")
               for n, c in CLASS_COLOURS.items()]
    strip.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -1.6), ncol=4, fontsize=7,
                 frameon=False)
    return fig


def plot_bifurcation(
    param: str, values: Sequence[float], results: list[dict[str, Any]], path: Path, title: str | None = None,
    coord: str = "x",
) -> str:
    """The paper-style diagram: ``coord`` ("x" or "z") on the section vs the parameter, plus a class strip."""
    import matplotlib.pyplot as plt

    fig = bifurcation_figure(param, values, results, title, coord)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=150, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return str(path)


def write_rerun(param: str, values: Sequence[float], results: list[dict[str, Any]], path: Path) -> str:
    """A Rerun recording: the section points as 2-D points (param, x), one entity per class."""
    import rerun as rr

    rec = rr.RecordingStream(application_id="mrhil_bifurcation")
    tmp = path.with_name(path.stem + ".tmp.rrd")
    rec.save(str(tmp))
    groups: dict[str, list[list[float]]] = {}
    for v, r in zip(values, results, strict=True):
        name = "period" if r["class"].startswith("period-") else r["class"]
        groups.setdefault(name, []).extend([[float(v), float(x)] for x in r["section_x"]])
    for name, pts in groups.items():
        colour = CLASS_COLOURS.get(name, "#000000").lstrip("#")
        rgb = [int(colour[i : i + 2], 16) for i in (0, 2, 4)]
        rec.log(f"bifurcation/{param}/{name}", rr.Points2D(np.asarray(pts), radii=0.002, colors=[rgb]),
                static=True)
    rec.flush()
    rec.disconnect()
    os.replace(tmp, path)
    return str(path)


def bifurcation(
    param: str,
    values: Sequence[float],
    base: Any,
    settings: SweepSettings,
    out_dir: Path | str,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = True,
    progress: bool = True,
    rerun: bool = False,
    title: str | None = None,
    figure: bool = True,
) -> BifurcationResult:
    """Sweep ``param`` over ``values`` from ``base`` (SuspensionParams) and write the outputs (module doc).

    ``resume=False`` discards an existing checkpoint. Raises SweepError for an unknown parameter.
    """
    check_param(param)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.jsonl"
    if not resume and ckpt.exists():
        ckpt.unlink()
    tasks = make_tasks(base, [{param: float(v)} for v in values], settings)
    results = run_sweep(tasks, ckpt, workers, scheduler, progress, desc=f"{param} sweep")
    base_d = params_to_dict(base) if not isinstance(base, dict) else dict(base)
    meta = {"base": base_d, "settings": settings.to_dict()}
    files = write_tables(param, list(values), results, out, meta)
    if figure:
        files["png"] = plot_bifurcation(param, list(values), results, out / "bifurcation.png", title)
    if rerun:
        files["rrd"] = write_rerun(param, list(values), results, out / "bifurcation.rrd")
    return BifurcationResult(param, list(values), results, settings, base_d, files)
