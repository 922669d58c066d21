"""Soak: a realtime HIL run of configurable length; latency percentiles, deadline misses per minute, RSS.

Runs ``mrhil hil --mode realtime --before 0 --duration S --json`` (the embedded virtual-bus rig:
plant, controller and recorder in one process, paced by the wall clock) as a child process, samples
the child's resident set size (``/proc/PID/status`` VmRSS) every ``--rss-every`` seconds, and reads
the run's MCAP afterwards: every ``/controller/state`` record carries the controller's latency for
that sample (``latency_ns``: sender's send time -> our command sent). A *deadline miss* is a latency
above one sensor period (the controller loop's definition). Reported:

* latency p50 / p99 / max over the run, and per window of ``--window`` seconds (default 60 s);
* deadline misses per minute (per window, scaled to 60 s) and in total (also the rig's own count);
* RSS of the child at the start and the end of the controlled segment (ratio; a leak shows as a
  growing RSS; sampled from the rig's "segment" line, after imports and JIT, to the segment's end);
* ``p50_ratio``: the p50 latency of the last window over that of the first.

    .venv/bin/python benchmarks/soak_realtime.py                      # 30 minutes
    .venv/bin/python benchmarks/soak_realtime.py --duration 300       # 5 minutes
    .venv/bin/python benchmarks/soak_realtime.py --short --json       # 20 s (CI), JSON on stdout

Exit status: 0 when the run completed, 1 when the rig failed (its stderr tail is printed), or with
``--max-ratio`` when the RSS ratio exceeds it; 2 on a bad option.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHORT_S = 20.0
LONG_S = 1800.0


@dataclass
class Window:
    """One window of wall time: latency percentiles (µs) and deadline misses (count and per minute)."""

    index: int
    t_start_s: float
    samples: int
    p50_us: float
    p99_us: float
    max_us: float
    misses: int
    misses_per_min: float


@dataclass
class RealtimeSoak:
    duration_s: float
    sensor_rate_hz: float
    wall_s: float
    samples: int
    p50_us: float
    p99_us: float
    max_us: float
    misses: int
    misses_per_min: float
    rig_deadline_misses: int | None
    rss_start_mib: float
    rss_end_mib: float
    rss_max_mib: float
    rss_ratio: float
    p50_ratio: float
    windows: list[Window] = field(default_factory=list)
    rss_series_mib: list[float] = field(default_factory=list)  # one sample per window of wall time


def _rss_mib(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


def _mrhil() -> str:
    exe = Path(sys.executable).with_name("mrhil")
    return str(exe) if exe.exists() else "mrhil"


def run_rig(duration_s: float, rate_hz: float, mcap: Path,
            rss_every_s: float) -> tuple[dict[str, Any], list[float], float]:
    """Run the realtime rig; return (its JSON summary, RSS samples in MiB, wall seconds).

    RSS is sampled only while the controlled segment runs: from the rig's "segment" line on stderr
    (imports and JIT warm-up are over) until ``duration_s`` later (before the summary is computed).
    """
    cmd = [_mrhil(), "hil", "--mode", "realtime", "--before", "0", "--transient", "0", "--duration",
           f"{duration_s:g}", "--sensor-rate", f"{rate_hz:g}", "--record", str(mcap), "--rerun", "none",
           "--json"]
    t0 = time.perf_counter()
    started: list[float] = []
    err_lines: list[str] = []

    def watch(stream: Any) -> None:
        for raw in stream:
            line = raw.decode(errors="replace")
            err_lines.append(line)
            if not started and "segment" in line:
                started.append(time.perf_counter())

    with tempfile.TemporaryFile() as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.PIPE)
        reader = threading.Thread(target=watch, args=(proc.stderr,), daemon=True)
        reader.start()
        rss: list[float] = []
        while proc.poll() is None:
            now = time.perf_counter()
            if started and now <= started[0] + duration_s:
                sample = _rss_mib(proc.pid)
                if sample is not None:
                    rss.append(sample)
            try:
                proc.wait(timeout=rss_every_s)
            except subprocess.TimeoutExpired:
                pass
        wall = time.perf_counter() - t0
        reader.join(timeout=5.0)
        out.seek(0)
        text, errors = out.read().decode(), "".join(err_lines)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{errors[-2000:]}")
    return json.loads(text), rss, wall


def latencies(mcap: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s, latency_us)`` of every /controller/state record (t from the first record, wall clock)."""
    from bridge.mcap_log import LogReader

    t, lat = [], []
    with LogReader(mcap) as reader:
        for m in reader.messages(["/controller/state"]):
            if m.message.latency_ns > 0:
                t.append(m.message.timestamp_ns)
                lat.append(m.message.latency_ns / 1e3)
    ts = np.asarray(t, dtype=np.float64)
    return (ts - ts[0]) / 1e9 if ts.size else ts, np.asarray(lat, dtype=np.float64)


