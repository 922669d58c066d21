"""Sensor-side attacks with authentication off, across processes: plausibility, re-sync, rate limits.

The process-topology versions of the in-process attacks of ``tests/test_attacks.py`` (forged sensor
stream, counter-jump forgery, velocity jump, garbage flood): the plant node (``PlantNode``, realtime,
100 Hz), the controller loop (``ControlLoop``) and the attacker are three processes on one
``udp_multicast`` bus inside a private network namespace where only loopback exists
(``tests/netns.py``; the test re-runs itself there). The plant and controller are the ``_CHILD``
roles of ``tests/test_attacks.py``; the attacker roles are :data:`_ATTACKER` here. Each attacker
builds its frames from the public DBC (``bridge.codec.Encoder``) and also watches the bus: it reports
every DAMPER_CMD the controller sent and every genuine SENSOR frame it saw, with its receive time
(``time.monotonic``), so the test can tell which commands answered which frames.

What is asserted, per attack, from counts and measured values (never wall-clock bounds):

* forged frames acted on: 0 (no ACTIVE command echoing a forged sample, no command beyond the
  unattacked loop's currents: the reference is the in-process lockstep loop of the same run);
* the guard that refused them did its work (its bad-event reason counted by the controller);
* the controller is not locked out (no STALE_COUNTER, ACTIVE at the end, the genuine stream acted
  on again) and the loop stays within bounds (plant displacement and currents, the gate's di/dt);
* at most one command per sensor period whatever arrives (the flood).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import netns
import pytest
import test_attacks as ta

from bridge.codec import DamperMode

_ATTACKER = textwrap.dedent('''
    import json, math, random, sys, threading, time
    import can
    from bridge.bus import open_bus
    from bridge.codec import DamperCommandFrame, Decoder, Encoder, SensorFrame
    from bridge.contract import load_contract
    role, spec, arg = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    c = load_contract()
    SENSOR_ID = c.frame_id("SENSOR", corner=0)
    stop = threading.Event()
    def wait_stdin():
        sys.stdin.read()
        stop.set()
    threading.Thread(target=wait_stdin, daemon=True).start()
    bus = open_bus(spec, contract=c, kinds=("SENSOR", "DAMPER_CMD"))
    dec = Decoder(c, max_delta_counter=14)
    own = set()  # udp_multicast loops our own frames back: never logged as the others'
    cmds, sensors, forged = [], [], []
    last = []  # the last genuine SensorFrame
    def encoder_at(alive):
        enc = Encoder(c, corner=0)
        for _ in range(alive % 16):
            enc.sensor(0, 0.0, None)
        return enc
    def send(msg):
        own.add((msg.arbitration_id, bytes(msg.data)))
        bus.send(msg)
    def log(msg):
        """Log one received frame; a genuine SensorFrame is returned."""
        if (msg.arbitration_id, bytes(msg.data)) in own:
            return None
        dec.reset()
        _, f = dec.decode(msg)
        now = time.monotonic()
        if isinstance(f, DamperCommandFrame):
            cmds.append([now, f.counter_echo, f.current1_a, f.current2_a, int(f.mode)])
        elif isinstance(f, SensorFrame):
            sensors.append([now, f.counter])
            last[:] = [f]
            return f
        return None
    def pump(timeout):
        """One frame (or None after timeout s) logged; a genuine SensorFrame is returned."""
        msg = bus.recv(timeout)
        return None if msg is None else log(msg)
    def drain():
        """Every frame waiting, logged."""
        while (msg := bus.recv(0.0)) is not None:
            log(msg)
    out = {}
    print("ready", flush=True)
    if role == "sensor-forger":  # once the sensor is quiet: the next samples, values from the issue
        while not (len(sensors) >= 50 and time.monotonic() - sensors[-1][0] > arg["quiet_s"]):
            pump(0.02)  # (the stop comes when the plant is done: the forging goes on after it)
        f0 = last[0]
        t_next = time.monotonic()
        for k in range(arg["frames"]):
            n = f0.counter + 1 + k
            y, z = 0.3 * math.sin(0.05 * k), 9.0 * math.cos(0.05 * k)
            msg = encoder_at(f0.alive + 1 + k).sensor(n % 65536, y, z)
            forged.append([time.monotonic(), n % 65536])
            send(msg)
            t_next += 0.01
            while time.monotonic() < t_next:
                pump(max(0.0, t_next - time.monotonic()))
        t_end = time.monotonic() + 0.2
        while time.monotonic() < t_end:
            pump(0.02)
    elif role in ("counter-jumper", "velocity-jumper"):  # right after the n-th genuine frame
        at = set(arg["after"])
        while not stop.is_set():
            f = pump(0.05)
            if f is None or len(sensors) not in at:
                continue
            enc = encoder_at(f.alive + 1)  # it takes the alive counter of the next genuine frame
            if role == "counter-jumper":
                n = (f.counter + arg["jump"]) % 65536
                msg = enc.sensor(n, arg["y_m"], None)
            else:
                n = (f.counter + 1) % 65536
                msg = enc.sensor(n, f.displacement_m, arg["z_mps"])
            send(msg)
            forged.append([time.monotonic(), n])
    elif role == "flooder":  # random bytes on the SENSOR id between the genuine frames
        rng = random.Random(arg["seed"])
        sent = 0
        while not stop.is_set():
            if arg["first"] <= len(sensors) < arg["last"]:
                send(can.Message(arbitration_id=SENSOR_ID, is_extended_id=False, data=rng.randbytes(8)))
                sent += 1
                drain()
                time.sleep(arg["gap_s"])
            else:
                pump(0.05)
        out["sent"] = sent
    else:
        raise SystemExit(f"unknown attacker role {role!r}")
    while not stop.is_set():
        pump(0.05)
    out.update(commands=cmds, sensors=sensors, forged=forged)
    print(json.dumps(out), flush=True)
''')


def _spawn_attacker(role: str, spec: str, arg: dict[str, Any]) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ta.ROOT)}
    return subprocess.Popen([sys.executable, "-c", _ATTACKER, role, spec, json.dumps(arg)], cwd=ta.ROOT,
                            env=env, text=True, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


_ACTIVE = int(DamperMode.ACTIVE)


Report = dict[str, Any]


def _run(role: str, arg: dict[str, Any], periods: int) -> tuple[Report, Report, Report]:
    """Controller, attacker ``role`` and a plant of ``periods`` sensor periods on a fresh loopback-only
    udp_multicast bus: (plant, controller, attacker) reports. The attacker is stopped after the plant
    is done (a sensor forger finishes its stream first), the controller after the attacker."""
    from test_hil_lockstep import _udp_multicast_spec

    spec = _udp_multicast_spec()
    ctl = ta._spawn("controller", spec)
    att = _spawn_attacker(role, spec, arg)
    try:
        ta._ready(ctl)
        ta._ready(att)
        plant = ta._finish(ta._spawn("plant", spec, str(periods)))
        attacker = ta._finish(att)
        return plant, ta._finish(ctl)["metrics"], attacker
    finally:
        for p in (ctl, att):
            if p.poll() is None:
                p.kill()


@functools.cache
def _reference(periods: int) -> tuple[float, float, float]:
    """The unattacked loop of the same length (in-process lockstep, ``test_attacks.Loop``): its largest
    |y| (m) and largest commanded |I| (A); and the largest |y| (m) of its passive twin (no controller:
    the fail-safe damper)."""
    ref = ta.Loop()
    ref.run(periods)
    passive = ta.Loop()
    for _ in range(periods):
        passive.advance()
    return (max(abs(v) for v in ref.y), max(max(abs(o.current1_a), abs(o.current2_a)) for o in ref.outs),
            max(abs(v) for v in passive.y))


def _i_max(cmds: list[list[float]]) -> float:
    """Largest commanded |I| (A) of monitor rows ``[t, echo, I1, I2, mode]``."""
    return max((max(abs(c[2]), abs(c[3])) for c in cmds), default=0.0)


def _check_plant(name: str, plant: dict[str, Any], periods: int, figures: dict[str, Any]) -> None:
    """Report ``figures`` with the plant's, then assert the legitimate loop within bounds: the plant ran,
    did not diverge, its displacement no worse than the fail-safe damper's (the passive twin; +5 %,
    + 1 cm), its coil currents in the DBC range and within the gate's di/dt limit."""
    m, rows = plant["metrics"], plant["rows"]
    y_ctl, _, y_passive = _reference(periods)
    y_max = max(abs(r[0]) for r in rows)
    i_plant = max(max(abs(r[1]), abs(r[2])) for r in rows)
    steps = [max(abs(b[1] - a[1]), abs(b[2] - a[2])) for a, b in itertools.pairwise(rows) if not b[3]]
    figures.update(y_max_m=y_max, y_ref_controlled_m=y_ctl, y_ref_passive_m=y_passive,
                   plant_i_max_a=i_plant, plant_missing_commands=m["missing_commands"],
                   plant_fail_safe_periods=m["fail_safe_periods"])
    print(f"{name}: {json.dumps(figures, sort_keys=True)}")
    assert m["periods"] == periods and not m["diverged"], m
    assert math.isfinite(y_max) and y_max <= 1.05 * max(y_ctl, y_passive) + 0.01, (y_max, y_ctl, y_passive)
    assert i_plant <= ta.I_MAX
    assert max(steps, default=0.0) <= ta.PLANT.gate.max_rate_a_per_s * ta.PLANT.period_s + 1e-9


