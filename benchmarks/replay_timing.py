"""Benchmark: real-time replay timing on a virtual bus (moved out of tests/test_replay.py).

A log of ``--frames`` frames at 2,000 frames/s with a 50 ms gap half-way is replayed at speed 1 onto
a python-can ``virtual`` bus. Printed: the player's own timing error ``e_i = t_sent_i - t_due_i``
(median, p99, max, us), the lateness of the half-way gap (replayed gap - logged gap, ms) and the
ratio replayed span / logged span. The tests check the schedule on a simulated clock (no load can
disturb it); this measures what the host's scheduler adds.

    .venv/bin/python benchmarks/replay_timing.py [--frames 400] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import uuid
from pathlib import Path

import can

from bridge.bus import open_bus
from bridge.mcap_log import Recorder
from bridge.replay import replay_onto_bus

DT_S = 0.0005
GAP_S = 0.05
T0 = 1_700_000_000.0


def write_log(path: Path, n: int) -> list[float]:
    """Write the log; return the frames' timestamps (s)."""
    stamps = [T0 + i * DT_S + (GAP_S if i >= n // 2 else 0.0) for i in range(n)]
    with Recorder(path, None) as rec:
        for i, t in enumerate(stamps):
            rec.frame(can.Message(timestamp=t, arbitration_id=0x110, is_extended_id=False,
                                  data=bytes([i % 256] * 8)), "rx")
    return stamps


def one_run(path: Path, stamps: list[float]) -> dict[str, float]:
    spec = f"virtual:bench-replay-{uuid.uuid4().hex[:8]}"
    rx = open_bus(spec)
    try:
        report = replay_onto_bus(path, spec, speed=1.0)
        got = []
        while (msg := rx.recv(0.2)) is not None:
            got.append(msg.timestamp)
    finally:
        rx.shutdown()
    n = len(stamps)
    if len(got) != n:
        raise RuntimeError(f"received {len(got)} of {n} frames")
    gap_late = (got[n // 2] - got[n // 2 - 1]) - (stamps[n // 2] - stamps[n // 2 - 1])
    return {"median_us": report.timing_error_median_us or 0.0, "p99_us": report.timing_error_p99_us or 0.0,
            "max_us": report.timing_error_max_us or 0.0, "gap_late_ms": gap_late * 1e3,
            "span_ratio": (got[-1] - got[0]) / (stamps[-1] - stamps[0])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.frames < 4 or args.repeats < 1:
        ap.error(f"--frames must be >= 4 and --repeats >= 1, got {args.frames!r}, {args.repeats!r}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "replay.mcap"
        stamps = write_log(path, args.frames)
        runs = [one_run(path, stamps) for _ in range(args.repeats)]
    if args.json:
        print(json.dumps(runs))
        return 0
    for k, r in enumerate(runs):
        print(f"run {k}: timing error median {r['median_us']:.1f} us, p99 {r['p99_us']:.1f} us, "
              f"max {r['max_us']:.1f} us; half-way gap late by {r['gap_late_ms']:.3f} ms; "
              f"span ratio {r['span_ratio']:.5f}")
    print(f"median over runs: p99 {statistics.median(r['p99_us'] for r in runs):.1f} us, gap late "
          f"{statistics.median(r['gap_late_ms'] for r in runs):.3f} ms, span ratio "
          f"{statistics.median(r['span_ratio'] for r in runs):.5f} (1 = the log's own timing)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