def summarise(t_s: np.ndarray, lat_us: np.ndarray, period_us: float, window_s: float) -> list[Window]:
    """Cut the run into windows of ``window_s``; a miss is a latency above one period."""
    out: list[Window] = []
    if not t_s.size:
        return out
    n_win = max(1, math.floor(t_s[-1] / window_s))  # whole windows; the tail joins the last one
    index = np.minimum((t_s // window_s).astype(np.int64), n_win - 1)
    for w in range(n_win):
        x = lat_us[index == w]
        if not x.size:
            continue
        span = window_s if w < n_win - 1 else max(float(t_s[-1]) - w * window_s, window_s)
        misses = int(np.count_nonzero(x > period_us))
        out.append(Window(w, w * window_s, int(x.size), float(np.percentile(x, 50)),
                          float(np.percentile(x, 99)), float(x.max()), misses, misses * 60.0 / span))
    return out


def run_soak(duration_s: float, rate_hz: float, window_s: float, rss_every_s: float,
             keep: Path | None = None) -> RealtimeSoak:
    with tempfile.TemporaryDirectory(prefix="mrhil-soak-") as d:
        mcap = keep if keep is not None else Path(d) / "soak.mcap"
        summary, rss, wall = run_rig(duration_s, rate_hz, mcap, rss_every_s)
        t_s, lat = latencies(mcap)
    period_us = 1e6 / rate_hz
    wins = summarise(t_s, lat, period_us, window_s)
    ctl = (summary.get("segments") or [{}])[-1].get("controller", {})
    misses = int(np.count_nonzero(lat > period_us)) if lat.size else 0
    span_min = max(float(t_s[-1]) if t_s.size else duration_s, 1e-9) / 60.0
    steady = rss
    return RealtimeSoak(
        duration_s=duration_s, sensor_rate_hz=rate_hz, wall_s=wall, samples=int(lat.size),
        p50_us=float(np.percentile(lat, 50)) if lat.size else math.nan,
        p99_us=float(np.percentile(lat, 99)) if lat.size else math.nan,
        max_us=float(lat.max()) if lat.size else math.nan,
        misses=misses, misses_per_min=misses / span_min, rig_deadline_misses=ctl.get("deadline_misses"),
        rss_start_mib=steady[0] if steady else math.nan, rss_end_mib=steady[-1] if steady else math.nan,
        rss_max_mib=max(rss) if rss else math.nan,
        rss_ratio=steady[-1] / steady[0] if steady else math.nan,
        p50_ratio=wins[-1].p50_us / wins[0].p50_us if wins else math.nan,
        windows=wins,
        rss_series_mib=steady[:: max(1, round(window_s / rss_every_s))] + steady[-1:],
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=None,
                    help=f"seconds of realtime run (default {LONG_S:g})")
    ap.add_argument("--short", action="store_true", help=f"CI size: {SHORT_S:g} s, 5 s windows")
    ap.add_argument("--sensor-rate", type=float, default=100.0, help="sensor rate, Hz (default 100)")
    ap.add_argument("--window", type=float, default=None, help="window, s (default 60; 5 with --short)")
    ap.add_argument("--rss-every", type=float, default=1.0, help="RSS sampling interval, s (default 1)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run's MCAP at this path")
    ap.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    ap.add_argument("--max-ratio", type=float, default=None, help="exit 1 when the RSS ratio exceeds this")
    args = ap.parse_args(argv)
    duration = args.duration if args.duration is not None else (SHORT_S if args.short else LONG_S)
    window = args.window if args.window is not None else (5.0 if args.short else 60.0)
    if not (math.isfinite(duration) and 1.0 <= duration <= 86_400.0):
        ap.error(f"--duration must be in [1, 86400] s, got {duration!r}")
    if not (math.isfinite(window) and 1.0 <= window <= duration):
        ap.error(f"--window must be in [1, duration] s, got {window!r}")
    if not (math.isfinite(args.rss_every) and 0.05 <= args.rss_every <= 60.0):
        ap.error(f"--rss-every must be in [0.05, 60] s, got {args.rss_every!r}")
    try:
        res = run_soak(duration, args.sensor_rate, window, args.rss_every, args.keep)
    except RuntimeError as err:
        print(f"soak_realtime: {err}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(asdict(res), indent=2))
    else:
        print(f"soak_realtime: {res.duration_s:g} s realtime at {res.sensor_rate_hz:g} Hz "
              f"({res.samples} samples, {res.wall_s:.0f} s wall)")
        print(f"  latency p50 {res.p50_us:.0f} us, p99 {res.p99_us:.0f} us, max {res.max_us:.0f} us; "
              f"deadline misses {res.misses} ({res.misses_per_min:.2f}/min; rig counted "
              f"{res.rig_deadline_misses})")
        print(f"  RSS {res.rss_start_mib:.1f} -> {res.rss_end_mib:.1f} MiB (max {res.rss_max_mib:.1f}, "
              f"ratio {res.rss_ratio:.3f}); p50 last/first window {res.p50_ratio:.2f}")
        for w in res.windows:
            print(f"  [{w.t_start_s:6.0f} s] n={w.samples} p50={w.p50_us:.0f} p99={w.p99_us:.0f} "
                  f"max={w.max_us:.0f} us misses={w.misses} ({w.misses_per_min:.2f}/min)")
    if args.max_ratio is not None and not res.rss_ratio <= args.max_ratio:
        print(f"soak_realtime: FAIL: RSS ratio {res.rss_ratio:.3f} exceeds {args.max_ratio}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
