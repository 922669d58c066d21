"""``mrhil record``: record a live bus to MCAP, recover a damaged log, import/export other formats."""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import TYPE_CHECKING, Any

from bridge.cli import CommandError, HelpFormatter, UsageError
from bridge.cli.service import add_rotation_args

if TYPE_CHECKING:
    from bridge.mcap_log import Recorder

# ``--recover`` exit codes (the dispatcher's own: 1 a runtime failure such as an unwritable copy, 2 usage)
EXIT_RECOVERED = 0  # damaged but messages survived: a repaired copy was written
EXIT_INTACT = 3  # a complete file: nothing to recover, nothing written
EXIT_UNRECOVERABLE = 4  # not an MCAP file, or not one message survived: nothing written

HELP = "record a CAN bus to MCAP; --recover a damaged log; --import/--export candump .log, .asc, .blf"

EPILOG = """\
modes:
  mrhil record --bus SPEC --out FILE.mcap [--duration S] [--rotate-mb MB] [--rotate-s S]
  mrhil record --config FILE.toml [--out FILE.mcap] [--duration S]
      record the contract's frames (raw, both directions as seen, plus decoded signals) from a
      live bus until --duration elapses or Ctrl-C / SIGTERM (exit 130 / 0); the DBC is attached
      to the log. While recording the file is FILE.mcap.part; it is renamed when the recording is
      closed. A run that could not finish its file exits 1 and says what is on disk.
      --config: the bus is its [bus] table (opened with exactly those settings: use_rc_files
      holds), the contract its [contract] (DBC, id overrides, FD), --out its [record] path and the
      rotation its [record] rotate_bytes / rotate_s; the flags given win. --rotate-mb / --rotate-s
      split the log into FILE-000.mcap, FILE-001.mcap, ... (no frame lost or doubled at a split).
  mrhil record --recover FILE [--out REPAIRED]
      read a truncated or damaged log (e.g. FILE.mcap.part after a crash) and write a repaired
      copy (default: FILE without .part, or FILE.recovered.mcap); prints how much was lost.
      An existing copy is never replaced without --force.
      Exit status: 0 recovered (a repaired copy written), 3 intact (a complete file: nothing to
      recover, nothing written), 4 unrecoverable (not an MCAP file, or no message survived:
      nothing written), 1 the copy could not be written (or exists: --force), 2 no such file.
  mrhil record --import X.log|X.asc|X.blf --out Y.mcap [--force]
      convert a python-can log (candump, Vector ASC/BLF) to MCAP, decoding contract frames.
      Lines that do not parse are skipped, counted and quoted (with line numbers); a file that
      ends early is a warning with the byte offset. An existing Y.mcap is replaced only with
      --force, and only by a complete file.
  mrhil record --export X.mcap --out Y.log|Y.asc|Y.blf
      write the raw frames of an MCAP log in a python-can format (chosen by the suffix).

bus SPEC examples: virtual:hil, socketcan:vcan0, pcan:PCAN_USBBUS1,bitrate=500000
"""


def add_subparser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "record",
        help=HELP,
        description=HELP,
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--bus", metavar="SPEC", help="record from this bus (see bus SPEC below)")
    mode.add_argument("--config", metavar="FILE.toml",
                      help="record from the [bus] of this vehicle configuration (with its [contract]; "
                           "--out defaults to its [record] path)")
    mode.add_argument("--recover", metavar="FILE", help="repair a truncated/damaged MCAP log")
    mode.add_argument("--import", dest="import_path", metavar="FILE", help="convert a .log/.asc/.blf to MCAP")
    mode.add_argument(
        "--export", dest="export_path", metavar="FILE.mcap", help="convert MCAP to .log/.asc/.blf"
    )
    p.add_argument("--out", metavar="FILE",
                   help="output file (required except with --recover; default there: FILE without .part, "
                        "or FILE.recovered.mcap)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop recording after S seconds (default: until Ctrl-C / SIGTERM)")
    p.add_argument("--dbc", metavar="PATH", help="DBC file of the contract (default: the config's [contract] "
                   "dbc, else the packaged one)")
    add_rotation_args(p)
    p.add_argument("--force", action="store_true",
                   help="--import / --recover: replace an existing output file (only by a complete one)")
    p.add_argument("--all-ids", action="store_true", help="record every frame, not only the contract's ids")
    p.add_argument("--no-decode", action="store_true", help="record raw frames only")
    p.add_argument(
        "--direction",
        choices=("rx", "tx"),
        default="rx",
        help="direction recorded for frames seen on the bus (default: rx)",
    )
    p.set_defaults(func=run)


