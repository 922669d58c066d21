"""The live loop on python-can's virtual bus: a fake sensor talks to ControlLoop running on a thread."""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any

import pytest

from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder, StatusFrame
from bridge.contract import load_contract
from controller.config import ControllerConfig
from controller.loop import ControlLoop, LoopMetrics
from controller.safety import Fault, State

CONTRACT = load_contract()
G1, G2 = CONTRACT.actuator_gain(1), CONTRACT.actuator_gain(2)


class Harness:
    """ControlLoop on its own thread plus a 'sensor' bus on the same virtual channel."""

    def __init__(self, cfg: ControllerConfig, recorder: Any = None, channel: str | None = None) -> None:
        from bridge.bus import open_bus

        channel = channel or f"virtual:ctl-{uuid.uuid4().hex[:8]}"
        self.ctl_bus = open_bus(channel, contract=CONTRACT, kinds=("SENSOR",))
        self.sensor_bus = open_bus(channel, contract=CONTRACT)
        self.loop = ControlLoop(cfg, CONTRACT, self.ctl_bus, recorder=recorder)
        self.loop.warm_up()
        self.enc = Encoder(CONTRACT, corner=cfg.corner)
        self.dec = Decoder(CONTRACT)
        self.stop = threading.Event()
        self.metrics: LoopMetrics | None = None
        self.statuses: list[StatusFrame] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.metrics = self.loop.run(stop_event=self.stop)

    def recv_command(self, timeout: float = 2.0, echo: int | None = None) -> DamperCommandFrame | None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            msg = self.sensor_bus.recv(0.05)
            if msg is None:
                continue
            _, frame = self.dec.decode(msg)
            if isinstance(frame, StatusFrame):
                self.statuses.append(frame)
            elif isinstance(frame, DamperCommandFrame) and (echo is None or frame.counter_echo == echo):
                return frame
        return None

    def close(self) -> LoopMetrics:
        self.stop.set()
        self.thread.join(timeout=10.0)
        assert not self.thread.is_alive()
        self.ctl_bus.shutdown()
        self.sensor_bus.shutdown()
        assert self.metrics is not None
        return self.metrics


@pytest.fixture
def harness() -> Iterator[Any]:
    made: list[Harness] = []

    def make(cfg: ControllerConfig, recorder: Any = None, channel: str | None = None) -> Harness:
        h = Harness(cfg, recorder, channel)
        made.append(h)
        return h

    yield make
    for h in made:
        if h.thread.is_alive():
            h.close()


CFG = ControllerConfig(K1=1.0, K2=2.0, sensor_rate_hz=100.0, timeout_periods=30.0, status_period_s=0.05,
                       degrade_after=1, fail_safe_after=3, recover_after=3, fail_safe_current1_a=0.05)


def _vcan_spec() -> str:
    from conftest import vcan_channel

    return f"socketcan:{vcan_channel()}"


BUSES = [pytest.param("virtual", id="virtual"), pytest.param("vcan", id="vcan0", marks=pytest.mark.vcan)]


@pytest.mark.parametrize("bus", BUSES)
def test_echoes_every_counter_with_the_law(harness: Any, bus: str) -> None:
    h = harness(CFG, channel=_vcan_spec() if bus == "vcan" else None)
    n = 60
    for k in range(n):
        y, z = 0.001 * k, 0.01 * (k % 7)
        h.sensor_bus.send(h.enc.sensor(k, y, z))
        cmd = h.recv_command(echo=k)
        assert cmd is not None, f"no command echoing counter {k}"
        assert cmd.mode is DamperMode.ACTIVE
        assert cmd.current1_a == pytest.approx(1.0 * y / G1, abs=3e-4)
        assert cmd.current2_a == pytest.approx(2.0 * z / G2, abs=3e-4)
    m = h.close()
    assert m.sensor_frames == n and m.commands_sent >= n and m.tx_failures == 0
    assert m.latency_samples == n and 0 < m.latency_p50_us <= m.latency_p99_us <= m.latency_max_us
    assert m.final_state == "ACTIVE" and m.faults == 0
    assert m.time_in_state_s["ACTIVE"] > 0


