"""The HIL rig over a real SocketCAN vcan0 with separate processes (the VM lane of CI).

- lockstep equivalence: plant and controller in spawned processes reproduce the offline reference
  bit for bit (as ``test_hil_lockstep`` does on the virtual bus);
- faults, each ending in the right state and fault bits (read from the CTRL_STATUS / PLANT_STATUS
  heartbeats on the bus and from the controller's metrics):
  the sensor stops -> controller FAIL_SAFE + SENSOR_TIMEOUT; garbage and bad-CRC frames injected ->
  E2E_ERROR, FAIL_SAFE, then recovery to ACTIVE on good frames; the controller process SIGKILLed ->
  the plant's actuator falls to its fail-safe current within its command timeout (WATCHDOG bit);
- replay mode 2 on the vcan run's MCAP reproduces the commands bit for bit; a changed gain shows the
  first divergence.

All tests are marked ``vcan`` (skipped where vcan0 is absent, failed under MRHIL_REQUIRE_VCAN=1). The
same suite runs on another inter-process bus by setting ``MRHIL_HIL_BUS`` (e.g.
``udp_multicast:239.74.1.2,port=45000``) and calling the tests directly (that is how it was checked
on a host without kernel CAN). A ``udp_multicast`` bus is refused outside a private network namespace
where only loopback exists: run such a check under ``python tests/netns.py CMD ...``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from pathlib import Path
from typing import Any

import can
import netns
import pytest
from conftest import vcan_channel

from bridge.bus import open_bus
from bridge.codec import Decoder, Encoder, Reject, StatusFrame
from bridge.contract import load_contract
from controller.config import ControllerConfig
from plant_sim.actuator import ActuatorConfig
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig
from plant_sim.plant_core import FAULT_CMD_TIMEOUT, STATE_FAIL_SAFE
from rig.procs import ControllerProcess, PlantProcess

pytestmark = pytest.mark.vcan

CONTRACT = load_contract()
SENSOR_TIMEOUT = 1 << 0  # CTRL_STATUS fault bits (DBC)
E2E_ERROR = 1 << 1
ACTIVE, FAIL_SAFE = 2, 4  # NodeState


def bus_spec() -> str:
    spec = os.environ.get("MRHIL_HIL_BUS") or f"socketcan:{vcan_channel()}"
    if spec.startswith("udp_multicast"):
        netns.require_inside(f"MRHIL_HIL_BUS={spec}")
    return spec


class StatusListener:
    """Collects decoded heartbeats (CTRL_STATUS, PLANT_STATUS) with their arrival time."""

    def __init__(self, spec: str) -> None:
        self.bus = open_bus(spec, contract=CONTRACT, kinds=("CTRL_STATUS", "PLANT_STATUS"))
        self.dec = Decoder(CONTRACT)
        self.frames: list[tuple[float, StatusFrame]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            reject, frame = self.dec.decode(msg)
            if reject is Reject.OK and isinstance(frame, StatusFrame):
                self.frames.append((time.monotonic(), frame))

    def of(self, kind: str) -> list[tuple[float, StatusFrame]]:
        return [(t, f) for t, f in self.frames if f.kind == kind]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


class StateSink:
    """Drains the children's QueueRecorder items; keeps the plant states."""

    def __init__(self, q: Any) -> None:
        self.q = q
        self.plant: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import queue

        while True:
            try:
                batch = self.q.get(timeout=0.05)
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            for name, _args, kwargs in batch:  # QueueRecorder sends batches of calls
                if name == "plant_state":
                    self.plant.append(kwargs)

    def close(self) -> None:
        time.sleep(0.2)
        self._stop.set()
        self._thread.join(10.0)


@pytest.fixture
def rig() -> Any:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    spec = bus_spec()
    listener = StatusListener(spec)
    sink = StateSink(q)
    parts: dict[str, Any] = {"ctx": ctx, "q": q, "spec": spec, "listener": listener, "sink": sink,
                             "procs": [], "sinks": []}
    yield parts
    for p in parts["procs"]:
        try:
            p.stop() if isinstance(p, PlantProcess) else p.stop(timeout_s=5.0)
        except Exception:
            pass
    listener.close()
    sink.close()
    for s in parts["sinks"]:
        s.close()


