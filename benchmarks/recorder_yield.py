"""Benchmark: does a busy recorder process hold up a task that wakes on its CPU?

A control loop that wakes on the CPU where a recorder round (a few ms of decoding, encoding and
compressing) is running must get the CPU at once. This measures it without the rest of the
controller: a waker (nice 0, the default policy, as a controller at its default settings) wakes
every ``--period-ms`` on an absolute schedule, pinned to the same CPU as the recorder process,
and records how late each wake-up is (``benchmarks/platform_probe.py`` without SCHED_FIFO). The
recorder records ``--rate`` frames/s (raw + decoded, zstd) from a loopback frame tap, fed by a
producer on the other CPUs. Cases, interleaved over ``--rounds``:

* ``none``: no recorder (the platform's own wake-up lateness on that CPU);
* ``idle``: the recorder process at its default, ``SCHED_IDLE``;
* ``batch``: the recorder process at ``SCHED_BATCH`` nice 10 (the policy before this benchmark).

Printed per case: the waker's lateness p50/p99/max, the wake-ups more than one period late, the
recorder's CPU and frames lost; then the p99 and max ratios batch/idle and idle/none (medians over
the rounds), measured in this run.

    .venv/bin/python benchmarks/recorder_yield.py [--rate 9500] [--duration 10] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from platform_probe import PlatformProbe  # benchmarks/, the script's own folder
from recorder import Producer, _frames

from bridge.contract import load_contract
from bridge.mcap_log.framesock import FrameTapSender, pack_frame
from bridge.mcap_log.procsink import RecorderProcess

CASES = ("none", "idle", "batch")


def run_case(case: str, rate: float, duration_s: float, period_s: float, cpu: int,
             out: Path) -> dict[str, Any]:
    """One case: the waker on ``cpu`` for ``duration_s`` while the producer sends ``rate`` frames/s
    to the recorder process (also on ``cpu``), or to nobody (``none``)."""
    contract = load_contract()
    packed = [pack_frame(m) for m in _frames(contract, 16 * 1024)]
    rec = None
    if case != "none":
        rec = RecorderProcess(out, contract, {"benchmark": "recorder_yield"}, source="frametap:127.0.0.1:0",
                              cpu_affinity=(cpu,), sched=case)
    address = rec.source_address if rec is not None else None
    tap = FrameTapSender(address) if address is not None else None
    n = len(packed)
    send = (lambda i: tap.send_raw(packed[i % n])) if tap is not None else (lambda i: None)
    probe = PlatformProbe(period_s, fifo=False, cpus=(cpu,))
    probe.start()
    producer = Producer(send, rate, duration_s)
    producer.start()
    producer.join()
    result = probe.stop()
    probe.kill()
    stats: dict[str, Any] = {}
    if rec is not None:
        time.sleep(0.1)  # the last round
        rec.close()
        proc = rec.stats()["process"]
        stats = {"recorder_policy": rec.policy, "recorder_cpu_frac": proc["cpu_run_s"] / producer.wall_s,
                 "lost": int(proc.get("socket_drops", 0)) + (tap.dropped if tap is not None else 0)}
    if tap is not None:
        tap.close()
    return {"case": case, "sent": producer.sent, "frames_per_s": producer.sent / producer.wall_s,
            **result.as_dict(), **stats}


def _median(results: list[dict[str, Any]], case: str, key: str) -> float:
    return float(np.median([r[key] for r in results if r["case"] == case]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=9500.0, help="frames/s recorded (default 9500)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per case (default 10)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the cases, interleaved (default 3)")
    ap.add_argument("--period-ms", type=float, default=1.0, help="the waker's period, ms (default 1)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}")
    ap.add_argument("--cpu", type=int, help="the CPU of the waker and the recorder (default: the last one)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON only")
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    for c in cases:
        if c not in CASES:
            ap.error(f"--cases: unknown case {c!r} ({', '.join(CASES)})")
    if args.rate <= 0 or args.duration <= 0 or args.rounds < 1 or args.period_ms <= 0:
        ap.error("--rate, --duration, --period-ms must be positive and --rounds at least 1")
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[-1] if args.cpu is None else args.cpu
    if cpu not in allowed:
        ap.error(f"--cpu {cpu} is not one of this process's CPUs {allowed}")
    others = [c for c in allowed if c != cpu]
    if others:  # the producer (and this process) off the measured CPU, as another ECU would be
        os.sched_setaffinity(0, set(others))
    results = []
    with tempfile.TemporaryDirectory(prefix="mrhil-yield-") as tmp:
        for rnd in range(args.rounds):
            for case in cases:
                r = run_case(case, args.rate, args.duration, args.period_ms / 1e3, cpu,
                             Path(tmp) / f"{case}{rnd}.mcap")
                r["round"] = rnd
                results.append(r)
                if not args.json:
                    extra = (f"; recorder {r['recorder_policy']}, CPU {100 * r['recorder_cpu_frac']:.1f} %, "
                             f"lost {r['lost']}" if "recorder_policy" in r else "")
                    print(f"round {rnd} {case:5s} waker late p50 {r['late_p50_us']:7.1f} us  p99 "
                          f"{r['late_p99_us']:7.1f} us  max {r['late_max_us']:8.1f} us  over a period "
                          f"{r['over_period']:4d} of {r['ticks']}  ({r['frames_per_s']:.0f} frames/s{extra})",
                          flush=True)
    lost = sum(r.get("lost", 0) for r in results)
    ratios = {}
    for a, b in (("batch", "idle"), ("idle", "none"), ("batch", "none")):
        if a in cases and b in cases:
            for key in ("late_p99_us", "late_max_us"):
                ratios[f"{a}/{b} {key}"] = _median(results, a, key) / _median(results, b, key)
    if args.json:
        print(json.dumps({"cpu": cpu, "results": results, "ratios": ratios, "lost": lost}, indent=2))
    else:
        print(f"waker and recorder on CPU {cpu}, producer on {others or [cpu]}; {args.rounds} round(s) of "
              f"{args.duration:g} s; medians over the rounds:")
        for case in cases:
            print(f"  {case:5s} p99 {_median(results, case, 'late_p99_us'):8.1f} us  max "
                  f"{_median(results, case, 'late_max_us'):8.1f} us  over a period "
                  f"{_median(results, case, 'over_period'):.0f}")
        for name, v in ratios.items():
            print(f"  {name}: {v:.2f}x")
        print(f"frames lost by the recorder: {lost}")
    return 0 if lost == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
