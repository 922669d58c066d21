"""``mrhil view LOG.mcap``: show a log in Rerun (write an .rrd, serve the web viewer, spawn or connect).

Targets: ``--out FILE.rrd`` (default: LOG.rrd next to the log); ``--web``: Rerun's web viewer served
on 127.0.0.1 only (the ``rerun`` CLI installed beside ``mrhil`` with ``--serve-web --bind 127.0.0.1``),
its URL printed, until Ctrl-C; ``--spawn``: the native viewer (the ``rerun`` beside ``mrhil``, then
PATH; it needs a display); ``--connect [URL]``: a running viewer.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import urllib.parse
from collections.abc import Callable
from typing import IO

from bridge.cli import CommandError, UsageError
from bridge.signals import StopSignals

HELP = "show an MCAP log in Rerun: write FILE.rrd, --web (browser), --spawn / --connect a viewer"
LOOPBACK = "127.0.0.1"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "view",
        help=HELP,
        description=HELP + ". With no target, writes LOG.rrd next to the log. The blueprint (timeline "
        "sim_time, the simulated time) shows y, x, z, the feedback terms and the currents over the run, "
        "the y-z phase portrait over the last few forcing periods, the Poincaré section of the whole run "
        "(one colour per segment: before / after control), the loop latency and its histogram, and the "
        "events; one tab per corner when there are several. A damaged log (no footer) is shown as far "
        "as it survived.",
    )
    p.add_argument("log", metavar="LOG.mcap", help="an MCAP log written by mrhil")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--out", metavar="FILE.rrd", help="write a Rerun recording (default: LOG.rrd)")
    target.add_argument("--web", action="store_true",
                        help=f"serve Rerun's web viewer on {LOOPBACK} and print its URL (Ctrl-C stops)")
    target.add_argument("--spawn", action="store_true",
                        help="spawn the native Rerun viewer (needs a display) and stream to it")
    target.add_argument(
        "--connect",
        nargs="?",
        const="",
        metavar="URL",
        help="stream to a running viewer (default URL: rerun+http://127.0.0.1:9876/proxy)",
    )
    p.add_argument("--web-port", type=int, default=9090, metavar="PORT",
                   help="--web: HTTP port of the web viewer")
    p.add_argument("--grpc-port", type=int, default=9876, metavar="PORT",
                   help="--web: port of the gRPC server the web viewer reads the recording from")
    p.add_argument(
        "--poincare-period",
        type=float,
        metavar="S",
        help="strobe period of the Poincaré section in seconds (default: 2 pi / omega from the log metadata)",
    )
    p.add_argument("--app-id", default="mrhil", help="Rerun application id")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it is shown on stderr only when stderr is a terminal)")
    p.set_defaults(func=run)


def progress_bar(args: argparse.Namespace, stream: IO[str] | None = None,
                 ) -> tuple[Callable[[int, int], None] | None, Callable[[], None]]:
    """``(progress, close)``: a tqdm bar over the messages read from the log, on ``stream``
    (default stderr) when it is a terminal and --no-progress is not given; else ``(None, no-op)``."""
    out = sys.stderr if stream is None else stream
    isatty = getattr(out, "isatty", None)
    if args.no_progress or isatty is None or not isatty():
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=0, unit="msg", unit_scale=True, file=out, desc="mrhil view: reading", leave=False)

    def progress(done: int, total: int) -> None:
        if total and bar.total != total:
            bar.total = total
        bar.update(done - bar.n)
        if total and done >= total:
            bar.refresh()  # tqdm draws at most every mininterval: show the end

    return progress, bar.close


def web_url(web_port: int, grpc_port: int) -> str:
    """The web viewer's URL, pointed at the gRPC server that holds the recording (both on loopback)."""
    grpc = f"rerun+http://{LOOPBACK}:{grpc_port}/proxy"
    return f"http://{LOOPBACK}:{web_port}/?url={urllib.parse.quote(grpc, safe='')}"


def _check(args: argparse.Namespace) -> None:
    """Usage errors (exit 2) naming the value."""
    if not os.path.isfile(args.log):
        raise UsageError(f"LOG {args.log!r} is not a file")
    if args.poincare_period is not None and not args.poincare_period > 0:
        raise UsageError(f"--poincare-period must be > 0, got {args.poincare_period!r}")
    for name in ("web_port", "grpc_port"):
        port = getattr(args, name)
        if not 1 <= port <= 65535:
            raise UsageError(f"--{name.replace('_', '-')} must be a port 1..65535, got {port!r}")


def _viewer() -> str:
    from bridge.views import find_viewer

    exe = find_viewer()
    if exe is None:
        raise CommandError("no `rerun` viewer beside this Python or on PATH: pip install rerun-sdk, "
                           "or write a recording with --out FILE.rrd")
    return exe


