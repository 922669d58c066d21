"""CAN ping-pong round trip on vcan0: python-can socketcan vs a raw AF_CAN socket, two processes.

An echo process answers every request; the pinger times ``send`` -> matching ``recv`` with
``time.perf_counter_ns``. Both the python-can ``socketcan`` bus and a bare ``socket(AF_CAN)``
(the baseline, no python-can) run in the same invocation, so the ratio is like for like.
Prints median, p99, min and max in microseconds and the python-can / raw ratio.

Where this machine has no vcan0 it re-runs itself under ``mrhil vcan run`` (User-Mode Linux),
so ``mrhil bench vcan_pingpong`` works anywhere the VM lane does. ``--direct`` disables that.

    python benchmarks/vcan_pingpong.py [--rounds N] [--warmup N] [--channel vcan0] [--direct]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import struct
import subprocess
import sys
import time

REQ_ID, REP_ID = 0x123, 0x321
_FMT = "=IB3x8s"  # struct can_frame: can_id, len, pad, data[8]


def vcan_ok(channel: str) -> bool:
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except (AttributeError, OSError):
        return False
    return True


def echo_raw(channel: str, n: int) -> None:
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
        sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", REQ_ID, 0x7FF))
        sock.bind((channel,))
        print("ready", flush=True)
        for _ in range(n):
            _, dlc, data = struct.unpack(_FMT, sock.recv(16))
            sock.send(struct.pack(_FMT, REP_ID, dlc, data))


def echo_pycan(channel: str, n: int) -> None:
    import can

    with can.Bus(interface="socketcan", channel=channel,
                 can_filters=[{"can_id": REQ_ID, "can_mask": 0x7FF, "extended": False}]) as bus:
        print("ready", flush=True)
        for _ in range(n):
            msg = bus.recv(timeout=30)
            if msg is None:
                raise SystemExit("echo: timed out")
            bus.send(can.Message(arbitration_id=REP_ID, is_extended_id=False, data=msg.data))


def ping_raw(channel: str, n: int) -> list[int]:
    rtts = []
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
        sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", REP_ID, 0x7FF))
        sock.bind((channel,))
        sock.settimeout(30)
        for i in range(n):
            payload = struct.pack("=Q", i)
            t0 = time.perf_counter_ns()
            sock.send(struct.pack(_FMT, REQ_ID, 8, payload))
            _, _, data = struct.unpack(_FMT, sock.recv(16))
            rtts.append(time.perf_counter_ns() - t0)
            if data != payload:
                raise SystemExit(f"raw: reply {i} carried {data!r}, want {payload!r}")
    return rtts


def ping_pycan(channel: str, n: int) -> list[int]:
    import can

    rtts = []
    with can.Bus(interface="socketcan", channel=channel,
                 can_filters=[{"can_id": REP_ID, "can_mask": 0x7FF, "extended": False}]) as bus:
        for i in range(n):
            payload = struct.pack("=Q", i)
            msg = can.Message(arbitration_id=REQ_ID, is_extended_id=False, data=payload)
            t0 = time.perf_counter_ns()
            bus.send(msg)
            reply = bus.recv(timeout=30)
            rtts.append(time.perf_counter_ns() - t0)
            if reply is None or bytes(reply.data) != payload:
                raise SystemExit(f"python-can: reply {i} was {reply!r}, want data {payload!r}")
    return rtts


def measure(kind: str, channel: str, rounds: int, warmup: int) -> list[int]:
    total = rounds + warmup
    echo = subprocess.Popen([sys.executable, __file__, "--echo", kind, "--channel", channel,
                             "--rounds", str(total), "--warmup", "0"], stdout=subprocess.PIPE, text=True)
    try:
        assert echo.stdout is not None
        if echo.stdout.readline().strip() != "ready":
            raise SystemExit(f"{kind} echo process did not start")
        rtts = (ping_pycan if kind == "pycan" else ping_raw)(channel, total)
        if echo.wait(timeout=30) != 0:
            raise SystemExit(f"{kind} echo process failed")
    finally:
        if echo.poll() is None:
            echo.kill()
    return rtts[warmup:]


def summary(rtts: list[int]) -> dict[str, float]:
    us = sorted(t / 1000 for t in rtts)
    return {"median": statistics.median(us), "p99": us[min(len(us) - 1, int(0.99 * len(us)))],
            "min": us[0], "max": us[-1]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--channel", default="vcan0")
    parser.add_argument("--direct", action="store_true", help="never re-run under `mrhil vcan run`")
    parser.add_argument("--echo", choices=("raw", "pycan"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.rounds < 1 or args.warmup < 0:
        parser.error(f"--rounds must be >= 1 and --warmup >= 0, got {args.rounds} and {args.warmup}")
    if args.echo:
        (echo_pycan if args.echo == "pycan" else echo_raw)(args.channel, args.rounds)
        return 0
    if not vcan_ok(args.channel):
        if args.direct:
            print(f"vcan_pingpong: {args.channel} is not available here", file=sys.stderr)
            return 1
        print(f"vcan_pingpong: no {args.channel} here; re-running under `mrhil vcan run`", flush=True)
        cmd = [sys.executable, "-m", "bridge", "vcan", "run", "--", sys.executable,
               os.path.abspath(__file__), "--direct", "--rounds", str(args.rounds),
               "--warmup", str(args.warmup), "--channel", args.channel]
        return subprocess.call(cmd)
    print(f"vcan_pingpong: {args.rounds} round trips (+{args.warmup} warm-up) on {args.channel}, "
          f"kernel {os.uname().release}, two processes")
    results = {
        kind: summary(measure(kind, args.channel, args.rounds, args.warmup)) for kind in ("raw", "pycan")
    }
    for kind, label in (("raw", "raw AF_CAN socket (baseline)"), ("pycan", "python-can socketcan")):
        r = results[kind]
        print(f"  {label:<30} median {r['median']:8.1f} us  p99 {r['p99']:8.1f} us  "
              f"min {r['min']:7.1f} us  max {r['max']:9.1f} us")
    ratio = results["pycan"]["median"] / results["raw"]["median"]
    print(f"  python-can / raw median ratio: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
