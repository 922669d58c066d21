"""The shared room of the paper report: its configuration, its table row and its runner.

:mod:`plant_sim.analysis.report` (the entry point) and :mod:`plant_sim.analysis.report_sections` (the
claim-by-claim analyses) both build on this module, which imports neither of them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plant_sim.analysis.bifurcation import BifurcationResult, bifurcation, linspace_values, plot_bifurcation
from plant_sim.analysis.classify import ClassifyResult, classify
from plant_sim.analysis.ranges import class_intervals
from plant_sim.analysis.report_figs import Case
from plant_sim.analysis.sweep import SweepSettings
from plant_sim.model.params import SuspensionParams

__all__ = ["Range", "ReportConfig", "ReportRunner", "Row", "checkpoint_lines", "describe",
           "format_range_classes", "separation_rate"]

Range = tuple[float, float, int]


@dataclass(frozen=True)
class ReportConfig:
    """Every setting of the reproduction (SI units; ranges are (start, stop, num))."""

    quick: bool = False
    y0: float = 0.0
    z0: float = 0.0
    alt_ic: tuple[float, float] = (0.1, 0.0)
    h: float = 0.01
    h_integer: float = 0.005
    t_end: float = 600.0
    transient_s: float = 200.0
    method: str = "fft"
    q_sweep: Range = (0.5, 1.0, 251)
    q_fine: Range = (0.96, 1.0, 41)
    omega_sweep: Range = (5.0, 11.0, 121)
    k1: Range = (12000.0, 20000.0, 81)
    k2: Range = (-50000.0, -20000.0, 61)
    c1: Range = (210.0, 500.0, 59)
    c2: Range = (-29.0, -5.0, 49)
    gains_K1: Range = (0.0, 2.0, 11)
    gains_K2: Range = (0.0, 2.0, 11)
    sens_num: int = 21
    ics: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.1, 0.0), (-0.1, 0.3), (0.3, -1.0), (0.01, 0.01))
    fig4_q: tuple[float, ...] = (0.6, 0.974, 0.976, 0.99, 0.997, 1.0)
    section5_q: float = 0.98
    section5_omega: float = 7.78

    @staticmethod
    def quick_config() -> ReportConfig:
        return ReportConfig(
            quick=True,
            t_end=200.0,
            transient_s=100.0,
            q_sweep=(0.5, 1.0, 11),
            q_fine=(0.96, 1.0, 5),
            omega_sweep=(6.0, 10.0, 9),
            k1=(12000.0, 20000.0, 5),
            k2=(-50000.0, -20000.0, 5),
            c1=(210.0, 500.0, 5),
            c2=(-29.0, -5.0, 5),
            gains_K1=(0.0, 2.0, 3),
            gains_K2=(0.0, 2.0, 3),
            sens_num=3,
            ics=((0.0, 0.0), (0.1, 0.0)),
            fig4_q=(0.6, 0.976, 1.0),
        )


@dataclass
class Row:
    """One line of the summary table."""

    claim: str
    paper: str
    computed: str
    verdict: str
    detail: list[str] = field(default_factory=list)


class ReportRunner:
    """Runs the report's sweeps and cases with one configuration; collects timings and the census.

    Files go under ``out/figures`` and ``out/data``; every sweep resumes from its checkpoint.
    """

    def __init__(
        self, out: Path, cfg: ReportConfig, workers: int | None, scheduler: str | None, progress: bool
    ) -> None:
        self.out, self.cfg, self.workers, self.scheduler, self.progress = (
            out,
            cfg,
            workers,
            scheduler,
            progress,
        )
        self.fig_dir = out / "figures"
        self.data_dir = out / "data"
        self.fig_dir.mkdir(parents=True, exist_ok=True)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = {}
        self.n_points = 0
        self.resumed = 0
        self.census: list[tuple[str, dict[str, float], str, float | None]] = []

    def settings(
        self, h: float | None = None, t_end: float | None = None, ic: tuple[float, float] | None = None
    ) -> SweepSettings:
        c = self.cfg
        y0, z0 = ic if ic is not None else (c.y0, c.z0)
        return SweepSettings(
            y0=y0,
            z0=z0,
            h=h or c.h,
            t_end=t_end or c.t_end,
            transient_s=c.transient_s,
            method=c.method,
            lyapunov=True,
            n_keep=100,
        )

    def sweep(
        self,
        name: str,
        param: str,
        rng: Range,
        base: SuspensionParams,
        settings: SweepSettings | None = None,
        fig: str | None = None,
        title: str | None = None,
    ) -> BifurcationResult:
        t0 = time.perf_counter()
        values = linspace_values(*rng)
        self.resumed += checkpoint_lines(self.data_dir / name / "checkpoint.jsonl")
        res = bifurcation(
            param,
            values,
            base,
            settings or self.settings(),
            self.data_dir / name,
            self.workers,
            self.scheduler,
            True,
            self.progress,
            figure=False,
        )
        if fig:
            plot_bifurcation(param, values, res.results, self.fig_dir / fig, title)
        self.timings[name] = time.perf_counter() - t0
        self.n_points += len(values)
        self.census += [(name, r["over"], r["class"], r["lyapunov"]) for r in res.results]
        return res

    def case(
        self,
        params: SuspensionParams,
        label: str,
        h: float | None = None,
        t_end: float | None = None,
        ic: tuple[float, float] | None = None,
        separation: bool = True,
    ) -> tuple[ClassifyResult, Case]:
        c = self.cfg
        y0, z0 = ic if ic is not None else (c.y0, c.z0)
        r = classify(
            params,
            None,
            y0,
            z0,
            h or c.h,
            t_end or c.t_end,
            c.transient_s,
            c.method,
            lyapunov=True,
            separation=separation,
            keep_series=True,
        )
        s = r.series
        sec = r.section
        empty = np.empty(0)
        lt, lv = r.lyapunov_running if r.lyapunov_running is not None else (None, None)
        case = Case(
            label,
            np.asarray(s.t),
            np.asarray(s.x),
            np.asarray(s.y),
            np.asarray(s.z),
            sec.x if sec is not None else empty,
            sec.z if sec is not None else empty,
            c.transient_s,
            describe(r),
            lt,
            lv,
        )
        return r, case


def checkpoint_lines(path: Path) -> int:
    """Number of lines (finished points) in a sweep checkpoint; 0 when it does not exist yet."""
    if not path.exists():
        return 0
    with path.open() as fh:
        return sum(1 for _ in fh)


def describe(r: ClassifyResult) -> str:
    """One-line summary of a classification: class, largest exponent (1/s), 0-1 K, section points."""
    lam = "n/a" if r.lyapunov is None else f"{r.lyapunov:+.4f}/s"
    k = "n/a" if r.zero_one_K is None else f"{r.zero_one_K:.2f}"
    return f"{r.cls} (λ={lam}, K={k}, {r.section_points}/{r.n_section} distinct section pts)"


def separation_rate(r: ClassifyResult) -> str:
    """The separation growth rate (1/s) of a classification, formatted, or ``n/a``."""
    g = (r.separation or {}).get("growth_rate_per_s")
    return "n/a" if g is None else f"{g:+.4f}/s"


def format_range_classes(values: list[float], classes: list[str]) -> str:
    """The runs of equal class along ``values``, as ``"period-1 0.5–0.9; chaotic 0.95"``."""
    parts = []
    for iv in class_intervals(values, classes):
        parts.append(f"{iv.cls} {iv.lo:g}" + (f"–{iv.hi:g}" if iv.n > 1 else ""))
    return "; ".join(parts)
