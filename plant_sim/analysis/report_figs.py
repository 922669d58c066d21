"""Figures of the paper report: time response, phase trajectory, Poincaré section, Lyapunov estimate.

Counterparts of the paper's Figs 2, 4, 10 and 11 (the bifurcation diagrams, Figs 3, 5–9, come from
:func:`bifurcation.plot_bifurcation`). All functions write a PNG via a temporary file and return its path.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class Case:
    """One simulated case to draw: the simulation result, its section and a label."""

    label: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    sec_x: np.ndarray
    sec_z: np.ndarray
    transient_s: float
    verdict: str
    lyap_t: np.ndarray | None = None
    lyap: np.ndarray | None = None


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> str:
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    _plt().close(fig)
    os.replace(tmp, path)
    return str(path)


def _time_panel(ax: Any, c: Case, window_s: float = 60.0) -> None:
    keep = c.t >= c.t[-1] - window_s
    ax.plot(c.t[keep], c.x[keep], "k-", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("x (m)")


# z = D^q1 y, the velocity state of Eq. 12: m/s for q1 = 1, m/s^q1 in general
Z_UNIT = "m/s^q1"
SECTION_MARKER_SIZE = 8.0  # pt^2: dots of about 3 px at 120 dpi
SECTION_MARKER_ALPHA = 0.7


def _phase_panel(ax: Any, c: Case) -> None:
    keep = c.t >= c.transient_s
    ax.plot(c.y[keep], c.z[keep], "k-", lw=0.25)
    ax.set_xlabel("y (m)")
    ax.set_ylabel(f"z ({Z_UNIT})")


def _section_panel(ax: Any, c: Case) -> None:
    ax.scatter(c.sec_x, c.sec_z, s=SECTION_MARKER_SIZE, c="k", marker="o", linewidths=0,
               alpha=SECTION_MARKER_ALPHA)
    ax.set_xlabel("x on section (m)")
    ax.set_ylabel(f"z on section ({Z_UNIT})")
    # Autoscale would blow a period-N fixed point's sub-micrometre convergence drift up into a
    # curve: keep each axis at least 10 % of the steady response's range wide.
    keep = c.t >= c.transient_s
    for values, whole, set_lim in ((c.sec_x, c.x[keep], ax.set_xlim), (c.sec_z, c.z[keep], ax.set_ylim)):
        if values.size == 0 or whole.size == 0:
            continue
        lo, hi = float(np.min(values)), float(np.max(values))
        half = max(0.5 * (hi - lo), 0.05 * float(np.ptp(whole)), 1e-12) * 1.1
        mid = 0.5 * (lo + hi)
        set_lim(mid - half, mid + half)


def plot_case(c: Case, path: Path, title: str) -> str:
    """Fig. 2 / 10 / 11 style: (a) time response, (b) phase trajectory, (c) section, (d) Lyapunov."""
    return _save(case_figure(c, title), path)


def case_figure(c: Case, title: str) -> Any:
    """The figure of :func:`plot_case` (matplotlib, Agg), not yet saved."""
    plt = _plt()
    n = 4 if c.lyap is not None else 3
    fig, axes = plt.subplots(1, n, figsize=(3.4 * n, 3.0))
    _time_panel(axes[0], c)
    _phase_panel(axes[1], c)
    _section_panel(axes[2], c)
    for ax, tag in zip(axes, "abcd", strict=False):
        ax.set_title(f"({tag})", fontsize=9, loc="left")
    if c.lyap is not None and c.lyap_t is not None:
        axes[3].plot(c.lyap_t, c.lyap, "k-", lw=0.8)
        axes[3].axhline(0.0, color="0.6", lw=0.6)
        axes[3].set_xlabel("t (s)")
        axes[3].set_ylabel("running λ (1/s)")
    fig.suptitle(f"{title} — {c.verdict}", fontsize=10)
    fig.tight_layout()
    return fig


def plot_cases(cases: Sequence[Case], path: Path, title: str) -> str:
    """Fig. 4 style: one row per case: phase trajectory, time response, section."""
    plt = _plt()
    fig, axes = plt.subplots(len(cases), 3, figsize=(10.5, 2.4 * len(cases)), squeeze=False)
    for row, c in zip(axes, cases, strict=True):
        _phase_panel(row[0], c)
        _time_panel(row[1], c)
        _section_panel(row[2], c)
        row[0].set_title(f"{c.label}: {c.verdict}", fontsize=9, loc="left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_threshold_sensitivity(
    variants: Sequence[tuple[str, Sequence[float], Sequence[str]]], param: str, path: Path, title: str,
) -> str:
    """Class strips of several sweeps of one parameter (one strip per run setting)."""
    from plant_sim.analysis.bifurcation import class_colour

    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.0, 0.5 + 0.45 * len(variants)))
    for k, (_label, values, classes) in enumerate(variants):
        v = np.asarray(values, dtype=float)
        w = float(np.min(np.diff(v))) if v.size > 1 else 1.0
        ax.bar(v, 0.8, width=w, bottom=k - 0.4, color=[class_colour(c) for c in classes], linewidth=0)
    ax.set_yticks(range(len(variants)))
    ax.set_yticklabels([lab for lab, _, _ in variants], fontsize=8)
    ax.set_xlabel(param)
    ax.set_title(title + " (blue period-N, red chaotic, orange quasi-periodic, grey escape)", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
