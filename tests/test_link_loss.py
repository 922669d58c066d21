"""Link loss ridden through on the virtual bus (host lane): the plant node, the controller loop and the
bus tap survive a link that fails every send and receive with ENETDOWN for a while (what SocketCAN
does while an interface is down), and a faked bus-off (CAN_ERR_BUSOFF, then CAN_ERR_RESTARTED error
frames: bus-off cannot happen on vcan, which has no CAN controller). Each records one event when the
link is lost and one when it is back, and frames flow again. The real interface-down case runs on
vcan0 in tests/test_link_loss_vcan.py."""

from __future__ import annotations

import errno
import threading
import time
import uuid
from typing import Any

import can
import pytest
from doctor_traffic import SensorSource

from bridge.bus import open_bus
from bridge.codec import Decoder, Reject, SensorFrame, StatusFrame
from bridge.contract import load_contract
from bridge.tap import BusTap
from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.loop import ControlLoop
from plant_sim.node import PlantConfig, PlantNode

CONTRACT = load_contract()
BUSOFF, RESTARTED = 0x040, 0x100  # linux/can/error.h error classes


class EventSink:
    """A RecordSink stand-in keeping the events (level, source, text) and counting the rest."""

    def __init__(self) -> None:
        self.events: list[tuple[Any, str, str]] = []
        self.frames = 0
        self.sensors: list[int] = []
        self.states: list[dict[str, Any]] = []

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        self.frames += 1

    def sensor(self, t_ns: int, frame: Any) -> None:
        self.sensors.append(frame.counter)

    def command(self, t_ns: int, frame: Any) -> None:
        pass

    def status(self, t_ns: int, frame: Any) -> None:
        pass

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        pass

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.states.append(fields)

    def event(self, t_ns: int, level: Any, source: str, text: str) -> None:
        self.events.append((level, source, text))

    def controller_event(self, t_ns: int, kind: Any, counter: int, text: str) -> None:
        pass

    def wake(self) -> None:
        pass

    @property
    def dropped(self) -> int:
        return 0

    def texts(self, needle: str) -> list[str]:
        return [t for _, _, t in self.events if needle in t]


class LinkDown:
    """While :attr:`down` is set, ``bus.send`` and ``bus.recv`` raise ENETDOWN like SocketCAN's."""

    def __init__(self, bus: can.BusABC) -> None:
        self.down = threading.Event()
        real_send, real_recv = bus.send, bus.recv

        def send(msg: can.Message, timeout: float | None = None) -> None:
            if self.down.is_set():
                raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
            real_send(msg, timeout)

        def recv(timeout: float | None = None) -> can.Message | None:
            if self.down.is_set():
                time.sleep(min(timeout or 0.0, 0.005))
                raise can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN)
            return real_recv(timeout=timeout)

        bus.send = send  # type: ignore[method-assign]
        bus.recv = recv  # type: ignore[method-assign]

    def outage(self, after_s: float, for_s: float) -> threading.Thread:
        def run() -> None:
            time.sleep(after_s)
            self.down.set()
            time.sleep(for_s)
            self.down.clear()

        th = threading.Thread(target=run, daemon=True)
        th.start()
        return th


def _error_frames(spec: str, *plan: tuple[float, int]) -> threading.Thread:
    """Send error frames (class ``ident`` at ``t`` s from now) on ``spec`` from a thread."""
    def run() -> None:
        with open_bus(spec) as tx:
            t0 = time.monotonic()
            for t, ident in plan:
                time.sleep(max(0.0, t0 + t - time.monotonic()))
                tx.send(can.Message(arbitration_id=ident, is_error_frame=True, data=bytes(8),
                                    is_extended_id=False))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def _spec() -> str:
    return f"virtual:link-{uuid.uuid4().hex[:8]}"


def _listen(spec: str, stop: threading.Event, out: list[tuple[float, Any]]) -> threading.Thread:
    def run() -> None:  # a fresh decoder per frame: frames not sent while down skip alive counters
        with open_bus(spec) as bus:
            while not stop.is_set():
                msg = bus.recv(0.05)
                if msg is not None and not msg.is_error_frame:
                    reject, frame = Decoder(CONTRACT).decode(msg)
                    if reject is Reject.OK:
                        out.append((time.monotonic(), frame))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


# ---- the plant node ------------------------------------------------------------------------------

