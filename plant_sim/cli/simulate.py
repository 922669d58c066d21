"""``mrhil simulate``: integrate the suspension of Eq. 12 offline and save the trajectory.

Road grammar of ``--road`` (see :func:`plant_sim.model.roads.parse_road`)::

    sine                                   paper's A0 sin(ω t) with --A0/--omega (default)
    sine:A0,OMEGA                          explicit amplitude [m], angular frequency [rad/s]
    iso8608:CLASS[,speed=V][,seed=S][,length=L]   ISO 8608 class A-H, speed [m/s], seed, length [m]
    bump:HEIGHT,LENGTH[,speed=V][,start=T] one raised-cosine bump [m, m], speed [m/s], start [s]
    chirp:A,F0,F1,DURATION                 linear sweep: amplitude [m], F0 -> F1 [Hz] over DURATION [s]
    csv:PATH                               time,displacement table [s, m] (natural cubic spline)

--K1/--K2 are Eq. 12's offline feedback gains (``D^q1 y = z - K1 y``, ``... - K2 z``): model inputs of
this offline run. The HIL path never uses them; its gains come from the controller's config only.

Exit codes: 0 done, 1 diverged (partial result still saved) or a runtime failure, 2 bad value.
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING, Any

from bridge.cli import HelpFormatter, show_default
from plant_sim.cli.options import paper_default, paper_text

if TYPE_CHECKING:
    from plant_sim.model.params import SuspensionParams

PROGRESS_MIN_STEPS = 200_000
"""Runs with at least this many steps show a progress bar (on a terminal)."""

_PARAM_FIELDS = ("m", "k1", "k2", "c1", "c2", "A0", "omega", "K1", "K2", "q1", "q2")


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``simulate`` on the ``mrhil`` dispatcher."""
    p = subparsers.add_parser(
        "simulate",
        help="integrate the fractional-order suspension (Eq. 12) offline",
        description=__doc__,
        formatter_class=HelpFormatter,
    )
    g = p.add_argument_group("model (SI units; defaults: the paper's values)")
    show_default(g.add_argument("--q", type=float, default=None, help="both orders q1 = q2 in (0, 1]"),
                 lambda: f"the paper's q1 = {paper_default('q1'):g}, q2 = {paper_default('q2'):g}")
    for name, text in (("q1", "order of D^q1 y (overrides --q)"), ("q2", "order of D^q2 z (overrides --q)"),
                       ("omega", "sine road angular frequency, rad/s"), ("A0", "sine road amplitude, m"),
                       ("m", "sprung mass, kg"), ("k1", "linear stiffness, N/m"),
                       ("k2", "cubic stiffness, N/m^3"), ("c1", "linear damping, N s/m"),
                       ("c2", "cubic damping, N s^3/m^3"),
                       ("K1", "offline feedback gain of Eq. 12 on y, 1/s^q1 (model input)"),
                       ("K2", "offline feedback gain of Eq. 12 on z, 1/s^q2 (model input)")):
        show_default(g.add_argument(f"--{name}", type=float, default=None, help=text),
                     paper_text(name))
    g.add_argument("--road", default="sine", help="road excitation (grammar above; default: sine)")
    s = p.add_argument_group("solver")
    s.add_argument("--y0", type=float, default=0.0, help="initial relative displacement y(0), m")
    s.add_argument("--z0", type=float, default=0.0, help="initial velocity state z(0), m/s")
    s.add_argument("--h", type=float, default=0.01, help="step, s")
    s.add_argument("--t-end", type=float, default=600.0, help="end time, s")
    s.add_argument("--method", choices=("direct", "fft", "soe"), default="fft", help="solver")
    s.add_argument("--corrector-iterations", type=int, default=1, help="corrector evaluations per step")
    s.add_argument("--tol", type=float, default=1e-10, help="sum-of-exponentials tolerance (--method soe)")
    s.add_argument("--out", default=None, metavar="FILE",
                   help="save the trajectory to FILE.npz or FILE.csv (default: not saved)")
    s.add_argument("--no-progress", action="store_true", help="never show a progress bar")
    p.set_defaults(func=run)
    return p