@pytest.mark.parametrize("bus", BUSES)
def test_killing_the_sensor_ends_in_fail_safe(harness: Any, bus: str) -> None:
    cfg = CFG.replace(timeout_periods=3.0)
    h = harness(cfg, channel=_vcan_spec() if bus == "vcan" else None)
    for k in range(5):
        h.sensor_bus.send(h.enc.sensor(k, 0.01, 0.1))
        assert h.recv_command(echo=k) is not None
    # the sensor stops: timeouts every period after 3 periods -> FAIL_SAFE after 3 of them
    t_end = time.monotonic() + 2.0
    cmd = None
    while time.monotonic() < t_end:
        cmd = h.recv_command(timeout=0.5)
        if cmd is not None and cmd.mode is DamperMode.PASSIVE:
            break
    assert cmd is not None and cmd.mode is DamperMode.PASSIVE
    assert cmd.current1_a == pytest.approx(0.05, abs=3e-4) and cmd.counter_echo == 4
    # collect heartbeats until one reports the new state (a slow VM may still deliver older ones first)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not (h.statuses and h.statuses[-1].state == int(State.FAIL_SAFE)):
        h.recv_command(timeout=0.2)
    last = h.statuses[-1]
    assert last.state == int(State.FAIL_SAFE) and last.faults & int(Fault.SENSOR_TIMEOUT)
    m = h.close()
    assert m.final_state == "FAIL_SAFE" and m.timeouts >= 3 and m.bad_events["TIMEOUT"] >= 3


def test_bad_crc_frames_then_recovery(harness: Any) -> None:
    h = harness(CFG)
    h.sensor_bus.send(h.enc.sensor(0, 0.0, 0.0))
    assert h.recv_command(echo=0) is not None
    for k in range(1, 4):
        msg = h.enc.sensor(k, 0.0, 0.0)
        msg.data[0] ^= 0x5A
        h.sensor_bus.send(msg)
        h.recv_command()
    cmd = h.recv_command(timeout=0.2) or h.loop.controller.out
    assert h.loop.controller.state is State.FAIL_SAFE
    assert h.loop.controller.faults & int(Fault.E2E_ERROR)
    for k in range(4, 9):  # 4 is an alive-counter skip, then 3 good frames recover
        h.sensor_bus.send(h.enc.sensor(k, 0.0, 0.0))
        cmd = h.recv_command(echo=k)
    assert cmd is not None and cmd.mode is DamperMode.ACTIVE
    m = h.close()
    assert m.rejected.get("BAD_CRC") == 3 and m.final_state == "ACTIVE"


