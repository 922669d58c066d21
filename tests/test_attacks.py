"""Attacks on the bus with authentication off: receiver-side gating, plausibility, re-sync, rate limits.

Each attack of issue #11 is built the way an attacker on the bus would (frames from
``bridge.codec.Encoder`` and the shipped DBC) and run against the real code path: the plant's
``PlantCore`` (decoder, command gate, actuator) and the controller's ``Controller`` (decoder, core),
in the lockstep loop of ``rig.reference`` with the frames delivered in bus order (:class:`Loop`,
simulated time, in-process), or - where the attack needs separate nodes - separate processes on a
``udp_multicast`` bus inside a private network namespace (``tests/netns.py``: only loopback exists).

What is asserted, per attack: how many forged frames were acted on (0 where the attack is detectable),
that the legitimate loop recovers (period-1 again, ``plant_sim.analysis.classify``), and for forged
commands that the damper current never leaves the DBC range or the gate's di/dt limit and the plant
does not diverge. Every number is measured here, never hard-coded as an expected output.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import random
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import can
import netns
import numpy as np
import pytest

from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder
from bridge.contract import load_contract
from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.core import Controller, ControlOutput
from controller.safety import State
from plant_sim.actuator import Actuator
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig
from plant_sim.plant_core import PlantCore

CONTRACT = load_contract()
ROOT = Path(__file__).resolve().parent.parent
PARAMS = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
PLANT = PlantConfig(params=PARAMS, h=0.001, sensor_divisor=10, publish_velocity=True)
CTL = ControllerConfig(K1=0.0, K2=2.0, q=0.98)
T_NS = 10_000_000  # the 100 Hz sensor period, ns
CMD_ID = CONTRACT.frame_id("DAMPER_CMD", corner=0)
SENSOR_ID = CONTRACT.frame_id("SENSOR", corner=0)
I_MAX = max(abs(v) for v in (*CONTRACT.current_range(1), *CONTRACT.current_range(2)))

_PROBE: list[tuple[float, float, bool]] = []  # (I1, I2, fail_safe) after every internal plant step


class _Probe(Actuator):
    """The plant's actuator, logging its coil currents after every internal step (same layout)."""

    __slots__ = ()

    def advance(self, t_s: float) -> tuple[float, float]:
        u = super().advance(t_s)
        _PROBE.append((self.current1_a, self.current2_a, self.fail_safe))
        return u


class Loop:
    """The lockstep loop of ``rig.reference`` (one controller, the plant core), frame by frame.

    ``sensor()`` is the plant's SENSOR frame of this period; ``control(msg)`` is the controller's
    answer (decoded by its Decoder, as on a bus) or None; ``actuate(msg)`` hands a DAMPER_CMD frame to
    the plant (its decoder and gate); ``advance()`` steps the plant one period and logs it.
    """

    def __init__(self, ctl: ControllerConfig = CTL, plant: PlantConfig = PLANT) -> None:
        self.core = PlantCore(plant, CONTRACT)
        self.core.actuator.__class__ = _Probe
        _PROBE.clear()
        self.ctl = Controller(ctl, CONTRACT)
        self.dec = Decoder(CONTRACT)
        self.enc = Encoder(CONTRACT, corner=0)
        self.outs: list[ControlOutput] = []
        self.y: list[float] = []
        self.z: list[float] = []

    @property
    def t_ns(self) -> int:
        return self.core.k * T_NS

    def sensor(self) -> can.Message:
        return self.core.sensor_message()

    def control(self, msg: can.Message, t_ns: int | None = None) -> can.Message | None:
        reject, frame = self.dec.decode(msg)
        out = self.ctl.on_sensor(reject, frame, self.t_ns if t_ns is None else t_ns)
        if out is None:
            return None
        self.outs.append(out.copy())
        return self.ctl.encode(out, self.enc)

    def actuate(self, msg: can.Message | None) -> DamperCommandFrame | None:
        return None if msg is None else self.core.apply(msg)

    def advance(self) -> None:
        self.core.advance()
        self.y.append(self.core.y)
        self.z.append(self.core.z)

    def run(self, periods: int) -> None:
        """Unattacked periods."""
        for _ in range(periods):
            self.actuate(self.control(self.sensor()))
            self.advance()

    def period1(self, last: int) -> str:
        """The class of the last ``last`` periods of the plant's (y, z) (``classify_series``)."""
        from plant_sim.analysis.classify import classify_series

        y = np.asarray(self.y[-last:])
        z = np.asarray(self.z[-last:])
        t = np.arange(len(self.y) - last + 1, len(self.y) + 1) * (T_NS / 1e9)
        return classify_series(t, y, z, PARAMS.omega, t[0] + 5.0).cls