def _plant(spec: str, sink: EventSink) -> tuple[PlantNode, can.BusABC]:
    bus = open_bus(spec, contract=CONTRACT, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    node = PlantNode(PlantConfig(sensor_divisor=10, status_every=5), CONTRACT, bus, mode="realtime",
                     recorder=sink)  # type: ignore[arg-type]
    return node, bus


def _echo(spec: str, stop: threading.Event) -> threading.Thread:
    """A stand-in controller: answers each SENSOR frame with the DAMPER_CMD echoing its counter."""
    from bridge.codec import DamperMode, Encoder

    def run() -> None:
        dec, enc = Decoder(CONTRACT), Encoder(CONTRACT, 0)
        with open_bus(spec, contract=CONTRACT, kinds=("SENSOR",)) as bus:
            while not stop.is_set():
                msg = bus.recv(0.05)
                if msg is None or msg.is_error_frame:
                    continue
                _, frame = dec.decode(msg)
                if isinstance(frame, SensorFrame):
                    bus.send(enc.damper_command(frame.counter, 0.0, 0.0, DamperMode.ACTIVE))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_plant_rides_through_a_link_that_is_down(mode: str) -> None:
    spec, sink, stop, seen = _spec(), EventSink(), threading.Event(), []
    listener = _listen(spec, stop, seen)
    echo = _echo(spec, stop)
    time.sleep(0.1)  # the listener's and the echo's buses are open
    bus = open_bus(spec, contract=CONTRACT, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    cfg = PlantConfig(sensor_divisor=10, status_every=5, lockstep_wait_s=0.02, lockstep_max_missing=3)
    node = PlantNode(cfg, CONTRACT, bus, mode=mode, recorder=sink)  # type: ignore[arg-type]
    link = LinkDown(bus)  # lockstep: the outage is longer than lockstep_max_missing * lockstep_wait_s
    th = link.outage(0.15, 0.3)
    t_back = time.monotonic() + 0.45
    node_stop = threading.Timer(0.8, stop.set)
    node_stop.start()
    try:
        m = node.run(periods=10**9, stop_event=stop)  # lockstep runs as fast as the echo answers
    finally:
        th.join()
        stop.set()
        listener.join()
        echo.join()
        bus.shutdown()
    assert m.periods > 45
    lost, back = sink.texts("plant: link lost"), sink.texts("plant: link back")
    assert len(lost) == 1 and "interface_down" in lost[0] and len(back) == 1, sink.events
    sensors_after = [f for t, f in seen if isinstance(f, SensorFrame) and t > t_back + 0.02]
    assert sensors_after, "no SENSOR frame after the link came back"
    status = [f for _, f in seen if isinstance(f, StatusFrame) and f.kind == "PLANT_STATUS"]
    assert any(f.faults & int(Fault.BUS_ERROR) for f in status)


def test_plant_records_a_faked_bus_off_and_the_restart() -> None:
    spec, sink, stop, seen = _spec(), EventSink(), threading.Event(), []
    listener = _listen(spec, stop, seen)
    node, bus = _plant(spec, sink)
    inj = _error_frames(spec, (0.1, BUSOFF), (0.2, RESTARTED))
    try:
        m = node.run(periods=40)
    finally:
        inj.join()
        stop.set()
        listener.join()
        bus.shutdown()
    assert m.periods == 40
    assert len(sink.texts("plant: link lost (bus_off")) == 1, sink.events
    assert len(sink.texts("plant: bus restarted")) == 1 and len(sink.texts("plant: link back")) == 1
    status = [f for _, f in seen if isinstance(f, StatusFrame) and f.kind == "PLANT_STATUS"]
    assert any(f.faults & int(Fault.BUS_OFF) for f in status)


# ---- the controller ------------------------------------------------------------------------------

def _controller(spec: str, sink: EventSink) -> tuple[ControlLoop, can.BusABC]:
    bus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
    cfg = ControllerConfig(sensor_rate_hz=100.0, status_period_s=0.05, recover_after=5)
    loop = ControlLoop(cfg, CONTRACT, bus, recorder=sink)
    loop.warm_up()
    return loop, bus


def test_controller_rides_through_a_link_that_is_down() -> None:
    spec, sink = _spec(), EventSink()
    loop, bus = _controller(spec, sink)
    link = LinkDown(bus)
    with SensorSource(spec, CONTRACT, 100.0):
        th = link.outage(0.3, 0.3)
        m = loop.run(duration_s=1.2)
        th.join()
    bus.shutdown()
    lost, back = sink.texts("controller: link lost"), sink.texts("controller: link back")
    assert len(lost) == 1 and "interface_down" in lost[0] and len(back) == 1, sink.events
    assert m.bus_events.get("INTERFACE_DOWN", 0) >= 1
    assert m.final_state == "ACTIVE"  # recovered once frames flowed again
    states = [s["state"] for s in sink.states]
    assert "FAIL_SAFE" in {getattr(s, "name", s) for s in states}


def test_controller_records_a_faked_bus_off() -> None:
    spec, sink = _spec(), EventSink()
    loop, bus = _controller(spec, sink)
    with SensorSource(spec, CONTRACT, 100.0):
        inj = _error_frames(spec, (0.3, BUSOFF), (0.4, RESTARTED))
        m = loop.run(duration_s=1.0)
        inj.join()
    bus.shutdown()
    assert len(sink.texts("controller: bus bus_off")) == 1, sink.events
    assert len(sink.texts("controller: bus restarted")) == 1
    assert m.bus_events.get("BUS_OFF") == 1 and m.final_state == "ACTIVE"


# ---- the bus tap (the recorder's) ----------------------------------------------------------------

@pytest.mark.parametrize("lazy", [False, True])
def test_tap_rides_through_a_link_that_is_down(lazy: bool) -> None:
    spec, sink = _spec(), EventSink()
    bus = open_bus(spec, contract=CONTRACT)
    link = LinkDown(bus)
    tap = BusTap(bus, CONTRACT, sink, lazy=lazy, poll_s=0.02)
    tap.start()
    with SensorSource(spec, CONTRACT, 200.0) as src:
        th = link.outage(0.2, 0.3)
        th.join()
        n_back = src.sent
        time.sleep(0.3)
    inj = _error_frames(spec, (0.0, BUSOFF))
    inj.join()
    time.sleep(0.1)
    tap.stop()
    bus.shutdown()
    assert len(sink.texts("tap: link lost")) == 1 and len(sink.texts("tap: link back")) == 1, sink.events
    assert max(sink.sensors) >= n_back  # frames sent after the outage were recorded
    assert len(sink.texts("tap: bus bus_off")) == 1
