"""Benchmark: record a fully loaded bus (>= 9,000 frames/s) to MCAP, against python-can's own writer.

Measured in one run, at each ``--rates`` (default 9,500 and 20,000 frames/s, the second a CAN
FD-class load), for ``--duration`` seconds each:

* **baseline**: python-can's ``can.Notifier`` + ``can.Logger`` writing a candump ``.log`` (raw frames
  only) from a ``virtual`` bus; its CPU = this process's CPU time minus the producer thread's.
* **ours, raw only** and **ours, raw + decoded** (zstd): the recorder process
  (:class:`bridge.mcap_log.procsink.RecorderProcess`) reading the frames on its own socket, here a
  loopback frame tap that delivers the kernel's ``struct can_frame`` datagrams exactly as a
  SocketCAN socket does (one ``recvmsg`` per frame, kernel time stamps, ``SO_RXQ_OVFL``); its CPU =
  the recorder process's own CPU time while recording (start-up excluded, as for the baseline).
  The producer thread sends the same contract SENSOR frames (built by the real Encoder).
* ``--inprocess`` adds the in-process :class:`bridge.mcap_log.Recorder` (raw + decoded, the
  recorder before issue #15) for reference.

Zero loss: frames sent == frames in the file, nothing dropped by the kernel or the recorder.
Ratios are ours / baseline CPU, measured in the same run. Bytes per frame: file size / frames
(the MCAP file includes the DBC attachment and its index).

    .venv/bin/python benchmarks/recorder.py [--duration 10] [--rates 9500,20000] [--inprocess] [--json]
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
from collections.abc import Callable
from typing import Any

import can

from bridge.bus import open_bus
from bridge.codec import Decoder, Encoder
from bridge.contract import Contract, load_contract
from bridge.mcap_log import LogReader, Recorder
from bridge.mcap_log import schemas as S
from bridge.mcap_log.decoded import record_decoded
from bridge.mcap_log.framesock import FrameTapSender, pack_frame
from bridge.mcap_log.procsink import RecorderProcess


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class Producer(threading.Thread):
    """Call ``send(i)`` for frame ``i`` at ``rate`` frames/s for ``duration`` seconds."""

    def __init__(self, send: Callable[[int], None], rate: float, duration: float) -> None:
        super().__init__(name="producer", daemon=True)
        self.send, self.rate, self.duration = send, rate, duration
        self.sent = 0
        self.cpu_s = 0.0
        self.wall_s = 0.0

    def run(self) -> None:
        t0 = time.perf_counter()
        total = int(self.rate * self.duration)
        send = self.send
        while self.sent < total:
            due = min(total, int((time.perf_counter() - t0) * self.rate) + 1)
            while self.sent < due:
                send(self.sent)
                self.sent += 1
            time.sleep(0.0005)
        self.wall_s = time.perf_counter() - t0
        self.cpu_s = time.thread_time()


def _frames(contract: Contract, n: int) -> list[can.Message]:
    enc = Encoder(contract, corner=0)
    return [enc.sensor(i % 65536, 0.001 * (i % 1000), velocity_mps=0.01 * (i % 100)) for i in range(n)]


def _topics(path: str) -> dict[str, int]:
    with LogReader(path) as log:
        return log.topics()


def run_process(contract: Contract, frames: list[can.Message], rate: float, duration: float, out: str,
                decode: bool) -> dict[str, Any]:
    """Ours: the recorder process on a loopback frame tap."""
    rec = RecorderProcess(out, contract, {"benchmark": "recorder"}, source="frametap:127.0.0.1:0",
                          decode=decode)
    assert rec.source_address is not None
    tap = FrameTapSender(rec.source_address)
    packed = [pack_frame(m) for m in frames]
    n_frames = len(packed)
    send_raw = tap.send_raw
    producer = Producer(lambda i: send_raw(packed[i % n_frames]), rate, duration)
    producer.start()
    producer.join()
    time.sleep(0.1)  # the last round
    rec.close()
    tap.close()
    proc = rec.stats()["process"]
    topics = _topics(out)
    raw = topics.get(S.TOPIC_CAN_RX, 0)
    return {
        "sent": producer.sent, "raw_in_file": raw, "decoded_in_file": topics.get(S.TOPIC_SENSOR, 0),
        "lost": (producer.sent - raw) + tap.dropped, "socket_drops": proc.get("socket_drops", 0),
        "frames_per_s": producer.sent / producer.wall_s, "wall_s": producer.wall_s,
        "recorder_cpu_s": proc["cpu_run_s"], "recorder_cpu_frac": proc["cpu_run_s"] / producer.wall_s,
        "startup_cpu_s": proc["cpu_s"] - proc["cpu_run_s"], "kernel_cpu_s": proc["cpu_sys_run_s"],
        "file_bytes": os.path.getsize(out),
    }


def run_inprocess(contract: Contract, frames: list[can.Message], rate: float, duration: float,
                  out: str) -> dict[str, Any]:
    """The in-process Recorder (raw + decoded) fed by a receive loop like ``mrhil record``'s."""
    rx = open_bus("virtual:bench_ours", contract=contract, kinds=("SENSOR",))
    tx = open_bus("virtual:bench_ours")
    decoder = Decoder(contract)
    n_frames = len(frames)
    producer = Producer(lambda i: tx.send(frames[i % n_frames]), rate, duration)
    received = 0
    with Recorder(out, contract, metadata={"benchmark": "recorder"}) as rec:
        cpu0 = _cpu()
        producer.start()
        while producer.is_alive() or received < producer.sent:
            msg = rx.recv(0.05)
            if msg is None:
                continue
            rec.frame(msg, "rx")
            record_decoded(rec, decoder, msg)
            received += 1
    cpu = _cpu() - cpu0 - producer.cpu_s
    rx.shutdown()
    tx.shutdown()
    raw = _topics(out).get(S.TOPIC_CAN_RX, 0)
    return {"sent": producer.sent, "raw_in_file": raw, "lost": producer.sent - raw + rec.dropped,
            "frames_per_s": producer.sent / producer.wall_s, "wall_s": producer.wall_s,
            "recorder_cpu_s": cpu, "recorder_cpu_frac": cpu / producer.wall_s,
            "file_bytes": os.path.getsize(out)}