def encoder_at(kind: str, alive: int) -> Encoder:
    """A fresh Encoder (the public DBC) whose next ``kind`` frame carries E2E alive counter ``alive``."""
    enc = Encoder(CONTRACT, corner=0)
    for _ in range(alive % 16):
        if kind == "SENSOR":
            enc.sensor(0, 0.0, None)
        else:
            enc.damper_command(0, 0.0, 0.0, DamperMode.PASSIVE)
    return enc


def forge_command(real: can.Message, current_a: float) -> can.Message:
    """The attacker's frame right after a real command: same id and echo, alive counter + 1, and the
    currents it wants, built from the public DBC (E2E CRC and all)."""
    _, frame = Decoder(CONTRACT).decode(real)
    assert isinstance(frame, DamperCommandFrame)
    enc = encoder_at("DAMPER_CMD", frame.alive + 1)
    return enc.damper_command(frame.counter_echo, current_a, -current_a, DamperMode.ACTIVE)


def _di_dt_and_range() -> tuple[float, float]:
    """The largest |dI/dt| (A/s) between internal steps where the actuator followed a command, and the
    largest |I| (A), from the probe."""
    h = PLANT.h
    worst_rate = 0.0
    worst_i = 0.0
    for (a1, a2, _fs_a), (b1, b2, fs_b) in itertools.pairwise(_PROBE):
        worst_i = max(worst_i, abs(b1), abs(b2))
        if not fs_b:  # following a command (falling to the fail-safe current is the coil's own lag)
            worst_rate = max(worst_rate, abs(b1 - a1) / h, abs(b2 - a2) / h)
    return worst_rate, worst_i


# ----------------------------------------------------------------------------- forged DAMPER_CMD
@pytest.mark.parametrize("order", ["same_period", "next_period"])
def test_forged_commands_do_not_take_over_the_plant(order: str) -> None:
    """Alive counter + 1 right after each real command (so every real command is a repeat) with
    I1 = +5 A, I2 = -5 A: delivered in the same period (realtime) or ahead of the next real one (how
    lockstep queues it)."""
    passive = Loop()  # the twin: the same 5 s, then the controller silent - the passive damper
    passive.run(500)
    for _ in range(300):
        passive.advance()
    y_passive = max(abs(v) for v in passive.y[-300:])
    loop = Loop()
    loop.run(500)  # 5 s of the controlled loop
    applied_forged = 0
    queued: can.Message | None = None
    for _ in range(300):  # the attack: 3 s
        cmd = loop.control(loop.sensor())
        if queued is not None:  # lockstep: the forged frame of the last period comes first
            applied_forged += loop.actuate(queued) is not None
            queued = None
        loop.actuate(cmd)
        assert cmd is not None
        forged = forge_command(cmd, 5.0)  # I1 = +5 A, I2 = -5 A: the plant diverged in 0.3 s
        if order == "same_period":
            applied_forged += loop.actuate(forged) is not None
        else:
            queued = forged
        loop.advance()
    attacked_y = max(abs(v) for v in loop.y[-300:])
    rate, i_max = _di_dt_and_range()
    assert applied_forged == 0, f"{applied_forged} forged commands applied"
    assert i_max <= I_MAX + 1e-9
    assert rate <= PLANT.gate.max_rate_a_per_s * (1 + 1e-9), f"|dI/dt| reached {rate:.0f} A/s"
    # no worse than the passive damper (the fail-safe) over the same 3 s; the attack used to diverge
    assert math.isfinite(attacked_y) and attacked_y <= 1.05 * y_passive + 0.01, (attacked_y, y_passive)
    gate = loop.core.gate
    assert gate.contested and loop.core.faults & Fault.CONTESTED and loop.core.actuator.fail_safe
    # the attacker stops: the gate clears after recover_periods clean periods, the loop is period-1 again
    loop.run(2000)
    assert not gate.contested and not loop.core.actuator.fail_safe
    assert loop.period1(1500) == "period-1"


