"""Link loss ridden through on the virtual bus (host lane): the plant node, the controller loop and the
bus tap survive a link that fails every send and receive with ENETDOWN for a while (what SocketCAN
does while an interface is down), and a faked bus-off (CAN_ERR_BUSOFF, then CAN_ERR_RESTARTED error
frames: bus-off cannot happen on vcan, which has no CAN controller). Each records one event when the
link is lost and one when it is back, and frames flow again. With the plant and the controller losing
the link together (the sample counter jumps, the alive counter skips, as on vcan0) the controller is
ACTIVE again within a bound of sensor periods and commands the law (:func:`recovery_after_gap`, read
from what the controller recorded). The real interface-down case runs on vcan0 in
tests/test_link_loss_vcan.py."""

from __future__ import annotations

import errno
import itertools
import json
import threading
import time
import uuid
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest
from doctor_traffic import SensorSource

from bridge.bus import open_bus
from bridge.codec import Decoder, Reject, SensorFrame, StatusFrame
from bridge.contract import Contract, load_contract
from bridge.tap import BusTap
from bridge.vocab import ControllerEventKind, Fault
from controller.config import ControllerConfig, config_from_mapping
from controller.law import Law, LawParams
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
        self.states: list[dict[str, Any]] = []  # t_ns and the fields of Recorder.controller_state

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
        self.states.append({"t_ns": t_ns, **fields})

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