def _plant_cfg(**actuator: float) -> PlantConfig:
    params = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
    return PlantConfig(params=params, h=0.001, sensor_divisor=10, publish_velocity=True, status_every=5,
                       actuator=ActuatorConfig(time_constant_s=0.0, **actuator))


def _start(rig: Any, plant_cfg: PlantConfig,
           ccfg: ControllerConfig) -> tuple[PlantProcess, ControllerProcess]:
    ctl_q = rig["ctx"].Queue()  # its own queue: a SIGKILL mid-write must not wedge the plant's
    rig["sinks"].append(StateSink(ctl_q))
    ctl = ControllerProcess(rig["ctx"], ccfg, rig["spec"], ctl_q)
    rig["procs"].append(ctl)
    ctl.wait_ready()
    plant = PlantProcess(rig["ctx"], plant_cfg, rig["spec"], "realtime", rig["q"])
    rig["procs"].insert(0, plant)
    return plant, ctl


# ----------------------------------------------------------------------------- equivalence
def test_vcan_lockstep_with_processes_reproduces_reference(tmp_path: Path) -> None:
    from test_hil_lockstep import _config, check_equivalence

    cfg = _config(tmp_path, velocity=False, noise_m=1e-4, K1=0.5, K2=2.0, bus=bus_spec())
    assert cfg.use_processes
    check_equivalence(cfg)


# ----------------------------------------------------------------------------- faults
def test_sensor_stops_controller_goes_fail_safe_with_timeout_bit(rig: Any) -> None:
    ccfg = ControllerConfig(K2=2.0, sensor_rate_hz=100.0, timeout_periods=3.0, fail_safe_after=5)
    plant, ctl = _start(rig, _plant_cfg(), ccfg)
    plant.start_segment(100, first_wait_s=60.0)  # 1 s of sensor frames, then the sensor stops
    _, _, pm = plant.wait_segment(120.0)
    time.sleep(1.0)  # FAIL_SAFE is due ~0.08 s after the stop: let heartbeats report it (not asserted)
    metrics = ctl.stop()
    # the heartbeats in the order they arrived (no time windows): ACTIVE while the sensor talked, then
    # FAIL_SAFE with SENSOR_TIMEOUT from the first one that reports it to the last
    seen = [(f.state, bool(f.faults & SENSOR_TIMEOUT)) for _, f in rig["listener"].of("CTRL_STATUS")]
    assert (FAIL_SAFE, True) in seen, seen
    first_fs = seen.index((FAIL_SAFE, True))
    assert (ACTIVE, False) in seen[:first_fs], seen
    assert all(x == (FAIL_SAFE, True) for x in seen[first_fs:]), seen  # latched: no sensor, no recovery
    assert pm["commands_ok"] > 50
    assert metrics["final_state"] == "FAIL_SAFE" and metrics["timeouts"] >= 5
    assert metrics["faults"] & SENSOR_TIMEOUT


