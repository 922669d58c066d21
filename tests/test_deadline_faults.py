"""Real missed deadlines: the LOOP_OVERRUN fault bit and the miss counts, on python-can's virtual bus.

Each test *causes* lateness with a sleep placed in one node's path and then checks, by the order
of events (bus order, per-period snapshots taken in the node's own thread), never by how fast
anything ran:

- the controller (``controller.loop.ControlLoop``): a sensor frame handed to the loop
  ``SLOW_PERIODS`` sensor periods after it was stamped (``bridge.bus.recv`` wrapped for the loop's
  bus only) is answered with a latency above one period, i.e. a deadline miss. Its CTRL_STATUS
  heartbeats carry ``Fault.LOOP_OVERRUN`` exactly when the miss count they report grew since the
  previous heartbeat, so the bit is clear before the miss and set in the first heartbeat after it;
- the plant (``plant_sim.node.PlantNode``, realtime): a fake controller echoes one chosen counter
  ``SLOW_PERIODS`` periods late. The plant counts a deadline miss for that period and its
  PLANT_STATUS carries ``FAULT_LATE_CMD`` (``Fault.LOOP_OVERRUN``) exactly in the status windows
  with a miss; ``rig.summary.build_summary`` reports the count;
- the rig (``rig.run.run_hil``, realtime): the controller's recorder sleeps once, so the next sensor
  frame is answered late: the summary's controller and plant miss counts are both >= 1, they equal
  what the MCAP recorded, and the recorded CTRL_STATUS / PLANT_STATUS frames carry the bits.

A deadline here is one sensor period (``T = 1/sensor_rate_hz`` s): the controller misses when
``t_tx - t_rx > T`` (``t_rx``: the frame's virtual-bus send stamp), the plant in realtime when the
command echoing sample ``k`` has not arrived by its period's wall-clock deadline ``<= t_send,k + T``.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

import bridge.bus
from bridge.bus import open_bus
from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder, Reject, SensorFrame, StatusFrame
from bridge.contract import load_contract
from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.loop import ControlLoop, LoopMetrics
from plant_sim.actuator import ActuatorConfig
from plant_sim.node import PlantConfig, PlantNode
from plant_sim.plant_core import FAULT_LATE_CMD

CONTRACT = load_contract()
OVERRUN = int(Fault.LOOP_OVERRUN)
SLOW_PERIODS = 3.0  # the injected lateness, in sensor periods (> 1: a miss by construction)


def _wait_for(cond: Callable[[], bool], limit_s: float) -> bool:
    """Poll ``cond`` every 10 ms for at most ``limit_s`` s (a liveness wait, not a timing check)."""
    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _check_overrun_bit_tracks_the_count(statuses: list[StatusFrame]) -> None:
    """Each heartbeat: LOOP_OVERRUN set iff its miss count grew since the previous one (from 0)."""
    prev = 0
    for i, st in enumerate(statuses):
        assert st.overruns >= prev, f"heartbeat {i}: miss count went down ({prev} -> {st.overruns})"
        assert bool(st.faults & OVERRUN) == (st.overruns > prev), (
            f"heartbeat {i}: LOOP_OVERRUN {'set' if st.faults & OVERRUN else 'clear'} with the miss "
            f"count {prev} -> {st.overruns}")
        prev = st.overruns


# ----------------------------------------------------------------------------- controller
class LatencyLog:
    """A RecordSink stand-in keeping ``(counter, latency_ns)`` of every recorded controller output."""

    def __init__(self) -> None:
        self.latency: list[tuple[int, int]] = []

    def frame(self, msg: can.Message, direction: str = "rx") -> None: ...

    def sensor(self, t_ns: int, frame: Any) -> None: ...

    def command(self, t_ns: int, frame: Any) -> None: ...

    def status(self, t_ns: int, frame: Any) -> None: ...

    def plant_state(self, t_ns: int, **fields: Any) -> None: ...

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.latency.append((int(fields["counter"]), int(fields["latency_ns"])))

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None: ...

    def controller_event(self, t_ns: int, kind: Any, counter: int, text: str) -> None: ...

    def wake(self) -> None: ...

    @property
    def dropped(self) -> int:
        return 0


CTL_CFG = ControllerConfig(K1=1.0, K2=0.0, sensor_rate_hz=20.0, timeout_periods=200.0, status_period_s=0.05)
N_FRAMES, LATE_FRAME = 16, 8  # sensor frames sent one at a time; frame LATE_FRAME is handed over late


@pytest.fixture
def slowed_loop(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, Any]]:
    """ControlLoop on its thread whose bus hands sensor frame LATE_FRAME over SLOW_PERIODS late."""
    channel = f"virtual:late-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(channel, contract=CONTRACT, kinds=("SENSOR",))
    sensor_bus = open_bus(channel, contract=CONTRACT)
    sensor_id = CONTRACT.frame_id("SENSOR", corner=0)
    real_recv = bridge.bus.recv
    seen = {"n": 0}

    def slow_recv(bus: can.BusABC, timeout: float | None = 0.0) -> Any:
        msg, event = real_recv(bus, timeout)
        if bus is ctl_bus and msg is not None and msg.arbitration_id == sensor_id:
            if seen["n"] == LATE_FRAME:
                time.sleep(SLOW_PERIODS * CTL_CFG.period_s)  # the loop is busy elsewhere: frame waits
            seen["n"] += 1
        return msg, event

    monkeypatch.setattr(bridge.bus, "recv", slow_recv)  # the loop binds bridge.bus.recv in run()
    log = LatencyLog()
    loop = ControlLoop(CTL_CFG, CONTRACT, ctl_bus, recorder=log, record_frames=False)
    loop.warm_up()
    stop = threading.Event()
    out: dict[str, LoopMetrics] = {}
    th = threading.Thread(target=lambda: out.update(m=loop.run(stop_event=stop)), daemon=True)
    th.start()
    try:
        yield {"sensor_bus": sensor_bus, "log": log, "stop": stop, "thread": th, "out": out}
    finally:
        stop.set()
        th.join(10.0)
        ctl_bus.shutdown()
        sensor_bus.shutdown()


def _drive(sensor_bus: can.BusABC) -> list[tuple[str, Any]]:
    """Heartbeats first (no traffic), then N_FRAMES frames one at a time (each after the previous
    command), then heartbeats again. Returns ("status", StatusFrame) / ("cmd", echo) in bus order."""
    enc, dec = Encoder(CONTRACT, corner=0), Decoder(CONTRACT)
    events: list[tuple[str, Any]] = []

    def pump(until: Callable[[], bool], limit_s: float = 10.0) -> None:
        t_end = time.monotonic() + limit_s
        while not until() and time.monotonic() < t_end:
            msg = sensor_bus.recv(0.05)
            if msg is None:
                continue
            _, frame = dec.decode(msg)
            if isinstance(frame, StatusFrame) and frame.kind == "CTRL_STATUS":
                events.append(("status", frame))
            elif isinstance(frame, DamperCommandFrame):
                events.append(("cmd", frame.counter_echo))
        assert until(), f"no progress on the bus: {events[-5:]}"

    def n_status() -> int:
        return sum(kind == "status" for kind, _ in events)

    pump(lambda: n_status() >= 2)  # heartbeats before any sensor frame
    for k in range(N_FRAMES):
        sensor_bus.send(enc.sensor(k, 0.001 * k, 0.0))
        pump(lambda k=k: ("cmd", k) in events)
        time.sleep(0.01)  # spread the frames over several heartbeats
    after = n_status()
    pump(lambda: n_status() >= after + 2)  # heartbeats after the last command
    return events


def test_controller_heartbeat_sets_loop_overrun_after_a_late_frame_and_counts_it(
        slowed_loop: dict[str, Any]) -> None:
    events = _drive(slowed_loop["sensor_bus"])
    slowed_loop["stop"].set()
    slowed_loop["thread"].join(10.0)
    m: LoopMetrics = slowed_loop["out"]["m"]
    log: LatencyLog = slowed_loop["log"]
    period_ns = CTL_CFG.period_ns

    # the frame handed over late was answered with a latency above one period: a real miss
    lat = dict(log.latency)
    assert lat[LATE_FRAME] > period_ns, lat
    # the loop's miss count is the number of answered frames whose latency exceeded a period
    assert m.deadline_misses == sum(v > period_ns for _, v in log.latency) >= 1
    assert m.sensor_frames == N_FRAMES

    statuses = [f for kind, f in events if kind == "status"]
    _check_overrun_bit_tracks_the_count(statuses)
    i_late = events.index(("cmd", LATE_FRAME))
    before = [f for kind, f in events[:i_late] if kind == "status"]
    after = [f for kind, f in events[i_late + 1:] if kind == "status"]
    # before any traffic there is no miss and no bit
    first_cmd = next(i for i, (kind, _) in enumerate(events) if kind == "cmd")
    idle = [f for kind, f in events[:first_cmd] if kind == "status"]
    assert len(idle) >= 2 and all(f.overruns == 0 and not f.faults & OVERRUN for f in idle)
    # the first heartbeat after the late command reports the new miss, with the bit
    assert after, "no heartbeat after the late command"
    assert after[0].faults & OVERRUN, after[0]
    assert after[0].overruns > (before[-1].overruns if before else 0)
    # nothing was answered after the last command: the last heartbeat carries the final count
    assert statuses[-1].overruns == m.deadline_misses
    assert not statuses[-1].faults & OVERRUN  # and a window without a new miss clears the bit


# ----------------------------------------------------------------------------- plant
class LateEchoController:
    """Answers every SENSOR frame at once with an ACTIVE DAMPER_CMD echoing its counter, except the
    counters in ``late``, whose echo is sent ``delay_s`` seconds after the frame was received."""

    def __init__(self, spec: str, late: set[int], delay_s: float) -> None:
        self.bus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
        self.enc = Encoder(CONTRACT, corner=0)
        self.dec = Decoder(CONTRACT)
        self.late = late
        self.delay_s = delay_s
        self.lock = threading.Lock()  # the Encoder's alive counter: frames leave in encode order
        self.timers: list[threading.Timer] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _echo(self, counter: int) -> None:
        with self.lock:
            if not self.stop.is_set():
                self.bus.send(self.enc.damper_command(counter, 0.0, 0.0, DamperMode.ACTIVE))

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            reject, frame = self.dec.decode(msg)
            if reject is not Reject.OK or not isinstance(frame, SensorFrame):
                continue
            if frame.counter in self.late:
                timer = threading.Timer(self.delay_s, self._echo, (frame.counter,))
                self.timers.append(timer)
                timer.start()
            else:
                self._echo(frame.counter)

    def close(self) -> None:
        self.stop.set()
        for timer in self.timers:
            timer.cancel()
        self.thread.join(5.0)
        with self.lock:
            self.bus.shutdown()


class StatusListener:
    """Collects the PLANT_STATUS frames on the bus, decoded, in bus order."""

    def __init__(self, spec: str) -> None:
        self.bus = open_bus(spec, contract=CONTRACT, kinds=("PLANT_STATUS",))
        self.dec = Decoder(CONTRACT)
        self.statuses: list[StatusFrame] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            _, frame = self.dec.decode(msg)
            if isinstance(frame, StatusFrame):  # a rejected one is missing from the count checked
                self.statuses.append(frame)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.bus.shutdown()


class MissSnapshots:
    """The plant's recorder: after each period (``plant_state``, in the node's own thread, after the
    period's miss was counted) it keeps ``node.metrics.deadline_misses``; forwards to ``inner``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.node: PlantNode | None = None
        self.misses: list[int] = []

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        assert self.node is not None
        self.misses.append(self.node.metrics.deadline_misses)
        self.inner.plant_state(t_ns, **fields)

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        self.inner.event(t_ns, level, source, text)


