"""An unplugged CAN adapter ridden through (host lane, fake buses; the real unplug - ``ip link delete
vcan0`` - runs on vcan0 in tests/test_enodev_vcan.py).

The fake: :class:`Unplugged` makes a virtual bus behave as a SocketCAN socket whose interface was
unregistered - the first receive or send fails with ENODEV (the socket's pending error), later sends
with ENXIO, receives get nothing, and that socket never comes back. ``bridge.reopen.
ReopeningSocketcanBus`` around it (``exists``: a fake "is the interface there") closes it, reports the
failure once, and opens a new bus when the interface is back. Checked: the bus itself (errors once,
no spin, no reopen while absent, filters carried over), the BusEvent (INTERFACE_GONE: FATAL,
BUS_ERROR), and the controller loop, the plant node and the bus tap riding through it: one "link
lost" and one "link back" each, fail-safe while gone, ACTIVE and frames again after.
"""

from __future__ import annotations

import errno
import threading
import time
import uuid
from collections.abc import Callable

import can
import pytest
from doctor_traffic import SensorSource
from test_link_loss import EventSink, _echo, _listen

from bridge.bus import BusEventKind, Severity, open_bus, recv, send
from bridge.codec import SensorFrame
from bridge.contract import load_contract
from bridge.reopen import GONE_ERRNOS, ReopeningSocketcanBus, error_errno
from bridge.tap import BusTap
from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.loop import ControlLoop
from plant_sim.node import PlantConfig, PlantNode

CONTRACT = load_contract()
NAME = "can9"  # the fake interface's name (never opened: the buses are virtual)


