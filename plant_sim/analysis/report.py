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
from dataclasses import asdict
from pathlib import Path
from typing import Any

from plant_sim.analysis import report_claims as rc
from plant_sim.analysis import report_sections as sec
from plant_sim.analysis.report_md import write_markdown
from plant_sim.analysis.report_runner import ReportConfig, ReportRunner, Row


def _point(over: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in over.items())


def _census(run: ReportRunner) -> dict[str, Any]:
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
    cfg = config or (ReportConfig.quick_config() if quick else ReportConfig())
    out = Path(out_dir)
    run = ReportRunner(out, cfg, workers, scheduler, progress)
    start = time.perf_counter()
    rows: list[Row] = []
    stages = (("integer", sec.claim_integer), ("q", sec.q_claims), ("omega", sec.omega_claim),
              ("ranges", sec.range_claims), ("control", sec.control_claims))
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
