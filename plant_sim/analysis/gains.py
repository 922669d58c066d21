"""Gain finder for the variable feedback of Eq. 12 (``D^q1 y = z - K1 y``, ``... - K2 z``).

A K1 × K2 grid is swept (:mod:`sweep`); each cell gets the motion class and the response amplitude
(half the peak-to-peak of the body displacement x after the transient, m). The suggestion is the cell
of smallest normalised gain ``sqrt((K1/K1max)² + (K2/K2max)²)`` (``K·max`` = the largest |gain| of the
grid) whose class is ``period-1`` *and* whose whole neighbourhood within ``margin`` cells (a
(2·margin+1)² block, clipped at the grid edge) is ``period-1`` too: a gain that stays period-1 when
either gain is off by ``margin`` grid steps.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.analysis.bifurcation import class_colour
from plant_sim.analysis.sweep import SweepSettings, make_tasks, params_to_dict, run_sweep


@dataclass
class GainMap:
    """Class and amplitude per (K2 row, K1 column), the suggestion and the files written."""

    k1_values: list[float]
    k2_values: list[float]
    classes: list[list[str]]  # [i_k2][j_k1]
    amplitude_m: list[list[float | None]]
    suggestion: dict[str, Any] | None
    margin: int
    results: list[dict[str, Any]]
    files: dict[str, str]

    def to_dict(self) -> dict[str, Any]:
        return {"K1": self.k1_values, "K2": self.k2_values, "classes": self.classes,
                "amplitude_m": self.amplitude_m, "suggestion": self.suggestion, "margin": self.margin}


def suggest(
    k1_values: Sequence[float], k2_values: Sequence[float], classes: Sequence[Sequence[str]],
    amplitude: Sequence[Sequence[float | None]], margin: int = 1, target: str = "period-1",
) -> dict[str, Any] | None:
    """The smallest-gain cell of class ``target`` with a ``margin``-cell neighbourhood of the same class."""
    k1m = max((abs(v) for v in k1_values), default=1.0) or 1.0
    k2m = max((abs(v) for v in k2_values), default=1.0) or 1.0
    n2, n1 = len(k2_values), len(k1_values)
    best: tuple[float, int, int] | None = None
    for i in range(n2):
        for j in range(n1):
            block = [classes[a][b] for a in range(max(0, i - margin), min(n2, i + margin + 1))
                     for b in range(max(0, j - margin), min(n1, j + margin + 1))]
            if all(c == target for c in block):
                norm = math.hypot(k1_values[j] / k1m, k2_values[i] / k2m)
                if best is None or norm < best[0]:
                    best = (norm, i, j)
    if best is None:
        return None
    _, i, j = best
    return {"K1": float(k1_values[j]), "K2": float(k2_values[i]), "class": classes[i][j],
            "amplitude_m": amplitude[i][j], "margin_cells": margin,
            "margin_gain": [margin * _step(k1_values), margin * _step(k2_values)]}


def _step(v: Sequence[float]) -> float:
    return float(abs(v[1] - v[0])) if len(v) > 1 else 0.0


def plot_gain_map(gm: GainMap, path: Path, title: str | None = None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb

    k1, k2 = np.asarray(gm.k1_values), np.asarray(gm.k2_values)
    rgb = np.array([[to_rgb(class_colour(c)) for c in row] for row in gm.classes])
    amp = np.array([[np.nan if a is None else a for a in row] for row in gm.amplitude_m], dtype=float)
    ext = [k1[0] - _step(gm.k1_values) / 2, k1[-1] + _step(gm.k1_values) / 2,
           k2[0] - _step(gm.k2_values) / 2, k2[-1] + _step(gm.k2_values) / 2]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.imshow(rgb, origin="lower", extent=ext, aspect="auto", interpolation="nearest")
    for i, row in enumerate(gm.classes):
        for j, c in enumerate(row):
            if c.startswith("period-") and len(gm.k1_values) <= 16:
                a.text(k1[j], k2[i], c.split("-")[1], ha="center", va="center", fontsize=6, color="w")
    a.set_xlabel("K1 (1/s)")
    a.set_ylabel("K2 (1/s)")
    a.set_title("class (blue period-N, red chaotic, orange quasi-periodic, grey escape)", fontsize=8)
    im = b.imshow(amp, origin="lower", extent=ext, aspect="auto", interpolation="nearest", cmap="viridis")
    fig.colorbar(im, ax=b, label="amplitude of x (m)")
    b.set_xlabel("K1 (1/s)")
    if gm.suggestion:
        for ax in (a, b):
            ax.plot(gm.suggestion["K1"], gm.suggestion["K2"], "w*", markersize=12, markeredgecolor="k")
    if title:
        fig.suptitle(title, fontsize=10)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=130, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return str(path)


def gain_map(
    base: Any,
    k1_values: Sequence[float],
    k2_values: Sequence[float],
    settings: SweepSettings,
    out_dir: Path | str,
    margin: int = 1,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    resume: bool = True,
    figure: bool = True,
) -> GainMap:
    """Sweep the K1 × K2 grid from ``base`` and write ``gains.json``, ``gains.png``, ``checkpoint.jsonl``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.jsonl"
    if not resume and ckpt.exists():
        ckpt.unlink()
    grid = [{"K1": float(a), "K2": float(b)} for b in k2_values for a in k1_values]
    results = run_sweep(make_tasks(base, grid, settings), ckpt, workers, scheduler, progress, desc="gain map")
    n1 = len(k1_values)
    classes = [[results[i * n1 + j]["class"] for j in range(n1)] for i in range(len(k2_values))]
    amp = [[results[i * n1 + j]["amplitude_m"] for j in range(n1)] for i in range(len(k2_values))]
    gm = GainMap([float(v) for v in k1_values], [float(v) for v in k2_values], classes, amp,
                 suggest(k1_values, k2_values, classes, amp, margin), margin, results, {})
    doc = {**gm.to_dict(), "base": params_to_dict(base) if not isinstance(base, dict) else base,
           "settings": settings.to_dict()}
    path = out / "gains.json"
    tmp = path.with_name("gains.json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)
    gm.files["json"] = str(path)
    if figure:
        gm.files["png"] = plot_gain_map(gm, out / "gains.png", "K1 × K2 feedback gain map")
    return gm