def _i_bound(periods: int) -> float:
    """The commanded-current bound (A): the unattacked loop's largest |I|, x 1.5 + 0.05 A (the realtime
    loop's commands differ a little from lockstep's); every attack here used to command 3.5 to 5 A."""
    return 1.5 * _reference(periods)[1] + 0.05


def _assert_active_at_the_end(att: dict[str, Any], last: int = 50) -> None:
    """The controller is in command at the end of the plant's run: every command answering one of the
    last ``last`` genuine SENSOR frames is ACTIVE (the controller's final state is read after the
    plant stopped, when the silence has timed it out already)."""
    t_end = att["sensors"][-1][0] + 1.5 * ta.PLANT.period_s  # before the silence's first timeout hold
    counters = {n for _t, n in att["sensors"][-last:]}
    answers = [c for c in att["commands"] if c[1] in counters and c[0] <= t_end]
    assert len(answers) >= last // 2 and all(c[4] == _ACTIVE for c in answers), \
        f"the last {last} genuine frames: {len(answers)} answers, modes {sorted({c[4] for c in answers})}"


def _inside(test: str) -> bool:
    if netns.inside():
        return True
    netns.run_test_inside(f"tests/{Path(__file__).name}::{test}")
    return False


@pytest.mark.matrix(
    case="forged SENSOR stream, auth off, separate processes (udp_multicast, private netns)",
    injected="plant quiet after 300 periods; a forger process sends 400 frames continuing the real sequence "
             "(sample and alive counter + 1), y = 0.3 sin(0.05 k), z = 9 cos(0.05 k)",
    expected="0 ACTIVE commands while only forged frames arrive; refused by plausibility; currents no higher "
             "than the real loop's",
    data_lost="none (forged frames only)")
