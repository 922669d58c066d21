"""``mrhil analyze paper``: reproduce Sections 4–5 of the paper and write ``DIR/report.md``.

Regenerates counterparts of Figs 2–11 under ``DIR/figures/`` and, for every claim, a side-by-side
row: what the paper says, what we computed (thresholds, exponents, section-point counts), and a
verdict (:mod:`report_claims`). Sweep data (CSV/JSON, checkpoints) go to ``DIR/data/``; an
interrupted report resumes its sweeps from their checkpoints.

Nothing here is tuned toward the paper: the settings are fixed in :class:`ReportConfig` (the paper's
step h = 0.01, h = 0.005 for the integer order; the initial condition, which the paper does not give,
is y0 = z0 = 0), and each threshold is recomputed at h/2, at twice the run length and from another
initial condition to show how much it moves.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.analysis import report_claims as rc
from plant_sim.analysis.bifurcation import BifurcationResult, bifurcation, linspace_values, plot_bifurcation
from plant_sim.analysis.classify import ClassifyResult, classify
from plant_sim.analysis.ranges import class_intervals
from plant_sim.analysis.report_figs import Case
from plant_sim.analysis.sweep import SweepSettings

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


class _Runner:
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
        base: Any,
        settings: SweepSettings | None = None,
        fig: str | None = None,
        title: str | None = None,
    ) -> BifurcationResult:
        t0 = time.perf_counter()
        values = linspace_values(*rng)
        self.resumed += _checkpoint_lines(self.data_dir / name / "checkpoint.jsonl")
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
        params: Any,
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


def _checkpoint_lines(path: Path) -> int:
    if not path.exists():
        return 0
    with path.open() as fh:
        return sum(1 for _ in fh)


def describe(r: ClassifyResult) -> str:
    lam = "n/a" if r.lyapunov is None else f"{r.lyapunov:+.4f}/s"
    k = "n/a" if r.zero_one_K is None else f"{r.zero_one_K:.2f}"
    return f"{r.cls} (λ={lam}, K={k}, {r.section_points}/{r.n_section} distinct section pts)"


def _sep(r: ClassifyResult) -> str:
    g = (r.separation or {}).get("growth_rate_per_s")
    return "n/a" if g is None else f"{g:+.4f}/s"


def _fmt_range_classes(values: list[float], classes: list[str]) -> str:
    parts = []
    for iv in class_intervals(values, classes):
        parts.append(f"{iv.cls} {iv.lo:g}" + (f"–{iv.hi:g}" if iv.n > 1 else ""))
    return "; ".join(parts)


def _point(over: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in over.items())


def _census(run: _Runner) -> dict[str, Any]:
    """Classes over every sweep point of the report, and where the largest exponents were found."""
    counts: dict[str, int] = {}
    for _, _, cls, _ in run.census:
        key = "period-N" if rc.is_periodic(cls) else cls
        counts[key] = counts.get(key, 0) + 1
    with_lam = sorted((x for x in run.census if x[3] is not None), key=lambda x: -float(x[3] or 0.0))
    top = [{"sweep": n, "point": _point(o), "class": c, "lyapunov": lam} for n, o, c, lam in with_lam[:8]]
    chaotic = [{"sweep": n, "point": _point(o), "lyapunov": lam} for n, o, c, lam in run.census
               if c == "chaotic"]
    return {"counts": counts, "top_lyapunov": top, "chaotic_points": chaotic}


def generate_report(
    out_dir: Path | str,
    quick: bool = False,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    config: ReportConfig | None = None,
) -> Path:
    """Run every analysis and write ``out_dir/report.md``; returns its path."""
    from plant_sim.analysis.report_md import write_markdown

    cfg = config or (ReportConfig.quick_config() if quick else ReportConfig())
    out = Path(out_dir)
    run = _Runner(out, cfg, workers, scheduler, progress)
    start = time.perf_counter()
    rows: list[Row] = []
    from plant_sim.analysis import report_sections as sec

    stages = (("integer", sec._claim_integer), ("q", sec._q_claims), ("omega", sec._omega_claim),
              ("ranges", sec._range_claims), ("control", sec._control_claims))
    for name, fn in stages:
        t0 = time.perf_counter()
        fn(run, rows)
        run.timings[f"stage:{name}"] = time.perf_counter() - t0
    wall = time.perf_counter() - start
    meta = {
        "config": asdict(cfg),
        "wall_s": wall,
        "timings": run.timings,
        "points": run.n_points,
        "resumed_points": run.resumed,
        "census": _census(run),
        "machine": f"{platform.node()} {platform.machine()} Python {platform.python_version()}",
        "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    (out / "report.json").write_text(json.dumps({"meta": meta, "rows": [asdict(r) for r in rows]}, indent=1))
    return write_markdown(out / "report.md", rows, cfg, meta)


__all__ = ["ReportConfig", "Row", "generate_report"]
