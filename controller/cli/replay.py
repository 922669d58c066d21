"""``mrhil replay LOG.mcap``: the three replay modes.

    mrhil replay LOG.mcap --bus SPEC [--speed X] [--id-map OLD=NEW,...] [--ids ID,...]
                          [--start S] [--end S]                      mode 1: onto a bus
    mrhil replay LOG.mcap --controller [--K1 X --K2 X ...]           mode 2: through the controller,
                                                                      bit-for-bit, first divergence
    mrhil replay LOG.mcap --rerun FILE.rrd|spawn|connect[=URL]       mode 3: into Rerun

Mode 2 exits 0 when the replayed commands are bit-identical to the recorded ones, 1 when they
diverge (the first divergence is printed) - unless settings were changed ("what if"), where a
divergence is the expected answer and the exit status is 0.
"""

from __future__ import annotations

import argparse
import os
from typing import TYPE_CHECKING, Any

from bridge.cli import HelpFormatter
from bridge.strict_json import dumps
from controller.cli.control import add_config_args, config_from_args

if TYPE_CHECKING:
    from bridge.contract import Contract


def _int(text: str) -> int:
    return int(text, 0)


def _id_map(text: str) -> dict[int, int]:
    from bridge.cli import UsageError

    out: dict[int, int] = {}
    for part in filter(None, text.split(",")):
        old, sep, new = part.partition("=")
        try:
            if not sep:
                raise ValueError(part)
            out[_int(old)] = _int(new)
        except ValueError:
            raise UsageError(f"--id-map entries must be OLD=NEW (ints, 0x.. allowed), got {part!r}") from None
    return out


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("replay", help="replay a log onto a bus, through the controller or into Rerun",
                              description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("log", metavar="LOG.mcap")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--bus", metavar="SPEC", help="mode 1: replay the raw frames onto this bus")
    mode.add_argument("--controller", action="store_true", help="mode 2: replay through the controller")
    mode.add_argument("--rerun", metavar="TARGET", help="mode 3: FILE.rrd, spawn or connect[=URL]")
    g1 = p.add_argument_group("mode 1 (onto a bus)")
    g1.add_argument("--speed", type=float, default=1.0,
                    help="1 real time, 2 twice as fast, 0 as fast as possible")
    g1.add_argument("--id-map", default="", metavar="OLD=NEW,...",
                    help="remap arbitration ids (default: none)")
    g1.add_argument("--ids", default="", metavar="ID,...", help="replay only these (log) ids (default: all)")
    g1.add_argument("--start", type=float, metavar="S",
                    help="window start, s after the first frame (default: the first frame)")
    g1.add_argument("--end", type=float, metavar="S",
                    help="window end (exclusive), s after the first frame (default: the last frame)")
    g1.add_argument("--directions", default="rx,tx", help="recorded directions to send (rx,tx)")
    g2 = p.add_argument_group("mode 2 (through the controller): settings change the recorded ones")
    add_config_args(g2, defaults="the recorded configuration's")  # type: ignore[arg-type]
    g2.add_argument("--dbc", metavar="FILE", help="contract (default: the DBC attached to the log)")
    g2.add_argument("--segment", metavar="NAME",
                    help="replay only this segment of an mrhil hil log (default: every segment)")
    g2.add_argument("--key", metavar="FILE", default=None,
                    help="the run's SecOC key, for a log recorded with authenticated frames: only the SENSOR "
                         "frames the live controller verified are replayed (docs/security.md) "
                         "(default: none)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bridge.cli import CommandError, UsageError

    if not os.path.exists(args.log):
        raise UsageError(f"log {args.log!r} does not exist")
    if args.bus:
        return _mode_bus(args, CommandError, UsageError)
    if args.controller:
        return _mode_controller(args, CommandError, UsageError)
    return _mode_rerun(args, CommandError, UsageError)


def _mode_bus(args: argparse.Namespace, CommandError: type[Exception],
              UsageError: type[Exception]) -> int:
    from bridge.replay import ReplayError, ReplayLogError, replay_onto_bus
    from bridge.signals import StopSignals

    try:
        ids = [_int(t) for t in filter(None, args.ids.split(","))] or None
    except ValueError:
        raise UsageError(f"--ids must be a comma-separated list of ids, got {args.ids!r}") from None
    id_map = _id_map(args.id_map)
    with StopSignals("mrhil replay") as signals:  # SIGTERM -> exit 0, SIGINT -> 130, report printed
        try:
            report = replay_onto_bus(args.log, args.bus, speed=args.speed, id_map=id_map,
                                     id_filter=ids, start_s=args.start, end_s=args.end,
                                     directions=tuple(filter(None, args.directions.split(","))),
                                     stop=signals.event)
        except ReplayLogError as err:  # an unreadable log: a runtime failure (exit 1), not usage
            raise CommandError(str(err)) from err
        except ReplayError as err:
            raise UsageError(str(err)) from err
        except Exception as err:
            raise CommandError(str(err)) from err
    print(dumps(report.__dict__, default=str) if args.json else report.summary())
    if signals.stopped and not args.json:
        print(signals.note())
    return signals.exit_code()


def _mode_controller(args: argparse.Namespace, CommandError: type[Exception],
                     UsageError: type[Exception]) -> int:
    from bridge.contract import load_contract
    from controller.errors import ConfigError, ControllerError
    from controller.replay import replay_through_controller

    # the flags are changes on top of the recorded configuration (config_from_args is only used to
    # validate them and collect which were given)
    _, changes = config_from_args(args)
    from bridge.cli.key import check_key_option

    check_key_option(args.key)  # a refused key file: exit 2 naming it, before the log is read
    cfg = None
    if args.config:
        from controller.config import load_config

        try:
            cfg = load_config(args.config)
        except ConfigError as err:
            raise UsageError(str(err)) from err
    contract: Contract | None = None
    if args.dbc:
        try:
            contract = load_contract(dbc_path=args.dbc)
        except Exception as err:
            raise UsageError(f"cannot load the contract: {err}") from err
    try:
        report = replay_through_controller(args.log, config=cfg, changes=changes, contract=contract,
                                           segment=args.segment, key_file=args.key)
    except ConfigError as err:
        raise UsageError(str(err)) from err
    except ControllerError as err:
        raise CommandError(str(err)) from err
    if args.json:
        d = {k: v for k, v in report.__dict__.items() if k not in ("config", "first_divergence")}
        d["first_divergence"] = None if report.first_divergence is None else report.first_divergence.__dict__
        d["config"] = report.config.to_dict()
        print(dumps(d, default=str))
    else:
        print(report.summary())
        print(f"configuration: {report.config_source}")
    _warn_if_damaged(args.log)
    if report.identical or changes:
        return 0
    return 1


def _warn_if_damaged(path: str) -> None:
    """A warning on stderr when ``path`` was not read whole (damaged chunks skipped, or no footer)."""
    import sys

    from bridge.mcap_log import LogError, LogReader

    try:
        with LogReader(path) as reader:
            complete = reader.complete
    except LogError:
        return
    if not complete:
        print(f"mrhil replay: warning: {path} is damaged or has no footer: replayed what survived "
              "(damaged chunks skipped; `mrhil record --recover` says how much was lost)", file=sys.stderr)


def _mode_rerun(args: argparse.Namespace, CommandError: type[Exception],
                UsageError: type[Exception]) -> int:
    from bridge import views, views_mcap
    from bridge.mcap_log import LogError

    target = args.rerun
    try:
        if target.endswith(".rrd"):
            report = views_mcap.mcap_to_rrd(args.log, target)
        else:
            rec = views.open_recording(target)
            report = views_mcap.log_mcap(rec, args.log)
            rec.flush()
    except LogError as err:  # a damaged or foreign log: the message names the file and the problem
        raise CommandError(str(err)) from err
    except ValueError as err:
        raise UsageError(str(err)) from err
    except Exception as err:
        raise CommandError(f"cannot view {args.log!r}: {err}") from err
    rows = ", ".join(f"{k} {v}" for k, v in report.rows.items() if v)
    print(f"logged {args.log} into Rerun ({target}): {rows}; {report.poincare_points} Poincaré points")
    return 0
