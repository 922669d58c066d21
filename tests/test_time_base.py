"""One time base: lockstep MCAP log times are simulated time (2000-01-01 epoch), wall time in publish time.

A lockstep run's MCAP must span the simulated duration (within one sensor period), its
``/plant/state`` messages must be exactly one sensor period apart (integer ns), and every message
that carries ``sim_time_ns`` must sit at ``epoch + sim_time_ns``. The derivation itself
(``bridge.mcap_log.timebase``) is checked on its own: the 16-bit counter unwrapped across a wrap,
messages arriving out of order as they do from the spawned-process topology, and realtime logs that
keep the wall time.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
import uuid
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bridge.mcap_log import Recorder
from bridge.mcap_log.timebase import SIM_EPOCH_NS, SimClock, TimeBase, unwrap_counter
from controller.config import ControllerConfig
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig
from rig.config import HilConfig
from rig.run import run_hil

T_NS = 10_000_000  # the sensor period of the runs below (h = 1 ms, divisor 10)
BEFORE_S, AFTER_S = 2.0, 2.0


def _messages(path: Path) -> tuple[list[tuple[str, int, int, Any]], Any]:
    """``[(topic, log_time, publish_time, proto)]`` in file order, and the summary statistics."""
    out: list[tuple[str, int, int, Any]] = []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _s, channel, message, proto in reader.iter_decoded_messages(log_time_order=False):
            out.append((channel.topic, message.log_time, message.publish_time, proto))
        summary = reader.get_summary()
        assert summary is not None
        stats = summary.statistics
    return out, stats


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float, int, int]:
    """A short lockstep run (embedded topology): (MCAP, simulated duration s, wall start, wall end ns)."""
    out = tmp_path_factory.mktemp("timebase") / "lockstep.mcap"
    plant = PlantConfig(params=SuspensionParams(), h=0.001, sensor_divisor=10)
    cfg = HilConfig(plant=plant, controller=ControllerConfig(K1=0.0, K2=2.0),
                    bus=f"virtual:{uuid.uuid4().hex}", mode="lockstep", before_s=BEFORE_S,
                    duration_s=AFTER_S, transient_s=0.5, record=str(out), rerun="none")
    w0 = time.time_ns()
    run_hil(cfg)
    return out, BEFORE_S + AFTER_S, w0, time.time_ns()


def test_lockstep_mcap_spans_the_simulated_duration(lockstep_run: tuple[Path, float, int, int]) -> None:
    path, sim_s, _, _ = lockstep_run
    msgs, stats = _messages(path)
    duration_ns = stats.message_end_time - stats.message_start_time
    assert abs(duration_ns - sim_s * 1e9) <= T_NS, duration_ns
    assert stats.message_start_time == SIM_EPOCH_NS  # the run's t = 0 on the 2000-01-01 epoch
    assert min(m[1] for m in msgs) == SIM_EPOCH_NS


def test_plant_states_are_exactly_one_sensor_period_apart(lockstep_run: tuple[Path, float, int, int]) -> None:
    path, sim_s, _, _ = lockstep_run
    msgs, _ = _messages(path)
    t = np.sort(np.array([m[1] for m in msgs if m[0] == "/plant/state"], dtype=np.int64))
    assert len(t) == round(sim_s * 1e9 / T_NS)
    assert set(np.diff(t).tolist()) == {T_NS}  # exactly, in integer ns
    for topic in ("/decoded/sensor", "/decoded/command", "/controller/state"):
        ts = np.sort(np.array([m[1] for m in msgs if m[0] == topic], dtype=np.int64))
        assert set(np.diff(ts).tolist()) == {T_NS}, topic


def test_every_message_sits_at_its_simulated_time(lockstep_run: tuple[Path, float, int, int]) -> None:
    """log_time = epoch + sim_time_ns wherever the message carries it; publish_time is the wall time."""
    path, _, w0, w1 = lockstep_run
    msgs, _ = _messages(path)
    carried = 0
    for topic, log_time, publish_time, proto in msgs:
        assert w0 <= publish_time <= w1, (topic, publish_time)
        if topic == "/events":
            stamp = proto.timestamp.seconds * 1_000_000_000 + proto.timestamp.nanos
            assert stamp == log_time  # foxglove.Log's own timestamp is its log time
            continue
        assert proto.HasField("sim_time_ns"), topic
        assert log_time == SIM_EPOCH_NS + proto.sim_time_ns, topic
        assert proto.timestamp_ns == publish_time  # the wall time, kept in the message too
        carried += 1
    assert carried > 1000
    plant = [p for t, _, _, p in msgs if t == "/plant/state"]
    assert all(p.sim_time_ns == p.step * 1_000_000 for p in plant)  # step * h, h = 1 ms
    sensors = [p for t, _, _, p in msgs if t == "/decoded/sensor"]
    assert [p.sim_time_ns for p in sensors] == [k * T_NS for k in range(len(sensors))]


def test_rerun_mcap_info_reports_the_simulated_duration(lockstep_run: tuple[Path, float, int, int]) -> None:
    """The check the issue ran: ``rerun mcap info`` (the CLI shipped with rerun-sdk, no network)."""
    path, sim_s, _, _ = lockstep_run
    exe = Path(sys.executable).with_name("rerun")
    out = subprocess.run([str(exe), "mcap", "info", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    m = re.search(r"^\s*Duration\s+([0-9.]+)s\s*$", out.stdout, re.M)
    assert m, out.stdout
    assert abs(float(m.group(1)) - sim_s) <= T_NS / 1e9
    assert re.search(r"^\s*Start\s+2000-01-01T00:00:00", out.stdout, re.M), out.stdout


# ----------------------------------------------------------------------------- the derivation
def test_unwrap_counter_follows_the_reference_across_a_wrap() -> None:
    m = 1 << 16
    assert unwrap_counter(5, m, None) == 5
    assert unwrap_counter(2, m, m - 3) == m + 2  # forward across the wrap
    assert unwrap_counter(m - 1, m, m + 1) == m - 1  # a late message from before the wrap
    assert unwrap_counter(7, m, 3 * m + 5) == 3 * m + 7
    with pytest.raises(ValueError, match="modulo"):
        unwrap_counter(1, 1, 0)


def test_time_base_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="'later'"):
        TimeBase("later")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="-5"):
        TimeBase.lockstep(-5)
    base = TimeBase.lockstep(T_NS)
    assert TimeBase.from_metadata(base.as_metadata()) == base
    assert TimeBase.from_metadata("not json") is None


def test_sim_clock_orders_of_the_process_topology() -> None:
    """Spawned processes: the tap's frames arrive at once, plant/controller states in late batches."""
    clock = SimClock(TimeBase.lockstep(T_NS))
    m = 1 << 16
    n0 = m - 40  # the run crosses the counter's wrap
    wall = [1_000_000_000 + 3_000_000 * k for k in range(n0 + 80)]
    sims = [clock.sample(0, k % m, wall[k]) for k in range(n0, n0 + 80)]  # SENSOR frames from the tap
    assert sims == [k * T_NS for k in range(n0, n0 + 80)]  # across the wrap at k = 65536
    late = [(k, clock.sample(0, k % m, wall[k])) for k in range(n0 + 10, n0 + 60)]  # controller states
    assert all(sim == k * T_NS for k, sim in late)
    assert clock.at_wall(wall[n0 + 50] + 1) == (n0 + 50) * T_NS  # a status frame after sample n0 + 50
    lo, pub = clock.stamp(wall[3], None)
    assert pub == wall[3] and lo == SIM_EPOCH_NS + (n0 + 79) * T_NS  # unknown: the latest known


