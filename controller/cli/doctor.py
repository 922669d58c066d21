"""``mrhil doctor``: commissioning checks of this machine and a CAN bus, without sending anything.

    mrhil doctor --config /etc/mrhil/vehicle.toml [--listen-s 2] [--json]
    mrhil doctor --bus socketcan:can0 [--config FILE] [--corners FL,FR] [--expect-rate 1000]

One line per check: ``PASS`` / ``WARN`` / ``FAIL`` / ``SKIP``, the check, the measured value and a
hint. The checks (``bridge.doctor``): contract (DBC + vocabulary), config, interface exists and is
up, bitrate, CAN state, error counters, bus-off recovery (restart-ms), permission to open a raw CAN
socket, SCHED_FIFO and mlockall, the loop CPU's PM QoS resume latency file (writable?), bus errors
while listening, and per corner the SENSOR rate
(against the DBC cycle time), E2E CRCs, counters and SecOC MACs (with a key).

``--config`` (the vehicle configuration, as every command that talks to the bus reads it; a flat
controller file works too) gives the bus (``[bus]``, opened with exactly those settings, so
``use_rc_files`` holds), the contract (``[contract]``: DBC, id overrides, FD), the corners
(``[corners] active``), the expected SENSOR rate (``[contract] sensor_rate_hz``, else the DBC's
cycle time), the ``[rt]`` priority and the ``[security]`` key. The flags given win: ``--bus SPEC``
replaces ``[bus]`` (python-can's rc files are then not read), ``--dbc``, ``--corners``,
``--expect-rate``, ``--sched-fifo`` and ``--key`` their keys. Without ``--config``, ``--bus`` is
required.

The bus is opened receive-only and nothing is ever sent. Exit status: 0 no check failed (WARN and
SKIP pass), 1 a check failed, 2 a usage error (bad option, bus spec or config file, naming the
value).

The CLI lives in ``controller`` (not ``bridge``): ``--config`` is read with the controller's
sections (``controller.config.vehicle_document``, ``config_from_settings``), which ``bridge`` may
not import.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import TYPE_CHECKING, Any, TextIO

from bridge.cli import HelpFormatter, show_default
from bridge.strict_json import dumps

if TYPE_CHECKING:
    from bridge.doctor import Check, DoctorOptions, Report
    from controller.config import RtOptions

HELP = "commissioning checks of a CAN bus and this machine (sends nothing)"


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("doctor", help=HELP, description=__doc__, formatter_class=HelpFormatter)
    bus = p.add_argument("--bus", metavar="SPEC",
                         help="bus to check, e.g. socketcan:can0 or virtual:hil (required without --config)")
    show_default(bus, lambda: "the config's [bus]")
    p.add_argument("--config", metavar="FILE.toml",
                   help="the vehicle configuration (TOML, `mrhil config example`; a flat controller file "
                        "works too): its [bus], [contract], [corners], sensor rate, [rt] priority and "
                        "[security] key are checked; the flags given win (default: none)")
    dbc = p.add_argument("--dbc", metavar="FILE", help="DBC contract")
    show_default(dbc, lambda: "the config's [contract] dbc, else the packaged one")
    corners = p.add_argument("--corners", metavar="LIST",
                             help="corners whose SENSOR frames must arrive, e.g. FL or FL,FR,RL,RR or 0,3")
    show_default(corners, lambda: "the config's [corners] active, else FL")
    p.add_argument("--listen-s", type=float, default=2.0, metavar="S", help="listen window, s")
    rate = p.add_argument("--expect-rate", type=float, metavar="HZ",
                          help="expected SENSOR rate per corner, Hz")
    show_default(rate, lambda: "the config's [contract] sensor_rate_hz, else 1000 / the DBC's SENSOR "
                               "GenMsgCycleTime (ms)")
    p.add_argument("--rate-tolerance", type=float, default=0.1, metavar="FRAC",
                   help="relative rate tolerance")
    bitrate = p.add_argument("--bitrate", type=int, metavar="BIT/S", help="expected bitrate of the interface")
    show_default(bitrate, lambda: "the bus's bitrate (--bus SPEC,bitrate=N or [bus] bitrate), else any")
    fifo = p.add_argument("--sched-fifo", type=int, metavar="PRIO", help="SCHED_FIFO priority to try, 1..99")
    show_default(fifo, lambda: "the config's [rt] sched_fifo_priority, else 80 (as the systemd unit)")
    key = p.add_argument("--key", metavar="FILE", help="SecOC key file: verify the SENSOR frames' MACs")
    show_default(key, lambda: "the config's [security] key_file, else off")
    p.add_argument("--json", action="store_true", help="print the report as strict JSON")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace) -> DoctorOptions:
    """The :class:`bridge.doctor.DoctorOptions` of the command line and ``--config``; raises
    ``bridge.cli.UsageError`` naming the bad option, value or config key."""
    from bridge.cli import UsageError
    from bridge.doctor import DoctorOptions, parse_corners

    if not (math.isfinite(args.listen_s) and 0 < args.listen_s <= 600):
        raise UsageError(f"--listen-s must be in (0, 600] s, got {args.listen_s!r}")
    if not (math.isfinite(args.rate_tolerance) and 0 < args.rate_tolerance < 1):
        raise UsageError(f"--rate-tolerance must be in (0, 1), got {args.rate_tolerance!r}")
    if args.expect_rate is not None and not (math.isfinite(args.expect_rate) and args.expect_rate > 0):
        raise UsageError(f"--expect-rate must be > 0 Hz, got {args.expect_rate!r}")
    if args.bitrate is not None and not 0 < args.bitrate <= 20_000_000:
        raise UsageError(f"--bitrate must be in 1..20000000 bit/s, got {args.bitrate!r}")
    if args.sched_fifo is not None and not 1 <= args.sched_fifo <= 99:
        raise UsageError(f"--sched-fifo must be in 1..99, got {args.sched_fifo!r}")
    if not args.bus and not args.config:
        raise UsageError("give the bus to check: --bus SPEC, or --config FILE with its [bus] table")
    try:
        corners = parse_corners(args.corners) if args.corners else None
    except ValueError as err:
        raise UsageError(f"--corners: {err}") from err
    opts = DoctorOptions(
        bus=args.bus or "", dbc_path=args.dbc, corners=corners or (0,),
        listen_s=args.listen_s, expected_rate_hz=args.expect_rate, rate_tolerance=args.rate_tolerance,
        expected_bitrate=args.bitrate, key_file=args.key, fifo_priority=args.sched_fifo or 80,
        resume_latency_paths=profile_resume_paths())
    return _with_config(opts, args) if args.config else opts


def profile_resume_paths(explicit: RtOptions | None = None) -> tuple[str, ...]:
    """The per-CPU resume latency files the real-time profile holds under ``explicit`` (the
    config's ``[rt]``: its ``cpu_affinity`` wins over the profile's CPU)."""
    from controller.config import RtOptions
    from controller.rt import merge_rt, realtime_profile, resume_latency_paths

    return tuple(resume_latency_paths(merge_rt(explicit or RtOptions(), realtime_profile())))


def _with_config(opts: DoctorOptions, args: argparse.Namespace) -> DoctorOptions:
    """``opts`` completed from the validated ``--config`` (the flags given win): its [bus] settings
    (use_rc_files included), [contract] (DBC, id overrides, FD), [corners] active, the expected
    sensor rate, the [rt] priority and the [security] key. Raises UsageError (exit 2) naming the key."""
    import dataclasses

    from bridge.cli import UsageError
    from bridge.cli.config import load_for_command
    from bridge.settings import Override
    from controller.config import config_from_settings, vehicle_document
    from controller.errors import ConfigError

    overrides = {"contract.dbc": Override(args.dbc, "--dbc")} if args.dbc else {}
    settings = load_for_command(args.config, overrides, adapt=vehicle_document)
    try:
        cfg = config_from_settings(settings)
    except ConfigError as err:
        raise UsageError(f"--config: {err}") from err
    rate_given = settings.is_given("contract.sensor_rate_hz")
    return dataclasses.replace(
        opts, bus=opts.bus or settings.bus, contract=settings.contract(),
        corners=opts.corners if args.corners else tuple(c.index for c in settings.corners),
        expected_rate_hz=opts.expected_rate_hz if opts.expected_rate_hz is not None
        else settings.sensor_rate_hz if rate_given else None,
        key_file=opts.key_file or settings.key_file,
        fifo_priority=args.sched_fifo or cfg.rt.sched_fifo_priority or 80,
        resume_latency_paths=profile_resume_paths(cfg.rt),
        config_path=args.config, config_rate_hz=settings.sensor_rate_hz if rate_given else None)


def format_check(check: Check) -> str:
    """``PASS  interface         vcan0: UP (vcan, ...)  - hint`` (one line)."""
    hint = f"  - {check.detail}" if check.detail else ""
    return f"{check.verdict.value:<5} {check.name:<20} {check.value}{hint}"


def print_report(report: Report, out: TextIO | None = None) -> None:
    """The report, one line per check, then a one-line verdict (to ``out``, default stdout)."""
    out = out if out is not None else sys.stdout
    print(f"mrhil doctor: {report.bus}", file=out)
    for check in report.checks:
        print(format_check(check), file=out)
    counts = ", ".join(f"{n} {k}" for k, n in report.counts().items() if n)
    verdict = "FAILED" if report.exit_code else "ok"
    print(f"doctor: {verdict} ({counts})", file=out)


def run(args: argparse.Namespace) -> int:
    from bridge.cli import UsageError
    from bridge.doctor import run_doctor
    from bridge.errors import BusSpecError

    opts = options_from_args(args)
    try:
        report = run_doctor(opts)
    except BusSpecError as err:
        raise UsageError(f"--bus: {err}") from err
    if args.json:
        print(dumps(report.as_dict(), sort_keys=False))
    else:
        print_report(report)
    return report.exit_code
