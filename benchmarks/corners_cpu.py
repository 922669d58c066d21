"""CPU time per sensor frame of ``controller.loop.ControlLoop``, 1 and 4 corners, on the virtual bus.

N sensor frames per corner are queued on a python-can virtual bus before the loop starts; the loop
then answers them all (decode, law, encode, send) and the loop thread's CPU time
(``time.thread_time``) over the frames answered is reported, in us per frame - a figure that does not
depend on how busy the machine is, unlike a latency. ``--baseline FILE.py`` loads another version of
``controller/loop.py`` (e.g. ``git show HEAD~1:controller/loop.py > /tmp/old_loop.py``) and runs the same
single-corner case with it, printing the ratio new/baseline.

    .venv/bin/python benchmarks/corners_cpu.py [--frames 20000] [--repeat 5] [--baseline /tmp/old_loop.py]
                                               [--recorder]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
import uuid
from pathlib import Path
from types import ModuleType
from typing import Any

from bridge.bus import open_bus
from bridge.codec import Encoder
from bridge.contract import load_contract
from controller.config import ControllerConfig


def _load(path: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location("baseline_loop", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["baseline_loop"] = mod
    spec.loader.exec_module(mod)
    return mod


def cpu_per_frame_us(loop_mod: ModuleType, corners: tuple[int, ...], n: int,
                     record_dir: str | None = None) -> dict[str, Any]:
    """Queue ``n`` SENSOR frames per corner, run the loop until all are answered; CPU us per frame
    of the loop's thread (``record_dir``: with an in-process ``Recorder`` writing there - its writer
    thread's CPU is not counted, the loop thread's recording calls and GIL hand-offs are)."""
    contract = load_contract()
    ch = f"virtual:cpu-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(ch, contract=contract, kinds=("SENSOR",))
    sen_bus = open_bus(ch, contract=contract)
    base = ControllerConfig(
        K1=1.0,
        K2=2.0,
        sensor_rate_hz=1000.0,
        timeout_periods=1e9,
        answer_newest=False,
        status_period_s=1e6,
        velocity_source="frame",
    )
    cfgs = [base.replace(corner=c) for c in corners]
    rec = None
    if record_dir is not None:
        from bridge.mcap_log import Recorder

        rec = Recorder(str(Path(record_dir) / f"cpu-{uuid.uuid4().hex[:8]}.mcap"), contract)
    loop = loop_mod.ControlLoop(cfgs[0] if len(cfgs) == 1 else cfgs, contract, ctl_bus, recorder=rec)
    loop.warm_up()
    encs = [Encoder(contract, corner=c) for c in corners]
    for k in range(n):
        y = 0.001 * (k % 50)
        for enc in encs:
            sen_bus.send(enc.sensor(k % 65536, y, None))
    t0 = time.thread_time()
    w0 = time.perf_counter()
    m = loop.run(duration_s=0.05 + 2e-4 * n * len(corners))
    cpu = time.thread_time() - t0
    wall = time.perf_counter() - w0
    if rec is not None:
        rec.close()
    ctl_bus.shutdown()
    sen_bus.shutdown()
    answered = m.commands_sent
    return {
        "corners": len(corners),
        "frames": n * len(corners),
        "answered": answered,
        "cpu_us_per_frame": 1e6 * cpu / max(answered, 1),
        "wall_s": wall,
    }


def paced_latency(corners: tuple[int, ...], rate_hz: float, duration_s: float) -> dict[str, Any]:
    """A sender thread paces SENSOR frames of ``corners`` at ``rate_hz`` (all corners' frames of a
    period back to back, as a plant sends them) for ``duration_s``; the loop answers them. Returns
    the loop's per-corner latency figures (us) and deadline misses."""
    import threading

    contract = load_contract()
    ch = f"virtual:lat-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(ch, contract=contract, kinds=("SENSOR",))
    sen_bus = open_bus(ch, contract=contract, kinds=())
    base = ControllerConfig(
        K1=0.0, K2=2.0, sensor_rate_hz=rate_hz, timeout_periods=10.0, max_velocity_mismatch_mps=8.0
    )
    import controller.loop as new

    loop = new.ControlLoop([base.replace(corner=c) for c in corners], contract, ctl_bus)
    loop.warm_up()
    encs = [Encoder(contract, corner=c) for c in corners]
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    th.start()
    time.sleep(0.2)
    period = 1.0 / rate_hz
    t0 = time.perf_counter()
    k = 0
    import math

    while time.perf_counter() - t0 < duration_s:
        y = 0.01 * math.sin(2 * math.pi * k * period)
        z = 0.02 * math.pi * math.cos(2 * math.pi * k * period)
        for enc in encs:
            sen_bus.send(enc.sensor(k % 65536, y, z))
        k += 1
        delay = t0 + k * period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    time.sleep(0.005)
    stop.set()
    th.join(10.0)
    ctl_bus.shutdown()
    sen_bus.shutdown()
    return {
        name: {
            "p50_us": c["latency_p50_us"],
            "p99_us": c["latency_p99_us"],
            "max_us": c["latency_max_us"],
            "misses": c["deadline_misses"],
            "samples": c["latency_samples"],
        }
        for name, c in loop.metrics.corners.items()
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20000, help="frames per corner")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--baseline", metavar="LOOP.py", help="another controller/loop.py to compare (1 corner)")
    ap.add_argument(
        "--latency",
        type=float,
        metavar="HZ",
        default=None,
        help="instead: paced sensor frames at HZ for --duration s, per-corner latency, 1 and 4 corners",
    )
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--recorder", action="store_true", help="with an in-process Recorder (MCAP, zstd)")
    args = ap.parse_args(argv)
    if args.latency:
        for corners in ((0,), (0, 1, 2, 3)):
            for name, r in paced_latency(corners, args.latency, args.duration).items():
                print(
                    f"{len(corners)} corner(s) {name}: p50 {r['p50_us']:.1f} us  p99 {r['p99_us']:.1f} us  "
                    f"max {r['max_us']:.1f} us  misses {r['misses']} of {r['samples']}"
                )
        return 0
    import controller.loop as new

    cases: list[tuple[str, ModuleType, tuple[int, ...]]] = [
        ("new 1 corner", new, (0,)),
        ("new 4 corners", new, (0, 1, 2, 3)),
    ]
    if args.baseline:
        base_mod = _load(str(Path(args.baseline)))
        cases.insert(0, ("baseline 1 corner", base_mod, (0,)))
        cases.append(("baseline 4 corners", base_mod, (0, 1, 2, 3)))
    import tempfile

    tmp = tempfile.TemporaryDirectory(prefix="mrhil-cpu-") if args.recorder else None
    results: dict[str, list[float]] = {name: [] for name, _, _ in cases}
    for _ in range(args.repeat):  # interleaved, so that a busy moment of the machine hits every case
        for name, mod, corners in cases:
            r = cpu_per_frame_us(
                mod, corners, args.frames // len(corners) if len(corners) > 1 else args.frames,
                None if tmp is None else tmp.name,
            )
            if r["answered"] != r["frames"]:
                print(f"{name}: answered {r['answered']} of {r['frames']}", file=sys.stderr)
            results[name].append(r["cpu_us_per_frame"])
    for name, vals in results.items():
        print(
            f"{name:<18} CPU per frame: median {statistics.median(vals):6.2f} us  min {min(vals):6.2f} us  "
            f"(runs: {', '.join(f'{v:.2f}' for v in vals)})"
        )
    if tmp is not None:
        tmp.cleanup()
    if args.baseline:
        b4 = statistics.median(results["baseline 4 corners"])
        print(f"four corners new/baseline: {statistics.median(results['new 4 corners']) / b4:.3f} (median)")
        b = statistics.median(results["baseline 1 corner"])
        v = statistics.median(results["new 1 corner"])
        print(
            f"single corner new/baseline: {v / b:.3f} (median), "
            f"{min(results['new 1 corner']) / min(results['baseline 1 corner']):.3f} (min)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
