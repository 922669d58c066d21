"""``mrhil view LOG.mcap``: show a log in Rerun (write an .rrd, spawn a viewer, or connect to one)."""

from __future__ import annotations

import argparse
import os

from bridge.cli import CommandError, UsageError

HELP = "show an MCAP log in Rerun: write FILE.rrd, or --spawn / --connect a viewer"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "view",
        help=HELP,
        description=HELP + ". With no target, writes LOG.rrd next to the log. The blueprint shows "
        "y, x, z, the feedback terms and the currents over time, the y-z phase portrait over a "
        "trailing window, the Poincaré section, the loop latency and the events. A damaged log "
        "(no footer) is shown as far as it survived.",
    )
    p.add_argument("log", metavar="LOG.mcap", help="an MCAP log written by mrhil")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--out", metavar="FILE.rrd", help="write a Rerun recording (default: LOG.rrd)")
    target.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer and stream to it")
    target.add_argument(
        "--connect",
        nargs="?",
        const="",
        metavar="URL",
        help="stream to a running viewer (default URL: rerun+http://127.0.0.1:9876/proxy)",
    )
    p.add_argument(
        "--poincare-period",
        type=float,
        metavar="S",
        help="strobe period of the Poincaré section in seconds (default: 2 pi / omega from the log metadata)",
    )
    p.add_argument("--app-id", default="mrhil", help="Rerun application id (default: mrhil)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bridge.mcap_log import LogError
    from bridge.views import log_mcap, mcap_to_rrd, open_recording

    if not os.path.isfile(args.log):
        raise UsageError(f"LOG {args.log!r} is not a file")
    if args.poincare_period is not None and not args.poincare_period > 0:
        raise UsageError(f"--poincare-period must be > 0, got {args.poincare_period!r}")
    try:
        if args.spawn or args.connect is not None:
            target = "spawn" if args.spawn else ("connect=" + args.connect if args.connect else "connect")
            rec = open_recording(target, app_id=args.app_id)
            report = log_mcap(rec, args.log, args.poincare_period)
            rec.flush()
            where = "the spawned viewer" if args.spawn else (args.connect or "the default viewer URL")
        else:
            out = args.out or os.path.splitext(args.log)[0] + ".rrd"
            if not out.endswith(".rrd"):
                raise UsageError(f"--out {out!r} must end in .rrd")
            report = mcap_to_rrd(args.log, out, app_id=args.app_id, poincare_period_s=args.poincare_period)
            where = out
    except LogError as err:
        raise CommandError(str(err)) from err
    except OSError as err:
        raise CommandError(f"cannot write the Rerun recording: {err}") from err
    counts = ", ".join(f"{t}={n}" for t, n in report.rows.items() if n)
    print(f"sent {args.log} to {where}: {counts or 'no plottable messages'}")
    if report.poincare_period_s is not None:
        print(f"Poincaré section: {report.poincare_points} points, period {report.poincare_period_s:.6g} s")
    if not report.log_complete:
        print("note: the log has no footer (damaged or still being written); shown as far as it survived")
    return 0