def test_recorder_stamps_lockstep_and_realtime(tmp_path: Path) -> None:
    """Lockstep: log_time = epoch + sim; realtime: log_time = wall, sim_time_ns beside it."""
    for base in (TimeBase.lockstep(T_NS), TimeBase.realtime(T_NS)):
        path = tmp_path / f"{base.log_time}.mcap"
        w = 1_700_000_000_000_000_000
        with Recorder(path, None, time_base=base) as rec:
            rec.event(w, "info", "plant", "start")
            for k in range(65530, 65540):  # plant state of sample k, then its SENSOR frame (wrapped)
                t = w + 4_000_000 * k
                rec.plant_state(t - 1, step=10 * k, y_m=0.0, z_mps=0.0, sim_time_ns=k * T_NS)
                sensor = SimpleNamespace(corner=0, counter=k % 65536, displacement_m=0.0, velocity_mps=None,
                                         velocity_valid=False, alive=k % 15)
                rec.sensor(t, sensor)
                rec.frame(can.Message(timestamp=t / 1e9, arbitration_id=0x110, data=bytes(8)), "rx")
                cmd = SimpleNamespace(corner=0, counter_echo=k % 65536, current1_a=0.0, current2_a=0.0,
                                      mode="ACTIVE", alive=k % 15)
                rec.command(t + 500_000, cmd)
                rec.controller_state(t, counter=k % 65536, y_m=0.0, latency_ns=500_000, corner=0)
            rec.event(w + 4_000_000 * 65540, "info", "plant", "stop")
        msgs, _ = _messages(path)
        for topic, log_time, publish_time, proto in msgs:
            wall = proto.timestamp_ns if topic != "/events" else publish_time
            if topic != "/events":
                sim = proto.sim_time_ns
                assert 65530 * T_NS <= sim < 65540 * T_NS, (topic, sim)  # unwrapped: no jump back to 0
                expected = SIM_EPOCH_NS + sim if base.simulated else wall
                assert log_time == expected, topic
            assert publish_time == wall
        first, last = msgs[0], msgs[-1]
        assert first[0] == last[0] == "/events"
        if base.simulated:
            assert first[1] == SIM_EPOCH_NS  # nothing known yet: the run's t = 0
            assert last[1] == SIM_EPOCH_NS + 65539 * T_NS  # the latest sample before it
        raw = [p for t, _, _, p in msgs if t == "/can/rx"]
        sensors = [p for t, _, _, p in msgs if t == "/decoded/sensor"]
        assert [p.sim_time_ns for p in raw] == [p.sim_time_ns for p in sensors]