@pytest.mark.slow
def test_forged_sensor_stream_after_the_sensor_goes_quiet_across_processes() -> None:
    """The plant stops (the sensor goes quiet); 0.3 s later the forger sends 400 frames at 100 Hz that
    continue the genuine sequence exactly (sample and alive counter + 1 each), with the issue's values
    (y = 0.3 sin(0.05 k), z = 9 cos(0.05 k): 3.5 A+ commands before). None is acted on."""
    if not _inside("test_forged_sensor_stream_after_the_sensor_goes_quiet_across_processes"):
        return
    periods = 300
    plant, ctl, att = _run("sensor-forger", {"quiet_s": 0.3, "frames": 400}, periods)
    figures: dict[str, Any] = {}
    t_forge = att["forged"][0][0]
    before = [c for c in att["commands"] if c[0] < t_forge]
    during = [c for c in att["commands"] if c[0] >= t_forge]
    forged = {n for _t, n in att["forged"]}
    acted = [c for c in during if c[4] == _ACTIVE]
    implausible = sum(ctl["bad_events"].get(r, 0) for r in
                      ("STEP_TOO_LARGE", "VELOCITY_RANGE", "VELOCITY_STEP", "VELOCITY_MISMATCH"))
    figures.update(forged=len(forged), commands_during=len(during), acted_on=len(acted),
                   i_max_during_a=_i_max(during), i_max_before_a=_i_max(before), implausible=implausible,
                   )
    _check_plant("forged sensor stream", plant, periods, figures)
    assert len(att["forged"]) == 400 and len(before) >= periods // 2
    assert len(during) >= 100, "the controller went on answering at the period rate"
    assert not acted, f"{len(acted)} ACTIVE commands on forged frames alone, up to {_i_max(acted):.2f} A"
    assert _i_max(during) <= _i_max(before) + 1e-9
    assert implausible >= len(forged) // 2, ctl["bad_events"]  # refused by plausibility, not by chance


