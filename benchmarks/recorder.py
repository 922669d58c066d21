"""Benchmark: record a fully loaded 1 Mbit/s classical CAN bus (>= 9,000 frames/s) to MCAP.

A producer thread sends contract SENSOR frames (8 bytes, built by the real Encoder) onto a
``virtual`` bus at ``--rate`` frames/s for ``--duration`` seconds; a receive loop like
``mrhil record`` records every frame raw, decodes it and records the decoded signals. Zero loss
means: frames sent == frames received == raw messages in the file, and ``Recorder.dropped == 0``.

CPU use of the recorder = (process CPU time - producer thread CPU time) / wall time, in the same
run as a baseline: python-can's own ``can.Notifier`` + ``can.Logger`` writing candump ``.log``
(raw frames only). Ratios are ours / baseline.

    .venv/bin/python benchmarks/recorder.py [--duration 12] [--rate 9500]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import threading
import time
from typing import Any

import can

from bridge.bus import open_bus
from bridge.codec import Decoder, Encoder
from bridge.contract import Contract, load_contract
from bridge.mcap_log import LogReader, Recorder
from bridge.mcap_log import schemas as S
from bridge.mcap_log.decoded import record_decoded


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class Producer(threading.Thread):
    """Send ``frames`` cyclically at ``rate`` frames/s for ``duration`` seconds."""

    def __init__(self, bus: can.BusABC, frames: list[can.Message], rate: float, duration: float) -> None:
        super().__init__(name="producer", daemon=True)
        self.bus, self.frames, self.rate, self.duration = bus, frames, rate, duration
        self.sent = 0
        self.cpu_s = 0.0
        self.wall_s = 0.0

    def run(self) -> None:
        t0 = time.perf_counter()
        n_frames = len(self.frames)
        total = int(self.rate * self.duration)
        while self.sent < total:
            due = min(total, int((time.perf_counter() - t0) * self.rate) + 1)
            while self.sent < due:
                self.bus.send(self.frames[self.sent % n_frames])
                self.sent += 1
            time.sleep(0.0005)
        self.wall_s = time.perf_counter() - t0
        self.cpu_s = time.thread_time()


def _frames(contract: Contract, n: int) -> list[can.Message]:
    enc = Encoder(contract, corner=0)
    return [enc.sensor(i % 65536, 0.001 * (i % 1000), velocity_mps=0.01 * (i % 100)) for i in range(n)]


def run_ours(
    contract: Contract, frames: list[can.Message], rate: float, duration: float, out: str
) -> dict[str, Any]:
    rx = open_bus("virtual:bench_ours", contract=contract, kinds=("SENSOR",))
    tx = open_bus("virtual:bench_ours")
    decoder = Decoder(contract)
    producer = Producer(tx, frames, rate, duration)
    cpu0, wall0 = _cpu(), time.perf_counter()
    received = 0
    with Recorder(out, contract, metadata={"benchmark": "recorder"}) as rec:
        producer.start()
        while producer.is_alive() or received < producer.sent:
            msg = rx.recv(0.05)
            if msg is None:
                continue
            rec.frame(msg, "rx")
            record_decoded(rec, decoder, msg)
            received += 1
    wall = time.perf_counter() - wall0
    cpu = _cpu() - cpu0 - producer.cpu_s
    rx.shutdown()
    tx.shutdown()
    with LogReader(out) as log:
        topics = log.topics()
    return {
        "sent": producer.sent,
        "received": received,
        "raw_in_file": topics.get(S.TOPIC_CAN_RX, 0),
        "decoded_in_file": topics.get(S.TOPIC_SENSOR, 0),
        "dropped": rec.dropped,
        "queue_high_water": rec.queue_high_water,
        "frames_per_s": producer.sent / producer.wall_s,
        "wall_s": wall,
        "recorder_cpu_s": cpu,
        "recorder_cpu_frac": cpu / wall,
        "writer_thread_cpu_frac": rec.writer_cpu_s / wall,
        "file_bytes": os.path.getsize(out),
    }


def run_baseline(frames: list[can.Message], rate: float, duration: float, out: str) -> dict[str, Any]:
    rx = open_bus("virtual:bench_base")
    tx = open_bus("virtual:bench_base")
    producer = Producer(tx, frames, rate, duration)
    logger = can.Logger(out)
    counter = _Count()
    cpu0, wall0 = _cpu(), time.perf_counter()
    notifier = can.Notifier(rx, [logger, counter], timeout=0.05)
    producer.start()
    producer.join()
    while counter.n < producer.sent and time.perf_counter() - wall0 < duration + 30:
        time.sleep(0.01)
    notifier.stop()
    logger.stop()
    wall = time.perf_counter() - wall0
    cpu = _cpu() - cpu0 - producer.cpu_s
    rx.shutdown()
    tx.shutdown()
    with open(out) as fh:
        lines = sum(1 for _ in fh)
    return {
        "sent": producer.sent,
        "received": counter.n,
        "raw_in_file": lines,
        "frames_per_s": producer.sent / producer.wall_s,
        "wall_s": wall,
        "recorder_cpu_s": cpu,
        "recorder_cpu_frac": cpu / wall,
        "file_bytes": os.path.getsize(out),
    }


class _Count(can.Listener):
    def __init__(self) -> None:
        self.n = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.n += 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=12.0, help="seconds per phase (default 12)")
    ap.add_argument("--rate", type=float, default=9500.0, help="frames/s (default 9500; >= 9000 = full bus)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON only")
    args = ap.parse_args(argv)
    contract = load_contract()
    frames = _frames(contract, 16 * 1024)
    with tempfile.TemporaryDirectory() as tmp:
        ours = run_ours(contract, frames, args.rate, args.duration, os.path.join(tmp, "bench.mcap"))
        base = run_baseline(frames, args.rate, args.duration, os.path.join(tmp, "bench.log"))
    zero_loss = ours["sent"] == ours["received"] == ours["raw_in_file"] and ours["dropped"] == 0
    result = {
        "ours": ours,
        "baseline_python_can_logger_log": base,
        "zero_loss": zero_loss,
        "cpu_ratio_ours_over_baseline": ours["recorder_cpu_s"] / base["recorder_cpu_s"],
        "bytes_per_frame_ours": ours["file_bytes"] / max(1, ours["raw_in_file"]),
        "bytes_per_frame_baseline": base["file_bytes"] / max(1, base["raw_in_file"]),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"load: {ours['sent']} frames in {args.duration:g} s = "
            f"{ours['frames_per_s']:.0f} frames/s (virtual bus)"
        )
        print(
            f"ours (MCAP raw + decoded, zstd): received {ours['received']}, "
            f"raw in file {ours['raw_in_file']}, "
            f"decoded in file {ours['decoded_in_file']}, dropped {ours['dropped']}, "
            f"queue high-water {ours['queue_high_water']}"
        )
        print(
            f"  recorder CPU {100 * ours['recorder_cpu_frac']:.1f}% of one core "
            f"(writer thread {100 * ours['writer_thread_cpu_frac']:.1f}%), "
            f"{result['bytes_per_frame_ours']:.1f} bytes/frame"
        )
        print(
            f"baseline (can.Notifier + can.Logger .log, raw only): received {base['received']}, "
            f"in file {base['raw_in_file']}, CPU {100 * base['recorder_cpu_frac']:.1f}%, "
            f"{result['bytes_per_frame_baseline']:.1f} bytes/frame"
        )
        print(f"CPU ratio ours/baseline: {result['cpu_ratio_ours_over_baseline']:.2f}")
        print(f"zero loss: {zero_loss}")
    return 0 if zero_loss else 1


if __name__ == "__main__":
    sys.exit(main())