def test_garbage_and_bad_crc_frames_fault_then_recover(rig: Any) -> None:
    # recover_after=50 good frames keeps FAIL_SAFE for ~0.5 s: several 0.1 s heartbeats report it
    # (with 10 the state lasted one heartbeat period, and a slow VM could miss it)
    ccfg = ControllerConfig(K2=2.0, sensor_rate_hz=100.0, fail_safe_after=5, recover_after=50)
    plant, ctl = _start(rig, _plant_cfg(), ccfg)
    plant.start_segment(300, first_wait_s=60.0)  # 3 s
    injector = open_bus(rig["spec"], contract=CONTRACT, kinds=("PLANT_STATUS",))
    sensor_id = CONTRACT.frame_id("SENSOR", corner=0)
    good = Encoder(CONTRACT, corner=0).sensor(7, 0.01, 0.1)
    bad_crc = bytearray(good.data)
    bad_crc[0] ^= 0x5A
    try:
        time.sleep(1.0)
        t_inject = time.monotonic()
        for _ in range(10):
            injector.send(can.Message(arbitration_id=sensor_id, is_extended_id=False, data=bytes(bad_crc)))
        for n in (0, 3, 7):  # garbage: wrong length
            injector.send(can.Message(arbitration_id=sensor_id, is_extended_id=False, data=bytes(range(n))))
        injector.send(can.Message(arbitration_id=0x7E5, is_extended_id=False, data=b"\xff" * 8))  # unknown id
        _, _, pm = plant.wait_segment(120.0)  # the sensor stops here: later heartbeats show its timeout
    finally:
        injector.shutdown()
    metrics = ctl.stop()
    # the heartbeats that arrived after the injection began, in order (no time windows): FAIL_SAFE with
    # E2E_ERROR, then - good frames kept coming, a run of recover_after of them - ACTIVE with the bits
    # clear, before the sensor stopped at the segment's end (SENSOR_TIMEOUT)
    after = [f for t, f in rig["listener"].of("CTRL_STATUS") if t > t_inject]
    seen = [(f.state, f.faults) for f in after]
    faulted = [i for i, f in enumerate(after) if f.state == FAIL_SAFE and f.faults & E2E_ERROR]
    assert faulted, seen
    timed_out = [i for i, f in enumerate(after) if f.faults & SENSOR_TIMEOUT]
    recovered = [i for i, f in enumerate(after) if i > faulted[0] and f.state == ACTIVE
                 and not f.faults & (E2E_ERROR | SENSOR_TIMEOUT)]
    assert recovered, seen
    end = timed_out[0] if timed_out else len(after)
    assert recovered[0] < end, seen  # recovered while the sensor still talked ...
    assert all(after[i].state == ACTIVE and not after[i].faults & E2E_ERROR
               for i in range(recovered[0], end)), seen  # ... and stayed so
    assert metrics["rejected"].get("BAD_CRC", 0) >= 10
    assert metrics["rejected"].get("WRONG_DLC", 0) >= 3
    assert metrics["bad_events"].get("BAD_CRC", 0) >= 10
    assert pm["commands_ok"] > 200


def test_controller_sigkill_plant_actuator_falls_to_fail_safe_within_timeout(rig: Any) -> None:
    timeout_s = 0.05
    pcfg = _plant_cfg(timeout_s=timeout_s, fail_safe_current1_a=0.0, fail_safe_current2_a=0.0)
    plant, ctl = _start(rig, pcfg, ControllerConfig(K2=2.0, sensor_rate_hz=100.0))
    plant.start_segment(250, first_wait_s=60.0)  # 2.5 s
    time.sleep(1.2)
    ctl.kill()
    assert ctl.proc.exitcode == -9
    _, _, pm = plant.wait_segment(120.0)
    rig["sink"].close()
    states = rig["sink"].plant
    assert len(states) == 250
    flags = [bool(s["fail_safe"]) for s in states]
    live = [i for i, f in enumerate(flags) if not f]
    assert live, "the controller never controlled"
    last_live = live[-1]
    first_fs = flags.index(True, last_live)
    assert all(flags[first_fs:])
    dt = (states[first_fs]["step"] - states[last_live]["step"]) * 0.001
    assert dt <= timeout_s + 0.01 + 1e-9, f"fail-safe {dt:.3f} s after the last command ({timeout_s} s)"
    assert states[-1]["current1_a"] == 0.0 and states[-1]["current2_a"] == 0.0
    assert states[-1]["u1"] == 0.0 and states[-1]["u2"] == 0.0
    assert pm["actuator_timeouts"] == 1
    plant_status = rig["listener"].of("PLANT_STATUS")
    assert plant_status[-1][1].state == STATE_FAIL_SAFE and plant_status[-1][1].faults & FAULT_CMD_TIMEOUT
    rig["procs"].remove(ctl)


# ----------------------------------------------------------------------------- replay
def test_vcan_replay_mode_2_reproduces_commands(tmp_path: Path) -> None:
    from controller.replay import replay_through_controller
    from rig.config import HilConfig
    from rig.run import run_hil

    mcap = tmp_path / "vcan.mcap"
    cfg = HilConfig(plant=_plant_cfg(), controller=ControllerConfig(K1=0.0, K2=2.0), bus=bus_spec(),
                    mode="lockstep", before_s=0.0, duration_s=4.0, transient_s=1.0, record=str(mcap),
                    rerun="none")
    s = run_hil(cfg)
    assert s["topology"] == "processes"
    assert s["monitor"]["frames"] >= 800 and not s["monitor"]["rejected"], s["monitor"]
    same = replay_through_controller(mcap)
    assert same.identical and same.matched == 400, (same.summary(), same.first_divergence)
    other = replay_through_controller(mcap, changes={"K2": 3.0})
    assert not other.identical and other.first_divergence is not None
    assert other.matched == other.first_divergence.index