def _contract(args: argparse.Namespace) -> Any:
    from bridge.contract import load_contract
    from bridge.errors import ContractError

    if getattr(args, "contract", None) is not None:
        return args.contract  # the --config's [contract], loaded and validated with the file
    try:
        return load_contract(dbc_path=args.dbc) if args.dbc else load_contract()
    except ContractError as err:
        raise UsageError(str(err)) from err


def run(args: argparse.Namespace) -> int:
    from bridge.cli.service import rotation_from_args

    record = None
    args.bus_target = args.bus
    if getattr(args, "config", None):  # the whole file validated before the bus is opened
        from bridge.cli.config import load_for_command
        from bridge.settings import Override

        settings = load_for_command(args.config, {"contract.dbc": Override(args.dbc, "--dbc")} if args.dbc
                                    else None)
        args.bus_target = settings.bus  # the settings themselves: use_rc_files and config_context hold
        args.bus = settings.bus.spec()
        args.out = args.out or settings.record.path
        args.contract = settings.contract()
        record = settings.record
    args.rotate_bytes, args.rotate_s = rotation_from_args(args, record)
    if args.recover:
        return _recover(args)
    if not args.out:
        raise UsageError("--out FILE is required with --bus, --import and --export")
    if args.import_path:
        return _import(args)
    if args.export_path:
        return _export(args)
    return _record(args)


def _recover(args: argparse.Namespace) -> int:
    """``--recover FILE``: diagnose first; write a repaired copy only of a damaged file that has
    messages to save. Returns EXIT_RECOVERED, EXIT_INTACT or EXIT_UNRECOVERABLE."""
    from bridge.mcap_log import LogError
    from bridge.mcap_log.recover import Condition, diagnose, recover

    if not os.path.isfile(args.recover):
        raise UsageError(f"--recover {args.recover!r} is not a file")
    try:
        diagnosis = diagnose(args.recover)
        if diagnosis.condition is Condition.INTACT:
            print(diagnosis.summary())
            return EXIT_INTACT
        if diagnosis.condition is Condition.UNRECOVERABLE:
            print(diagnosis.summary())
            return EXIT_UNRECOVERABLE
        report = recover(args.recover, args.out, force=args.force)
    except LogError as err:
        raise CommandError(str(err)) from err
    print(f"{diagnosis.summary()}\n{report.summary()}")
    return EXIT_RECOVERED