PLANT_CFG = PlantConfig(sensor_divisor=50, status_every=4,  # T = 50 ms; a status every 4 periods
                        actuator=ActuatorConfig(time_constant_s=0.0, timeout_s=1.0))
PLANT_PERIODS, PLANT_LATE = 32, {13}  # status windows of periods 0-3, 4-7, ...; period 13 in 12-15


def test_plant_status_sets_late_cmd_for_a_delayed_echo_and_the_summary_counts_it(tmp_path: Path) -> None:
    from bridge.mcap_log import Recorder
    from rig.config import HilConfig, plan_segments
    from rig.summary import build_summary

    spec = f"virtual:{uuid.uuid4().hex}"
    period = PLANT_CFG.period_s
    listener = StatusListener(spec)
    ctl = LateEchoController(spec, PLANT_LATE, SLOW_PERIODS * period)
    mcap = tmp_path / "plant.mcap"
    rec = Recorder(mcap, CONTRACT)
    snaps = MissSnapshots(rec)
    bus = open_bus(spec, contract=CONTRACT, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    node = PlantNode(PLANT_CFG, CONTRACT, bus, mode="realtime", recorder=snaps)  # type: ignore[arg-type]
    snaps.node = node
    n_status = PLANT_PERIODS // PLANT_CFG.status_every
    t0 = time.perf_counter()
    try:
        m = node.run(periods=PLANT_PERIODS, first_wait_s=10.0)
        assert _wait_for(lambda: len(listener.statuses) >= n_status, 5.0)
    finally:
        bus.shutdown()
        ctl.close()
        listener.close()
        rec.close()
    wall = time.perf_counter() - t0

    assert len(snaps.misses) == PLANT_PERIODS and m.deadline_misses == snaps.misses[-1]
    per_period = [b - a for a, b in zip([0, *snaps.misses], snaps.misses, strict=False)]
    for k in PLANT_LATE:
        assert per_period[k] == 1, per_period  # the late echo is a miss of its own period
    # every period either got its own echo in time or is a miss (the late echo is not "ok")
    assert m.commands_ok + m.deadline_misses == PLANT_PERIODS

    statuses = listener.statuses
    assert len(statuses) == n_status
    every = PLANT_CFG.status_every
    window_misses = [sum(per_period[j * every:(j + 1) * every]) for j in range(n_status)]
    for j, (st, n_miss) in enumerate(zip(statuses, window_misses, strict=True)):
        assert bool(st.faults & FAULT_LATE_CMD) == (n_miss > 0), (
            f"status {j} (periods {j * every}-{(j + 1) * every - 1}): {n_miss} misses, faults {st.faults:#x}")
    for k in PLANT_LATE:
        assert statuses[k // every].faults & FAULT_LATE_CMD
    assert 0 in window_misses  # some window without a miss (so a clear bit was checked too)

    # the HIL summary's plant miss count is the node's
    hil = HilConfig(plant=PLANT_CFG, controller=ControllerConfig(), bus=spec, mode="realtime", before_s=0.0,
                    duration_s=PLANT_PERIODS * period, transient_s=0.5, record=str(mcap), rerun="none")
    segments = plan_segments(hil)
    result = {"controllers": [], "plant": m.as_dict(),
              "segments": [{"name": "after", "t_start_s": 0.0, "t_stop_s": node.core.t_s}]}
    s = build_summary(hil, segments, result, mcap, wall)
    assert s["plant_deadline_misses"] == m.deadline_misses == snaps.misses[-1] >= len(PLANT_LATE)


# ----------------------------------------------------------------------------- the rig
class SlowOnce:
    """The rig's controller sink, sleeping ``sleep_s`` in the ``n``-th ``controller_state`` call (right
    after that command went out), so the loop reads the next sensor frame late."""

    def __init__(self, inner: Any, n: int, sleep_s: float) -> None:
        self.inner, self.n, self.sleep_s, self.calls = inner, n, sleep_s, 0

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        self.inner.frame(msg, direction)

    def sensor(self, t_ns: int, frame: Any) -> None:
        self.inner.sensor(t_ns, frame)

    def command(self, t_ns: int, frame: Any) -> None:
        self.inner.command(t_ns, frame)

    def status(self, t_ns: int, frame: Any) -> None:
        self.inner.status(t_ns, frame)

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self.inner.plant_state(t_ns, **fields)

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.inner.controller_state(t_ns, **fields)
        self.calls += 1
        if self.calls == self.n:
            time.sleep(self.sleep_s)

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        self.inner.event(t_ns, level, source, text)

    def controller_event(self, t_ns: int, kind: Any, counter: int, text: str) -> None:
        self.inner.controller_event(t_ns, kind, counter, text)

    def wake(self) -> None:
        self.inner.wake()

    @property
    def dropped(self) -> int:
        return int(self.inner.dropped)


def test_rig_summary_and_recorded_status_frames_show_both_misses(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Realtime rig, controller slowed once by SLOW_PERIODS - 0.5 periods: the next sensor frame
    (sent <= T after the slowed one) waits >= 1.5 T, so the controller misses its deadline and the
    plant gets that echo late. ``answer_newest`` is off so that the late frame is answered."""
    import rig.control
    from bridge.mcap_log import LogReader
    from rig.config import HilConfig
    from rig.run import run_hil

    plant = PlantConfig(sensor_divisor=50, status_every=5)  # T = 50 ms
    period = plant.period_s
    real_make = rig.control.make_control_loop

    def slowed_make(config: ControllerConfig, contract: Any, bus: can.BusABC, recorder: Any) -> ControlLoop:
        return real_make(config, contract, bus, SlowOnce(recorder, 10, (SLOW_PERIODS - 0.5) * period))

    monkeypatch.setattr(rig.control, "make_control_loop", slowed_make)
    mcap = tmp_path / "rt.mcap"
    cfg = HilConfig(plant=plant, controller=ControllerConfig(K1=1.0, K2=0.0, answer_newest=False),
                    bus=f"virtual:{uuid.uuid4().hex}", mode="realtime", before_s=0.0, duration_s=1.5,
                    transient_s=0.5, record=str(mcap), rerun="none")
    s = run_hil(cfg)
    assert s["recorder"]["dropped"] == 0
    ctl = s["segments"][0]["controller"]
    assert s["controller_deadline_misses"] == ctl["deadline_misses"] >= 1
    assert s["plant_deadline_misses"] == s["plant"]["deadline_misses"] >= 1

    period_ns = round(period * 1e9)
    dec = Decoder(CONTRACT)
    ctrl_faults: list[int] = []
    plant_faults: list[int] = []
    latencies: list[int] = []
    with LogReader(mcap) as reader:
        for item in reader.messages(topics=["/controller/state"]):
            latencies.append(int(item.message.latency_ns))
        for _, msg in reader.frames(("rx",)):
            _, frame = dec.decode(msg)
            if isinstance(frame, StatusFrame):
                (ctrl_faults if frame.kind == "CTRL_STATUS" else plant_faults).append(frame.faults)
    assert s["controller_deadline_misses"] == sum(v > period_ns for v in latencies)
    assert any(f & OVERRUN for f in ctrl_faults), ctrl_faults
    assert any(f & FAULT_LATE_CMD for f in plant_faults), plant_faults
