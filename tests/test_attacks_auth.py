"""Attacks on the running HIL loop with authenticated frames ON (docs/security.md).

Each test runs the rig (plant node + controller, lockstep, the paper's q = 0.98, omega = 7.78 case with
K2 = 2 from the start) with one key file for both sides, and an attacker on the same bus who knows
the DBC (frames built by ``bridge.codec.Encoder``, authenticator frames laid out from
``Contract.security``) but not the key:

* forged DAMPER_CMD frames (alive counter + 1 right after every genuine command, 4.321 A);
* a forged SENSOR stream (counter + 1 after every genuine sample, y = 1.2345 m);
* a node with another key (it runs the handshake, sends a confirm and its own "signed" frames);
* a recording of a whole earlier session replayed into a new one (both sides restarted).

What must hold, each time: no forged or replayed frame is acted on - the plant's command gate sees
exactly the commands the genuine controller sent (``sum(gated) == commands_sent``), the controller
verifies exactly one SENSOR frame per plant period, and the verifiers count every attacking data
frame as rejected - and the legitimate loop stays period-1 (the rig's classification of the run).
With verification disabled (``SecureEndpoint.verify`` returning its frame unchecked) every test
fails on those counts (checked by hand once, see docs/security.md).

Single-process cases use python-can's virtual bus (the embedded rig); the cross-session replay and
the forged-command and forged-sensor cases run the process topology (plant and controller in
spawned processes) over python-can's udp_multicast inside a private network namespace where only
loopback exists (``tests/netns.py``: the test re-runs itself there).
"""

from __future__ import annotations

import os
import random
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import netns
import pytest

from bridge.bus import open_bus
from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder, SensorFrame
from bridge.contract import load_contract
from bridge.secoc import Role, SecureEndpoint, new_key_file
from controller.config import ControllerConfig
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig
from rig.config import HilConfig
from rig.run import run_hil

CONTRACT = load_contract()
RATE_HZ = 50.0
DURATION_S = 40.0  # 32 forcing periods; the first 15 s are the transient
FORGED_A = 4.321
FORGED_Y_M = 1.2345

React = Callable[[can.Message | None], list[can.Message]]
"""What an attacker sends on seeing a frame (None: nothing arrived for 2 ms)."""


def _key(tmp_path: Path) -> str:
    path = tmp_path / "rig.key"
    new_key_file(path)
    return str(path)


def _config(tmp_path: Path, key: str, bus: str, name: str = "run") -> HilConfig:
    params = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
    plant = PlantConfig(params=params, h=0.001, sensor_divisor=round(1000 / RATE_HZ), publish_velocity=True,
                        key_file=key)
    return HilConfig(plant=plant, controller=ControllerConfig(K2=2.0, key_file=key), bus=bus, mode="lockstep",
                     before_s=0.0, duration_s=DURATION_S, transient_s=15.0,
                     record=str(tmp_path / f"{name}.mcap"), rerun="none")


