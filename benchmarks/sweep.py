"""Benchmark: a 200-point q bifurcation sweep, 600 s of simulated time per point at h = 0.01.

Measures, in one run on this machine:

1. the sweep as ``mrhil analyze bifurcation`` runs it: local process pool (all CPUs), section +
   classification per point, no Lyapunov exponent, with the solver ``soe`` (the sweep default) and
   with ``fft`` (the exact-sum scheme); their classes and section points are compared;
2. the baseline: the same points run serially with the O(N²) ``direct`` solver. A full serial direct
   sweep takes many minutes, so by default it is **extrapolated** from ``--direct-samples`` points
   spread over the q range (mean time per point × number of points); ``--full-direct`` runs all.

Prints the wall times, the speed-up over serial direct, and checks that the classes agree between
solvers on the sampled points. ``--json FILE`` writes the figures. Target: sweep < 60 s on 2 cores.

    .venv/bin/python benchmarks/sweep.py [--points 200] [--t-end 600] [--h 0.01] [--workers N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from plant_sim.analysis.sweep import SweepSettings, comparable, make_tasks, run_point, run_sweep
from plant_sim.model import SuspensionParams


def _tasks(values: list[float], method: str, t_end: float, h: float) -> list[dict]:
    st = SweepSettings(h=h, t_end=t_end, transient_s=min(200.0, t_end / 3), method=method, lyapunov=False)
    return make_tasks(SuspensionParams(omega=8.0), [{"q": v} for v in values], st)


def _warm(method: str, h: float) -> None:
    run_point(_tasks([0.9], method, 20.0, h)[0])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--t-end", type=float, default=600.0)
    ap.add_argument("--h", type=float, default=0.01)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--direct-samples", type=int, default=3)
    ap.add_argument("--full-direct", action="store_true")
    ap.add_argument("--methods", default="soe,fft", help="comma-separated parallel sweep solvers [soe,fft]")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    values = [float(f"{v:.12g}") for v in np.linspace(0.5, 1.0, args.points)]
    workers = args.workers or os.cpu_count() or 1
    print(f"q sweep: {args.points} points, t_end={args.t_end:g} s, h={args.h:g} "
          f"({round(args.t_end / args.h)} steps each), {workers} workers, load {os.getloadavg()[0]:.1f}")
    out: dict = {"points": args.points, "t_end": args.t_end, "h": args.h, "workers": workers,
                 "cpu_count": os.cpu_count(), "machine": platform.platform(),
                 "load_before": os.getloadavg()[0]}

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    results = {}
    for m in methods:
        _warm(m, args.h)
        t0 = time.perf_counter()
        results[m] = run_sweep(_tasks(values, m, args.t_end, args.h), workers=workers, progress=False)
        wall = time.perf_counter() - t0
        out[f"sweep_{m}_wall_s"] = wall
        counts: dict[str, int] = {}
        for r in results[m]:
            counts[r["class"]] = counts.get(r["class"], 0) + 1
        print(f"  parallel {m:6s}: {wall:7.2f} s  ({wall / args.points * 1e3:.0f} ms/point wall; "
              f"classes {counts})")

    _warm("direct", args.h)
    if args.full_direct:
        sample = values
    else:
        idx = np.linspace(0, len(values) - 1, max(1, args.direct_samples)).round().astype(int)
        sample = [values[i] for i in idx]
    t0 = time.perf_counter()
    direct = run_sweep(_tasks(sample, "direct", args.t_end, args.h), workers=1, progress=False)
    t_direct = time.perf_counter() - t0
    per_point = t_direct / len(sample)
    serial_total = per_point * args.points
    kind = "measured" if args.full_direct else f"extrapolated from {len(sample)} points ({sample})"
    out.update({"direct_sample_q": sample, "direct_per_point_s": per_point,
                "serial_direct_total_s": serial_total, "serial_direct_kind": kind})
    print(f"  serial direct: {per_point:.2f} s/point -> {serial_total:.1f} s for {args.points} points "
          f"({kind})")

    if "soe" in results and "fft" in results:
        pairs = list(zip(results["fft"], results["soe"], strict=True))
        same_cls = sum(a["class"] == b["class"] for a, b in pairs)
        dx = max((abs(u - v) for a, b in pairs for u, v in zip(a["section_x"], b["section_x"], strict=False)),
                 default=0.0)
        out["classes_agree_fft_vs_soe"] = f"{same_cls}/{len(pairs)}"
        out["max_section_x_diff_fft_vs_soe_m"] = dx
        print(f"  fft vs soe: classes agree {same_cls}/{len(pairs)}, max |Δx| on the section {dx:.2e} m")
    ref = results[methods[0]]
    by_q = {r["over"]["q"]: r for r in ref}
    same = [comparable([by_q[r["over"]["q"]]])[0]["class"] == r["class"] for r in direct]
    out[f"classes_agree_direct_vs_{methods[0]}"] = f"{sum(same)}/{len(same)}"
    for m in methods:
        out[f"speedup_{m}_vs_serial_direct"] = serial_total / out[f"sweep_{m}_wall_s"]
        print(f"  speed-up {m} sweep vs serial direct: {out[f'speedup_{m}_vs_serial_direct']:.1f}x")
    print(f"  classes direct vs {methods[0]} on the sampled points: {sum(same)}/{len(same)} agree")
    for m in methods:
        ok = out[f"sweep_{m}_wall_s"] < 60.0
        print(f"  target (< 60 s) with {m}: {'met' if ok else 'NOT met'}")
    print(f"  load average after: {os.getloadavg()[0]:.1f} (the machine is shared)")
    out["load_after"] = os.getloadavg()[0]
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
