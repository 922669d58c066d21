"""The bus tap (``bridge.tap.BusTap``, the rig's bus monitor): lazy (idle-hinted) and blocking modes
record the same frames, in order."""

from __future__ import annotations

import uuid
from typing import Any

import can
import pytest

from bridge.bus import open_bus
from bridge.codec import Encoder
from bridge.contract import load_contract
from bridge.tap import BusTap


class _Sink:
    """Recorder stand-in: keeps what the monitor hands it, and counts writer wake-ups."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes, float]] = []
        self.sensors: list[int] = []
        self.wakes = 0

    def frame(self, msg: can.Message, direction: str) -> None:
        self.frames.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))

    def sensor(self, t_ns: int, frame: Any) -> None:
        self.sensors.append(frame.counter)

    def command(self, t_ns: int, frame: Any) -> None:
        pass

    def status(self, t_ns: int, frame: Any) -> None:
        pass

    def wake(self) -> None:
        self.wakes += 1


@pytest.mark.parametrize("lazy", [False, True])
def test_monitor_records_every_frame_in_order(lazy: bool) -> None:
    contract = load_contract()
    channel = f"virtual:{uuid.uuid4().hex}"
    tx = open_bus(channel, contract=contract, kinds=())
    mon_bus = open_bus(channel, contract=contract, kinds=None)
    sink = _Sink()
    monitor = BusTap(mon_bus, contract, sink, lazy=lazy, poll_s=0.5)
    monitor.start()
    enc = Encoder(contract, corner=0)
    sent = []
    try:
        for k in range(300):
            msg = enc.sensor(k, 0.001 * k, None)
            tx.send(msg)
            sent.append((msg.arbitration_id, bytes(msg.data)))
            if lazy and k % 50 == 49:
                monitor.wake()  # the controller's idle hint
    finally:
        if not lazy:
            monitor.drain()  # the blocking monitor is drained by the rig before stop()
        monitor.stop()  # lazy mode drains what is still queued before it returns
        tx.shutdown()
        mon_bus.shutdown()
    assert [(i, d) for i, d, _ in sink.frames] == sent
    assert sink.sensors == list(range(300))
    stamps = [t for _, _, t in sink.frames]
    assert stamps == sorted(stamps)
    if lazy:
        assert sink.wakes >= 1  # frames it recorded were handed on to the writer at once