def test_a_second_controller_on_the_bus_is_detected_and_fails_safe() -> None:
    """Two controllers answer every SENSOR frame (each its own alive sequence); whichever came first
    used to be applied. The gate detects two interleaved sequences and holds the fail-safe current."""
    loop = Loop()
    loop.run(300)
    other = Controller(CTL.replace(K2=-6.0), CONTRACT)  # a destabilising second controller
    other_dec, other_enc = Decoder(CONTRACT), Encoder(CONTRACT, corner=0)
    applied_other = periods_to_detect = 0
    for i in range(200):
        smsg = loop.sensor()
        mine = loop.control(smsg)
        out = other.on_sensor(*other_dec.decode(smsg), loop.t_ns)
        theirs = None if out is None else other.encode(out, other_enc)
        first, second = (theirs, mine) if i % 2 else (mine, theirs)  # who wins the race varies
        a = loop.actuate(first)
        b = loop.actuate(second)
        applied_other += (a is not None and first is theirs) + (b is not None and second is theirs)
        if not getattr(getattr(loop.core, "gate", None), "contested", False):
            periods_to_detect = i + 1
        loop.advance()
    assert applied_other <= 1, f"{applied_other} of 200 commands of the second controller applied"
    assert loop.core.gate.contested and loop.core.actuator.fail_safe
    assert loop.core.faults & Fault.CONTESTED
    assert periods_to_detect <= PLANT.gate.contest_after
    loop.run(1500)
    assert not loop.core.gate.contested and loop.period1(1200) == "period-1"


