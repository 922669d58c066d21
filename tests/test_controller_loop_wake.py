"""The loop's ``wake()`` hint to the recorder: once a period with four corners, not once a command.

A woken writer thread competes for the GIL with the frames of the period that are still waiting, so
the loop hints only after the period's last corner's command (or a period after its last hint). The
frames are queued before the loop starts (every period's four in corner order, as a plant sends them);
the recording itself is complete: every state and every rx/tx frame reaches the sink.
"""

from __future__ import annotations

import time
import uuid
from typing import Any

import can

from bridge.bus import open_bus
from bridge.codec import Encoder
from bridge.contract import load_contract
from bridge.vocab import ControllerEventKind
from controller.config import ControllerConfig
from controller.loop import ControlLoop

CONTRACT = load_contract()


class CountingSink:
    """A RecordSink stand-in that counts what it is given."""

    def __init__(self) -> None:
        self.wakes = 0
        self.states: list[int] = []
        self.frames: dict[str, int] = {"rx": 0, "tx": 0}
        self.events: list[tuple[Any, str, str]] = []
        self.dropped = 0

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        self.frames[direction] += 1

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.states.append(int(fields["corner"]))

    def event(self, t_ns: int, level: Any, source: str, text: str) -> None:
        self.events.append((level, source, text))

    def controller_event(self, t_ns: int, kind: ControllerEventKind, counter: int, text: str) -> None:
        pass

    def wake(self) -> None:
        self.wakes += 1


def _run(corners: tuple[int, ...], periods: int) -> tuple[CountingSink, int]:
    ch = f"virtual:wake-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(ch, contract=CONTRACT, kinds=("SENSOR",))
    sen_bus = open_bus(ch, contract=CONTRACT, kinds=())
    base = ControllerConfig(K1=0.0, K2=2.0, sensor_rate_hz=1000.0, timeout_periods=1e9, answer_newest=False,
                            status_period_s=1e6)
    sink = CountingSink()
    try:
        loop = ControlLoop([base.replace(corner=c) for c in corners], CONTRACT, ctl_bus, recorder=sink)
        loop.warm_up()
        encs = [Encoder(CONTRACT, corner=c) for c in corners]
        for k in range(periods):
            for enc in encs:
                sen_bus.send(enc.sensor(k, 0.001 * (k % 7), None))
        t0 = time.monotonic()
        m = loop.run(duration_s=1.0 + 1e-3 * periods * len(corners))
        assert time.monotonic() - t0 < 60.0
    finally:
        ctl_bus.shutdown()
        sen_bus.shutdown()
    return sink, m.commands_sent


def test_four_corners_wake_the_recorder_once_a_period() -> None:
    periods = 200
    sink, sent = _run((0, 1, 2, 3), periods)
    assert sent == 4 * periods
    # all recorded: a state per command, every received and sent frame
    assert len(sink.states) == sent and sorted(set(sink.states)) == [0, 1, 2, 3]
    assert sink.frames["rx"] == 4 * periods and sink.frames["tx"] == sent
    # one hint per period's burst (the last corner's command); the frames were queued, so the
    # fallback "a period since the last hint" adds a few at most, never one per command
    assert periods <= sink.wakes <= periods + periods // 4, sink.wakes


def test_one_corner_wakes_after_every_command() -> None:
    sink, sent = _run((2,), 50)
    assert sent == 50 and sink.wakes == sent  # the one corner is the last of its period