class _Count(can.Listener):
    def __init__(self) -> None:
        self.n = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.n += 1


def run_baseline(frames: list[can.Message], rate: float, duration: float, out: str) -> dict[str, Any]:
    """python-can: Notifier + Logger (.log) on a virtual bus."""
    rx = open_bus("virtual:bench_base")
    tx = open_bus("virtual:bench_base")
    n_frames = len(frames)
    producer = Producer(lambda i: tx.send(frames[i % n_frames]), rate, duration)
    logger = can.Logger(out)
    counter = _Count()
    cpu0 = _cpu()
    notifier = can.Notifier(rx, [logger, counter], timeout=0.05)
    producer.start()
    producer.join()
    t_end = time.perf_counter() + 30
    while counter.n < producer.sent and time.perf_counter() < t_end:
        time.sleep(0.01)
    notifier.stop()
    logger.stop()
    cpu = _cpu() - cpu0 - producer.cpu_s
    rx.shutdown()
    tx.shutdown()
    with open(out) as fh:
        lines = sum(1 for _ in fh)
    return {"sent": producer.sent, "raw_in_file": lines, "lost": producer.sent - lines,
            "frames_per_s": producer.sent / producer.wall_s, "wall_s": producer.wall_s,
            "recorder_cpu_s": cpu, "recorder_cpu_frac": cpu / producer.wall_s,
            "file_bytes": os.path.getsize(out)}


def measure(contract: Contract, frames: list[can.Message], rate: float, duration: float,
            inprocess: bool) -> dict[str, Any]:
    """Every phase at ``rate``, in one temporary folder; ratios against the baseline."""
    with tempfile.TemporaryDirectory() as tmp:
        path = lambda name: os.path.join(tmp, name)  # noqa: E731
        phases: dict[str, dict[str, Any]] = {
            "baseline_python_can_log": run_baseline(frames, rate, duration, path("b.log")),
            "ours_raw": run_process(contract, frames, rate, duration, path("r.mcap"), False),
            "ours_raw_decoded": run_process(contract, frames, rate, duration, path("d.mcap"), True),
        }
        if inprocess:
            phases["inprocess_recorder"] = run_inprocess(contract, frames, rate, duration,
                                                         os.path.join(tmp, "i.mcap"))
    base = phases["baseline_python_can_log"]["recorder_cpu_s"]
    for p in phases.values():
        p["cpu_ratio_over_baseline"] = p["recorder_cpu_s"] / base if base > 0 else float("nan")
        p["bytes_per_frame"] = p["file_bytes"] / max(1, p["raw_in_file"])
    return phases


def _print(rate: float, phases: dict[str, dict[str, Any]]) -> None:
    print(f"-- {rate:.0f} frames/s requested")
    for name, p in phases.items():
        print(f"  {name:24s} {p['frames_per_s']:7.0f} frames/s  CPU {100 * p['recorder_cpu_frac']:5.1f}% "
              f"({p['recorder_cpu_s']:.2f} s)  ratio {p['cpu_ratio_over_baseline']:.2f}  "
              f"lost {p['lost']}  {p['bytes_per_frame']:.1f} B/frame  (in file {p['raw_in_file']})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per phase (default 10)")
    ap.add_argument("--rates", default="9500,20000", help="frames/s, comma-separated (default 9500,20000)")
    ap.add_argument("--rate", type=float, help="one rate only (frames/s; the former option)")
    ap.add_argument("--inprocess", action="store_true", help="also measure the in-process Recorder")
    ap.add_argument("--json", action="store_true", help="print the results as JSON only")
    args = ap.parse_args(argv)
    try:
        rates = [args.rate] if args.rate is not None else [float(r) for r in args.rates.split(",")]
    except ValueError:
        ap.error(f"--rates {args.rates!r} is not a comma-separated list of numbers")
    if any(r <= 0 for r in rates) or args.duration <= 0:
        ap.error(f"--rates {args.rates!r} and --duration {args.duration!r} must be positive")
    contract = load_contract()
    frames = _frames(contract, 16 * 1024)
    results = {f"{r:.0f}": measure(contract, frames, r, args.duration, args.inprocess) for r in rates}
    zero_loss = all(p["lost"] == 0 and p.get("socket_drops", 0) == 0
                    for ph in results.values() for name, p in ph.items() if name.startswith("ours"))
    if args.json:
        print(json.dumps({"rates": results, "zero_loss": zero_loss}, indent=2))
    else:
        for r, ph in zip(rates, results.values(), strict=True):
            _print(r, ph)
        print(f"zero loss (ours): {zero_loss}")
    return 0 if zero_loss else 1


if __name__ == "__main__":
    sys.exit(main())
