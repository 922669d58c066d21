"""Controller loop latency on python-can's virtual bus, against a bare echo loop as the baseline.

A sensor thread sends SENSOR frames at ``--rate`` Hz (sleep-paced, like a plant would) for
``--duration`` s; the controller loop (``controller.loop.ControlLoop``) answers each one. The same
run is repeated with a *bare echo* in place of the controller: ``recv`` -> ``send`` of a
precomputed frame, no decode, law or encode - the floor set by the virtual bus and the thread
wake-up. Printed: p50/p99/max of sensor-send -> command-send latency (the loop's own metric, see
``controller.loop``), deadline misses (latency above one period), timeouts, and the ratio of the
controller's p50/p99 to the echo's.

    .venv/bin/python benchmarks/controller_loop.py [--rate 1000] [--duration 10] [--switch-interval 1e-4]
    .venv/bin/mrhil vcan run -- .venv/bin/python benchmarks/controller_loop.py --bus socketcan:vcan0
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import uuid
from typing import Any

import numpy as np

from bridge.bus import open_bus
from bridge.codec import Encoder
from bridge.contract import load_contract
from controller.config import ControllerConfig, RtOptions
from controller.loop import ControlLoop


def _sensor(bus: Any, enc: Encoder, rate: float, duration: float, drain: Any) -> int:
    period = 1.0 / rate
    n = int(duration * rate)
    t0 = time.perf_counter()
    for k in range(n):
        bus.send(enc.sensor(k, 0.01 * np.sin(0.01 * k), None))
        drain()
        due = t0 + (k + 1) * period
        d = due - time.perf_counter()
        if d > 0:
            time.sleep(d)
    return n


def _channel(bus: str, tag: str) -> str:
    return f"virtual:{tag}-{uuid.uuid4().hex[:8]}" if bus == "virtual" else bus


def run_controller(rate: float, duration: float, switch: float | None,
                   bus: str = "virtual") -> dict[str, Any]:
    contract = load_contract()
    ch = _channel(bus, "bench")
    ctl_bus = open_bus(ch, contract=contract, kinds=("SENSOR",))
    sen_bus = open_bus(ch, contract=contract)
    cfg = ControllerConfig(K1=1.0, K2=2.0, sensor_rate_hz=rate, velocity_source="fractional", q=0.98,
                           rt=RtOptions(switch_interval_s=switch, gc_freeze=True))
    loop = ControlLoop(cfg, contract, ctl_bus)
    loop.warm_up()
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    th.start()
    time.sleep(0.2)

    def drain() -> None:
        while sen_bus.recv(0.0) is not None:
            pass

    _sensor(sen_bus, Encoder(contract, corner=0), rate, duration, drain)
    stop.set()
    th.join()
    ctl_bus.shutdown()
    sen_bus.shutdown()
    m = loop.metrics
    return {"p50": m.latency_p50_us, "p99": m.latency_p99_us, "max": m.latency_max_us, "n": m.latency_samples,
            "misses": m.deadline_misses, "timeouts": m.timeouts, "frames": m.sensor_frames}


def run_echo(rate: float, duration: float, switch: float | None, bus: str = "virtual") -> dict[str, Any]:
    contract = load_contract()
    ch = _channel(bus, "echo")
    ctl_bus = open_bus(ch, contract=contract, kinds=("SENSOR",))
    sen_bus = open_bus(ch, contract=contract)
    reply = Encoder(contract, corner=0).damper_command(0, 0.0, 0.0)
    lat: list[int] = []
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            msg = ctl_bus.recv(0.05)
            if msg is None:
                continue
            ctl_bus.send(reply, timeout=0.0)
            lat.append(int(time.time() * 1e9) - int(msg.timestamp * 1e9))

    old = sys.getswitchinterval()
    if switch is not None:
        sys.setswitchinterval(switch)
    th = threading.Thread(target=echo, daemon=True)
    th.start()
    time.sleep(0.2)

    def drain() -> None:
        while sen_bus.recv(0.0) is not None:
            pass

    try:
        _sensor(sen_bus, Encoder(contract, corner=0), rate, duration, drain)
    finally:
        stop.set()
        th.join()
        sys.setswitchinterval(old)
        ctl_bus.shutdown()
        sen_bus.shutdown()
    a = np.asarray(lat, dtype=np.float64) / 1e3
    period_us = 1e6 / rate
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": a.size, "misses": int((a > period_us).sum()), "timeouts": 0, "frames": a.size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--switch-interval", type=float, default=None,
                    help="sys.setswitchinterval during the runs (default: Python's 5 ms)")
    ap.add_argument("--bus", default="virtual",
                    help="virtual (a fresh channel) or a bus spec such as socketcan:vcan0")
    args = ap.parse_args()
    echo = run_echo(args.rate, args.duration, args.switch_interval, args.bus)
    ctl = run_controller(args.rate, args.duration, args.switch_interval, args.bus)
    print(f"bus {args.bus}; {ctl['n']} latency samples; latency = sensor frame timestamp -> after our send")
    for name, r in (("bare echo", echo), ("controller", ctl)):
        print(f"{name:10s} {r['frames']:6d} frames at {args.rate:g} Hz: latency p50 {r['p50']:8.1f} us  "
              f"p99 {r['p99']:8.1f} us  max {r['max']:9.1f} us  deadline misses {r['misses']}  "
              f"timeouts {r['timeouts']}")
    print(f"ratio controller / echo: p50 {ctl['p50'] / echo['p50']:.2f}x  "
          f"p99 {ctl['p99'] / echo['p99']:.2f}x")


if __name__ == "__main__":
    main()
