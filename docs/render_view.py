#!/usr/bin/env python3
"""Render the Rerun view of a fresh lockstep run to ``docs/figures/rerun-view.png`` (headless Chromium).

    .venv/bin/python docs/render_view.py [--before 40] [--after 40] [--out docs/figures/rerun-view.png]

1. ``mrhil hil --before B --duration A --record TMP/run.mcap --rerun none``: a fresh lockstep run
   (uncontrolled for B simulated seconds, then controlled for A);
2. ``mrhil view TMP/run.mcap --web``: Rerun's web viewer on 127.0.0.1 with the mrhil blueprint;
3. Debian's ``chromium`` (``apt-get install chromium``), headless, software GL (SwiftShader through
   ANGLE), driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: no port, no
   extra Python package): it opens the viewer's URL, waits until two screenshots ``--settle-s``
   apart are identical (the viewer has loaded the recording and drawn it), and saves the last one.

Needs no network beyond loopback. Exit status 1 with a message naming what failed.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


class Cdp:
    """The Chrome DevTools protocol over ``--remote-debugging-pipe`` (fd 3 in, fd 4 out, NUL-framed)."""

    def __init__(self, chromium: str, url: str, width: int, height: int, profile: str) -> None:
        to_child_r, self._w = os.pipe()
        self._r, from_child_w = os.pipe()

        def fds() -> None:  # the child's fd 3 reads our commands, fd 4 writes its answers
            a, b = os.dup(to_child_r), os.dup(from_child_w)  # out of the way of 3 and 4 first
            a, b = os.dup2(a, 100), os.dup2(b, 101)
            os.dup2(a, 3)
            os.dup2(b, 4)

        args = [chromium, "--headless=new", "--no-sandbox", "--remote-debugging-pipe",
                "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--ignore-gpu-blocklist", "--no-first-run", "--disable-extensions",
                f"--user-data-dir={profile}", f"--window-size={width},{height}", url]
        self.proc = subprocess.Popen(args, preexec_fn=fds, close_fds=False,  # dup2 leaves 3, 4 inheritable
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_child_r)
        os.close(from_child_w)
        self._buf = b""
        self._id = 0

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout_s: float = 60.0) -> dict[str, Any]:
        """Send one command and return its ``result``; raises RuntimeError on an error answer."""
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                answer = json.loads(raw)
                if answer.get("id") == self._id:
                    if "error" in answer:
                        raise RuntimeError(f"{method}: {answer['error']}")
                    return dict(answer.get("result", {}))
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise RuntimeError(f"{method}: chromium closed the pipe")
            self._buf += chunk
        raise RuntimeError(f"{method}: no answer within {timeout_s:g} s")

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout_s=10)
        except (RuntimeError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def screenshot(chromium: str, url: str, out: Path, width: int, height: int, wait_s: float,
               settle_s: float) -> None:
    """Open ``url`` and save a PNG once the page stops changing (at most ``wait_s`` seconds)."""
    with tempfile.TemporaryDirectory(prefix="mrhil-chromium-") as profile:
        cdp = Cdp(chromium, url, width, height, profile)
        try:
            pages = [t for t in cdp.call("Target.getTargets")["targetInfos"] if t["type"] == "page"]
            if not pages:
                raise RuntimeError("chromium opened no page")
            session = cdp.call("Target.attachToTarget", {"targetId": pages[0]["targetId"], "flatten": True})
            sid = session["sessionId"]
            cdp.call("Emulation.setDeviceMetricsOverride",
                     {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, sid)
            t_end = time.monotonic() + wait_s
            time.sleep(min(settle_s * 2, wait_s))
            last = b""
            while True:
                png = base64.b64decode(cdp.call("Page.captureScreenshot", {"format": "png"}, sid)["data"])
                if png == last or time.monotonic() > t_end:
                    break
                last = png
                time.sleep(settle_s)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(png)
        finally:
            cdp.close()


def _run(cmd: list[str], what: str) -> None:
    print("$", " ".join(cmd), flush=True)
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{what} failed ({res.returncode}): {res.stderr.strip()[-800:]}")


def _serve(mcap: Path) -> tuple[subprocess.Popen[str], str]:
    """``mrhil view MCAP --web`` on free loopback ports; returns (process, URL)."""
    import socket

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    cmd = [str(BIN / "mrhil"), "view", str(mcap), "--web", "--web-port", str(ports[0]),
           "--grpc-port", str(ports[1])]
    print("$", " ".join(cmd), flush=True)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:
        print("  " + line.rstrip(), flush=True)
        m = re.search(r"(http://127\.0\.0\.1:\d+/\?url=\S+)", line)
        if m:
            return proc, m.group(1)
    err = proc.stderr.read() if proc.stderr is not None else ""
    raise RuntimeError(f"mrhil view --web printed no URL: {err.strip()[-800:]}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before", type=float, default=40.0, help="uncontrolled simulated seconds (default 40)")
    p.add_argument("--after", type=float, default=40.0, help="controlled simulated seconds (default 40)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "rerun-view.png",
                   help="PNG to write (default docs/figures/rerun-view.png)")
    p.add_argument("--width", type=int, default=1800, help="viewport width in px (default 1800)")
    p.add_argument("--height", type=int, default=1100, help="viewport height in px (default 1100)")
    p.add_argument("--wait", type=float, default=240.0, help="longest wait for the page, s (default 240)")
    p.add_argument("--settle", type=float, default=8.0,
                   help="seconds between two identical screenshots that mean 'drawn' (default 8)")
    p.add_argument("--keep", type=Path, help="also keep the run's MCAP here")
    args = p.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        print("render_view: no chromium on PATH (Debian: apt-get install -y chromium)", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix="mrhil-render-") as tmp:
        mcap = Path(tmp) / "run.mcap"
        view: subprocess.Popen[str] | None = None
        try:
            _run([str(BIN / "mrhil"), "hil", "--before", f"{args.before:g}", "--duration", f"{args.after:g}",
                  "--record", str(mcap), "--rerun", "none"], "the lockstep run")
            if args.keep is not None:
                shutil.copyfile(mcap, args.keep)
            view, url = _serve(mcap)
            screenshot(chromium, url, args.out, args.width, args.height, args.wait, args.settle)
        except (RuntimeError, OSError) as err:
            print(f"render_view: {err}", file=sys.stderr)
            return 1
        finally:
            if view is not None:
                view.send_signal(signal.SIGTERM)  # mrhil view stops its viewer on SIGTERM
                view.wait(timeout=30)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
