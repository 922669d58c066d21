"""Benchmark of the Caputo solvers on the suspension (Eq. 7, paper parameters, q1 = q2 = 0.98, h = 0.01).

For each N (default 2e4, 1e5, 1e6) it times ``direct`` (only up to ``--direct-max``), ``fft`` and
``soe`` in the same run, prints each time's ratio against ``direct`` (or, where direct was skipped,
against ``fft``, labelled), and each method's maximum deviation from the reference over the whole
trajectory (relative to max |u_ref|). JIT compilation is done before any timing; runs shorter than
2 s are repeated (best of 3) because the machine is shared.

It then measures the online cost: medians of ``SuspensionPlant.step()`` batch times (from Python, 1 kHz
plant, h = 0.001) near step 1e3, 1e5, 1e6 and 1e7, plus ``SoeStepper.step()``.

Finally it solves the same problem with pycaputo (PyPI, ``PECE``: the same DFF scheme, O(N^2) in
numpy) up to ``--pycaputo-max`` steps, time and deviation side by side.

    .venv/bin/python benchmarks/solver.py [--json out.json] [--quick]

The machine is shared: absolute times are noisy, ratios measured in the same run matter.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.fde import solve
from plant_sim.fde.soe import SoeStepper
from plant_sim.model import SuspensionParams
from plant_sim.model.plant import SuspensionPlant
from plant_sim.model.suspension import pack_params, suspension_rhs

Q = 0.98
H = 0.01
PLANT_H = 0.001
U0 = np.zeros(2)


def _params() -> SuspensionParams:
    return SuspensionParams(q1=Q, q2=Q)


def _timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def _solve(method: str, n: int) -> Any:
    p = _params()
    return solve(suspension_rhs, np.array([p.q1, p.q2]), U0, H, n, pack_params(p, None, H, n), method=method)


def _rel_dev(u: np.ndarray, ref: np.ndarray) -> float:
    m = min(u.shape[0], ref.shape[0])
    return float(np.abs(u[:m] - ref[:m]).max() / np.abs(ref[:m]).max())


def bench_methods(sizes: list[int], direct_max: int) -> list[dict[str, Any]]:
    rows = []
    for n in sizes:
        row: dict[str, Any] = {"n": n}
        sols = {}
        for method in ("direct", "fft", "soe"):
            if method == "direct" and n > direct_max:
                continue
            wall, sol = _timed(functools.partial(_solve, method, n))
            if sol.status != "ok":
                raise SystemExit(f"{method} at N={n}: {sol.message}")
            runs = 1
            while wall < 2.0 and runs < 3:  # noisy shared machine: best of up to 3 for short runs
                wall = min(wall, _timed(functools.partial(_solve, method, n))[0])
                runs += 1
            sols[method] = sol
            row[f"{method}_s"] = wall
            row[f"{method}_runs"] = runs
        ref_name = "direct" if "direct" in sols else "fft"
        row["reference"] = ref_name
        ref = sols[ref_name].u
        for method, sol in sols.items():
            row[f"{method}_ratio_vs_{ref_name}"] = row[f"{ref_name}_s"] / row[f"{method}_s"]
            if method != ref_name:
                row[f"{method}_dev_vs_{ref_name}"] = _rel_dev(sol.u, ref)
        if "direct" not in sols:
            row["soe_dev_vs_fft"] = _rel_dev(sols["soe"].u, sols["fft"].u)
        row["soe_us_per_step"] = row["soe_s"] / n * 1e6
        rows.append(row)
        print(_row_text(row), flush=True)
    return rows


def _row_text(row: dict[str, Any]) -> str:
    n, ref = row["n"], row["reference"]
    parts = [f"N={n:>9,d}"]
    for method in ("direct", "fft", "soe"):
        if f"{method}_s" not in row:
            parts.append(f"{method:>6}: {'skipped':>22}")
            continue
        ratio = row[f"{method}_ratio_vs_{ref}"]
        dev = row.get(f"{method}_dev_vs_{ref}")
        dev_txt = f"dev {dev:8.1e}" if dev is not None else "(reference) "
        parts.append(f"{method:>6}: {row[f'{method}_s']:8.3f} s x{ratio:7.1f} {dev_txt}")
    parts.append(f"[ratios/devs vs {ref}]")
    return " | ".join(parts)


def _discretisation_error(n: int) -> float:
    """|u_h - u_{h/2}| / max|u| over N steps of h (fft), the scheme's own error scale."""
    p = _params()
    coarse = _solve("fft", n)
    fine = solve(suspension_rhs, np.array([p.q1, p.q2]), U0, H / 2, 2 * n, pack_params(p, None, H / 2, 2 * n),
                 method="fft")  # fmt: skip
    return _rel_dev(fine.u[::2], coarse.u)