@pytest.mark.matrix(
    case="counter-jump forgery (+30000), auth off, separate processes (udp_multicast, private netns)",
    injected="3 one-shot SENSOR frames from an attacker process, sample counter + 30000, y = 0.9 m, taking "
             "the next real alive counter",
    expected="no command echoes a forged counter; no STALE_COUNTER (no lock-out); real stream ACTIVE again; "
             "plant within the passive damper's bounds, di/dt within the gate's limit",
    data_lost="the real frame whose alive counter was taken + resync_frames periods held, per forgery")
@pytest.mark.slow
def test_one_shot_counter_jumps_do_not_lock_the_controller_out_across_processes() -> None:
    """Three times in the run (after genuine frames 150, 300, 450), one valid frame with the sample
    counter + 30000, y = 0.9 m, taking the next genuine frame's alive counter: none is acted on or
    adopted; the genuine stream is acted on again after the re-synchronisation (no STALE_COUNTER)."""
    if not _inside("test_one_shot_counter_jumps_do_not_lock_the_controller_out_across_processes"):
        return
    periods = 600
    plant, ctl, att = _run("counter-jumper", {"after": [150, 300, 450], "jump": 30000, "y_m": 0.9}, periods)
    figures: dict[str, Any] = {}
    forged = {n for _t, n in att["forged"]}
    t_last = att["forged"][-1][0]
    t_end = att["sensors"][-1][0] + 1.5 * ta.PLANT.period_s
    after = [c for c in att["commands"] if t_last + 0.1 < c[0] <= t_end]
    genuine_after = [s for s in att["sensors"] if s[0] > t_last + 0.1]
    active_after = [c for c in after if c[4] == _ACTIVE]
    bad = ctl["bad_events"]
    figures.update(forged=len(forged), echoed_forged=sum(c[1] in forged for c in att["commands"]),
                   i_max_a=_i_max(att["commands"]), i_bound_a=_i_bound(periods),
                   counter_jump=bad.get("COUNTER_JUMP", 0), stale=bad.get("STALE_COUNTER", 0),
                   active_after=len(active_after), genuine_after=len(genuine_after))
    _check_plant("counter jump", plant, periods, figures)
    assert len(forged) == 3
    assert not any(c[1] in forged for c in att["commands"]), "a command echoed a forged sample counter"
    assert bad.get("COUNTER_JUMP", 0) >= 1, bad  # (a forged frame that came after the next genuine one is
    # a repeated alive counter to the decoder instead: the jump guard must have seen one at least)
    assert bad.get("STALE_COUNTER", 0) == 0, f"genuine frames refused as stale after the forgery: {bad}"
    assert _i_max(att["commands"]) <= _i_bound(periods)
    assert len(genuine_after) >= 100 and len(active_after) >= 0.8 * len(genuine_after), figures
    _assert_active_at_the_end(att)


@pytest.mark.matrix(
    case="velocity jump to 32 m/s, auth off, separate processes (udp_multicast, private netns)",
    injected="4 times, an attacker process sends the next sample ahead of the real one with the real y "
             "and z = 32 m/s",
    expected="refused (VELOCITY_RANGE counted); no command beyond the real loop's currents; ACTIVE again",
    data_lost="the implausible sample and the real frame whose alive counter it took")
