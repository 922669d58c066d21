"""Soak: millions of lockstep plant steps, bus-less controller core; per-step cost and RSS must stay flat.

The loop is the one of :func:`rig.reference.run_reference` (the lockstep rig without a bus), per sensor
period ``k``::

    SENSOR     = PlantCore.sensor_message()            (plant Encoder: DBC quantisation, E2E)
    (rej, f)   = Decoder.decode(SENSOR)                (controller side)
    out        = Controller.on_sensor(rej, f, t_k)     (controller.core)
    PlantCore.apply(Controller.encode(out, Encoder))   (plant Decoder -> actuator)
    PlantCore.advance()                                (``sensor_divisor`` SuspensionPlant steps)

A *plant step* is one ``SuspensionPlant.step`` (one internal step ``h``); a lockstep period is
``sensor_divisor`` plant steps. The run is cut into ``--windows`` equal windows of periods; for each
window we report the CPU time (``time.process_time``, so time the OS gave to other processes does
not count) and the wall time per plant step in ns, and the resident set size (RSS, MiB) at its end.

Flatness figures: ``cost_ratio = cpu_ns_per_step(last window) / cpu_ns_per_step(first window)`` and
``rss_ratio = rss(last window) / rss(first window)``; a leak or a per-step cost that grows with the
history (an unbounded buffer, a solver whose memory grows) shows as a ratio well above 1.

    .venv/bin/python benchmarks/soak_lockstep.py                  # 10^7 plant steps (10^6 periods)
    .venv/bin/python benchmarks/soak_lockstep.py --short --json   # 10^5 plant steps, JSON on stdout

Exit status: 0 when the run completed (the ratios are reported, not judged, unless ``--max-ratio``
is given: then 1 when either ratio exceeds it), 2 on a bad option.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SHORT_STEPS = 100_000
LONG_STEPS = 10_000_000


def rss_mib() -> float:
    """Current resident set size of this process in MiB (``/proc/self/statm``; psutil elsewhere)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):  # pragma: no cover - non-Linux
        import psutil

        return float(psutil.Process().memory_info().rss) / 2**20


@dataclass
class Window:
    """One window of the soak: ``periods`` lockstep periods, ``steps`` plant steps."""

    index: int
    periods: int
    steps: int
    cpu_ns_per_step: float
    wall_ns_per_step: float
    rss_mib: float


@dataclass
class SoakResult:
    """The soak's figures (see the module docstring for the ratios)."""

    plant_steps: int
    periods: int
    sensor_divisor: int
    h_s: float
    sim_time_s: float
    wall_s: float
    windows: list[Window] = field(default_factory=list)
    cost_ratio: float = math.nan
    rss_ratio: float = math.nan
    rss_max_mib: float = math.nan
    final_state: str = ""
    plant_rejects: dict[str, int] = field(default_factory=dict)
    commands: int = 0


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=None,
                    help=f"plant steps (SuspensionPlant.step calls; default {LONG_STEPS:.0e})")
    ap.add_argument("--short", action="store_true", help=f"CI size: {SHORT_STEPS:.0e} plant steps")
    ap.add_argument("--windows", type=int, default=10, help="windows the run is cut into (default 10)")
    ap.add_argument("--divisor", type=int, default=10, help="plant steps per sensor period (default 10)")
    ap.add_argument("--h", type=float, default=0.001, help="plant step h, s (default 0.001)")
    ap.add_argument("--K2", type=float, default=2.0, help="controller gain K2 (default 2)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    ap.add_argument("--max-ratio", type=float, default=None,
                    help="exit 1 when cost_ratio or rss_ratio exceeds this")
    args = ap.parse_args(argv)
    steps = args.steps if args.steps is not None else (SHORT_STEPS if args.short else LONG_STEPS)
    if not 1 <= args.divisor <= 10_000:
        ap.error(f"--divisor must be in 1..10000, got {args.divisor}")
    if not (math.isfinite(args.h) and 1e-6 <= args.h <= 0.1):
        ap.error(f"--h must be in [1e-6, 0.1] s, got {args.h!r}")
    if not 2 <= args.windows <= 1000:
        ap.error(f"--windows must be in 2..1000, got {args.windows}")
    if not args.windows * args.divisor <= steps <= 10**10:
        ap.error(f"--steps must be in [windows*divisor, 1e10], got {steps}")
    args.steps = steps
    return args


