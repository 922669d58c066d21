"""The loop's ``wake()`` hint to the recorder: once a period with four corners, not once a command.

A woken writer thread competes for the GIL with the frames of the period that are still waiting, so
the loop hints only after the period's last corner's command (or a period after its last hint). The
frames are queued before the loop starts (every period's four in corner order, as a plant sends them);
the recording itself is complete: every state and every rx/tx frame reaches the sink.
"""

from __future__ import annotations

import math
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


BASE = ControllerConfig(K1=0.0, K2=2.0, sensor_rate_hz=1000.0, timeout_periods=1e9, answer_newest=False,
                        status_period_s=1e6)  # no timeouts, every queued frame answered, no heartbeat


def _buses(name: str) -> tuple[can.BusABC, can.BusABC]:
    """The controller's bus (SENSOR frames) and the sensor side's, on a fresh virtual channel."""
    ch = f"virtual:{name}-{uuid.uuid4().hex[:8]}"
    return open_bus(ch, contract=CONTRACT, kinds=("SENSOR",)), open_bus(ch, contract=CONTRACT, kinds=())


def _run(corners: tuple[int, ...], periods: int) -> tuple[CountingSink, int]:
    ctl_bus, sen_bus = _buses("wake")
    base = BASE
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


class OrderSink(CountingSink):
    """Notes, for every state recorded, its corner, counter echo and the commands sent by then."""

    def __init__(self, sent: list[int]) -> None:
        super().__init__()
        self.sent = sent
        self.rows: list[tuple[int, int, int, float]] = []

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        super().controller_state(t_ns, **fields)
        self.rows.append((int(fields["corner"]), int(fields["counter"]), self.sent[0], time.monotonic()))


def _in_arrival_order(rows: list[tuple[int, int, int, float]], corners: int, periods: int, sent: int) -> None:
    """A command per frame, and row i is corner i % corners's output for period i // corners (its
    counter): in arrival order, each state its own output, none lost or repeated."""
    assert sent == corners * periods == len(rows), (sent, len(rows))
    for i, row in enumerate(rows):
        assert row[:2] == (i % corners, i // corners), (i, rows[max(0, i - 4):i + 4])


def _counting_send(monkeypatch: Any) -> list[int]:
    import bridge.bus

    sent = [0]
    real = bridge.bus.send

    def send(bus: can.BusABC, msg: can.Message, *a: Any, **k: Any) -> Any:
        out = real(bus, msg, *a, **k)
        sent[0] += 1
        return out

    monkeypatch.setattr(bridge.bus, "send", send)
    return sent


def test_a_periods_commands_all_go_out_before_its_states_are_recorded(monkeypatch: Any) -> None:
    """Four corners' frames come back to back: recording corner FL's state before FR's command
    would add the recording to FR's latency (and RL's, RR's). Every state of a period is recorded
    after the period's fourth command, and each one is the output it was (the counter it echoed)."""
    sent = _counting_send(monkeypatch)
    periods = 100
    ctl_bus, sen_bus = _buses("defer")
    base = BASE
    sink = OrderSink(sent)
    try:
        loop = ControlLoop([base.replace(corner=c) for c in range(4)], CONTRACT, ctl_bus, recorder=sink)
        loop.warm_up()
        encs = [Encoder(CONTRACT, corner=c) for c in range(4)]
        for k in range(periods):
            for enc in encs:
                sen_bus.send(enc.sensor(k, 0.001 * math.sin(0.05 * k), None))  # plausible: no holds
        m = loop.run(duration_s=1.0 + 4e-3 * periods)
    finally:
        ctl_bus.shutdown()
        sen_bus.shutdown()
    _in_arrival_order(sink.rows, 4, periods, m.commands_sent)
    for i, (_, echo, sent_by_then, _) in enumerate(sink.rows):
        if echo:  # (period 0 starts the corners: a state change is recorded at once)
            assert sent_by_then >= 4 * (echo + 1), (i, sink.rows[i])  # after the period's last command
    assert sink.frames["rx"] == sink.frames["tx"] == 4 * periods


def test_a_burst_cut_short_is_recorded_once_the_loop_is_idle(monkeypatch: Any) -> None:
    """Only three of four corners send (the fourth is silent): nothing ends the burst, so the
    recording waits for the loop to find the bus idle - within the period, never lost."""
    import threading

    sent = _counting_send(monkeypatch)
    periods, gap_s = 20, 0.03
    ctl_bus, sen_bus = _buses("idle")
    base = BASE
    sink = OrderSink(sent)
    sent_at: list[float] = []
    encs = [Encoder(CONTRACT, corner=c) for c in range(3)]

    def feed() -> None:
        time.sleep(0.2)
        for k in range(periods):
            sent_at.append(time.monotonic())
            for enc in encs:
                sen_bus.send(enc.sensor(k, 0.001 * math.sin(0.05 * k), None))  # plausible: no holds
            time.sleep(gap_s)

    try:
        loop = ControlLoop([base.replace(corner=c) for c in range(4)], CONTRACT, ctl_bus, recorder=sink)
        loop.warm_up()
        th = threading.Thread(target=feed)
        th.start()
        m = loop.run(duration_s=0.5 + periods * gap_s * 1.5)
        th.join()
    finally:
        ctl_bus.shutdown()
        sen_bus.shutdown()
    _in_arrival_order(sink.rows, 3, periods, m.commands_sent)
    for i, (_, echo, _, at) in enumerate(sink.rows):
        if echo + 1 < periods:  # recorded before the next period's frames were sent: the idle flush
            assert at < sent_at[echo + 1], (i, at - sent_at[echo])
    assert sink.wakes >= periods  # and the recorder woken then