class SocketcanLinkDown:
    """While :attr:`down` is set, ``bus`` behaves as a SocketCAN socket on an interface that is down:
    every send fails with ENETDOWN, the first receive fails with ENETDOWN (the socket's error) and
    the next ones return the frames queued before the interface went down (``queued``), then
    nothing (no frame can arrive on a down interface)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.down = threading.Event()
        self.queued: list[can.Message] = []
        self._error_pending = False
        real_send, real_recv = bus.send, bus.recv

        def send(msg: can.Message, timeout: float | None = None) -> None:
            if self.down.is_set():
                raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
            real_send(msg, timeout)

        def recv(timeout: float | None = None) -> can.Message | None:
            if not self.down.is_set():
                return real_recv(timeout=timeout)
            if self._error_pending:
                self._error_pending = False
                raise can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN)
            if self.queued:
                return self.queued.pop(0)
            time.sleep(min(timeout or 0.0, 0.005))
            return None

        bus.send = send  # type: ignore[method-assign]
        bus.recv = recv  # type: ignore[method-assign]

    def go_down(self, queued: Sequence[can.Message] = ()) -> None:
        self.queued = list(queued)
        self._error_pending = True
        self.down.set()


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


# ---- recovery after a link loss, read from what the controller recorded ---------------------------

RECOVERY_SLACK = 2  # sensor periods beyond resync_frames + recover_after


@dataclass(frozen=True)
class Recovery:
    """How the controller came back after the longest silence of its SENSOR frames.

    gap_s: that silence (s); first_counter: the sample counter of the first frame after it;
    periods: sensor periods from that frame to the first law command in state ACTIVE; bound:
    ``resync_frames + recover_after + RECOVERY_SLACK``; answers: sensor answers (not holds) from
    then on; law_commands: those in ACTIVE/DEGRADED, each checked against the law.
    """

    gap_s: float
    first_counter: int
    periods: int
    bound: int
    answers: int
    law_commands: int


def sensor_arrivals(frames: Sequence[can.Message], contract: Contract,
                    corner: int = 0) -> list[tuple[int, int]]:
    """(rx time ns, sample counter) of each decodable SENSOR frame of ``corner`` in ``frames``."""
    dec = Decoder(contract)
    out = []
    for msg in frames:
        dec.reset()  # frames lost in the outage skip alive counters: every frame on its own
        reject, frame = dec.decode(msg)
        if reject is Reject.OK and isinstance(frame, SensorFrame) and frame.corner == corner:
            out.append((round(msg.timestamp * 1e9), frame.counter))
    return out


def recovery_after_gap(arrivals: Sequence[tuple[int, int]], states: Sequence[Mapping[str, Any]],
                       config: ControllerConfig, contract: Contract,
                       superseded: Collection[int] = ()) -> Recovery:
    """Check the controller's recovery after the longest gap in ``arrivals`` (see :class:`Recovery`).

    ``states``: the recorded controller states in output order, each with ``t_ns`` (rx time of the
    frame answered, or the timeout's time) and the fields of ``ControlOutput.record_fields``;
    ``superseded``: counters of outputs computed but not sent (not in ``states``).
    Raises AssertionError (with the states after the gap) when it is not ACTIVE with the law's
    command within the bound, or a later ACTIVE/DEGRADED answer is not the law's command for its
    own sample: I_i = rate_limit(clip(K_i * (y, z)_i / g_i), I_i_prev) (``controller.law``).
    """
    m = contract.counter_modulo("SENSOR")
    assert len(arrivals) > 2, arrivals
    gap_ns, i_back = max((b[0] - a[0], i + 1) for i, (a, b) in enumerate(itertools.pairwise(arrivals)))
    t_back, first = arrivals[i_back]
    t_from = t_back - config.period_ns // 2  # (rx times read back from a log: ns rounding)
    j0 = next((j for j, r in enumerate(states) if r["t_ns"] >= t_from), len(states))
    after = states[j0:]
    trail = [(r["counter"], r["state"], r["z_source"]) for r in after[:30]]
    i_act = next((i for i, r in enumerate(after) if r["state"] == "ACTIVE" and r["z_source"] != "hold"), None)
    assert i_act is not None, f"never ACTIVE with a law command after the {gap_ns / 1e9:.2f} s gap: {trail}"
    periods = (after[i_act]["counter"] - first) % m
    bound = config.resync_frames + config.recover_after + RECOVERY_SLACK
    assert periods <= bound, f"ACTIVE {periods} sensor periods after the gap (bound {bound}): {trail}"
    law = Law(LawParams.from_contract(contract, config.K1, config.K2, config.rate_limit_a_per_s,
                                      config.period_s, config.semi_active))
    lost = set(superseded)
    answers = law_commands = 0
    for j in range(j0 + i_act, len(states)):
        r, prev = states[j], states[j - 1]
        if r["z_source"] == "hold":
            continue
        answers += 1
        if r["state"] not in ("ACTIVE", "DEGRADED"):
            continue
        assert r["mode"] == "ACTIVE", r
        ref = law.compute(r["y_m"], r["z_mps"], prev["current1_a"], prev["current2_a"])
        assert (r["u1"], r["u2"]) == (ref.u1, ref.u2), (r, ref.u1, ref.u2)
        if not lost & {r["counter"], (r["counter"] - 1) % m}:  # else the rate limit's base was not recorded
            assert (r["current1_a"], r["current2_a"]) == (ref.current1_a, ref.current2_a), (r, prev)
        law_commands += 1
    return Recovery(gap_ns / 1e9, first, periods, bound, answers, law_commands)


_STATE_FIELDS = ("counter", "y_m", "z_mps", "z_source", "u1", "u2", "current1_raw_a", "current2_raw_a",
                 "current1_a", "current2_a", "mode", "state")


def recorded_controller_config(path: str | Path) -> ControllerConfig:
    """The ControllerConfig a controller recorded in its MCAP's run metadata (``controller.replay``)."""
    from bridge.mcap_log import LogReader
    from controller.replay import METADATA_KEY

    with LogReader(path) as log:
        raw = log.run_metadata()[METADATA_KEY]
    data = json.loads(raw) if isinstance(raw, str) else dict(raw)
    return config_from_mapping({k: float(v) if v in ("inf", "-inf") else v for k, v in data.items()})


def recovery_from_log(path: str | Path, contract: Contract = CONTRACT) -> Recovery:
    """:func:`recovery_after_gap` from a controller's MCAP (``mrhil control --record``): its rx
    frames, its /controller/state records, its SUPERSEDED events and its recorded configuration."""
    from bridge.mcap_log import LogReader
    from bridge.mcap_log import schemas as S

    config = recorded_controller_config(path)
    with LogReader(path) as log:
        frames = [msg for _, msg in log.frames(("rx",))]
        states = [{"t_ns": m.message.timestamp_ns, **{f: getattr(m.message, f) for f in _STATE_FIELDS}}
                  for m in log.messages([S.TOPIC_CONTROLLER])]
        superseded = [e.counter for e in log.controller_events([ControllerEventKind.SUPERSEDED])]
    return recovery_after_gap(sensor_arrivals(frames, contract, config.corner), states, config, contract,
                              superseded)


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


def test_a_frame_queued_before_the_link_went_down_is_no_recovery() -> None:
    """SocketCAN keeps the frames queued in a socket when its interface goes down: the plant reads
    them after its first failure. Such a frame (a command received before the outage) must not end
    the outage: one "link lost" and one "link back" per outage, the recovery at the end of it."""
    from bridge.codec import DamperMode, Encoder

    spec, sink = _spec(), EventSink()
    bus = open_bus(spec, contract=CONTRACT, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    node = PlantNode(PlantConfig(sensor_divisor=10, status_every=5), CONTRACT, bus, mode="realtime",
                     recorder=sink)  # type: ignore[arg-type]
    link = SocketcanLinkDown(bus)
    stale = Encoder(CONTRACT, 0).damper_command(3, 0.0, 0.0, DamperMode.ACTIVE)
    stale.timestamp = time.time()  # received before the outage, read after it began

    def outage() -> None:
        time.sleep(0.1)
        link.go_down([stale])
        time.sleep(0.3)
        link.down.clear()

    th = threading.Thread(target=outage, daemon=True)
    th.start()
    try:
        node.run(periods=70)
    finally:
        th.join()
        bus.shutdown()
    lost, back = sink.texts("plant: link lost"), sink.texts("plant: link back")
    assert len(lost) == 1 and len(back) == 1, sink.events
    assert float(back[0].rsplit(", ", 1)[1].removesuffix(" s")) >= 0.2, back  # the outage, not the frame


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


def test_plant_and_controller_lose_the_link_together_and_the_controller_recovers(tmp_path: Path) -> None:
    """Both nodes lose the link at once, as on vcan0: the plant goes on sampling (its sample counter
    jumps, its alive counter skips), the controller goes FAIL_SAFE on the timeouts, and once the link
    is back it is ACTIVE within resync_frames + recover_after + 2 sensor periods of the first frame,
    commanding the law. The plant is stopped first, as tests/test_link_loss_vcan.py does: the
    controller then ends FAIL_SAFE - its sensor went silent - so its final state is no evidence of the
    recovery; what it recorded is (read back from its MCAP as the VM test reads mrhil control's)."""
    from bridge.mcap_log import Recorder
    from controller.replay import config_metadata

    spec, log = _spec(), tmp_path / "control.mcap"
    cbus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
    cfg = ControllerConfig(K2=2.0, sensor_rate_hz=100.0, status_period_s=0.05)
    recorder = Recorder(log, CONTRACT, metadata=config_metadata(cfg))
    loop = ControlLoop(cfg, CONTRACT, cbus, recorder=recorder)
    loop.warm_up()
    pbus = open_bus(spec, contract=CONTRACT, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    node = PlantNode(PlantConfig(sensor_divisor=10, status_every=5), CONTRACT, pbus, mode="realtime",
                     recorder=EventSink())  # type: ignore[arg-type]
    links = (LinkDown(cbus), LinkDown(pbus))
    stop_plant, stop_ctl = threading.Event(), threading.Event()
    result: dict[str, Any] = {}
    threads = [threading.Thread(target=lambda: result.setdefault("c", loop.run(stop_event=stop_ctl))),
               threading.Thread(target=lambda: result.setdefault("p", node.run(periods=10**9,
                                                                                stop_event=stop_plant)))]
    try:
        for th in threads:
            th.start()
            time.sleep(0.2)
        time.sleep(0.8)
        for link in links:
            link.down.set()
        time.sleep(0.6)
        for link in links:
            link.down.clear()
        time.sleep(1.5)
    finally:
        stop_plant.set()
        threads[1].join()
        time.sleep(0.3)
        stop_ctl.set()
        threads[0].join()
        recorder.close()
        cbus.shutdown()
        pbus.shutdown()
    m = result["c"]
    assert m.bus_events.get("INTERFACE_DOWN", 0) >= 1 and m.bad_events.get("TIMEOUT", 0) > 30
    assert recorded_controller_config(log) == cfg
    rec = recovery_from_log(log)
    assert rec.gap_s >= 0.5, rec
    assert rec.law_commands >= 50 and rec.law_commands >= 0.9 * rec.answers, rec
    assert m.final_state == "FAIL_SAFE", m.final_state  # the plant stopped 0.3 s before the controller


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