def test_bus_tap_gives_raw_frames_their_samples_time(tmp_path: Path) -> None:
    """The tap records a frame's decoded signals before the raw frame, so the raw frame takes its own
    sample's simulated time even with no plant state in the log (a tap on a vehicle bus)."""
    from bridge.bus import open_bus
    from bridge.codec import Encoder
    from bridge.contract import load_contract
    from bridge.tap import BusTap

    contract = load_contract()
    spec = f"virtual:{uuid.uuid4().hex}"
    tx = open_bus(spec, contract=contract, kinds=None)
    rx = open_bus(spec, contract=contract, kinds=None)
    path = tmp_path / "tap.mcap"
    enc = Encoder(contract, corner=0)
    base = TimeBase.lockstep(T_NS, contract.counter_modulo("SENSOR"))
    with Recorder(path, contract, time_base=base) as rec:
        tap = BusTap(rx, contract, rec)
        tap.start()
        for k in range(65530, 65545):  # across the counter's wrap
            tx.send(enc.sensor(k % 65536, 0.001, None))
            time.sleep(0.002)
        tap.drain()
        tap.stop()
    tx.shutdown()
    rx.shutdown()
    msgs, _ = _messages(path)
    raw = [(lt, p.sim_time_ns) for t, lt, _, p in msgs if t == "/can/rx"]
    decoded = [(lt, p.sim_time_ns) for t, lt, _, p in msgs if t == "/decoded/sensor"]
    assert len(raw) == len(decoded) == 15
    assert raw == decoded
    assert [s for _, s in decoded] == [k * T_NS for k in range(65530, 65545)]