def run_soak(steps: int, windows: int, divisor: int, h: float, K2: float,
             progress: bool = False) -> SoakResult:
    """Run ``steps`` plant steps (rounded down to whole periods per window) and measure each window."""
    from bridge.codec import Decoder, Encoder
    from bridge.contract import load_contract
    from controller.config import ControllerConfig
    from controller.core import Controller
    from plant_sim.node import PlantConfig
    from plant_sim.plant_core import PlantCore

    contract = load_contract()
    pcfg = PlantConfig(h=h, sensor_divisor=divisor)
    core = PlantCore(pcfg, contract)
    ccfg = ControllerConfig(K2=K2, sensor_rate_hz=1.0 / (h * divisor))
    ctl = Controller(ccfg, contract)
    enc = Encoder(contract, corner=ccfg.corner)
    dec = Decoder(contract)
    period_ns = round(h * divisor * 1e9)
    per_window = steps // divisor // windows
    res = SoakResult(plant_steps=0, periods=0, sensor_divisor=divisor, h_s=h, sim_time_s=0.0, wall_s=0.0)
    # warm-up (numba JIT, first allocations): not measured
    for _ in range(200):
        out = ctl.on_sensor(*dec.decode(core.sensor_message()), core.k * period_ns)
        if out is not None:
            core.apply(ctl.encode(out, enc))
        core.advance()
    n0 = core.plant.n
    t_start = time.perf_counter()
    for w in range(windows):
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(per_window):  # the hot loop: the reference period, inline
            reject, frame = dec.decode(core.sensor_message())
            out = ctl.on_sensor(reject, frame, core.k * period_ns)
            if out is not None:
                core.apply(ctl.encode(out, enc))
                res.commands += 1
            core.advance()
        c1, t1 = time.process_time(), time.perf_counter()
        n_steps = per_window * divisor
        win = Window(w, per_window, n_steps, (c1 - c0) * 1e9 / n_steps, (t1 - t0) * 1e9 / n_steps, rss_mib())
        res.windows.append(win)
        if progress:
            print(f"soak_lockstep: window {w + 1}/{windows}: {win.cpu_ns_per_step:.0f} ns/step cpu, "
                  f"{win.wall_ns_per_step:.0f} ns/step wall, RSS {win.rss_mib:.1f} MiB", file=sys.stderr)
        if core.diverged:
            raise RuntimeError(f"plant diverged in window {w} (y = {core.y!r}, z = {core.z!r})")
    ctl.finish(core.k * period_ns)
    res.wall_s = time.perf_counter() - t_start
    res.plant_steps = core.plant.n - n0
    res.periods = per_window * windows
    res.sim_time_s = res.plant_steps * h
    first, last = res.windows[0], res.windows[-1]
    res.cost_ratio = last.cpu_ns_per_step / first.cpu_ns_per_step if first.cpu_ns_per_step > 0 else math.inf
    res.rss_ratio = last.rss_mib / first.rss_mib
    res.rss_max_mib = max(w.rss_mib for w in res.windows)
    res.final_state = ctl.state.name
    res.plant_rejects = core.reject_counts()
    return res


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    res = run_soak(args.steps, args.windows, args.divisor, args.h, args.K2, progress=not args.json)
    if args.json:
        print(json.dumps(asdict(res), indent=2))
    else:
        first, last = res.windows[0], res.windows[-1]
        print(f"soak_lockstep: {res.plant_steps} plant steps ({res.periods} periods, divisor "
              f"{res.sensor_divisor}, {res.sim_time_s:.0f} s simulated) in {res.wall_s:.1f} s wall")
        print(f"  per-step cost (cpu): first window {first.cpu_ns_per_step:.0f} ns, last "
              f"{last.cpu_ns_per_step:.0f} ns, ratio {res.cost_ratio:.3f}")
        print(f"  RSS: first window {first.rss_mib:.1f} MiB, last {last.rss_mib:.1f} MiB, max "
              f"{res.rss_max_mib:.1f} MiB, ratio {res.rss_ratio:.3f}")
        print(f"  controller final state {res.final_state}, commands {res.commands}, "
              f"plant rejects {res.plant_rejects or 'none'}")
    if args.max_ratio is not None and max(res.cost_ratio, res.rss_ratio) > args.max_ratio:
        print(f"soak_lockstep: FAIL: a ratio exceeds {args.max_ratio} (cost {res.cost_ratio:.3f}, "
              f"rss {res.rss_ratio:.3f})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