def run(args: argparse.Namespace) -> int:
    from bridge.mcap_log import LogError
    from bridge.views import has_display, open_recording
    from bridge.views_mcap import load_log, log_loaded, mcap_to_rrd

    _check(args)
    if args.spawn:
        _viewer()
        if not has_display():
            raise CommandError("no display (DISPLAY and WAYLAND_DISPLAY are unset): the native viewer cannot "
                               "open a window; use --web to serve the web viewer on 127.0.0.1, or "
                               "--out FILE.rrd to write a recording")
    try:
        if args.web:
            return _serve_web(args)
        if args.spawn or args.connect is not None:
            target = "spawn" if args.spawn else ("connect=" + args.connect if args.connect else "connect")
            progress, close = progress_bar(args)
            try:
                log = load_log(args.log, args.poincare_period, progress)
            finally:
                close()
            rec = open_recording(target, app_id=args.app_id, blueprint=log.blueprint())
            report = log_loaded(rec, log)
            rec.flush()
            where = "the spawned viewer" if args.spawn else (args.connect or "the default viewer URL")
        else:
            out = args.out or os.path.splitext(args.log)[0] + ".rrd"
            if not out.endswith(".rrd"):
                raise UsageError(f"--out {out!r} must end in .rrd")
            progress, close = progress_bar(args)
            try:
                report = mcap_to_rrd(args.log, out, app_id=args.app_id,
                                     poincare_period_s=args.poincare_period, progress=progress)
            finally:
                close()
            where = out
    except LogError as err:
        raise CommandError(str(err)) from err
    except (OSError, RuntimeError) as err:
        raise CommandError(f"cannot show the log in Rerun: {err}") from err
    _print_report(args.log, where, report)
    return 0


def _print_report(log: str, where: str, report: object) -> None:
    counts = ", ".join(f"{t}={n}" for t, n in getattr(report, "rows", {}).items() if n)
    print(f"sent {log} to {where}: {counts or 'no plottable messages'}")
    period = getattr(report, "poincare_period_s", None)
    if period is not None:
        by_seg = getattr(report, "poincare_by_segment", {}) or {}
        per = ", ".join(f"{k} {v}" for k, v in by_seg.items())
        print(f"Poincaré section: {getattr(report, 'poincare_points', 0)} points ({per or 'none'}), "
              f"period {period:.6g} s")
    sim = getattr(report, "sim_range_s", None)
    if sim is not None:
        print(f"simulated time {sim[0]:.6g} .. {sim[1]:.6g} s (timeline sim_time)")
    if not getattr(report, "log_complete", True):
        print(f"note: {log} is damaged or has no footer (still being written): shown as far as it survived "
              "(damaged chunks skipped; `mrhil record --recover` says how much was lost)")


def _serve_web(args: argparse.Namespace) -> int:
    """Write the recording to a temporary .rrd and serve it with the web viewer on loopback until
    the viewer process ends or Ctrl-C. Raises CommandError when the viewer cannot start."""
    from bridge.views_mcap import mcap_to_rrd

    exe = _viewer()
    with tempfile.TemporaryDirectory(prefix="mrhil-view-") as tmp:
        rrd = os.path.join(tmp, os.path.splitext(os.path.basename(args.log))[0] + ".rrd")
        report = mcap_to_rrd(args.log, rrd, app_id=args.app_id, poincare_period_s=args.poincare_period)
        cmd = [exe, "--serve-web", "--bind", LOOPBACK, "--web-viewer-port", str(args.web_port),
               "--port", str(args.grpc_port), "--hide-welcome-screen", rrd]
        errlog = open(os.path.join(tmp, "viewer.log"), "w+")
        try:  # its own process group: the viewer (a wrapper and its binary) is stopped as a whole
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=errlog, text=True,
                                    start_new_session=True)
        except OSError as err:
            errlog.close()
            raise CommandError(f"cannot start the viewer {exe!r}: {err}") from err
        _print_report(args.log, "the web viewer", report)
        print(f"Rerun web viewer (this machine only): {web_url(args.web_port, args.grpc_port)}", flush=True)
        print("Ctrl-C stops it", flush=True)
        rc: int | None = None
        with StopSignals("mrhil view") as signals:  # SIGTERM / SIGINT stop the viewer too
            try:
                while (rc := proc.poll()) is None and not signals.event.wait(0.2):
                    pass
            finally:
                if rc is None:
                    _stop_group(proc)
        if signals.stopped:
            errlog.close()
            print(signals.note(), flush=True)
            return signals.exit_code()
        errlog.seek(0)
        err_text = errlog.read()
        errlog.close()
        if rc != 0:
            raise CommandError(f"the web viewer exited with status {rc}: {err_text.strip()[-500:]}")
        return 0


def _stop_group(proc: subprocess.Popen[str]) -> None:
    """SIGTERM the viewer's process group, SIGKILL it after 10 s."""
    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue
