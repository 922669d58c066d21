"""Replay onto a real SocketCAN vcan0 (VM lane): the same frames in the same order, timing reported."""

from __future__ import annotations

import threading
from pathlib import Path

import can
import pytest

from bridge.mcap_log import Recorder

N = 300
DT_S = 0.001
T0 = 1_700_000_000.0


@pytest.mark.vcan
def test_replay_onto_vcan_reproduces_frames_and_order(tmp_path: Path) -> None:
    from conftest import vcan_channel

    from bridge.bus import open_bus
    from bridge.replay import replay_onto_bus

    spec = f"socketcan:{vcan_channel()}"
    frames = [
        can.Message(
            timestamp=T0 + i * DT_S,
            arbitration_id=0x100 + (i % 16),
            is_extended_id=False,
            data=bytes((i * 3 + k) % 256 for k in range(i % 9)),
        )
        for i in range(N)
    ]
    path = tmp_path / "vcan.mcap"
    with Recorder(path, None) as rec:
        for msg in frames:
            rec.frame(msg, "rx")

    rx = open_bus(spec)
    got: list[can.Message] = []

    def receive() -> None:  # concurrently, so the socket's receive buffer never overflows
        while len(got) < N and (msg := rx.recv(2.0)) is not None:
            got.append(msg)

    receiver = threading.Thread(target=receive)
    receiver.start()
    try:
        report = replay_onto_bus(path, spec, speed=1.0)
        receiver.join(10)
    finally:
        rx.shutdown()
    assert report.frames_sent == N and report.frames_failed == 0 and report.in_order
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in frames
    ]
    assert report.wall_s >= 0.95 * (N - 1) * DT_S
    assert report.timing_error_median_us is not None and report.timing_error_p99_us is not None
    # kernel receive timestamps: the recorded spacing was waited out, every frame no earlier than its
    # recorded offset from the first. No upper bound: a stalled 1-CPU CI VM ran a 0.3 s log in 3.3 s;
    # lateness is what report.timing_error_*_us measure, not a pass/fail property.
    early_s = [(m.timestamp - frames[0].timestamp) - (g.timestamp - got[0].timestamp)
               for m, g in zip(frames, got, strict=True)]
    assert max(early_s) <= 1e-3, f"frame {early_s.index(max(early_s))} sent {max(early_s) * 1e3:.2f} ms early"
    span = got[-1].timestamp - got[0].timestamp
    assert span >= 0.95 * (N - 1) * DT_S
    print(report.summary())