def test_full_tx_queue_is_counted_not_raised(harness: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    import bridge.bus

    real_send = bridge.bus.send
    calls = {"n": 0}
    full = bridge.bus.BusEvent(bridge.bus.BusEventKind.TX_QUEUE_FULL, 0)

    def flaky_send(bus: Any, msg: Any) -> Any:
        calls["n"] += 1
        return full if calls["n"] % 2 == 0 else real_send(bus, msg)

    monkeypatch.setattr(bridge.bus, "send", flaky_send)
    h = harness(CFG)
    for k in range(6):
        h.sensor_bus.send(h.enc.sensor(k, 0.0, 0.0))
        time.sleep(0.02)
    time.sleep(0.1)
    m = h.close()
    assert m.tx_failures >= 2 and m.bus_events.get("TX_QUEUE_FULL", 0) >= 2
    assert m.sensor_frames == 6


def test_listen_only_transmits_nothing_and_duration_returns(harness: Any) -> None:
    from bridge.bus import open_bus

    channel = f"virtual:lo-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(channel, contract=CONTRACT, kinds=("SENSOR",))
    sensor_bus = open_bus(channel, contract=CONTRACT)
    loop = ControlLoop(CFG.replace(listen_only=True), CONTRACT, ctl_bus)
    result: dict[str, LoopMetrics] = {}
    th = threading.Thread(target=lambda: result.setdefault("m", loop.run(duration_s=0.6)), daemon=True)
    th.start()
    time.sleep(0.2)
    enc = Encoder(CONTRACT, corner=0)
    for k in range(3):
        sensor_bus.send(enc.sensor(k, 0.0, 0.0))
    heard = [sensor_bus.recv(0.1) for _ in range(3)]
    th.join(timeout=5.0)  # a hang guard: without its duration the loop would run forever
    ended = not th.is_alive()
    ctl_bus.shutdown()
    sensor_bus.shutdown()
    assert ended, "run(duration_s=0.6) did not return by itself"
    m = result["m"]
    assert all(msg is None for msg in heard)
    assert m.sensor_frames == 3 and m.commands >= 3 and m.commands_sent == 0 and m.status_sent == 0
    assert m.final_state == "LISTEN_ONLY" and m.wall_s >= 0.6  # it ran its whole duration


def test_bus_off_is_flagged_and_cleared_not_raised(harness: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    import bridge.bus
    from bridge.bus import BusEvent, BusEventKind

    real_recv = bridge.bus.recv
    injected = {"n": 0}

    def recv_with_bus_off(bus: Any, timeout: float | None = 0.0) -> Any:
        if injected["n"] == 0:
            injected["n"] = 1
            return None, BusEvent(BusEventKind.BUS_OFF, time.time_ns(), "injected")
        if injected["n"] == 1:
            injected["n"] = 2
            raise_event = BusEvent(BusEventKind.RECEIVE_FAILED, time.time_ns(), "injected")
            return None, raise_event
        return real_recv(bus, timeout)

    monkeypatch.setattr(bridge.bus, "recv", recv_with_bus_off)
    h = harness(CFG)
    t_end = time.monotonic() + 2.0
    while injected["n"] < 2 and time.monotonic() < t_end:
        time.sleep(0.01)
    assert h.loop.controller.faults & int(Fault.BUS_OFF)
    h.sensor_bus.send(h.enc.sensor(0, 0.0, 0.0))
    assert h.recv_command(echo=0) is not None  # still running; the send succeeded ...
    t_end = time.monotonic() + 2.0  # a hang guard, not a speed requirement
    while h.loop.controller.faults & int(Fault.BUS_OFF) and time.monotonic() < t_end:
        time.sleep(0.005)
    assert not h.loop.controller.faults & int(Fault.BUS_OFF)  # ... and cleared the bus-off bit
    m = h.close()
    assert m.bus_events == {"BUS_OFF": 1, "RECEIVE_FAILED": 1}


def test_mrhil_control_cli_records_a_replayable_run(tmp_path: Any,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from bridge.bus import open_bus
    from bridge.cli import main
    from controller.replay import replay_through_controller

    channel = f"virtual:cli-{uuid.uuid4().hex[:8]}"
    sensor_bus = open_bus(channel, contract=CONTRACT)
    log = tmp_path / "control.mcap"
    rc: dict[str, int] = {}
    argv = ["control", "--bus", channel, "--K1", "0.5", "--K2", "1.0", "--sensor-rate", "100",
            "--timeout-periods", "50", "--duration", "1.5", "--record", str(log), "--json"]
    th = threading.Thread(target=lambda: rc.setdefault("rc", main(argv)), daemon=True)
    th.start()
    enc, dec = Encoder(CONTRACT, corner=0), Decoder(CONTRACT)
    time.sleep(0.5)  # start-up (JIT from cache)
    echoed = 0
    for k in range(30):
        sensor_bus.send(enc.sensor(k, 0.002 * k, None))
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            msg = sensor_bus.recv(0.05)
            if msg is not None:
                _, frame = dec.decode(msg)
                if isinstance(frame, DamperCommandFrame) and frame.counter_echo == k:
                    echoed += 1
                    break
    th.join(timeout=10.0)
    sensor_bus.shutdown()
    assert rc.get("rc") == 0 and echoed == 30
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["sensor_frames"] == 30 and metrics["rejected"] == {}
    # the sensor stopped ~1 s before the end: only timeouts, which end in FAIL_SAFE
    assert set(metrics["bad_events"]) == {"TIMEOUT"} and metrics["final_state"] == "FAIL_SAFE"
    report = replay_through_controller(log)
    assert report.config.K1 == 0.5 and report.identical, report.summary()


def test_other_corners_traffic_does_not_hold_off_the_timeout(harness: Any) -> None:
    h = harness(CFG.replace(timeout_periods=3.0))
    h.sensor_bus.send(h.enc.sensor(0, 0.0, 0.0))
    assert h.recv_command(echo=0) is not None
    other = Encoder(CONTRACT, corner=1)  # corner 1's sensor keeps talking (passes the SENSOR filter)
    t_end = time.monotonic() + 0.5
    k = 0
    while time.monotonic() < t_end:
        h.sensor_bus.send(other.sensor(k, 0.0, 0.0))
        k += 1
        time.sleep(0.002)
    assert h.loop.controller.state is State.FAIL_SAFE
    m = h.close()
    assert m.timeouts >= 3 and m.frames_received > 100


class StateLog:
    """A :class:`bridge.mcap_log.RecordSink` that keeps the controller states (``counter``,
    ``latency_ns``: -1 when the command was not a latency sample) and ignores everything else."""

    def __init__(self) -> None:
        self.states: list[dict[str, Any]] = []

    def frame(self, msg: Any, direction: str = "rx") -> None:
        pass

    def sensor(self, t_ns: int, frame: Any) -> None:
        pass

    def command(self, t_ns: int, frame: Any) -> None:
        pass

    def status(self, t_ns: int, frame: Any) -> None:
        pass

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        pass

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.states.append(fields)

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        pass

    def controller_event(self, t_ns: int, kind: Any, counter: int, text: str) -> None:
        pass

    def wake(self) -> None:
        pass

    @property
    def dropped(self) -> int:
        return 0


def _queued_then_live(cfg: ControllerConfig, n_queued: int, n_live: int,
                      recorder: StateLog | None = None) -> tuple[list[int], LoopMetrics]:
    """Queue ``n_queued`` frames (older than a timeout when read), start the loop, then send
    ``n_live`` frames one at a time, each after the previous command. Returns (echoes, metrics)."""
    from bridge.bus import open_bus

    channel = f"virtual:early-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(channel, contract=CONTRACT, kinds=("SENSOR",))
    sensor_bus = open_bus(channel, contract=CONTRACT)
    enc, dec = Encoder(CONTRACT), Decoder(CONTRACT)
    loop = ControlLoop(cfg, CONTRACT, ctl_bus, recorder=recorder)
    loop.warm_up()
    echoes: list[int] = []
    try:
        for k in range(n_queued):
            sensor_bus.send(enc.sensor(k, 0.001 * k, 0.0))
        time.sleep(1.5 * cfg.timeout_periods * cfg.period_s)
        stop = threading.Event()
        out: dict[str, LoopMetrics] = {}
        th = threading.Thread(target=lambda: out.update(m=loop.run(stop_event=stop)), daemon=True)
        th.start()
        t_end = time.monotonic() + 5.0
        k = n_queued
        while time.monotonic() < t_end and k < n_queued + n_live:
            msg = sensor_bus.recv(0.05)
            if msg is None:
                continue
            _, frame = dec.decode(msg)
            if isinstance(frame, DamperCommandFrame):
                echoes.append(frame.counter_echo)
                if frame.counter_echo >= n_queued - 1:  # the backlog is answered: now the live frames
                    sensor_bus.send(enc.sensor(k, 0.001 * k, 0.0))
                    k += 1
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end and (not echoes or echoes[-1] < k - 1):  # the last echo
            msg = sensor_bus.recv(0.05)
            _, frame = dec.decode(msg) if msg is not None else (None, None)
            if isinstance(frame, DamperCommandFrame):
                echoes.append(frame.counter_echo)
        stop.set()
        th.join(10.0)
    finally:
        ctl_bus.shutdown()
        sensor_bus.shutdown()
    return echoes, out["m"]


def test_frames_queued_before_the_loop_is_live_are_not_timed_and_only_the_newest_is_commanded() -> None:
    """A backlog waiting while the loop warms up: every frame goes through the controller, only the
    newest is commanded (``answer_newest``), none is a latency sample, and their old timestamps start
    no burst of timeouts (the first deadline counts from when the loop went live)."""
    log = StateLog()
    echoes, m = _queued_then_live(CFG, 3, 5, log)
    assert echoes[0] == 2 and echoes[1:] == [3, 4, 5, 6, 7]
    assert m.superseded == 2 and m.sensor_frames == 8
    assert m.latency_excluded == 1 and m.latency_samples == 5
    assert m.timeouts == 0
    # which commands were timed, one by one (instead of a bound on the largest latency): the
    # backlog's answer (counter 2) is not a sample, each live frame's is
    timed = [(s["counter"], s["latency_ns"] >= 0) for s in log.states if s["counter"] >= 2]
    assert timed == [(2, False), (3, True), (4, True), (5, True), (6, True), (7, True)], timed


def test_answer_newest_off_answers_every_queued_frame() -> None:
    echoes, m = _queued_then_live(CFG.replace(answer_newest=False), 3, 2)
    assert echoes == [0, 1, 2, 3, 4] and m.superseded == 0 and m.latency_excluded == 3


def test_a_loop_behind_on_timeout_holds_skips_the_stale_ones_instead_of_bursting() -> None:
    """The sensor is silent and every hold takes two periods of CPU (a machine too slow for the
    rate; a 1-CPU guest). A loop that caught up one period at a time would always be behind: holds
    back to back, the CPU never given up (at SCHED_FIFO it starves every other task). Instead the
    next hold is a period after the late one: the loop waits between holds."""
    period = 1e-3
    cfg = CFG.replace(sensor_rate_hz=1.0 / period, timeout_periods=2.0)
    from bridge.bus import open_bus

    spec = f"virtual:behind-{uuid.uuid4().hex[:8]}"
    bus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
    loop = ControlLoop(cfg, CONTRACT, bus)
    ctl = loop.slots[0].controller
    real = ctl.on_timeout
    spans: list[tuple[float, float]] = []

    def slow_hold(t_ns: int) -> Any:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 2 * period:  # CPU, not sleep: as a slow machine
            pass
        out = real(t_ns)
        spans.append((t0, time.perf_counter()))
        return out

    ctl.on_timeout = slow_hold  # type: ignore[method-assign]
    sensor = open_bus(spec, contract=CONTRACT)
    try:
        loop.warm_up()
        enc = Encoder(CONTRACT)
        for k in range(3):  # a sensor that then goes quiet: the deadlines start from these
            sensor.send(enc.sensor(k, 0.01, 0.1))
        loop.run(duration_s=0.4)
    finally:
        bus.shutdown()
        sensor.shutdown()
    gaps = sorted(b0 - a1 for (_a0, a1), (b0, _b1) in itertools.pairwise(spans))
    assert len(gaps) >= 10, spans
    median = gaps[len(gaps) // 2]
    assert median >= 0.5 * period, f"median gap between holds {median * 1e6:.0f} us"
