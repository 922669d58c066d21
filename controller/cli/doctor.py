"""``mrhil doctor``: commissioning checks of this machine and a CAN bus, without sending anything.

    mrhil doctor --bus socketcan:can0 [--config /etc/mrhil/vehicle.toml] [--listen-s 2] [--json]

One line per check: ``PASS`` / ``WARN`` / ``FAIL`` / ``SKIP``, the check, the measured value and a
hint. The checks (``bridge.doctor``): contract (DBC + vocabulary), config, interface exists and is
up, bitrate, CAN state, error counters, bus-off recovery (restart-ms), permission to open a raw CAN
socket, SCHED_FIFO and mlockall, bus errors while listening, and per corner the SENSOR rate
(against the DBC cycle time), E2E CRCs, counters and SecOC MACs (with a key).

The bus is opened receive-only and nothing is ever sent. Exit status: 0 no check failed (WARN and
SKIP pass), 1 a check failed, 2 a usage error (bad option, bus spec or config file).

The CLI lives in ``controller`` (not ``bridge``): ``--config`` reads the controller's TOML
(``controller.config.load_config``), which ``bridge`` may not import.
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

HELP = "commissioning checks of a CAN bus and this machine (sends nothing)"


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("doctor", help=HELP, description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--bus", metavar="SPEC", required=True,  # until the configuration names the bus
                   help="bus to check, e.g. socketcan:can0 or virtual:hil")
    p.add_argument("--config", metavar="FILE.toml",
                   help="controller configuration (TOML, as `mrhil control --config`): its corner, "
                        "sensor rate, [rt] priority and [security] key are checked (default: none)")
    p.add_argument("--dbc", metavar="FILE", help="DBC contract (default: the packaged one)")
    corners = p.add_argument("--corners", metavar="LIST",
                             help="corners whose SENSOR frames must arrive, e.g. FL or FL,FR,RL,RR or 0,3")
    show_default(corners, lambda: "the config's corner, else FL")
    p.add_argument("--listen-s", type=float, default=2.0, metavar="S", help="listen window, s")
    rate = p.add_argument("--expect-rate", type=float, metavar="HZ",
                          help="expected SENSOR rate per corner, Hz")
    show_default(rate, lambda: "1000 / the DBC's SENSOR GenMsgCycleTime (ms)")
    p.add_argument("--rate-tolerance", type=float, default=0.1, metavar="FRAC",
                   help="relative rate tolerance")
    bitrate = p.add_argument("--bitrate", type=int, metavar="BIT/S", help="expected bitrate of the interface")
    show_default(bitrate, lambda: "the bus spec's bitrate= option, else any")
    fifo = p.add_argument("--sched-fifo", type=int, metavar="PRIO", help="SCHED_FIFO priority to try, 1..99")
    show_default(fifo, lambda: "the config's [rt] sched_fifo_priority, else 80 (as the systemd unit)")
    key = p.add_argument("--key", metavar="FILE", help="SecOC key file: verify the SENSOR frames' MACs")
    show_default(key, lambda: "the config's [security] key_file, else off")
    p.add_argument("--json", action="store_true", help="print the report as strict JSON")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace) -> DoctorOptions:
    """The :class:`bridge.doctor.DoctorOptions` of the command line; raises ``bridge.cli.UsageError``
    naming the bad option, value or config key."""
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
    corner, rate_hz, key_file, prio = 0, None, None, None
    if args.config:
        from controller.config import load_config
        from controller.errors import ConfigError

        try:
            cfg = load_config(args.config)
        except ConfigError as err:
            raise UsageError(f"--config: {err}") from err
        corner, rate_hz, key_file = cfg.corner, cfg.sensor_rate_hz, cfg.key_file
        prio = cfg.rt.sched_fifo_priority
    try:
        corners = parse_corners(args.corners) if args.corners else (corner,)
    except ValueError as err:
        raise UsageError(f"--corners: {err}") from err
    return DoctorOptions(
        bus=args.bus, dbc_path=args.dbc, corners=corners, listen_s=args.listen_s,
        expected_rate_hz=args.expect_rate, rate_tolerance=args.rate_tolerance,
        expected_bitrate=args.bitrate, key_file=args.key or key_file,
        fifo_priority=args.sched_fifo or prio or 80, config_path=args.config, config_rate_hz=rate_hz)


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
