"""Benchmark: how much data a recorder killed with SIGKILL in full flow loses (moved out of the tests).

A child process records ~5,000 CAN frames/s (plus a plant state every 50 frames) with the default
``Recorder`` (``flush_interval_s`` = 0.1 s, 32 KiB chunks) and is SIGKILLed after ``--run`` seconds.
The ``.part`` file is recovered and the loss is ``t_kill - t_last_recovered`` (s). Printed per run and
summarised: absolute seconds and the ratio to the flush interval (1.0 = one interval lost). The module
docstring of ``bridge/mcap_log/recorder.py`` promises about one interval; ``tests/test_mcap_sigkill.py``
checks order and completeness, not this figure.

    .venv/bin/python benchmarks/recorder_sigkill.py [--runs 5] [--run 1.5]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bridge.mcap_log import recover

FLUSH_INTERVAL_S = 0.1  # the Recorder's default
CHILD = """
import sys, time, can
from bridge.mcap_log import Recorder
rec = Recorder(sys.argv[1], None)
msg = can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False)
i = 0
print("started", flush=True)
while True:
    for _ in range(50):
        msg.timestamp = time.time()
        msg.data[0] = i % 256
        rec.frame(msg)
        i += 1
    rec.plant_state(time.time_ns(), step=i, y_m=0.001 * i)
    time.sleep(0.01)
"""


def one_run(workdir: Path, run_s: float, k: int) -> float:
    """Record for ``run_s`` seconds, SIGKILL, recover; return the seconds of data lost."""
    path = workdir / f"killed{k}.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "started"
        time.sleep(run_s)
        killed_ns = time.time_ns()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    report = recover(Path(str(path) + ".part"))
    if report.last_ns is None:
        raise RuntimeError(f"run {k}: nothing recovered ({report.summary()})")
    return (killed_ns - report.last_ns) / 1e9


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--run", type=float, default=1.5, help="seconds recorded before the kill")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.runs < 1 or not args.run > 0:
        ap.error(f"--runs must be >= 1 and --run > 0, got {args.runs!r}, {args.run!r}")
    with tempfile.TemporaryDirectory() as tmp:
        lost = [one_run(Path(tmp), args.run, k) for k in range(args.runs)]
    out = {"runs": args.runs, "lost_s": lost, "lost_median_s": statistics.median(lost),
           "lost_max_s": max(lost), "flush_interval_s": FLUSH_INTERVAL_S,
           "lost_max_over_interval": max(lost) / FLUSH_INTERVAL_S}
    if args.json:
        print(json.dumps(out))
        return 0
    for k, x in enumerate(lost):
        print(f"run {k}: lost {x * 1e3:.1f} ms")
    print(f"SIGKILL loss: median {out['lost_median_s'] * 1e3:.1f} ms, max {out['lost_max_s'] * 1e3:.1f} ms "
          f"= {out['lost_max_over_interval']:.2f} x flush_interval_s ({FLUSH_INTERVAL_S} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
