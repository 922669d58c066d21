"""Lockstep equivalence: a lockstep HIL run over the virtual bus reproduces the offline reference loop.

The reference (``rig.reference``) runs the same discrete loop with no bus: the same
Encoder/Decoder bytes, the same one-sample delay, the same ``controller.core.Controller``. The HIL
run goes through python-can's virtual bus with the plant, the live controller loop and the bus
monitor on threads. Every SENSOR and DAMPER_CMD payload recorded in the MCAP, and every recorded
plant state, must equal the reference's bit for bit.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path
from typing import Any

import netns
import numpy as np
import pytest

from bridge.contract import load_contract
from bridge.mcap_log import LogReader
from controller.config import ControllerConfig
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig
from rig.config import HilConfig, plan_segments
from rig.reference import run_reference
from rig.run import run_hil


def _recorded(mcap: Path, contract: Any) -> dict[str, Any]:
    sensor_id = contract.frame_id("SENSOR", corner=0)
    cmd_id = contract.frame_id("DAMPER_CMD", corner=0)
    sensors: list[bytes] = []
    commands: list[bytes] = []
    states: list[tuple[int, float, float, float, float, float]] = []
    with LogReader(mcap) as reader:
        for _direction, msg in reader.frames():
            if msg.arbitration_id == sensor_id:
                sensors.append(bytes(msg.data))
            elif msg.arbitration_id == cmd_id:
                commands.append(bytes(msg.data))
        for m in reader.messages(topics=["/plant/state"]):
            p = m.message
            states.append((p.step, p.y_m, p.z_mps, p.x_m, p.u1, p.u2))
    states.sort(key=lambda r: r[0])
    return {"sensors": sensors, "commands": commands, "states": states}


def _config(tmp_path: Path, *, velocity: bool, noise_m: float, K1: float, K2: float,
            bus: str | None = None) -> HilConfig:
    params = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
    plant = PlantConfig(params=params, h=0.001, sensor_divisor=10, publish_velocity=velocity,
                        noise_m=noise_m, seed=7)
    return HilConfig(plant=plant, controller=ControllerConfig(K1=K1, K2=K2),
                     bus=bus or f"virtual:{uuid.uuid4().hex}",
                     mode="lockstep", before_s=2.0, duration_s=3.0, transient_s=1.0,
                     record=str(tmp_path / "lockstep.mcap"), rerun="none")


@pytest.mark.parametrize(("velocity", "noise_m", "K1", "K2"),
                         [(True, 0.0, 0.0, 2.0), (False, 1e-4, 1.0, 1.5)])
def test_lockstep_run_reproduces_reference_bit_for_bit(tmp_path: Path, velocity: bool, noise_m: float,
                                                       K1: float, K2: float) -> None:
    cfg = _config(tmp_path, velocity=velocity, noise_m=noise_m, K1=K1, K2=K2)
    check_equivalence(cfg)


def check_equivalence(cfg: HilConfig) -> None:
    """Run ``cfg`` (lockstep) and compare its MCAP with the offline reference, bit for bit."""
    summary = run_hil(cfg)
    contract = load_contract()
    got = _recorded(Path(cfg.record), contract)
    segs = plan_segments(cfg)
    ref = run_reference(cfg.plant, [(s.periods, s.controller) for s in segs], contract)

    n = sum(s.periods for s in segs)
    assert len(ref.sensor_data) == n
    assert summary["plant"]["deadline_misses"] == 0
    assert got["sensors"] == ref.sensor_data
    assert got["commands"] == ref.command_data
    assert len(got["states"]) == n
    steps = [s[0] for s in got["states"]]
    assert steps == ref.steps
    for col, name in enumerate(("y_m", "z_mps", "x_m", "u1", "u2"), start=1):
        rec = np.array([s[col] for s in got["states"]])
        exp = np.asarray(getattr(ref, name))
        assert np.array_equal(rec, exp), f"{name} differs first at period {int(np.argmax(rec != exp))}"
    # the feedback acted in the controlled segment (else the equivalence would be vacuous there)
    u2 = np.asarray(ref.u2)
    assert np.all(u2[: segs[0].periods] == 0.0)
    assert np.any(u2[segs[0].periods:] != 0.0)


def test_reference_detects_a_changed_gain(tmp_path: Path) -> None:
    """Negative control: the comparison above can fail - a reference with another gain differs."""
    cfg = _config(tmp_path, velocity=True, noise_m=0.0, K1=0.0, K2=2.0)
    contract = load_contract()
    segs = plan_segments(cfg)
    ref = run_reference(cfg.plant, [(s.periods, s.controller) for s in segs], contract)
    other = run_reference(cfg.plant, [(segs[0].periods, segs[0].controller),
                                      (segs[1].periods, segs[1].controller.replace(K2=2.001))], contract)
    assert ref.sensor_data[: segs[0].periods] == other.sensor_data[: segs[0].periods]
    assert ref.command_data != other.command_data
    assert ref.sensor_data != other.sensor_data


def _udp_multicast_spec() -> str:
    """A python-can udp_multicast bus (shared between processes without kernel CAN), on loopback only.

    Called inside the private network namespace (``tests/netns.py``): there it must work, so any
    failure is raised, not skipped.
    """
    import random

    import can

    netns.require_inside("udp_multicast")
    group = f"239.74.{random.randint(0, 255)}.{random.randint(1, 254)}"
    spec = f"udp_multicast:{group},port={random.randint(40000, 60000)}"
    from bridge.bus import open_bus

    a = open_bus(spec)
    b = open_bus(spec)
    try:
        a.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"probe"))
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            m = b.recv(0.2)
            if m is not None and m.arbitration_id == 0x7FF:
                return spec
        raise AssertionError(f"{spec}: the probe frame did not come back over loopback within 2 s")
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.slow
def test_lockstep_with_separate_processes_reproduces_reference(tmp_path: Path) -> None:
    """The process topology (spawned plant and controller processes, as on vcan0) over a bus that
    crosses processes without kernel CAN (python-can udp_multicast), inside a private network
    namespace where only loopback exists (``tests/netns.py``: the test re-runs itself there)."""
    if not netns.inside():
        netns.run_test_inside(f"tests/{Path(__file__).name}::"
                              "test_lockstep_with_separate_processes_reproduces_reference")
        return
    spec = _udp_multicast_spec()
    cfg = _config(tmp_path, velocity=False, noise_m=0.0, K1=0.5, K2=2.0, bus=spec)
    assert cfg.use_processes
    check_equivalence(cfg)