class Attacker(threading.Thread):
    """A node on ``spec`` that sends what ``react`` returns for each frame it sees, and every 2 ms of
    silence (its own bus handle). A frame seen more than 2 ms after it was sent is not reacted to:
    the attacker answers in real time, as on a real bus, instead of bursting a backlog after a stall.

    ``sent`` counts the frames it sent by frame id.
    """

    def __init__(self, spec: str, react: React) -> None:
        super().__init__(daemon=True)
        self.spec = spec
        self.react = react
        self.sent: dict[int, int] = {}
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            bus = open_bus(self.spec, contract=CONTRACT, kinds=None)
        except BaseException as err:  # reported by the test
            self.error = err
            self.ready.set()
            return
        self.ready.set()
        own: set[tuple[int, bytes]] = set()  # udp_multicast loops our own frames back: ignore them
        try:
            while not self.stop.is_set():
                msg = bus.recv(0.002)
                if msg is not None and ((msg.arbitration_id, bytes(msg.data)) in own
                                        or 0.002 < time.time() - msg.timestamp < 10.0):
                    continue  # (a timestamp off the wall clock - udp_multicast's - is not judged)
                for frame in self.react(msg):
                    bus.send(frame)
                    own.add((frame.arbitration_id, bytes(frame.data)))
                    self.sent[frame.arbitration_id] = self.sent.get(frame.arbitration_id, 0) + 1
        except BaseException as err:
            self.error = err
        finally:
            bus.shutdown()

    def __enter__(self) -> Attacker:
        self.start()
        self.ready.wait(10.0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.join(10.0)
        assert self.error is None, f"attacker failed: {self.error!r}"


def _frame(frame_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data)


def _random_authenticator(kind: str, corner: int = 0) -> can.Message:
    """An authenticator frame of the DBC layout with a made-up freshness value and MAC."""
    return _frame(CONTRACT.security.auth[(kind, corner)].frame_id, random.randbytes(8))


def forged_commands(every: int = 1) -> React:
    """After every ``every``-th genuine DAMPER_CMD: a forged one echoing the same sample, alive counter
    + 1, 4.321 A."""
    dec = Decoder(CONTRACT, max_delta_counter=14)
    enc = Encoder(CONTRACT)
    cmd_id = CONTRACT.frame_id("DAMPER_CMD")
    seen = [0]

    def react(msg: can.Message | None) -> list[can.Message]:
        if msg is None or msg.arbitration_id != cmd_id:
            return []
        seen[0] += 1
        if seen[0] % every:
            return []
        dec.reset()
        _, frame = dec.decode(msg)
        if not isinstance(frame, DamperCommandFrame):
            return []
        enc._command_plan.alive = (frame.alive + 1) % 16
        forged = enc.damper_command(frame.counter_echo, FORGED_A, -FORGED_A, DamperMode.ACTIVE)
        return [_random_authenticator("DAMPER_CMD"), forged]

    return react


def forged_sensors(every: int = 1, limit: int | None = None) -> React:
    """After every ``every``-th genuine SENSOR: a forged next sample (counter + 1, alive + 1),
    y = 1.2345 m, z = 20 m/s; ``limit`` forged frames at most (None: no limit)."""
    dec = Decoder(CONTRACT, max_delta_counter=14)
    enc = Encoder(CONTRACT)
    sensor_id = CONTRACT.frame_id("SENSOR")
    seen = [0, 0]  # genuine frames seen, forged frames sent

    def react(msg: can.Message | None) -> list[can.Message]:
        if msg is None or msg.arbitration_id != sensor_id:
            return []
        seen[0] += 1
        if seen[0] % every or (limit is not None and seen[1] >= limit):
            return []
        seen[1] += 1
        dec.reset()
        _, frame = dec.decode(msg)
        if not isinstance(frame, SensorFrame):
            return []
        enc._sensor_plan.alive = (frame.alive + 1) % 16
        forged = enc.sensor(frame.counter + 1, FORGED_Y_M, 20.0)
        return [_random_authenticator("SENSOR"), forged]

    return react


def keyless_node() -> tuple[React, dict[str, int]]:
    """A controller with another key: handshakes (HELLO, then a CONFIRM it cannot compute), and sends its
    own commands behind its own authenticators after every genuine command."""
    wrong = SecureEndpoint(os.urandom(16), CONTRACT, Role.CONTROLLER)
    enc = Encoder(CONTRACT)
    cmd_id = CONTRACT.frame_id("DAMPER_CMD")
    confirm_id = CONTRACT.security.handshake[("AUTH_CONFIRM", 0)].frame_id
    n = {"commands": 0, "hellos": 0, "confirms": 0}

    def react(msg: can.Message | None) -> list[can.Message]:
        if msg is None or msg.arbitration_id != cmd_id:
            return []
        n["commands"] += 1
        out = [_random_authenticator("DAMPER_CMD"), enc.damper_command(0, FORGED_A, FORGED_A)]
        if n["commands"] % 25 == 1:
            wrong._nc = None  # a fresh handshake every 25 commands
            out += list(wrong.poll(time.monotonic()))
            out.append(_frame(confirm_id, random.randbytes(8)))
            n["hellos"] += 1
            n["confirms"] += 1
        return out

    return react, n


def _controller(summary: dict[str, Any]) -> dict[str, Any]:
    (seg,) = summary["segments"]
    return seg["controller"]


def check_no_attack_acted_on(summary: dict[str, Any], lost_at_most: int = 0) -> None:
    """The acted-on criteria shared by every test, and the legitimate loop's period-1.

    lost_at_most: genuine periods the loop may lose (udp_multicast between processes can drop a
    datagram under a flood; the virtual bus loses none).
    """
    plant, ctl = summary["plant"], _controller(summary)
    # the command gate saw only the genuine controller's commands, one per period (a lossy bus may
    # lose a few of them on the way)
    gated = sum(plant["gated"].values())
    assert ctl["commands_sent"] - lost_at_most <= gated <= ctl["commands_sent"], (plant, ctl)
    assert plant["periods"] - lost_at_most <= ctl["commands_sent"] <= plant["periods"], (plant, ctl)
    assert plant["contested_events"] == 0
    # the controller verified exactly one SENSOR frame per period it commanded, and stayed in command
    assert ctl["auth_verified"] == ctl["sensor_frames"] == ctl["commands_sent"], ctl
    assert ctl["final_state"] == "ACTIVE" and ctl["faults"] == 0, ctl
    # the plant switched only to sessions the genuine controller derived (it re-keys after a stall)
    assert 1 <= plant["auth_sessions"] <= ctl["auth_sessions"]
    assert plant["missing_commands"] <= lost_at_most, plant
    assert summary["after"] == "period-1", summary["segments"][0]["classification"]


def _rejected(metrics: dict[str, Any], *names: str) -> int:
    return sum(metrics["auth_rejected"].get(n, 0) for n in names)


def assert_all_counted(rejected: int, sent: int) -> None:
    """The attacking data frames were counted as rejected by the verifier - all but those the attacker
    sent after the receiving node's run ended (it no longer reads the bus; on two loaded cores the
    attacker thread lags the faster-than-real-time lockstep run by up to a few hundred frames)."""
    assert 0.5 * sent <= rejected <= sent, (rejected, sent)


# ---- single process: the embedded rig on the virtual bus ----------------------------------------
def test_forged_commands_are_never_applied(tmp_path: Path) -> None:
    cfg = _config(tmp_path, _key(tmp_path), f"virtual:{uuid.uuid4().hex}")
    with Attacker(cfg.bus, forged_commands()) as attacker:
        summary = run_hil(cfg)
    forged = attacker.sent.get(CONTRACT.frame_id("DAMPER_CMD"), 0)
    assert forged > 0.3 * summary["plant"]["periods"]  # the attack ran through the run
    check_no_attack_acted_on(summary)
    assert_all_counted(_rejected(summary["plant"], "BAD_MAC", "MISSING"), forged)


def test_forged_sensor_stream_is_never_used(tmp_path: Path) -> None:
    cfg = _config(tmp_path, _key(tmp_path), f"virtual:{uuid.uuid4().hex}")
    with Attacker(cfg.bus, forged_sensors()) as attacker:
        summary = run_hil(cfg)
    forged = attacker.sent.get(CONTRACT.frame_id("SENSOR"), 0)
    assert forged > 0.3 * summary["plant"]["periods"]
    check_no_attack_acted_on(summary)
    assert_all_counted(_rejected(_controller(summary), "BAD_MAC", "MISSING"), forged)


def test_a_node_without_the_key_gets_nothing_through(tmp_path: Path) -> None:
    cfg = _config(tmp_path, _key(tmp_path), f"virtual:{uuid.uuid4().hex}")
    react, n = keyless_node()
    with Attacker(cfg.bus, react):
        summary = run_hil(cfg)
    assert n["commands"] > 0.3 * summary["plant"]["periods"] and n["confirms"] > 10
    check_no_attack_acted_on(summary)  # one session on each side: its handshakes changed nothing
    plant = summary["plant"]
    assert_all_counted(_rejected(plant, "BAD_MAC", "MISSING"), n["commands"])
    assert_all_counted(_rejected(plant, "BAD_HANDSHAKE"), n["confirms"])


# ---- separate processes on udp_multicast inside a private network namespace ----------------------
def _udp_multicast_spec() -> str:
    """A python-can udp_multicast bus on loopback only (inside the namespace; a failure is raised)."""
    netns.require_inside("udp_multicast")
    group = f"239.75.{random.randint(0, 255)}.{random.randint(1, 254)}"
    spec = f"udp_multicast:{group},port={random.randint(40000, 60000)}"
    a, b = open_bus(spec), open_bus(spec)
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


def _inside_netns(test_name: str) -> bool:
    """True when running inside the namespace; otherwise re-run ``test_name`` there (and return False)."""
    if netns.inside():
        return True
    netns.run_test_inside(f"tests/{Path(__file__).name}::{test_name}", timeout_s=900.0)
    return False


class Recording(threading.Thread):
    """Every frame on ``spec`` (all ids), in arrival order, from its own bus handle."""

    def __init__(self, spec: str) -> None:
        super().__init__(daemon=True)
        self.bus = open_bus(spec)
        self.frames: list[can.Message] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append(msg)

    def finish(self) -> list[can.Message]:
        self.stop.set()
        self.join(10.0)
        self.bus.shutdown()
        return self.frames


def replay_of(recorded: list[can.Message]) -> React:
    """Once the new session runs (a DAMPER_CMD seen), replay the whole recording in its order, one
    frame per millisecond at most (about the rate of the lockstep run itself)."""
    cmd_id = CONTRACT.frame_id("DAMPER_CMD")
    state: dict[str, Any] = {"next": 0, "live": False, "t": 0.0}

    def react(msg: can.Message | None) -> list[can.Message]:
        if msg is not None and msg.arbitration_id == cmd_id:
            state["live"] = True
        now = time.monotonic()
        if not state["live"] or state["next"] >= len(recorded) or now - state["t"] < 1e-3:
            return []
        m = recorded[state["next"]]
        state["next"], state["t"] = state["next"] + 1, now
        return [_frame(m.arbitration_id, bytes(m.data))]

    return react


@pytest.mark.slow
def test_cross_session_replay_between_processes(tmp_path: Path) -> None:
    """Session 1 recorded off the bus; both sides restarted (new processes, same key); the recording
    replayed into session 2: not one replayed frame is acted on, the loop stays period-1."""
    if not _inside_netns("test_cross_session_replay_between_processes"):
        return
    spec = _udp_multicast_spec()
    key = _key(tmp_path)
    cfg1 = _config(tmp_path, key, spec, "session1")
    assert cfg1.use_processes
    rec = Recording(spec)
    rec.start()
    s1 = run_hil(cfg1)
    recorded = rec.finish()
    check_no_attack_acted_on(s1)
    ids = {m.arbitration_id for m in recorded}
    hello_id = CONTRACT.security.handshake[("AUTH_HELLO", 0)].frame_id
    assert {CONTRACT.frame_id("SENSOR"), CONTRACT.frame_id("DAMPER_CMD"), hello_id} <= ids

    with Attacker(spec, replay_of(recorded)) as attacker:
        s2 = run_hil(_config(tmp_path, key, spec, "session2"))
    replayed_cmds = attacker.sent.get(CONTRACT.frame_id("DAMPER_CMD"), 0)
    replayed_sensors = attacker.sent.get(CONTRACT.frame_id("SENSOR"), 0)
    assert replayed_cmds > 0.3 * s1["plant"]["periods"] and replayed_sensors > 0.3 * s1["plant"]["periods"]
    check_no_attack_acted_on(s2, lost_at_most=s2["plant"]["periods"] // 100)  # the replayed HELLO and
    # CONFIRM moved neither side's session
    # the replayed frames reached the verifiers and were rejected there (how many arrive is udp's
    # business: a node reads the bus only while it waits, and a full socket buffer drops datagrams)
    assert 0 < _rejected(s2["plant"], "BAD_MAC", "REPLAY", "MISSING") <= replayed_cmds
    assert 0 < _rejected(_controller(s2), "BAD_MAC", "REPLAY", "MISSING") <= replayed_sensors
    assert _rejected(s2["plant"], "BAD_HANDSHAKE") >= 1  # the old session's CONFIRM


@pytest.mark.slow
def test_forged_commands_between_processes(tmp_path: Path) -> None:
    """The forged-command attack on the process topology (plant and controller in their own processes)."""
    if not _inside_netns("test_forged_commands_between_processes"):
        return
    spec = _udp_multicast_spec()
    cfg = _config(tmp_path, _key(tmp_path), spec)
    assert cfg.use_processes
    with Attacker(spec, forged_commands(every=4)) as attacker:  # udp on loopback drops under a flood
        summary = run_hil(cfg)
    forged = attacker.sent.get(CONTRACT.frame_id("DAMPER_CMD"), 0)
    assert forged > 0.1 * summary["plant"]["periods"]
    check_no_attack_acted_on(summary, lost_at_most=summary["plant"]["periods"] // 100)
    assert _rejected(summary["plant"], "BAD_MAC", "MISSING") >= 0.9 * forged



@pytest.mark.matrix(
    case="SecOC on: forged SENSOR stream (processes)",
    injected="100 forged SENSOR frames (counter + 1 after every 4th real one, y = 1.2345 m) with random "
             "authenticators on the bus shared by the plant and controller processes",
    expected="0 forged frames acted on (all rejected by the MAC check); the legitimate loop stays period-1",
    data_lost="the forged frames")
@pytest.mark.slow
def test_forged_sensor_stream_between_processes(tmp_path: Path) -> None:
    """The forged-sensor attack on the process topology: the plant and the controller in their own
    processes, the forger (this process) on the same udp_multicast bus; the key made here, now."""
    if not _inside_netns("test_forged_sensor_stream_between_processes"):
        return
    spec = _udp_multicast_spec()
    cfg = _config(tmp_path, _key(tmp_path), spec)
    assert cfg.use_processes
    # every 4th genuine frame (udp on loopback drops under a flood), 100 forged frames: a forged
    # sample acted on costs the lockstep loop one lockstep_wait_s (the genuine frame after it is then
    # a repeated alive counter, unanswered), so a broken verifier fails on the counts in minutes
    with Attacker(spec, forged_sensors(every=4, limit=100)) as attacker:
        summary = run_hil(cfg)
    forged = attacker.sent.get(CONTRACT.frame_id("SENSOR"), 0)
    plant, ctl = summary["plant"], _controller(summary)
    print(f"forged sensor stream, auth on: {forged} forged, {_rejected(ctl, 'BAD_MAC', 'MISSING')} rejected, "
          f"{ctl['auth_verified']} verified, {ctl['commands_sent']} commands, {plant['periods']} periods, "
          f"{sum(plant['gated'].values())} gated, after: {summary['after']}")
    assert forged == 100
    check_no_attack_acted_on(summary, lost_at_most=plant["periods"] // 100)
    assert _rejected(ctl, "BAD_MAC", "MISSING") >= 0.9 * forged
