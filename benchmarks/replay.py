"""Replay timing: ``mrhil replay --bus`` against python-can's ``can.MessageSync`` and can-utils' canplayer.

One synthetic HIL-like log (a SENSOR frame every sensor period, its DAMPER_CMD 150 us later, and a
CTRL_STATUS and a PLANT_STATUS frame at 10 Hz) is replayed in real time (speed 1) by each player in
turn, side by side in one run:

* **mrhil**: ``bridge.replay.replay_onto_bus`` from the MCAP log (a reader thread decodes ahead);
* **MessageSync**: ``for msg in can.MessageSync(can.LogReader(LOG.log)): bus.send(msg)``, python-can's
  own player loop (what ``python -m can.player`` does), from the same frames as a candump log;
* **canplayer**: can-utils' ``canplayer -I LOG.log`` (vcan0 only).

Every player's frames are timed where they arrive, by one receiver that takes no CPU while a player
runs: on vcan0 a raw CAN socket with the kernel's receive timestamps (``SO_TIMESTAMPNS``, a 64 MiB
buffer, read after the replay); on the in-process virtual bus (``--virtual``, the fallback where there
is no vcan0; canplayer cannot take part) the virtual bus's own send timestamps, read afterwards. For
the frames ``i`` that arrived, with log time ``l_i`` and arrival ``r_i``:

* inter-frame error ``e_i = (r_i - r_{i-1}) - (l_i - l_{i-1})``: its p99 of ``|e_i|`` (us);
* offset error ``d_i = (r_i - r_0) - (l_i - l_0)``: the total drift ``d_last`` and the largest ``d_i`` (ms);
* the wall time the replay took against the log's span.

    .venv/bin/mrhil vcan run -- .venv/bin/python benchmarks/replay.py [--rate 1000] [--duration 5]
    .venv/bin/python benchmarks/replay.py --virtual            # the in-process fallback, no vcan0
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

T0 = 1_700_000_000.0
SENSOR_ID, CMD_ID, CTRL_ID, PLANT_ID = 0x100, 0x110, 0x120, 0x130


def make_frames(rate_hz: float, duration_s: float) -> list[can.Message]:
    """The synthetic log (see the module docstring), in time order; payloads carry the frame index."""
    frames: list[tuple[float, int]] = []
    period = 1.0 / rate_hz
    for k in range(round(duration_s * rate_hz)):
        t = T0 + k * period
        frames.append((t, SENSOR_ID))
        frames.append((t + 150e-6, CMD_ID))
    for k in range(round(duration_s * 10)):
        frames.append((T0 + k * 0.1 + 50e-6, CTRL_ID))
        frames.append((T0 + k * 0.1 + 300e-6, PLANT_ID))
    frames.sort()
    return [can.Message(timestamp=t, arbitration_id=i, is_extended_id=False, data=n.to_bytes(8, "little"))
            for n, (t, i) in enumerate(frames)]


def write_logs(frames: list[can.Message], folder: Path, channel: str) -> tuple[Path, Path]:
    """The frames as an mrhil MCAP log and as a candump ``-L`` log on ``channel``."""
    from bridge.mcap_log import Recorder

    mcap = folder / "replay_bench.mcap"
    with Recorder(mcap, None) as rec:
        for msg in frames:
            rec.frame(msg, "rx")
    text = folder / "replay_bench.log"
    with open(text, "w", encoding="ascii") as fh:
        for m in frames:
            fh.write(f"({m.timestamp:.6f}) {channel} {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}\n")
    return mcap, text


# ------------------------------------------------------------------------------------------ players
def play_mrhil(mcap: Path, spec: str) -> None:
    from bridge.replay import replay_onto_bus

    replay_onto_bus(mcap, spec, speed=1.0, directions=("rx",))


def play_messagesync(text: Path, spec: str) -> None:
    from bridge.bus import open_bus

    bus = open_bus(spec)
    try:
        with can.LogReader(text) as reader:
            for msg in can.MessageSync(messages=reader):
                msg.channel = None
                bus.send(msg)
    finally:
        bus.shutdown()


def play_canplayer(text: Path, spec: str) -> None:
    channel = spec.split(":", 1)[1]
    subprocess.run(["canplayer", "-I", str(text), f"{channel}={channel}"], check=True)


# ------------------------------------------------------------------------------------------ receivers
# The receivers do nothing while a player runs (no CPU, no GIL taken from it): frames wait in a large
# socket / queue buffer with the time the kernel (vcan) or the virtual bus stamped them on arrival,
# and are read after the player is done.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_FRAME = struct.Struct("=IB3x8s")
_TIMESPEC = struct.Struct("=qq")


def vcan_receiver(channel: str) -> socket.socket:
    """A raw CAN socket on ``channel`` with kernel receive timestamps (ns) and a 64 MiB buffer."""
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 64 << 20)  # root (the VM guest)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 20)  # capped by rmem_max
    sock.bind((channel,))
    return sock


def drain_vcan(sock: socket.socket) -> list[tuple[float, int]]:
    """``[(kernel receive time s, payload index)]`` of the frames queued on ``sock``."""
    sock.setblocking(False)
    got: list[tuple[float, int]] = []
    while True:
        try:
            data, anc, _flags, _addr = sock.recvmsg(_FRAME.size, socket.CMSG_SPACE(_TIMESPEC.size))
        except BlockingIOError:
            return got
        _can_id, _dlc, payload = _FRAME.unpack(data)
        t_s = math.nan
        for level, kind, blob in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack(blob[: _TIMESPEC.size])
                t_s = sec + nsec * 1e-9
        got.append((t_s, int.from_bytes(payload, "little")))


def run_vcan(player: Any, source: Path, channel: str) -> tuple[list[tuple[float, int]], float]:
    sock = vcan_receiver(channel)
    try:
        t0 = time.perf_counter()
        player(source, f"socketcan:{channel}")
        wall = time.perf_counter() - t0
        time.sleep(0.2)
        return drain_vcan(sock), wall
    finally:
        sock.close()


def run_virtual(player: Any, source: Path) -> tuple[list[tuple[float, int]], float]:
    from bridge.bus import open_bus

    spec = f"virtual:replay-bench-{os.getpid()}-{time.monotonic_ns()}"
    rx = open_bus(spec)  # the virtual bus stamps each frame when it is sent (time.time())
    got: list[tuple[float, int]] = []
    try:
        t0 = time.perf_counter()
        player(source, spec)
        wall = time.perf_counter() - t0
        while (msg := rx.recv(timeout=0.2)) is not None:
            got.append((msg.timestamp, int.from_bytes(bytes(msg.data), "little")))
    finally:
        rx.shutdown()
    return got, wall


# ------------------------------------------------------------------------------------------ figures
def figures(frames: list[can.Message], got: list[tuple[float, int]], wall_s: float) -> dict[str, Any]:
    """Timing figures of one replay (see the module docstring), over the frames that arrived."""
    idx = np.array([i for _, i in got], dtype=np.int64)
    if idx.size < 2:
        return {"error": f"only {idx.size} of {len(frames)} frames arrived"}
    if np.any(np.diff(idx) <= 0):
        return {"error": "frames arrived out of order"}
    stamps = np.array([m.timestamp for m in frames])
    log = stamps[idx] - stamps[idx[0]]
    rx = np.array([t for t, _ in got])
    rx = rx - rx[0]
    e = np.abs(np.diff(rx) - np.diff(log)) * 1e6
    d = (rx - log) * 1e3
    return {"frames": int(idx.size), "of": len(frames), "p99_interframe_us": float(np.percentile(e, 99)),
            "median_interframe_us": float(np.median(e)), "drift_ms": float(d[-1]),
            "max_offset_ms": float(np.max(np.abs(d))),
            "max_offset_at_s": float(log[int(np.argmax(np.abs(d)))]), "span_log_s": float(log[-1]),
            "span_replay_s": float(rx[-1]), "wall_s": wall_s}


def vcan_ok(channel: str) -> bool:
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except (AttributeError, OSError):
        return False
    return True


def bench(args: argparse.Namespace) -> dict[str, Any]:
    frames = make_frames(args.rate, args.duration)
    on_vcan = not args.virtual and vcan_ok(args.channel)
    result: dict[str, Any] = {"bus": f"socketcan:{args.channel}" if on_vcan else "virtual (in-process)",
                              "kernel": os.uname().release, "rate_hz": args.rate, "duration_s": args.duration,
                              "frames": len(frames), "players": {}}
    with tempfile.TemporaryDirectory(prefix="replay-bench-") as tmp:
        folder = Path(tmp)
        mcap, text = write_logs(frames, folder, args.channel)
        players: list[tuple[str, Any, Path]] = [("mrhil replay", play_mrhil, mcap),
                                                ("can.MessageSync", play_messagesync, text)]
        if on_vcan:
            if shutil.which("canplayer"):
                players.append(("canplayer", play_canplayer, text))
            else:
                result["players"]["canplayer"] = {"error": "not installed (apt-get install can-utils)"}
        for name, player, source in players:
            got, wall = run_vcan(player, source, args.channel) if on_vcan else run_virtual(player, source)
            result["players"][name] = figures(frames, got, wall)
    return result


def show(result: dict[str, Any]) -> None:
    print(f"replay timing on {result['bus']} (kernel {result['kernel']}): {result['frames']} frames, "
          f"{result['duration_s']:g} s of log at {result['rate_hz']:g} Hz sensor rate, speed 1")
    for name, r in result["players"].items():
        if "error" in r:
            print(f"  {name:<16} {r['error']}")
            continue
        print(f"  {name:<16} p99 inter-frame error {r['p99_interframe_us']:9.1f} us  (median "
              f"{r['median_interframe_us']:7.1f} us)  drift {r['drift_ms']:8.3f} ms  max offset "
              f"{r['max_offset_ms']:8.3f} ms (at {r['max_offset_at_s']:.2f} s)  "
              f"{r['span_replay_s']:.3f} s for {r['span_log_s']:.3f} s of log"
              + f"  (wall {r['wall_s']:.3f} s)"
              + ("" if r["frames"] == r["of"] else f"  ({r['frames']} of {r['of']} frames arrived)"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--rate", type=float, default=1000.0, help="sensor rate of the log, Hz")
    parser.add_argument("--duration", type=float, default=5.0, help="log length, s")
    parser.add_argument("--channel", default="vcan0", help="SocketCAN channel")
    parser.add_argument("--virtual", action="store_true", help="the in-process virtual bus, not vcan")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    if not (math.isfinite(args.rate) and args.rate > 0
            and math.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--rate and --duration must be > 0, got {args.rate!r} and {args.duration!r}")
    if not args.virtual and not vcan_ok(args.channel):
        print(f"replay bench: no {args.channel} here; measuring on the in-process virtual bus "
              f"(run it under `mrhil vcan run --` for vcan0 and canplayer)", file=sys.stderr)
        args.virtual = True
    result = bench(args)
    if args.json:
        print(json.dumps(result, indent=2, allow_nan=False))
    else:
        show(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