# ----------------------------------------------------------------------------- forged SENSOR
def test_forged_sensor_stream_after_the_sensor_goes_quiet() -> None:
    """The real sensor stops; a forger sends 400 frames from its own Encoder (its own counter) with
    values that commanded 3.5 A+ before; when the real sensor returns, both interleave."""
    loop = Loop()
    loop.run(300)
    legit_max = max(max(abs(o.current1_a), abs(o.current2_a)) for o in loop.outs)
    forger = Encoder(CONTRACT, corner=0)
    t0 = loop.t_ns
    acted = []
    for k in range(400):
        y = 0.3 * math.sin(0.05 * k)
        msg = forger.sensor(k, y, 9.0 * math.cos(0.05 * k))
        before = len(loop.outs)
        loop.control(msg, t0 + k * T_NS)
        acted += [o for o in loop.outs[before:] if o.cause == "sensor" and o.mode is DamperMode.ACTIVE]
    assert not acted, f"{len(acted)} commands computed from forged frames, up to " \
                      f"{max(abs(o.current2_a) for o in acted):.2f} A"
    assert loop.ctl.state is State.FAIL_SAFE
    worst = max(max(abs(o.current1_a), abs(o.current2_a)) for o in loop.outs)
    assert worst <= legit_max + 1e-9
    # the real sensor is back while the forger goes on (now with plausible values): two sequences
    for i in range(60):
        loop.actuate(loop.control(loop.sensor()))
        loop.control(forger.sensor(400 + i, 0.01, 0.05), loop.t_ns + T_NS // 3)
        loop.advance()
    assert loop.ctl.faults & Fault.CONTESTED and loop.ctl.state is State.FAIL_SAFE
    assert loop.ctl.contested_events >= 1


def test_one_forged_counter_jump_does_not_lock_the_controller_out() -> None:
    """One valid frame with the sample counter + 30000 (and a displacement the scaled step limit let
    through) right after a real one, taking its alive counter: not acted on, not adopted; the real
    stream is held for ``resync_frames`` periods (its next frame lost its alive counter), then goes on."""
    ref = Loop()
    ref.run(600)
    loop = Loop()
    loop.run(300)
    smsg = loop.sensor()
    real = loop.control(smsg)
    _, frame = Decoder(CONTRACT).decode(smsg)
    forger = encoder_at("SENSOR", frame.alive + 1)
    forged_counter = (frame.counter + 30000) % 65536
    n_before = len(loop.outs)
    loop.control(forger.sensor(forged_counter, 0.9, None), loop.t_ns + 1000)
    forged_outs = loop.outs[n_before:]
    loop.actuate(real)
    for out in forged_outs:
        loop.actuate(loop.ctl.encode(out, loop.enc))
    loop.advance()
    n_after = len(loop.outs)
    loop.run(299)
    after = loop.outs[n_after:]
    assert all(o.counter_echo != forged_counter for o in loop.outs)
    assert all(o.cause != "sensor" or o.z_source == "hold" for o in forged_outs)
    assert loop.ctl.safety.reason_counts[7] == 0, "real frames refused as stale after the forgery"
    # the real frame after the forgery lost its alive counter to it (a repeat: rejected, not answered);
    # every later one is answered with its own sample, acted on after resync_frames (lockstep goes on)
    assert [o.counter_echo for o in after] == list(range(302, 600))
    held = [o.z_source == "hold" for o in after[:CTL.resync_frames]]
    assert held == [True] * (CTL.resync_frames - 1) + [False]
    assert max(abs(o.current2_a) for o in loop.outs) <= max(abs(o.current2_a) for o in ref.outs) + 1e-9
    assert max(abs(a - b) for a, b in zip(loop.y, ref.y, strict=True)) < 1e-3
    assert loop.ctl.state is State.ACTIVE


def test_a_velocity_jump_is_refused() -> None:
    """z from 0.05 to 32 m/s in one sample: refused (range and step), no 5 A command."""
    ctl = Controller(CTL, CONTRACT)
    enc, dec = Encoder(CONTRACT, corner=0), Decoder(CONTRACT)
    outs = []
    for k, z in enumerate([0.05] * 20 + [32.0] + [0.05] * 3):
        out = ctl.on_sensor(*dec.decode(enc.sensor(k, 0.001, z)), k * T_NS)
        assert out is not None
        outs.append(out.copy())
    spike = outs[20]
    assert spike.cause == "implausible" and abs(spike.current2_a) == abs(outs[19].current2_a)
    assert max(abs(o.current2_a) for o in outs) < 0.1
    assert ctl.faults & Fault.RANGE_ERROR
    # a consistent motion accelerating at 20 m/s^2 (y = 10 t^2, z = 20 t: inside the limits) is accepted
    ctl2 = Controller(CTL, CONTRACT)
    dec2 = Decoder(CONTRACT)
    enc2 = Encoder(CONTRACT, corner=0)
    ok = [ctl2.on_sensor(*dec2.decode(enc2.sensor(k, 10.0 * (k / 100) ** 2, 20.0 * k / 100)), k * T_NS)
          for k in range(20)]
    assert all(o is not None and o.cause == "sensor" for o in ok)
    # and the same velocity with a displacement that does not move is refused (y and z disagree)
    ctl3 = Controller(CTL, CONTRACT)
    dec3 = Decoder(CONTRACT)
    enc3 = Encoder(CONTRACT, corner=0)
    bad = [ctl3.on_sensor(*dec3.decode(enc3.sensor(k, 0.0, 20.0 * k / 100)), k * T_NS) for k in range(20)]
    assert bad[-1] is not None and bad[-1].cause == "implausible"
    assert ctl3.safety.reason_counts[15] > 0  # VELOCITY_MISMATCH


# ----------------------------------------------------------------------------- garbage flood
def test_a_garbage_flood_triggers_no_extra_commands() -> None:
    """100 random frames on the SENSOR id per period between the real frames (40,000 in 400 periods):
    exactly one command per period; with the real sensor silent, holds at the period rate."""
    rng = random.Random(3)
    loop = Loop()
    loop.run(100)
    n0 = len(loop.outs)
    garbage = 0
    for _ in range(400):
        t_k = loop.t_ns
        loop.actuate(loop.control(loop.sensor()))
        for j in range(100):
            msg = can.Message(arbitration_id=SENSOR_ID, is_extended_id=False, data=rng.randbytes(8))
            loop.actuate(loop.control(msg, t_k + (j + 1) * T_NS // 101))
            garbage += 1
        loop.advance()
    commands = len(loop.outs) - n0
    times = np.asarray([o.t_ns for o in loop.outs[n0:]])
    in_any_period = max(int(np.searchsorted(times, t + T_NS, "left")) - i for i, t in enumerate(times))
    # random bytes pass the CRC 1 time in 256 (about 156 frames here): those disturb the alive counter,
    # and a real frame after one is rejected too; then the hold of that missing sample is the period's
    # command (never more than one per sample: at most 2 in any window of one period, hold + next)
    assert garbage == 40_000 and commands <= 400, f"{garbage} garbage frames in, {commands} commands out"
    assert in_any_period <= 2 and commands >= 250
    assert loop.ctl.suppressed >= 39_000
    loop.run(1500)  # the flood ends: the legitimate loop is period-1 again
    assert loop.ctl.state is State.ACTIVE and loop.period1(1200) == "period-1"
    # the real sensor silent: only garbage arrives; the holds go out once per period
    t0 = loop.t_ns
    n1 = len(loop.outs)
    for j in range(20_000):
        msg = can.Message(arbitration_id=SENSOR_ID, is_extended_id=False, data=rng.randbytes(8))
        loop.control(msg, t0 + j * (T_NS // 100))
    holds = loop.outs[n1:]
    slots = [o.t_ns // T_NS for o in holds]
    assert len(slots) == len(set(slots)), "two commands in one period"
    assert len(holds) >= 190 and all(o.mode is DamperMode.PASSIVE for o in holds[5:])


def test_live_loop_under_a_garbage_flood_sends_one_command_per_sensor_frame() -> None:
    """The live loop (``controller.loop``) on python-can's virtual bus: real frames at 100 Hz and a flood
    of CRC-valid-looking garbage between them; commands out = sensor frames answered, not frames in."""
    import threading
    import uuid

    from bridge.bus import open_bus
    from controller.loop import ControlLoop

    spec = f"virtual:flood-{uuid.uuid4().hex[:8]}"
    cfg = CTL.replace(timeout_periods=3.0)
    ctl_bus = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
    tx = open_bus(spec, contract=CONTRACT)
    loop = ControlLoop(cfg, CONTRACT, ctl_bus)
    loop.warm_up()
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    th.start()
    enc = Encoder(CONTRACT, corner=0)
    rng = random.Random(5)
    n_sensor = 100
    flood = 0
    try:
        t_next = time.perf_counter()
        for k in range(n_sensor):
            tx.send(enc.sensor(k, 0.01 * math.sin(0.1 * k), 0.05))
            t_next += 0.01
            while time.perf_counter() < t_next - 0.0005:
                tx.send(can.Message(arbitration_id=SENSOR_ID, is_extended_id=False, data=rng.randbytes(8)))
                flood += 1
                time.sleep(0.0002)
    finally:
        time.sleep(0.005)  # the last frame answered, before its timeout is due
        stop.set()
        th.join(10.0)
        ctl_bus.shutdown()
        tx.shutdown()
    m = loop.metrics
    assert flood >= 10 * n_sensor
    # one command per sensor frame, whatever the flood (the holds of a period are the period's one)
    assert m.commands <= n_sensor + 2, f"{flood} garbage + {n_sensor} sensor frames in, {m.commands} out"
    assert m.commands >= n_sensor // 2


# ----------------------------------------------------------------------------- separate processes
_CHILD = textwrap.dedent('''
    import json, math, sys, threading, time
    from bridge.bus import open_bus
    from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder
    from bridge.contract import load_contract
    role, spec = sys.argv[1], sys.argv[2]
    c = load_contract()
    stop = threading.Event()
    def wait_stdin():
        sys.stdin.read()
        stop.set()
    threading.Thread(target=wait_stdin, daemon=True).start()
    if role == "controller" or role == "second":
        from controller.config import ControllerConfig
        from controller.loop import ControlLoop
        cfg = ControllerConfig(K1=0.0, K2=2.0 if role == "controller" else -6.0, q=0.98)
        loop = ControlLoop(cfg, c, open_bus(spec, contract=c, kinds=("SENSOR",)))
        loop.warm_up()
        print("ready", flush=True)
        m = loop.run(stop_event=stop)
        print(json.dumps({"commands": m.commands, "metrics": m.as_dict()}), flush=True)
    elif role == "forger":
        bus = open_bus(spec, contract=c, kinds=("DAMPER_CMD",))
        dec = Decoder(c)
        print("ready", flush=True)
        sent = 0
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is None:
                continue
            _, f = dec.decode(msg)
            if not isinstance(f, DamperCommandFrame) or abs(f.current1_a) == 5.0:
                continue  # not a real command (or our own)
            enc = Encoder(c, corner=0)
            for _ in range((f.alive + 1) % 16):
                enc.damper_command(0, 0.0, 0.0, DamperMode.PASSIVE)
            bus.send(enc.damper_command(f.counter_echo, 5.0, -5.0, DamperMode.ACTIVE))
            sent += 1
        print(json.dumps({"sent": sent}), flush=True)
    else:  # plant
        from plant_sim.model import SuspensionParams
        from plant_sim.node import PlantConfig, PlantNode
        class Log:
            def __init__(self): self.rows = []
            def plant_state(self, t_ns, **f):
                self.rows.append((f["y_m"], f["current1_a"], f["current2_a"], f["fail_safe"]))
            def event(self, *a): pass
        p = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
        cfg = PlantConfig(params=p, h=0.001, sensor_divisor=10, publish_velocity=True)
        log = Log()
        bus = open_bus(spec, contract=c, kinds=("DAMPER_CMD", "CTRL_STATUS"))
        node = PlantNode(cfg, c, bus, mode="realtime", recorder=log)
        m = node.run(periods=int(sys.argv[3]), first_wait_s=60.0)
        print(json.dumps({"metrics": m.as_dict(), "rows": log.rows}), flush=True)
''')


def _spawn(role: str, spec: str, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", _CHILD, role, spec, *args], cwd=ROOT, env=env, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _ready(proc: subprocess.Popen[str]) -> None:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.strip() == "ready", f"child not ready: {line!r} {proc.stderr.read() if proc.stderr else ''}"


def _finish(proc: subprocess.Popen[str]) -> dict[str, Any]:
    """Close the child's stdin (its stop signal), wait, and return its last stdout line as JSON."""
    out, err = proc.communicate("", timeout=120)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def _run_processes(spec: str, attacker: str, periods: int) -> tuple[dict[str, Any], dict[str, Any]]:
    ctl = _spawn("controller", spec)
    att = _spawn(attacker, spec)
    try:
        _ready(ctl)
        _ready(att)
        result = _finish(_spawn("plant", spec, str(periods)))
        return result, {"controller": _finish(ctl), "attacker": _finish(att)}
    finally:
        for p in (ctl, att):
            if p.poll() is None:
                p.kill()


@pytest.mark.slow
@pytest.mark.parametrize("attacker", ["forger", "second"])
def test_attacks_across_processes_in_a_private_network_namespace(attacker: str) -> None:
    """Plant node, controller loop and the attacker (a command forger, or a second controller) as
    separate processes on one udp_multicast bus inside a private network namespace."""
    if not netns.inside():
        netns.run_test_inside(f"tests/{Path(__file__).name}::"
                              f"test_attacks_across_processes_in_a_private_network_namespace[{attacker}]")
        return
    from test_hil_lockstep import _udp_multicast_spec

    spec = _udp_multicast_spec()
    result, others = _run_processes(spec, attacker, periods=300)
    m = result["metrics"]
    rows = result["rows"]
    i_max = max(max(abs(r[1]), abs(r[2])) for r in rows)
    y_max = max(abs(r[0]) for r in rows)
    steps = [max(abs(b[1] - a[1]), abs(b[2] - a[2])) for a, b in itertools.pairwise(rows) if not b[3]]
    period_s = PLANT.period_s
    assert not m["diverged"] and math.isfinite(y_max) and y_max < 0.5
    assert i_max <= I_MAX
    if attacker == "forger":
        assert others["attacker"]["sent"] > 100
        assert i_max < 2.0, f"forged +-5 A reached the damper: {i_max:.2f} A"
    assert max(steps, default=0.0) <= PLANT.gate.max_rate_a_per_s * period_s + 1e-9
    assert m["contested_events"] >= 1 and m["gated"].get("CONTESTED", 0) + m["gated"].get("REJECTED", 0) > 0