class Unplugged:
    """``bus`` as a SocketCAN socket after its interface was unregistered, from :meth:`unplug` on."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.dead = False
        self._pending = False
        real_send, real_recv = bus.send, bus.recv

        def send(msg: can.Message, timeout: float | None = None) -> None:
            if self.dead:
                if self._pending:
                    self._pending = False
                    raise can.CanOperationError("Failed to transmit: No such device", errno.ENODEV)
                raise can.CanOperationError("Failed to transmit: No such device or address", errno.ENXIO)
            real_send(msg, timeout)

        def recv(timeout: float | None = None) -> can.Message | None:
            if self.dead:
                if self._pending:
                    self._pending = False
                    raise can.CanOperationError("Error receiving: No such device", errno.ENODEV)
                time.sleep(min(timeout if timeout is not None else 0.05, 0.05))
                return None  # an unbound socket receives nothing, ever
            return real_recv(timeout=timeout)

        bus.send = send  # type: ignore[method-assign]
        bus.recv = recv  # type: ignore[method-assign]

    def unplug(self) -> None:
        self._pending = True
        self.dead = True


class Adapter:
    """A fake pluggable interface: :attr:`present` (the name exists), and the buses opened on it, each
    a virtual bus on ``spec`` behind :class:`Unplugged`. :meth:`unplug` kills the open socket and
    takes the name away; :meth:`plug` brings the name back (the dead socket stays dead)."""

    def __init__(self, spec: str, kinds: tuple[str, ...] | None) -> None:
        self.spec = spec
        self.kinds = kinds
        self.present = threading.Event()
        self.present.set()
        self.sockets: list[Unplugged] = []
        self.opened = 0

    def open(self) -> can.BusABC:
        self.opened += 1
        bus = open_bus(self.spec, contract=CONTRACT, kinds=self.kinds)
        self.sockets.append(Unplugged(bus))
        return bus

    def exists(self, name: str) -> bool:
        assert name == NAME
        return self.present.is_set()

    def bus(self, poll_s: float = 0.02) -> ReopeningSocketcanBus:
        return ReopeningSocketcanBus(self.open(), self.open, NAME, poll_s=poll_s, exists=self.exists)

    def unplug(self) -> None:
        self.present.clear()
        for s in self.sockets:
            s.unplug()

    def plug(self) -> None:
        self.present.set()

    def outage(self, after_s: float, for_s: float) -> threading.Thread:
        def run() -> None:
            time.sleep(after_s)
            self.unplug()
            time.sleep(for_s)
            self.plug()

        th = threading.Thread(target=run, daemon=True)
        th.start()
        return th


def _spec() -> str:
    return f"virtual:enodev-{uuid.uuid4().hex[:8]}"


def _raises(fn: Callable[[], object]) -> int | None:
    try:
        fn()
    except (can.CanError, OSError) as err:
        return error_errno(err)
    return None


# ---- the bus ------------------------------------------------------------------------------------

def test_the_bus_reports_the_unplug_once_waits_without_spinning_and_reopens_with_its_filters() -> None:
    spec = _spec()
    adapter = Adapter(spec, ("SENSOR",))
    bus = adapter.bus(poll_s=0.05)
    only_fl = [{"can_id": CONTRACT.frame_id("SENSOR", 0), "can_mask": 0x7FF, "extended": False}]
    msg = can.Message(arbitration_id=CONTRACT.frame_id("SENSOR", 0), data=bytes(8), is_extended_id=False)
    with open_bus(spec) as peer:
        try:
            bus.set_filters(only_fl)  # after the open: the reopened socket must get these too
            adapter.unplug()
            assert _raises(lambda: bus.recv(0.01)) == errno.ENODEV  # once
            assert bus.gone and bus.losses == 1 and bus.socket is None
            t0 = time.monotonic()
            assert bus.recv(0.3) is None  # waits its timeout (no error, no spin), looking every 50 ms
            assert time.monotonic() - t0 >= 0.29
            assert 3 <= bus.polls <= 9, bus.polls
            assert _raises(lambda: bus.send(msg)) == errno.ENODEV  # the frame did not go out
            assert adapter.opened == 1  # nothing opened while the interface is absent
            adapter.plug()
            got: can.Message | None = None
            deadline = time.monotonic() + 5
            while got is None and time.monotonic() < deadline:
                peer.send(msg)
                got = bus.recv(0.1)
            assert got is not None and got.arbitration_id == msg.arbitration_id
            assert not bus.gone and bus.reopens == 1 and adapter.opened == 2
            assert bus.filters == only_fl and adapter.sockets[-1].bus.filters == only_fl
            assert _raises(lambda: bus.send(msg)) is None
        finally:
            bus.shutdown()
    assert _raises(lambda: bus.recv(0.0)) == errno.EBADF  # shut down: no more looking


def test_a_send_while_gone_reopens_once_the_interface_is_back() -> None:
    adapter = Adapter(_spec(), ())
    bus = adapter.bus(poll_s=0.02)
    msg = can.Message(arbitration_id=0x123, data=b"\1", is_extended_id=False)
    try:
        adapter.unplug()
        codes = [_raises(lambda: bus.send(msg)) for _ in range(3)]
        assert codes == [errno.ENODEV] * 3 and bus.losses == 1
        adapter.plug()
        time.sleep(0.03)
        assert _raises(lambda: bus.send(msg)) is None and bus.reopens == 1
    finally:
        bus.shutdown()


@pytest.mark.parametrize(("code", "ok"), [(errno.ENODEV, True), (errno.ENXIO, True), (errno.ENETDOWN, False)])
def test_enodev_and_enxio_are_interface_gone_events(code: int, ok: bool) -> None:
    class Dead(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="x")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Failed to transmit", code)

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            raise OSError(code, "gone")

    with Dead() as bus:
        _, rx = recv(bus, 0.0)
        tx = send(bus, can.Message(arbitration_id=1))
    assert rx is not None and tx is not None
    for event in (rx, tx):
        assert (event.kind is BusEventKind.INTERFACE_GONE) is ok, event
        assert event.severity is Severity.FATAL and event.fault == Fault.BUS_ERROR and event.errno == code
    assert (code in GONE_ERRNOS) is ok


def test_only_socketcan_is_wrapped() -> None:
    with open_bus(_spec()) as bus:
        assert not isinstance(bus, ReopeningSocketcanBus)


# ---- the nodes riding through it ----------------------------------------------------------------

def test_controller_rides_through_an_unplugged_adapter() -> None:
    spec, sink = _spec(), EventSink()
    adapter = Adapter(spec, ("SENSOR",))
    bus = adapter.bus()
    cfg = ControllerConfig(sensor_rate_hz=100.0, status_period_s=0.05, recover_after=5)
    loop = ControlLoop(cfg, CONTRACT, bus, recorder=sink)  # type: ignore[arg-type]
    loop.warm_up()
    with SensorSource(spec, CONTRACT, 100.0):
        th = adapter.outage(0.3, 0.4)
        m = loop.run(duration_s=1.4)
        th.join()
    bus.shutdown()
    lost, back = sink.texts("controller: link lost"), sink.texts("controller: link back")
    assert len(lost) == 1 and "interface_gone" in lost[0] and len(back) == 1, sink.events
    assert m.bus_events.get("INTERFACE_GONE", 0) >= 1 and bus.reopens == 1 and bus.losses == 1
    states = [getattr(s["state"], "name", s["state"]) for s in sink.states]
    assert "FAIL_SAFE" in states  # fail-safe while the adapter was gone
    assert m.final_state == "ACTIVE"  # back through the normal re-synchronisation
    t_back = [i for i, s in enumerate(states) if s == "FAIL_SAFE"][-1]
    assert states[t_back + 1:].count("ACTIVE") > 20  # and commanding again after it


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_plant_rides_through_an_unplugged_adapter(mode: str) -> None:
    spec, sink, stop, seen = _spec(), EventSink(), threading.Event(), []
    listener = _listen(spec, stop, seen)
    echo = _echo(spec, stop)
    time.sleep(0.1)
    adapter = Adapter(spec, ("DAMPER_CMD", "CTRL_STATUS"))
    bus = adapter.bus()
    cfg = PlantConfig(sensor_divisor=10, status_every=5, lockstep_wait_s=0.02, lockstep_max_missing=3)
    node = PlantNode(cfg, CONTRACT, bus, mode=mode, recorder=sink)  # type: ignore[arg-type]
    th = adapter.outage(0.15, 0.3)
    t_back = time.monotonic() + 0.45
    timer = threading.Timer(0.9, stop.set)
    timer.start()
    try:
        m = node.run(periods=10**9, stop_event=stop)
    finally:
        th.join()
        stop.set()
        listener.join()
        echo.join()
        bus.shutdown()
    assert m.periods > 45
    lost, back = sink.texts("plant: link lost"), sink.texts("plant: link back")
    assert len(lost) == 1 and "interface_gone" in lost[0] and len(back) == 1, sink.events
    assert bus.reopens == 1
    assert [f for t, f in seen if isinstance(f, SensorFrame) and t > t_back + 0.05], "no SENSOR after"


def test_tap_rides_through_an_unplugged_adapter() -> None:
    spec, sink = _spec(), EventSink()
    adapter = Adapter(spec, None)
    bus = adapter.bus()
    tap = BusTap(bus, CONTRACT, sink)
    tap.start()
    with SensorSource(spec, CONTRACT, 200.0):
        adapter.outage(0.2, 0.3).join()
        n_back = len(sink.sensors)
        time.sleep(0.4)
    tap.stop()
    bus.shutdown()
    lost, back = sink.texts("tap: link lost"), sink.texts("tap: link back")
    assert len(lost) == 1 and "No such device" in lost[0] and len(back) == 1, sink.events
    assert len(sink.sensors) > n_back + 40  # recording again after the adapter came back


def test_a_listen_only_controller_notices_the_unplug_by_its_receive_alone() -> None:
    """Listen-only sends nothing: the failed receive (INTERFACE_GONE) is all it sees of the unplug."""
    spec, sink = _spec(), EventSink()
    adapter = Adapter(spec, ("SENSOR",))
    bus = adapter.bus()
    cfg = ControllerConfig(sensor_rate_hz=100.0, status_period_s=0.05, listen_only=True)
    loop = ControlLoop(cfg, CONTRACT, bus, recorder=sink)  # type: ignore[arg-type]
    loop.warm_up()
    with SensorSource(spec, CONTRACT, 100.0):
        th = adapter.outage(0.3, 0.4)
        m = loop.run(duration_s=1.4)
        th.join()
    bus.shutdown()
    lost, back = sink.texts("controller: link lost"), sink.texts("controller: link back")
    assert len(lost) == 1 and "interface_gone" in lost[0] and len(back) == 1, sink.events
    assert m.bus_events.get("INTERFACE_GONE") == 1 and m.commands_sent == 0 and bus.reopens == 1
