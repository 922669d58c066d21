"""``mrhil vcan``: run a command with a real SocketCAN vcan0 (natively or inside User-Mode Linux).

    mrhil vcan run [--timeout S] [--memory M] [--no-shim] [--verbose] [--force-uml] -- CMD [ARG...]
    mrhil vcan status

``run`` passes CMD's exit status through; a timeout kills the command (and the VM) and exits 124.
"""

from __future__ import annotations

import argparse
import re
import sys
from typing import Any

from bridge.cli import CommandError, HelpFormatter, UsageError

TIMEOUT_EXIT_CODE = 124  # as timeout(1); equals bridge.vcan.TIMEOUT_EXIT_CODE


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--timeout must be a number of seconds, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"--timeout must be > 0 and finite, got {text!r}")
    return value


def _memory(text: str) -> str:
    if not re.fullmatch(r"[1-9][0-9]*[KMG]", text):
        raise argparse.ArgumentTypeError(f"--memory must look like 512M or 2G, got {text!r}")
    return text


def add_subparser(subparsers: Any) -> None:
    """Register ``mrhil vcan`` and its ``run`` / ``status`` sub-commands."""
    parser = subparsers.add_parser(
        "vcan",
        help="run a command with a real vcan0 (User-Mode Linux where the kernel has no CAN)",
        description=(
            "Run a command with a real SocketCAN vcan0. Where vcan0 exists, or `modprobe vcan` and "
            "`ip link add` work, the command runs directly; otherwise inside a User-Mode Linux guest "
            "whose root is the host's / (hostfs), so the host's Python and .venv run unchanged."
        ),
        formatter_class=HelpFormatter,
    )
    parser.set_defaults(func=_no_action, _vcan_parser=parser)
    sub = parser.add_subparsers(dest="vcan_command", metavar="ACTION")
    run_p = sub.add_parser("run", help="run CMD with vcan0 available; its exit status passes through",
                           formatter_class=HelpFormatter)
    run_p.add_argument("--timeout", type=_positive_seconds, default=None, metavar="S",
                       help="kill the command (and VM) after S seconds and exit 124 (default: no timeout)")
    run_p.add_argument("--memory", type=_memory, default="1024M", metavar="M",
                       help="guest RAM for the VM, e.g. 512M or 2G")
    run_p.add_argument("--no-shim", action="store_true",
                       help="do not preload the ptrace xstate shim (only for hosts without AVX-512/AMX)")
    run_p.add_argument("--force-uml", action="store_true",
                       help="use the VM even where a native vcan0 is possible")
    run_p.add_argument("--verbose", action="store_true", help="also show the guest kernel's boot log")
    run_p.add_argument("cmd_argv", nargs=argparse.REMAINDER, metavar="-- CMD [ARG...]",
                       help="the command to run")
    run_p.set_defaults(func=run)
    status_p = sub.add_parser("status", help="say which path `run` would take here, and why",
                              formatter_class=HelpFormatter)
    status_p.set_defaults(func=status)


def _no_action(args: argparse.Namespace) -> int:
    args._vcan_parser.print_help(sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    """``mrhil vcan run``: returns the command's exit status, or 124 on timeout."""
    from bridge.vcan import UmlConfig, VcanError, VcanTimeoutError
    from bridge.vcan import run as vcan_run

    command = list(args.cmd_argv)
    if command and command[0] == "--":
        command = command[1:]
    if not command:
        raise UsageError("no command given: use `mrhil vcan run [OPTIONS] -- CMD [ARG...]`")
    config = UmlConfig(
        memory=args.memory,
        timeout_s=args.timeout,
        use_shim=not args.no_shim,
        verbose=args.verbose,
        force_uml=args.force_uml,
    )
    try:
        return vcan_run(command, config)
    except VcanTimeoutError as err:
        print(f"mrhil vcan: error: {err}; exit {TIMEOUT_EXIT_CODE}", file=sys.stderr, flush=True)
        return TIMEOUT_EXIT_CODE
    except VcanError as err:
        raise CommandError(str(err)) from err


def status(args: argparse.Namespace) -> int:
    """``mrhil vcan status``: 0 if some path to a vcan0 exists here, else 1."""
    from bridge.vcan import plan
    from bridge.vcan.launcher import shim_state

    chosen = plan()
    print(f"path:     {chosen.path}")
    print(f"reason:   {chosen.reason}")
    if chosen.uml_binary:
        print(f"uml:      {chosen.uml_binary} (kernel {chosen.uml_version or 'unknown'})")
        print(f"modules:  {chosen.module_dir or 'not found'}")
        print(f"shim:     {shim_state()}")
    return 0 if chosen.path != "unavailable" else 1