def bench_plant(total: int, batch: int = 100, window: int = 50) -> dict[str, Any]:
    """Median per-step time (µs) of ``SuspensionPlant.step`` in a window of ``window`` batches of
    ``batch`` calls centred on each checkpoint; every step in between is a real ``step()`` call too."""
    checkpoints = [c for c in (1_000, 100_000, 1_000_000, 10_000_000) if c <= total]
    plant = SuspensionPlant(_params(), None, h=PLANT_H)
    step = plant.step
    clock = time.perf_counter
    medians: dict[str, float] = {}
    started = clock()
    for c in checkpoints:
        for _ in range(max(c - window * batch // 2 - plant.n, 0)):
            step(0.0, 0.0)
        times = []
        for _ in range(window):
            t0 = clock()
            for _ in range(batch):
                step(0.0, 0.0)
            times.append((clock() - t0) / batch * 1e6)
        medians[str(c)] = float(np.median(times))
    wall = clock() - started
    values = list(medians.values())
    spread = (max(values) / min(values) - 1.0) if values else float("nan")
    return {"h": PLANT_H, "steps": plant.n, "wall_s": wall, "median_us_at_step": medians,
            "max_over_min_minus_1": spread, "final_y_m": plant.y, "final_t_s": plant.t}


def bench_stepper(n_forward: int, batch: int = 100, window: int = 50) -> dict[str, Any]:
    """``SoeStepper.step`` medians at step ~1e3 and after fast-forwarding by ``run`` to ``n_forward``."""
    p = _params()
    st = SoeStepper(suspension_rhs, np.array([p.q1, p.q2]), U0, PLANT_H, pack_params(p, None, PLANT_H, 1))

    def median_now() -> float:
        times = []
        for _ in range(window):
            t0 = time.perf_counter()
            for _ in range(batch):
                st.step()
            times.append((time.perf_counter() - t0) / batch * 1e6)
        return float(np.median(times))

    st.run(1_000)
    early = median_now()
    st.run(max(n_forward - st.n, 0))
    late = median_now()
    return {"median_us_at_1e3": early, f"median_us_at_{n_forward:.0e}": late, "n_modes": st.n_modes.tolist(),
            "memory_bytes": st.memory_nbytes()}


def bench_pycaputo(sizes: list[int], direct_rows: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    try:
        from pycaputo.controller import make_fixed_controller
        from pycaputo.derivatives import CaputoDerivative
        from pycaputo.events import StepCompleted
        from pycaputo.fode.caputo import PECE
        from pycaputo.stepping import evolve
    except ImportError as err:
        print(f"pycaputo not installed ({err}); pip install pycaputo (bench extra)")
        return []
    import importlib.metadata

    version = importlib.metadata.version("pycaputo")
    p = _params()
    a, b, c, d, a0, w = p.A, p.B, p.C, p.D, p.A0, p.omega

    def source(t: float, u: np.ndarray) -> np.ndarray:
        y, z = u
        return np.array([z, a0 * w * w * math.sin(w * t) - a * y - b * y**3 - c * z - d * z**3])

    rows = []
    for n in sizes:
        m = PECE(ds=(CaputoDerivative(Q), CaputoDerivative(Q)), control=make_fixed_controller(H, nsteps=n),
                 source=source, y0=(U0.copy(),), corrector_iterations=1)  # type: ignore[type-var]
        t0 = time.perf_counter()
        events = evolve(m, dtinit=H)  # type: ignore[type-var]
        ys = [ev.y.copy() for ev in events if isinstance(ev, StepCompleted)]
        wall = time.perf_counter() - t0
        u = np.array(ys)
        ref = _solve("direct", n)
        soe_wall, soe = _timed(functools.partial(_solve, "soe", n))
        row = {"n": n, "version": version, "method": "pycaputo.fode.caputo.PECE", "pycaputo_s": wall,
               "steps_returned": int(u.shape[0] - 1), "pycaputo_dev_vs_direct": _rel_dev(u, ref.u),
               "soe_s": soe_wall, "soe_dev_vs_direct": _rel_dev(soe.u, ref.u),
               "soe_speedup_vs_pycaputo": wall / soe_wall}
        if n in direct_rows and "direct_s" in direct_rows[n]:
            row["direct_s"] = direct_rows[n]["direct_s"]
        rows.append(row)
        print(f"pycaputo {version} PECE N={n:,d}: {wall:.2f} s, "
              f"dev vs direct {row['pycaputo_dev_vs_direct']:.1e} | soe {soe_wall:.4f} s, "
              f"dev {row['soe_dev_vs_direct']:.1e} | soe is x{wall / soe_wall:,.0f} faster", flush=True)
    return rows


def _warm_up() -> None:
    for method in ("direct", "fft", "soe"):
        _solve(method, 64)
    SuspensionPlant(_params(), None, h=PLANT_H).step(0.0, 0.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="20000,100000,1000000", help="comma-separated step counts")
    ap.add_argument("--direct-max", type=int, default=100_000, help="largest N for direct (O(N^2))")
    ap.add_argument("--pycaputo-max", type=int, default=20_000, help="largest N for pycaputo (O(N^2), numpy)")
    ap.add_argument("--plant-steps", type=int, default=10_000_000, help="SuspensionPlant.step() calls")
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--json", type=Path, help="write the results as JSON to this file")
    args = ap.parse_args(argv)
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    if args.quick:
        sizes, args.direct_max, args.pycaputo_max, args.plant_steps = [5000, 20000], 20000, 2000, 200_000
    info = {"python": sys.version.split()[0], "machine": platform.machine(), "cpus": os.cpu_count(),
            "loadavg_start": os.getloadavg(),
            "problem": f"suspension (paper parameters), q1=q2={Q}, h={H}, sine road, y0=z0=0",
            "note": "shared, noisy machine: ratios from the same run matter"}
    print(f"# {info['problem']}; load average {info['loadavg_start']}", flush=True)
    _warm_up()
    rows = bench_methods(sizes, args.direct_max)
    disc = _discretisation_error(min(sizes))
    print(f"scheme's own error at h={H} (|u_h - u_h/2|/max|u|, N={min(sizes):,d}): {disc:.1e}", flush=True)
    stepper = bench_stepper(min(args.plant_steps, 10_000_000))
    print(f"SoeStepper.step(): median {stepper['median_us_at_1e3']:.2f} us at n=1e3, "
          f"{list(stepper.values())[1]:.2f} us after run() to n={min(args.plant_steps, 10_000_000):.0e}; "
          f"modes {stepper['n_modes']}, {stepper['memory_bytes']} bytes", flush=True)
    plant = bench_plant(args.plant_steps)
    meds = ", ".join(f"n~{int(k):.0e}: {v:.2f} us" for k, v in plant["median_us_at_step"].items())
    print(f"SuspensionPlant.step() medians ({plant['steps']:,d} steps, {plant['wall_s']:.1f} s): {meds}; "
          f"max/min - 1 = {plant['max_over_min_minus_1']:+.1%}", flush=True)
    pyc_sizes = [n for n in sizes if n <= args.pycaputo_max] or [min(sizes)]
    pyc = bench_pycaputo(pyc_sizes, {r["n"]: r for r in rows})
    info["loadavg_end"] = os.getloadavg()
    result = {"info": info, "methods": rows, "discretisation_error_rel": disc, "stepper": stepper,
              "plant": plant, "pycaputo": pyc}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=args.json.parent, delete=False, suffix=".tmp") as fh:
            json.dump(result, fh, indent=2)
        os.replace(fh.name, args.json)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