@pytest.mark.slow
def test_velocity_jumps_are_refused_across_processes() -> None:
    """Four times (after genuine frames 150, 250, 350, 450), a valid next sample with the genuine y but
    z = 32 m/s (alive and sample counter + 1, ahead of the genuine frame): refused (velocity range),
    no 5 A command; the loop goes on, ACTIVE."""
    if not _inside("test_velocity_jumps_are_refused_across_processes"):
        return
    periods = 600
    plant, ctl, att = _run("velocity-jumper", {"after": [150, 250, 350, 450], "z_mps": 32.0}, periods)
    figures: dict[str, Any] = {}
    bad = ctl["bad_events"]
    t_last = att["forged"][-1][0]
    genuine_after = [s for s in att["sensors"] if s[0] > t_last + 0.1]
    t_end = att["sensors"][-1][0] + 1.5 * ta.PLANT.period_s
    active_after = [c for c in att["commands"] if t_last + 0.1 < c[0] <= t_end and c[4] == _ACTIVE]
    figures.update(forged=len(att["forged"]), i_max_a=_i_max(att["commands"]), i_bound_a=_i_bound(periods),
                   velocity_range=bad.get("VELOCITY_RANGE", 0), stale=bad.get("STALE_COUNTER", 0),
                   active_after=len(active_after), genuine_after=len(genuine_after))
    _check_plant("velocity jump", plant, periods, figures)
    assert len(att["forged"]) == 4
    assert bad.get("VELOCITY_RANGE", 0) >= 1, bad  # the range guard saw (and refused) one at least
    assert _i_max(att["commands"]) <= _i_bound(periods), figures
    assert bad.get("STALE_COUNTER", 0) == 0, bad
    assert len(genuine_after) >= 100 and len(active_after) >= 0.8 * len(genuine_after), figures
    _assert_active_at_the_end(att)


@pytest.mark.matrix(
    case="garbage flood on the SENSOR id, auth off, separate processes (udp_multicast, private netns)",
    injected="a flooder process: random 8-byte frames between real frames 100 and 400 (about 12 a period)",
    expected="commands during the flood <= real frames + 2; plant within the passive damper's bounds; "
             "ACTIVE again after it",
    data_lost="CRC-valid garbage (1 in 256) reads as a second sender: fail-safe for most of the flood")
@pytest.mark.slow
def test_a_garbage_flood_triggers_no_extra_commands_across_processes() -> None:
    """Random 8-byte frames on the SENSOR id between genuine frames 100 and 400 (several per period):
    at most one command per sensor period; the flood ends and the loop is ACTIVE again."""
    if not _inside("test_a_garbage_flood_triggers_no_extra_commands_across_processes"):
        return
    periods = 600
    plant, ctl, att = _run("flooder", {"first": 100, "last": 400, "gap_s": 0.0004, "seed": 3}, periods)
    figures: dict[str, Any] = {}
    sensors = att["sensors"]
    t0, t1 = sensors[100][0], sensors[399][0]
    cmds_flood = [c for c in att["commands"] if t0 <= c[0] <= t1]
    genuine_flood = [s for s in sensors if t0 <= s[0] <= t1]
    fl = ctl["corners"]["FL"]
    figures.update(garbage=att["sent"], commands_during=len(cmds_flood), genuine_during=len(genuine_flood),
                   commands_sent=ctl["commands_sent"], plant_periods=plant["metrics"]["periods"],
                   timeouts=ctl["timeouts"], rejected=ctl["rejected"], bad_events=ctl["bad_events"],
                   sensor_frames=fl["sensor_frames"], i_max_a=_i_max(att["commands"]))
    _check_plant("garbage flood", plant, periods, figures)
    assert att["sent"] >= 5 * 300, "the flood was not a flood"
    assert len(cmds_flood) <= len(genuine_flood) + 2, figures
    assert ctl["commands_sent"] <= plant["metrics"]["periods"] + ctl["timeouts"] + 2, figures
    _assert_active_at_the_end(att)