def _import(args: argparse.Namespace) -> int:
    from bridge.formats import FormatError, import_frames
    from bridge.mcap_log import LogError

    contract = None if args.no_decode else _contract(args)
    try:
        report = import_frames(args.import_path, args.out, contract=contract, force=args.force)
    except (FormatError, LogError) as err:
        raise CommandError(str(err)) from err
    for line in report.warnings():
        print(f"mrhil record: warning: {line}", file=sys.stderr)
    print(
        f"imported {report.frames} frames from {report.source} into {report.out_path} "
        f"({report.decoded} decoded; rejected {report.rejected or 0}; "
        f"{report.bad_lines} unreadable line(s) skipped)"
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from bridge.formats import FormatError, export_log

    try:
        report = export_log(args.export_path, args.out)
    except FormatError as err:
        raise CommandError(str(err)) from err
    for line in report.warnings():
        print(f"mrhil record: warning: {line}", file=sys.stderr)
    print(f"exported {report.frames} frames from {args.export_path} to {args.out}")
    return 0


def _record(args: argparse.Namespace) -> int:
    import can

    from bridge.bus import classify_error_frame, open_bus, settings_of
    from bridge.codec import Decoder
    from bridge.errors import BridgeInitializationError
    from bridge.linkwatch import LinkMonitor
    from bridge.mcap_log import LogInitializationError
    from bridge.mcap_log.decoded import record_decoded
    from bridge.signals import StopSignals

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0, got {args.duration!r}")
    contract = _contract(args)
    try:
        if args.all_ids:
            bus = open_bus(args.bus_target, contract=contract, can_filters=None)
        else:
            bus = open_bus(args.bus_target, contract=contract)  # kernel filters: every kind of the contract
    except BridgeInitializationError as err:
        from bridge.errors import BusSpecError

        if isinstance(err, BusSpecError):
            raise UsageError(f"--bus: {err}") from err
        raise CommandError(f"cannot open bus {args.bus!r}: {err}") from err
    decoder = None if args.no_decode else Decoder(contract)
    meta = {"mode": "record", "bus": args.bus, "dbc": contract.source, "all_ids": args.all_ids,
            "bus_settings": settings_of(args.bus_target).effective()}
    link = LinkMonitor("mrhil record")  # link loss: one event per outage, keep recording
    frames = 0
    t_start = time.monotonic()
    with StopSignals("mrhil record") as stop:
        try:
            try:
                rec = _open_recorder(args, contract, meta)
            except LogInitializationError as err:
                raise CommandError(str(err)) from err
            print(f"recording {args.bus} to {args.out} (Ctrl-C to stop)", flush=True)
            deadline = None if args.duration is None else t_start + args.duration
            try:
                while not stop.stopped and not rec.failed:
                    timeout = 0.1 if deadline is None else min(0.1, max(0.0, deadline - time.monotonic()))
                    try:
                        msg = bus.recv(timeout)
                    except (OSError, can.CanError) as err:  # the link went down: ride through it
                        text = link.failed(f"receiving from {args.bus!r} failed: {type(err).__name__}: {err}")
                        if text is not None:
                            rec.event(time.time_ns(), "error", "mrhil record", text)
                            print(text, flush=True)
                        time.sleep(min(timeout, 0.05))
                        continue
                    if msg is not None and link.down and (text := link.ok()) is not None:
                        rec.event(time.time_ns(), "info", "mrhil record", text)
                        print(text, flush=True)
                    if msg is None:
                        pass
                    elif msg.is_error_frame:
                        rec.frame(msg, args.direction)
                        event = classify_error_frame(msg)
                        if event is not None:
                            text = f"{event.kind.value}: {event.detail}"
                            rec.event(event.timestamp_ns, "warning", "bus", text)
                    else:
                        rec.frame(msg, args.direction)
                        frames += 1
                        if decoder is not None:
                            record_decoded(rec, decoder, msg)
                    if deadline is not None and time.monotonic() >= deadline:
                        break
            finally:
                rec.close()
        finally:
            bus.shutdown()
    wall = time.monotonic() - t_start
    if stop.stopped:
        print(stop.note())
    print(
        f"recorded {frames} frames in {wall:.2f} s ({frames / wall if wall > 0 else 0:.0f} frames/s), "
        f"{rec.written} messages written, {rec.dropped} dropped"
    )
    if decoder is not None:
        rejects = {k.name: v for k, v in decoder.counts.items() if v and k.name != "OK"}
        ok = sum(v for k, v in decoder.counts.items() if k.name == "OK")
        print(f"decoded {ok} frames; rejected: {rejects or 'none'}")
    if link.losses:
        print(f"link lost {link.losses} time(s) ({link.failures} failed receives): recorded as events")
    if not rec.completed:
        raise CommandError(rec.outcome())
    print(rec.outcome())
    return stop.exit_code()


def _open_recorder(args: argparse.Namespace, contract: Any, meta: dict[str, Any]) -> Recorder:
    """The recorder of ``--out``: a RotatingRecorder with ``--rotate-mb`` / ``--rotate-s`` (or the
    config's [record] rotate_*), else one file. Raises LogInitializationError naming the path or limit."""
    from bridge.mcap_log import Recorder

    if args.rotate_bytes is None and args.rotate_s is None:
        return Recorder(args.out, contract, metadata=meta)
    from bridge.mcap_log.rotate import RotatingRecorder

    return RotatingRecorder(args.out, contract, meta, rotate_bytes=args.rotate_bytes, rotate_s=args.rotate_s)
