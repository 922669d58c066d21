"""``mrhil analyze``: classification, bifurcation sweeps, parameter ranges, gain maps, the paper report.

    mrhil analyze classify    [model options] [--t-end S] [--transient S] [--json]
    mrhil analyze bifurcation --param NAME --start A --stop B --num N [--scheduler tcp://H:P] --out DIR
    mrhil analyze ranges      --param NAME --start A --stop B --num N --out DIR
    mrhil analyze gains       --K1-range A B N --K2-range A B N --out DIR
    mrhil analyze paper       --out DIR [--quick]

``--K1``/``--K2`` and ``gains``' K1 x K2 grid are Eq. 12's offline feedback gains (``D^q1 y = z - K1 y``,
``... - K2 z``): model inputs of these offline analyses. The HIL path never uses them; its gains come from
the controller's config only.

Heavy imports (numba kernels, matplotlib, dask) happen inside the handlers.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.cli import HelpFormatter, show_default
from bridge.strict_json import dumps
from plant_sim.cli.options import paper_default, paper_text

if TYPE_CHECKING:
    from plant_sim.model.params import SuspensionParams

MODEL_FIELDS = ("m", "k1", "k2", "c1", "c2", "A0", "omega", "K1", "K2", "q1", "q2")
MODEL_HELP = {"m": "sprung mass, kg", "k1": "linear stiffness, N/m", "k2": "cubic stiffness, N/m^3",
              "c1": "linear damping, N s/m", "c2": "cubic damping, N s^3/m^3", "A0": "sine road amplitude, m",
              "omega": "sine road angular frequency, rad/s", "q1": "order of D^q1 y", "q2": "order of D^q2 z"}


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from err
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from err
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return v


def add_model_args(p: argparse.ArgumentParser, t_end: float = 600.0, transient: float = 200.0,
                   method: str = "fft") -> None:
    """Model and run options as in ``mrhil simulate`` (defaults: the paper's values). No ``--road``:
    the analyses need the periodic sine road (section once per period, Lyapunov of Eq. 12)."""
    g = p.add_argument_group("model (SI units; defaults are the paper's)")
    show_default(g.add_argument("--q", type=_finite_float,
                                help="both orders q1 = q2 (--q1/--q2 override it)"),
                 lambda: f"the paper's q1 = {paper_default('q1'):g}, q2 = {paper_default('q2'):g}")
    for name in MODEL_FIELDS:
        hint = (f"offline feedback gain {name} of Eq. 12 (model input)" if name in ("K1", "K2")
                else MODEL_HELP.get(name))
        show_default(g.add_argument(f"--{name}", type=_finite_float, default=None, help=hint),
                     paper_text(name))
    r = p.add_argument_group("run")
    r.add_argument("--y0", type=_finite_float, default=0.0, help="initial y, m")
    r.add_argument("--z0", type=_finite_float, default=0.0, help="initial z, m/s")
    r.add_argument("--h", type=_finite_float, default=0.01, help="step, s")
    r.add_argument("--t-end", type=_finite_float, default=t_end, help="run length, s")
    r.add_argument("--transient", type=_finite_float, default=transient, help="transient discarded, s")
    r.add_argument("--method", choices=("direct", "fft", "soe"), default=method, help="solver")


def params_from_args(args: argparse.Namespace) -> SuspensionParams:
    """SuspensionParams from the options; raises UsageError naming a bad value."""
    from bridge.cli import UsageError
    from plant_sim.model import SuspensionParams

    changes: dict[str, float] = {}
    if getattr(args, "q", None) is not None:
        changes["q1"] = changes["q2"] = args.q
    changes.update({n: getattr(args, n) for n in MODEL_FIELDS if getattr(args, n, None) is not None})
    try:
        return SuspensionParams(**changes)
    except ValueError as err:
        raise UsageError(str(err)) from err


def _settings(args: argparse.Namespace, lyapunov: bool) -> Any:
    from bridge.cli import UsageError
    from plant_sim.analysis.sweep import SweepSettings

    if not (args.h > 0):
        raise UsageError(f"--h {args.h} must be > 0")
    if not (args.t_end > args.transient >= 0):
        raise UsageError(f"need --t-end > --transient >= 0, got {args.t_end} and {args.transient}")
    return SweepSettings(y0=args.y0, z0=args.z0, h=args.h, t_end=args.t_end, transient_s=args.transient,
                         method=args.method, lyapunov=lyapunov)


def _add_sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="local processes (default: all CPUs)")
    p.add_argument("--scheduler", default=None,
                   help="Dask distributed scheduler, tcp://HOST:PORT (default: none, local processes)")
    p.add_argument("--no-resume", action="store_true", help="discard the checkpoint and start over")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--lyapunov", action="store_true", help="also compute the Lyapunov exponent per point")


def _add_param_range(p: argparse.ArgumentParser) -> None:
    p.add_argument("--param", required=True, help="q, q1, q2, omega, k1, k2, c1, c2, K1, K2, A0 or m")
    p.add_argument("--start", type=_finite_float, required=True)
    p.add_argument("--stop", type=_finite_float, required=True)
    p.add_argument("--num", type=_positive_int, required=True)


def sub_parser(sub: Any, name: str, text: str) -> argparse.ArgumentParser:
    """One ``mrhil analyze NAME`` parser (its --help shows the defaults)."""
    parser: argparse.ArgumentParser = sub.add_parser(name, help=text, formatter_class=HelpFormatter)
    return parser


def add_subparser(subparsers: Any) -> None:
    """Register ``mrhil analyze`` and its sub-commands."""
    top = subparsers.add_parser(
        "analyze", help="classify motion, bifurcation sweeps, ranges, gains, paper report",
        description=__doc__, formatter_class=HelpFormatter,
    )
    sub = top.add_subparsers(dest="analyze_cmd", metavar="ANALYSIS")
    top.set_defaults(func=_no_analysis, analyze_parser=top)

    p = sub_parser(sub, "classify", "classify the motion of one parameter set (with its evidence)")
    add_model_args(p)
    p.add_argument("--no-lyapunov", action="store_true", help="skip the Lyapunov exponent")
    p.add_argument("--no-separation", action="store_true", help="skip the two-trajectory separation")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--from", dest="from_file", type=Path, default=None, metavar="FILE",
                   help="classify a saved trajectory (mrhil simulate --out .npz/.csv) instead of simulating; "
                        "the Lyapunov exponent is then estimated from the data (default: simulate)")
    p.set_defaults(func=run_classify)

    p = sub_parser(sub, "bifurcation", "bifurcation diagram in one parameter (PNG, CSV, JSON, .rrd)")
    _add_param_range(p)
    add_model_args(p, method="soe")
    _add_sweep_args(p)
    p.add_argument("--rerun", action="store_true", help="also write bifurcation.rrd (Rerun)")
    p.set_defaults(func=run_bifurcation)

    p = sub_parser(sub, "ranges", "intervals of each motion class along one parameter")
    _add_param_range(p)
    add_model_args(p, method="soe")
    _add_sweep_args(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run_ranges)

    p = sub_parser(sub, "gains", "K1 x K2 map of Eq. 12's offline feedback gains, smallest period-1")
    p.add_argument("--K1-range", nargs=3, metavar=("START", "STOP", "NUM"), required=True)
    p.add_argument("--K2-range", nargs=3, metavar=("START", "STOP", "NUM"), required=True)
    p.add_argument("--margin", type=int, default=1, help="grid cells of period-1 required around")
    add_model_args(p, method="soe")
    _add_sweep_args(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run_gains)

    p = sub_parser(sub, "paper", "reproduce the paper's Sections 4-5: figures and DIR/report.md")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--quick", action="store_true", help="reduced sweeps and run lengths (CI)")
    p.add_argument("--workers", type=_positive_int, default=None, help="local processes (default: all CPUs)")
    p.add_argument("--scheduler", default=None,
                   help="Dask distributed scheduler, tcp://HOST:PORT (default: none, local processes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_paper)


def _no_analysis(args: argparse.Namespace) -> int:
    args.analyze_parser.print_help()
    return 2


def _json_default(o: Any) -> Any:
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)


def run_classify(args: argparse.Namespace) -> int:
    from bridge.cli import UsageError
    from plant_sim.analysis.classify import classify

    if args.from_file is not None:
        r = _classify_file(args)
    else:
        params = params_from_args(args)
        _settings(args, False)
        try:
            r = classify(params, None, args.y0, args.z0, args.h, args.t_end, args.transient, args.method,
                         lyapunov=not args.no_lyapunov, separation=not args.no_separation)
        except ValueError as err:
            raise UsageError(str(err)) from err
    d = r.to_dict()
    if args.json:
        print(dumps(d, default=_json_default))
        return 0
    sep = d["separation"] or {}
    spec = d["spectrum"] or {}
    lines = [
        f"class: {d['class']}" + (f" (period {d['period']})" if d["period"] else ""),
        f"  Lyapunov exponent: {_fmt(d['lyapunov'])} 1/s",
        f"  0-1 test K: {_fmt(d['zero_one_K'])}",
        f"  separation growth: {_fmt(sep.get('growth_rate_per_s'))} 1/s (final {_fmt(sep.get('final'))})",
        f"  section: {d['section_points']} distinct of {d['n_section']} points",
        f"  spectrum: harmonic {_fmt(spec.get('harmonic_fraction'))}, subharmonic "
        f"{_fmt(spec.get('subharmonic_fraction'))}, other {_fmt(spec.get('broadband_fraction'))}",
        f"  amplitude of x: {_fmt(d['amplitude_m'])} m",
        f"  settings: {_settings_line(args)}",
    ]
    lines += [f"  note: {n}" for n in d["notes"]]
    print("\n".join(lines))
    return 0


def _settings_line(args: argparse.Namespace) -> str:
    if args.from_file is not None:
        return f"from {args.from_file}, transient={args.transient}"
    return (f"y0={args.y0} z0={args.z0} h={args.h} t_end={args.t_end} transient={args.transient} "
            f"method={args.method}")


def _classify_file(args: argparse.Namespace) -> Any:
    """classify_series on a saved SimulationResult (ω from --omega or the file's parameters)."""
    from bridge.cli import CommandError
    from plant_sim.analysis.classify import classify_series
    from plant_sim.model import SimulationResult

    try:
        res = SimulationResult.load(args.from_file)
    except (OSError, ValueError) as err:
        raise CommandError(f"cannot read {args.from_file}: {err}") from err
    omega = args.omega if args.omega is not None else float(res.params.omega)
    lyap = None if args.no_lyapunov else "data"
    r = classify_series(res.t, res.y, res.z, omega, args.transient, lyapunov=lyap, x=res.x, status=res.status)
    r.settings.update({"source": str(args.from_file), "params": res.params.as_dict(), "h": res.h,
                       "method": res.method})
    return r


def _fmt(v: Any) -> str:
    return "n/a" if v is None else f"{v:.4g}"


def _sweep_common(args: argparse.Namespace) -> tuple[Any, Any]:
    from bridge.cli import UsageError
    from plant_sim.analysis.sweep import check_param

    params = params_from_args(args)
    settings = _settings(args, args.lyapunov)
    if hasattr(args, "param"):
        try:
            check_param(args.param)
        except ValueError as err:
            raise UsageError(str(err)) from err
        if args.stop < args.start:
            raise UsageError(f"--stop {args.stop} must be >= --start {args.start}")
    return params, settings


def run_bifurcation(args: argparse.Namespace) -> int:
    from bridge.cli import CommandError, UsageError
    from plant_sim.analysis.bifurcation import bifurcation, linspace_values
    from plant_sim.analysis.sweep import SchedulerError

    params, settings = _sweep_common(args)
    try:
        res = bifurcation(args.param, linspace_values(args.start, args.stop, args.num), params, settings,
                          args.out, args.workers, args.scheduler, not args.no_resume, not args.no_progress,
                          rerun=args.rerun, title=f"x-{args.param} bifurcation diagram")
    except ValueError as err:
        raise UsageError(str(err)) from err
    except SchedulerError as err:
        raise CommandError(str(err)) from err
    except OSError as err:
        raise CommandError(f"cannot write to {args.out}: {err}") from err
    counts: dict[str, int] = {}
    for c in res.classes():
        counts[c] = counts.get(c, 0) + 1
    print(f"{args.param}: {len(res.values)} values; classes {counts}; wrote {', '.join(res.files.values())}")
    return 0


def run_ranges(args: argparse.Namespace) -> int:
    from bridge.cli import CommandError, UsageError
    from plant_sim.analysis.ranges import Interval, find_ranges, format_intervals
    from plant_sim.analysis.sweep import SchedulerError

    params, settings = _sweep_common(args)
    try:
        doc = find_ranges(args.param, args.start, args.stop, args.num, params, settings, args.out,
                          args.workers, args.scheduler, not args.no_progress, not args.no_resume)
    except ValueError as err:
        raise UsageError(str(err)) from err
    except SchedulerError as err:
        raise CommandError(str(err)) from err
    if args.json:
        print(dumps(doc, default=_json_default))
    else:
        print(format_intervals(args.param, [Interval(**i) for i in doc["intervals"]], doc["resolution"]))
        print(format_intervals(args.param + " (grouped)", [Interval(**i) for i in doc["grouped"]],
                               doc["resolution"]))
    return 0


def _range3(name: str, vals: list[str]) -> list[float]:
    from bridge.cli import UsageError
    from plant_sim.analysis.bifurcation import linspace_values

    try:
        a, b, n = float(vals[0]), float(vals[1]), int(vals[2])
    except ValueError as err:
        raise UsageError(f"{name} {' '.join(vals)}: expected START STOP NUM") from err
    if n < 1 or b < a:
        raise UsageError(f"{name} {' '.join(vals)}: need NUM >= 1 and STOP >= START")
    return linspace_values(a, b, n)


def run_gains(args: argparse.Namespace) -> int:
    from bridge.cli import UsageError
    from plant_sim.analysis.gains import gain_map

    params, settings = _sweep_common(args)
    if args.margin < 0:
        raise UsageError(f"--margin {args.margin} must be >= 0")
    from bridge.cli import CommandError
    from plant_sim.analysis.sweep import SchedulerError, SweepError

    try:
        gm = gain_map(params, _range3("--K1-range", args.K1_range), _range3("--K2-range", args.K2_range),
                      settings, args.out, args.margin, args.workers, args.scheduler, not args.no_progress,
                      not args.no_resume)
    except SweepError as err:
        raise UsageError(str(err)) from err
    except SchedulerError as err:
        raise CommandError(str(err)) from err
    if args.json:
        print(dumps(gm.to_dict(), default=_json_default))
    else:
        s = gm.suggestion
        if s is None:
            print(f"no period-1 cell with a {args.margin}-cell period-1 margin in the grid")
        else:
            print(f"smallest period-1 gains with a {args.margin}-cell margin: K1={s['K1']:.6g}, "
                  f"K2={s['K2']:.6g} (amplitude {_fmt(s['amplitude_m'])} m)")
        print("class map (rows K2, columns K1):")
        print("  K2 \\ K1 " + " ".join(f"{k:>10.4g}" for k in gm.k1_values))
        for k2, row in zip(gm.k2_values, gm.classes, strict=True):
            print(f"  {k2:>8.4g} " + " ".join(f"{c:>10.10s}" for c in row))
        print(f"wrote {', '.join(gm.files.values())}")
    return 0


def run_paper(args: argparse.Namespace) -> int:
    from bridge.cli import CommandError, UsageError
    from plant_sim.analysis.report import generate_report
    from plant_sim.analysis.sweep import SchedulerError, SweepError

    try:
        path = generate_report(args.out, quick=args.quick, workers=args.workers, scheduler=args.scheduler,
                               progress=not args.no_progress)
    except SweepError as err:
        raise UsageError(str(err)) from err
    except SchedulerError as err:
        raise CommandError(str(err)) from err
    except OSError as err:
        raise CommandError(f"cannot write the report to {args.out}: {err}") from err
    print(f"wrote {path}", file=sys.stdout)
    return 0