def _params(args: argparse.Namespace) -> SuspensionParams:
    from bridge.cli import UsageError
    from plant_sim.model import ParameterError, SuspensionParams

    changes: dict[str, float] = {}
    if args.q is not None:
        changes["q1"] = changes["q2"] = args.q
    for name in _PARAM_FIELDS:
        value = getattr(args, name)
        if value is not None:
            changes[name] = value
    for name, value in changes.items():
        if not math.isfinite(value):
            raise UsageError(f"--{name} must be finite, got {value!r}")
    try:
        return SuspensionParams().replace(**changes)
    except ParameterError as err:
        raise UsageError(str(err)) from err


def run(args: argparse.Namespace) -> int:
    """Run the simulation; print a one-line summary; return the exit code."""
    from bridge.cli import CommandError, UsageError
    from plant_sim.errors import PlantSimInitializationError, PlantSimOperationError
    from plant_sim.model import ResultIOError, RoadError, parse_road, simulate

    params = _params(args)
    for name, value in (
        ("y0", args.y0),
        ("z0", args.z0),
        ("h", args.h),
        ("t-end", args.t_end),
        ("tol", args.tol),
    ):
        if not math.isfinite(value):
            raise UsageError(f"--{name} must be finite, got {value!r}")
    if not args.h > 0.0:
        raise UsageError(f"--h must be > 0, got {args.h!r}")
    if not args.t_end >= args.h:
        raise UsageError(f"--t-end must be at least one step --h={args.h!r}, got {args.t_end!r}")
    if args.corrector_iterations < 1:
        raise UsageError(f"--corrector-iterations must be >= 1, got {args.corrector_iterations!r}")
    if not args.tol > 0.0:
        raise UsageError(f"--tol must be > 0, got {args.tol!r}")
    if args.out is not None and not args.out.lower().endswith((".npz", ".csv")):
        raise UsageError(f"--out {args.out!r} must end in .npz or .csv")
    try:
        road = parse_road(args.road)
    except RoadError as err:
        raise UsageError(f"--road: {err}") from err

    n_steps = round(args.t_end / args.h)
    from bridge.cli.config import refuse_if_too_big

    # the result (t, y, z, x, f) and the solver's history (u and F(u), 2 components each, FFT-padded):
    # about 12 float64 per step; refused with the estimate before anything is allocated
    refuse_if_too_big(96.0 * (n_steps + 1),
                      f"--t-end {args.t_end:g} / --h {args.h:g} = {n_steps + 1:.3g} steps",
                      "shorten --t-end or raise --h")
    bar = None
    progress = None
    if not args.no_progress and n_steps >= PROGRESS_MIN_STEPS:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, unit="step", unit_scale=True, disable=None, desc="simulate", leave=False)

        def progress(done: int, total: int) -> None:
            bar.update(done - bar.n)

    try:
        res = simulate(params, road, args.y0, args.z0, args.h, args.t_end, args.method,
                       corrector_iterations=args.corrector_iterations, soe_tol=args.tol,
                       progress=progress)  # fmt: skip
    except PlantSimInitializationError as err:
        raise UsageError(str(err)) from err
    except PlantSimOperationError as err:
        raise CommandError(str(err)) from err
    finally:
        if bar is not None:
            bar.close()

    saved = ""
    if args.out is not None:
        try:
            res.save(args.out)
        except ResultIOError as err:
            raise CommandError(str(err)) from err
        saved = f" -> {args.out}"
    qtxt = f"q1={params.q1:g} q2={params.q2:g}"
    if res.status != "ok":
        print(
            f"simulate: DIVERGED ({res.message}) {qtxt} method={res.method} road={res.road}; "
            f"partial result t=0..{res.t[-1]:g} s{' saved' + saved if saved else ''}"
        )
        return 1
    print(
        f"simulate: ok {qtxt} method={res.method} road={res.road} steps={res.n_done} h={res.h:g} s "
        f"t_end={res.t[-1]:g} s y=[{res.y.min():.4g},{res.y.max():.4g}] m "
        f"x=[{res.x.min():.4g},{res.x.max():.4g}] m wall={res.wall_time_s:.3g} s{saved}"
    )
    return 0
