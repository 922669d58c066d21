"""The plant node on python-can's virtual bus, and its actuator model.

A minimal stand-in controller (a thread that answers each SENSOR frame with a fixed command through
the bridge codec) drives the node; the node's own frames are checked through the bridge Decoder.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from typing import Any

import pytest

from bridge.bus import open_bus
from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder, Reject, SensorFrame, StatusFrame
from bridge.contract import load_contract
from plant_sim.actuator import Actuator, ActuatorConfig, ActuatorError
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig, PlantNode, PlantNodeError, divisor_for_rate
from plant_sim.plant_core import FAULT_CMD_TIMEOUT, STATE_ACTIVE, STATE_FAIL_SAFE, PlantCore

CONTRACT = load_contract()
GAINS = (CONTRACT.actuator_gain(1), CONTRACT.actuator_gain(2))
RANGES = (CONTRACT.current_range(1), CONTRACT.current_range(2))


# ----------------------------------------------------------------------------- actuator
def test_actuator_first_order_lag_matches_exponential() -> None:
    tau, h = 0.01, 0.001
    act = Actuator(ActuatorConfig(time_constant_s=tau, timeout_s=1.0), GAINS, RANGES, h)
    act.command(0.0, 1.0, -0.5, active=True)
    for n in range(50):
        act.advance(n * h)
    expected = 1.0 - math.exp(-50 * h / tau)
    assert act.current1_a == pytest.approx(expected, rel=1e-12)
    assert act.current2_a == pytest.approx(-0.5 * expected, rel=1e-12)
    assert act.u1 == pytest.approx(GAINS[0] * act.current1_a, rel=1e-15)
    assert act.u2 == pytest.approx(GAINS[1] * act.current2_a, rel=1e-15)
    assert not act.fail_safe


def test_actuator_saturates_times_out_and_obeys_passive() -> None:
    h = 0.001
    cfg = ActuatorConfig(time_constant_s=0.0, timeout_s=0.02, fail_safe_current1_a=0.1,
                         fail_safe_current2_a=0.2)
    act = Actuator(cfg, GAINS, RANGES, h)
    assert act.fail_safe and act.current1_a == 0.1  # no command yet
    act.command(0.0, 1e3, -1e3, active=True)
    act.advance(0.0)
    assert (act.current1_a, act.current2_a) == (RANGES[0][1], RANGES[1][0])
    act.advance(0.02)  # exactly at the timeout: still fresh
    assert not act.fail_safe
    act.advance(0.021)
    assert act.fail_safe and (act.current1_a, act.current2_a) == (0.1, 0.2) and act.timeouts == 1
    act.command(0.03, 1.0, 1.0, active=False)  # PASSIVE: fail-safe current whatever is commanded
    act.advance(0.03)
    assert act.fail_safe and act.current1_a == 0.1


def test_actuator_rejects_bad_configuration() -> None:
    with pytest.raises(ActuatorError, match="time_constant_s"):
        ActuatorConfig(time_constant_s=-1.0)
    with pytest.raises(ActuatorError, match="timeout_s"):
        ActuatorConfig(timeout_s=0.0)
    with pytest.raises(ActuatorError, match="`h`"):
        Actuator(ActuatorConfig(), GAINS, RANGES, 0.0)


def test_sensor_rate_must_divide_the_internal_rate() -> None:
    assert divisor_for_rate(0.001, 100.0) == 10
    assert divisor_for_rate(0.001, 1000.0) == 1
    with pytest.raises(PlantNodeError, match="300"):
        divisor_for_rate(0.001, 300.0)
    with pytest.raises(PlantNodeError, match="2000"):
        divisor_for_rate(0.001, 2000.0)


# ----------------------------------------------------------------------------- core (no bus)
def test_core_quantises_through_the_dbc_and_noise_is_seeded() -> None:
    params = SuspensionParams()
    a = PlantCore(PlantConfig(params=params, sensor_divisor=10, noise_m=1e-3, seed=5, publish_velocity=True),
                  CONTRACT)
    b = PlantCore(PlantConfig(params=params, sensor_divisor=10, noise_m=1e-3, seed=5, publish_velocity=True),
                  CONTRACT)
    c = PlantCore(PlantConfig(params=params, sensor_divisor=10, noise_m=1e-3, seed=6, publish_velocity=True),
                  CONTRACT)
    clean = PlantCore(PlantConfig(params=params, sensor_divisor=10, delay_samples=2), CONTRACT)
    dec = Decoder(CONTRACT)
    data_a, data_b, data_c, ys, clean_y = [], [], [], [], []
    for k in range(20):
        data_a.append(bytes(a.sensor_message().data))
        data_b.append(bytes(b.sensor_message().data))
        data_c.append(bytes(c.sensor_message().data))
        ys.append(clean.y)
        reject, frame = dec.decode(clean.sensor_message())
        assert reject is Reject.OK and isinstance(frame, SensorFrame)
        assert frame.counter == k and not frame.velocity_valid
        clean_y.append(frame.displacement_m)
        for core in (a, b, c, clean):
            core.advance()
    assert data_a == data_b and data_a != data_c
    lsb = CONTRACT.message("SENSOR", 0).signals["Displacement"].scale
    for k in range(2, 20):  # two samples of delay, quantised to the DBC's resolution
        assert clean_y[k] == pytest.approx(round(ys[k - 2] / lsb) * lsb, abs=1e-12)
    assert clean_y[0] == clean_y[1] == 0.0


# ----------------------------------------------------------------------------- node on the bus
class EchoController:
    """Answers every SENSOR frame with DAMPER_CMD(current1, current2, mode), echoing its counter."""

    def __init__(self, spec: str, current1_a: float, current2_a: float, mode: DamperMode,
                 stop_after: int | None = None) -> None:
        self.bus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
        self.enc = Encoder(CONTRACT, corner=0)
        self.dec = Decoder(CONTRACT)
        self.cmd = (current1_a, current2_a, mode)
        self.stop_after = stop_after
        self.answered = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            reject, frame = self.dec.decode(msg)
            if reject is not Reject.OK or not isinstance(frame, SensorFrame):
                continue
            if self.stop_after is not None and self.answered >= self.stop_after:
                continue
            self.bus.send(self.enc.damper_command(frame.counter, *self.cmd))
            self.answered += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.bus.shutdown()


class Listener:
    """Collects every frame on the bus (decoded)."""

    def __init__(self, spec: str) -> None:
        self.bus = open_bus(spec, contract=CONTRACT, kinds=None)
        self.dec = Decoder(CONTRACT)
        self.frames: list[Any] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append(self.dec.decode(msg))

    def close(self) -> None:
        time.sleep(0.1)
        self.stop.set()
        self.thread.join(5.0)
        self.bus.shutdown()


class StateLog:
    def __init__(self) -> None:
        self.states: list[dict[str, Any]] = []
        self.events: list[str] = []

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self.states.append(fields)

    def event(self, t_ns: int, level: Any, source: str, text: str) -> None:
        self.events.append(text)


def _node(spec: str, mode: str, cfg: PlantConfig, rec: Any = None) -> tuple[PlantNode, Any]:
    bus = open_bus(spec, contract=CONTRACT, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    return PlantNode(cfg, CONTRACT, bus, mode=mode, recorder=rec), bus  # type: ignore[arg-type]


def test_lockstep_node_applies_each_echoed_command() -> None:
    spec = f"virtual:{uuid.uuid4().hex}"
    listener = Listener(spec)
    ctl = EchoController(spec, 0.4, -0.3, DamperMode.ACTIVE)
    rec = StateLog()
    cfg = PlantConfig(sensor_divisor=10, actuator=ActuatorConfig(time_constant_s=0.0), status_every=5)
    node, bus = _node(spec, "lockstep", cfg, rec)
    try:
        m = node.run(periods=50, first_wait_s=5.0)
    finally:
        bus.shutdown()
        ctl.close()
        listener.close()
    assert m.periods == 50 and m.commands_ok == 50 and m.deadline_misses == 0 and m.missing_commands == 0
    assert m.steps == 500 and m.sim_time_s == pytest.approx(0.5)
    assert len(rec.states) == 50
    last = rec.states[-1]
    assert last["current1_a"] == pytest.approx(0.4, abs=2e-4)
    assert last["current2_a"] == pytest.approx(-0.3, abs=2e-4)
    assert last["u1"] == pytest.approx(GAINS[0] * last["current1_a"]) and not last["fail_safe"]
    frames = [f for r, f in listener.frames if r is Reject.OK]
    sensors = [f for f in frames if isinstance(f, SensorFrame)]
    assert [f.counter for f in sensors] == list(range(50))
    status = [f for f in frames if isinstance(f, StatusFrame) and f.kind == "PLANT_STATUS"]
    assert len(status) == 10 and status[-1].state == STATE_ACTIVE
    assert sum(isinstance(f, DamperCommandFrame) for f in frames) == 50


def test_realtime_node_without_controller_counts_misses_and_stays_fail_safe() -> None:
    spec = f"virtual:{uuid.uuid4().hex}"
    listener = Listener(spec)
    cfg = PlantConfig(sensor_divisor=10, status_every=10)
    node, bus = _node(spec, "realtime", cfg)
    t0 = time.perf_counter()
    try:
        m = node.run(periods=30)
    finally:
        bus.shutdown()
        listener.close()
    wall = time.perf_counter() - t0
    assert wall >= 0.29  # paced at 100 Hz
    assert m.deadline_misses == 30 and m.commands_ok == 0 and m.fail_safe_periods == 30
    status = [f for r, f in listener.frames if r is Reject.OK and isinstance(f, StatusFrame)]
    assert status and all(f.state == 1 for f in status)  # READY: no command ever received


@pytest.mark.matrix(
    case="controller stops (plant node, realtime bus)",
    injected="the controller stops sending after 20 commands",
    expected="actuator fail-safe within the 0.05 s timeout; PLANT_STATUS FAIL_SAFE + CMD_TIMEOUT",
    data_lost="none",
)
def test_realtime_command_timeout_drops_to_fail_safe_and_sets_the_fault_bit() -> None:
    spec = f"virtual:{uuid.uuid4().hex}"
    listener = Listener(spec)
    ctl = EchoController(spec, 1.0, 1.0, DamperMode.ACTIVE, stop_after=20)
    rec = StateLog()
    cfg = PlantConfig(sensor_divisor=10, status_every=5,
                      actuator=ActuatorConfig(time_constant_s=0.0, timeout_s=0.05))
    node, bus = _node(spec, "realtime", cfg, rec)
    try:
        m = node.run(periods=40, first_wait_s=5.0)
    finally:
        bus.shutdown()
        ctl.close()
        listener.close()
    flags = [s["fail_safe"] for s in rec.states]
    assert not any(flags[5:19])  # commanded (allowing a few late periods at start)
    last_cmd = max(i for i in range(len(flags)) if not flags[i])
    first_fs = flags.index(True, last_cmd)
    # the command held at period ~19 is too old after timeout_s = 0.05 s = 5 periods
    assert first_fs - last_cmd <= 6
    assert all(flags[first_fs:])
    assert m.actuator_timeouts == 1
    status = [f for r, f in listener.frames if r is Reject.OK and isinstance(f, StatusFrame)]
    assert status[-1].state == STATE_FAIL_SAFE and status[-1].faults & FAULT_CMD_TIMEOUT


@pytest.mark.matrix(
    case="corrupted DAMPER_CMD on the bus (plant node)",
    injected="a bad-CRC and a 2-byte DAMPER_CMD frame",
    expected="both rejected and counted (BAD_CRC, WRONG_DLC); no command applied",
    data_lost="the bad frames",
)
def test_bad_frames_are_rejected_and_counted() -> None:
    spec = f"virtual:{uuid.uuid4().hex}"
    sender = open_bus(spec, contract=CONTRACT, kinds=())
    cfg = PlantConfig(sensor_divisor=10, lockstep_wait_s=0.05)
    node, bus = _node(spec, "lockstep", cfg)
    import can

    cmd_id = CONTRACT.frame_id("DAMPER_CMD", 0)
    enc = Encoder(CONTRACT, 0)
    good = enc.damper_command(0, 0.1, 0.1, DamperMode.ACTIVE)
    bad_crc = bytearray(good.data)
    bad_crc[0] ^= 0xFF

    def inject() -> None:
        time.sleep(0.01)
        sender.send(can.Message(arbitration_id=cmd_id, is_extended_id=False, data=bytes(bad_crc)))
        sender.send(can.Message(arbitration_id=cmd_id, is_extended_id=False, data=b"\x01\x02"))

    th = threading.Thread(target=inject)
    th.start()
    try:
        m = node.run(periods=3)
    finally:
        th.join()
        bus.shutdown()
        sender.shutdown()
    assert m.rejected.get("BAD_CRC") == 1 and m.rejected.get("WRONG_DLC") == 1
    assert m.missing_commands == 3 and m.commands_ok == 0


@pytest.mark.matrix(
    case="controller gone (lockstep)",
    injected="no DAMPER_CMD for 3 periods (lockstep_max_missing 3)",
    expected="the plant node stops with a named PlantNodeError",
    data_lost="none",
)
def test_lockstep_gives_up_when_the_controller_is_gone() -> None:
    spec = f"virtual:{uuid.uuid4().hex}"
    cfg = PlantConfig(sensor_divisor=10, lockstep_wait_s=0.02, lockstep_max_missing=3)
    node, bus = _node(spec, "lockstep", cfg)
    try:
        with pytest.raises(PlantNodeError, match="3 consecutive periods"):
            node.run(periods=100)
    finally:
        bus.shutdown()
    assert node.metrics.missing_commands == 3 and node.metrics.periods == 2


def test_divergent_plant_stops_with_an_error() -> None:
    """A softening spring with a huge road excitation escapes: the node stops and says so."""
    spec = f"virtual:{uuid.uuid4().hex}"
    ctl = EchoController(spec, 0.0, 0.0, DamperMode.ACTIVE)
    params = SuspensionParams().replace(A0=3.0)
    node, bus = _node(spec, "lockstep", PlantConfig(params=params, sensor_divisor=10))
    try:
        with pytest.raises(PlantNodeError, match="diverged"):
            node.run(periods=20_000, first_wait_s=5.0)
    finally:
        bus.shutdown()
        ctl.close()
    assert node.metrics.diverged and node.metrics.periods < 20_000


def test_mrhil_plant_cli_runs_and_records(tmp_path: Any, capsys: Any) -> None:
    import json

    from bridge.cli import main
    from bridge.mcap_log import LogReader

    mcap = tmp_path / "plant.mcap"
    rc = main(["plant", "--bus", f"virtual:{uuid.uuid4().hex}", "--mode", "realtime", "--sensor-rate", "100",
               "--duration", "0.2", "--record", str(mcap), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["periods"] == 20 and out["deadline_misses"] == 20 and out["fail_safe_periods"] == 20
    with LogReader(mcap) as reader:
        assert reader.topics().get("/plant/state") == 20
    assert main(["plant", "--sensor-rate", "300", "--duration", "1"]) == 2


def test_two_controllers_on_one_bus_are_gated_to_fail_safe() -> None:
    """Two controllers answer every SENSOR frame: the node's command gate sees two interleaved alive
    sequences, counts them as contested (PLANT_STATUS fault CONTESTED) and holds the fail-safe current."""
    from plant_sim.plant_core import FAULT_CONTESTED

    spec = f"virtual:{uuid.uuid4().hex}"
    listener = Listener(spec)
    a = EchoController(spec, 0.4, -0.3, DamperMode.ACTIVE)
    b = EchoController(spec, -4.0, 4.0, DamperMode.ACTIVE)
    rec = StateLog()
    cfg = PlantConfig(sensor_divisor=10, actuator=ActuatorConfig(time_constant_s=0.0), status_every=5,
                      lockstep_wait_s=0.2)
    node, bus = _node(spec, "realtime", cfg, rec)
    try:
        m = node.run(periods=40, first_wait_s=5.0)
    finally:
        bus.shutdown()
        a.close()
        b.close()
        listener.close()
    assert m.contested_events >= 1 and m.gated.get("CONTESTED", 0) + m.gated.get("SUSPENDED", 0) > 0
    # the very first answer may be either controller's (nothing to compare it with yet); from the
    # second period on the damper holds the fail-safe current
    assert all(abs(s["current1_a"]) < 1.0 and abs(s["current2_a"]) < 1.0 for s in rec.states[2:])
    assert rec.states[-1]["fail_safe"]
    status = [f for r, f in listener.frames if r is Reject.OK and isinstance(f, StatusFrame)]
    assert any(f.faults & FAULT_CONTESTED for f in status)
