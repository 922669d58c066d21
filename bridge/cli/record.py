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
    from bridge.codec import Decoder
    from bridge.linkwatch import LinkMonitor
    from bridge.mcap_log import Recorder

# ``--recover`` exit codes (the dispatcher's own: 1 a runtime failure such as an unwritable copy, 2 usage)
EXIT_RECOVERED = 0  # damaged but messages survived: a repaired copy was written
EXIT_INTACT = 3  # a complete file: nothing to recover, nothing written
EXIT_UNRECOVERABLE = 4  # not an MCAP file, or not one message survived: nothing written

HELP = "record a CAN bus to MCAP; --recover a damaged log; --import/--export candump .log, .asc, .blf"

EPILOG = """\
modes:
  mrhil record --bus SPEC --out FILE.mcap [--duration S] [--rotate-mb MB] [--rotate-s S]
               [--recorder auto|process|in-process]
  mrhil record --config FILE.toml [--out FILE.mcap] [--duration S]
      record the contract's frames (raw, both directions as seen, plus decoded signals) from a
      live bus until --duration elapses or Ctrl-C / SIGTERM (exit 130 / 0); the DBC is attached
      to the log. While recording the file is FILE.mcap.part; it is renamed when the recording is
      closed. A run that could not finish its file exits 1 and says what is on disk.
      --config: the bus is its [bus] table (opened with exactly those settings: use_rc_files
      holds), the contract its [contract] (DBC, id overrides, FD), --out its [record] path and the
      rotation its [record] rotate_bytes / rotate_s; the flags given win. --rotate-mb / --rotate-s
      split the log into FILE-000.mcap, FILE-001.mcap, ... (no frame lost or doubled at a split).
      On socketcan and IPv4 udp_multicast a recorder process (python -m bridge.mcap_log.recproc)
      reads the bus on its own socket and writes in bulk; this command only waits (--recorder
      in-process: record here, as on virtual and vendor buses). A recorder process that dies is
      an error (exit 1) saying what is on disk.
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
        help="direction recorded for frames seen on the bus (default: rx); with the recorder process "
             "tx means 'sent from this host' (every frame on udp_multicast; on socketcan the other "
             "nodes' frames stay rx)",
    )
    p.add_argument(
        "--recorder",
        choices=("auto", "process", "in-process"),
        default="auto",
        help="auto (default): a recorder process reading the bus on its own socket where a second "
             "process can see the bus (socketcan, IPv4 udp_multicast), else in this process; process: "
             "that or a usage error; in-process: python-can's bus read by this process",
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
    """``--bus`` / ``--config``: record the live bus, out of process where a second process can see
    the bus (``--recorder auto``/``process``), else in this process. Returns the exit status."""
    from bridge.bus import settings_of
    from bridge.errors import BusSpecError
    from bridge.mcap_log.procsink import out_of_process_source

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0, got {args.duration!r}")
    try:
        bus_settings = settings_of(args.bus_target)
    except BusSpecError as err:
        raise UsageError(f"--bus: {err}") from err
    source = out_of_process_source(bus_settings.interface, bus_settings.channel, bus_settings.options)
    if args.recorder == "process" and source is None:
        raise UsageError(f"--recorder process: no second process can see the bus {args.bus!r} "
                         f"({bus_settings.interface}: only socketcan and IPv4 udp_multicast buses can be "
                         "recorded out of process); use --recorder in-process or auto")
    contract = _contract(args)
    meta = {"mode": "record", "bus": args.bus, "dbc": contract.source, "all_ids": args.all_ids,
            "bus_settings": bus_settings.effective()}
    if source is not None and args.recorder != "in-process":
        return _record_process(args, contract, source, {**meta, "recorder": "process"})
    return _record_in_process(args, contract, {**meta, "recorder": "in-process"})


def _record_in_process(args: argparse.Namespace, contract: Any, meta: dict[str, Any]) -> int:
    """Record in this process: python-can's bus read here, every frame through the
    :class:`~bridge.mcap_log.Recorder` (a virtual bus, vendor drivers, ``--recorder in-process``)."""
    import can

    from bridge.bus import classify_error_frame, open_bus
    from bridge.codec import Decoder
    from bridge.errors import BridgeInitializationError
    from bridge.linkwatch import LinkMonitor
    from bridge.mcap_log import LogInitializationError
    from bridge.mcap_log.decoded import record_decoded
    from bridge.signals import StopSignals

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
    if stop.stopped:
        print(stop.note())
    _print_in_process_summary(rec, frames, time.monotonic() - t_start, decoder, link)
    if not rec.completed:
        raise CommandError(rec.outcome())
    print(rec.outcome())
    return stop.exit_code()


def _print_in_process_summary(rec: Recorder, frames: int, wall_s: float, decoder: Decoder | None,
                              link: LinkMonitor) -> None:
    """Frames, frames/s over ``wall_s``, messages written and dropped, decoded counts and rejects,
    link losses."""
    print(
        f"recorded {frames} frames in {wall_s:.2f} s ({frames / wall_s if wall_s > 0 else 0:.0f} frames/s), "
        f"{rec.written} messages written, {rec.dropped} dropped"
    )
    if decoder is not None:
        rejects = {k.name: v for k, v in decoder.counts.items() if v and k.name != "OK"}
        ok = sum(v for k, v in decoder.counts.items() if k.name == "OK")
        print(f"decoded {ok} frames; rejected: {rejects or 'none'}")
    if link.losses:
        print(f"link lost {link.losses} time(s) ({link.failures} failed receives): recorded as events")


def _record_process(args: argparse.Namespace, contract: Any, source: str, meta: dict[str, Any]) -> int:
    """Record with a :class:`~bridge.mcap_log.procsink.RecorderProcess` that reads the bus on its own
    socket (``source``): this process does no per-frame work, it only waits for Ctrl-C / SIGTERM,
    ``--duration`` (counted from the moment the recorder listens) or the recorder's death.

    ``--direction rx`` is ``tx_kinds=()`` (every frame rx, as the in-process path records it);
    ``--direction tx`` is ``tx_kinds=None``: every frame sent from this host is tx - on
    udp_multicast, whose datagrams do not say their sender, that is every frame (as in-process); on
    SocketCAN, which says it, the frames of other nodes stay rx. Raises CommandError when the
    recorder cannot start, dies, or leaves no file."""
    from bridge.mcap_log import LogInitializationError
    from bridge.mcap_log.procsink import RecorderProcess
    from bridge.signals import StopSignals

    with StopSignals("mrhil record") as stop:
        try:
            rec = RecorderProcess(args.out, contract, meta, source=source,
                                  can_filters=None if args.all_ids else contract.receive_filters(None),
                                  tx_kinds=() if args.direction == "rx" else None, decode=not args.no_decode,
                                  rotate_bytes=args.rotate_bytes, rotate_s=args.rotate_s)
        except LogInitializationError as err:
            raise CommandError(f"cannot record {args.bus!r}: {err}") from err
        t_start = time.monotonic()
        print(f"recording {args.bus} to {args.out} (recorder process {rec.pid} on {source}; Ctrl-C to stop)",
              flush=True)
        deadline = None if args.duration is None else t_start + args.duration
        died = None
        try:
            while not stop.stopped and (died := _ended(rec.pid)) is None:
                left = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
                if left <= 0:
                    break
                stop.event.wait(left)
        finally:
            rec.close()
    wall = time.monotonic() - t_start
    if died is not None:
        raise CommandError(f"the recorder process {died} while recording {args.bus!r}: {rec.outcome()}")
    if stop.stopped:
        print(stop.note())
    _print_process_summary(rec.stats(), wall, decoded=not args.no_decode)
    if not rec.completed:
        raise CommandError(rec.outcome())
    print(rec.outcome())
    return stop.exit_code()


def _ended(pid: int) -> str | None:
    """None while child ``pid`` runs (a stopped one included), else how it ended: ``"(pid N) was
    killed by SIGKILL"`` / ``"(pid N) exited with status 1"``. Peeks (``WNOWAIT``): the child is
    left for its ``Popen`` to reap."""
    import signal

    try:
        info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:  # reaped already
        return f"(pid {pid}) ended"
    if info is None:
        return None
    if info.si_code in (os.CLD_KILLED, os.CLD_DUMPED):
        try:
            name = signal.Signals(info.si_status).name
        except ValueError:
            name = f"signal {info.si_status}"
        return f"(pid {pid}) was killed by {name}"
    return f"(pid {pid}) exited with status {info.si_status}"


def _print_process_summary(stats: dict[str, Any], wall_s: float, *, decoded: bool) -> None:
    """The summary of a recording by the recorder process, in the shape of the in-process one,
    from its ``stats()`` (frames/s = frames seen / ``wall_s``, the seconds since it listened)."""
    proc = stats.get("process") or {}
    frames = int(proc.get("frames_seen", 0))
    written = int(proc.get("raw_written", 0)) + int(proc.get("decoded_written", 0))
    lost = int(proc.get("socket_drops", 0))
    rate = frames / wall_s if wall_s > 0 else 0.0
    print(f"recorded {frames} frames in {wall_s:.2f} s ({rate:.0f} frames/s), "
          f"{written} messages written, {lost + int(stats.get('dropped', 0))} dropped")
    if decoded:
        counts = dict(proc.get("decode_rejects") or {})
        ok = int(counts.pop("OK", 0))
        rejects = {k: v for k, v in counts.items() if v}
        print(f"decoded {ok} frames; rejected: {rejects or 'none'}")
    if lost:
        print(f"the kernel dropped {lost} frames (receive buffer full): recorded as events")
    if proc.get("bad_datagrams"):
        print(f"{proc['bad_datagrams']} datagram(s) that are not CAN frames were skipped")
    if proc.get("link_losses"):
        print(f"link lost {proc['link_losses']} time(s): recorded as events")
    cpu = proc.get("cpu_run_s")
    if cpu is not None:
        print(f"recorder process: {cpu:.2f} s CPU")


def _open_recorder(args: argparse.Namespace, contract: Any, meta: dict[str, Any]) -> Recorder:
    """The recorder of ``--out``: a RotatingRecorder with ``--rotate-mb`` / ``--rotate-s`` (or the
    config's [record] rotate_*), else one file. Raises LogInitializationError naming the path or limit."""
    from bridge.mcap_log import Recorder

    if args.rotate_bytes is None and args.rotate_s is None:
        return Recorder(args.out, contract, metadata=meta)
    from bridge.mcap_log.rotate import RotatingRecorder

    return RotatingRecorder(args.out, contract, meta, rotate_bytes=args.rotate_bytes, rotate_s=args.rotate_s)
