"""The recorder process: what it records off its own socket equals the in-process recorder's file, and a
stalled (SIGSTOP) or killed recorder never holds up the control loop, while the loss is reported."""

from __future__ import annotations

import os
import signal
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from bridge.bus import open_bus
from bridge.codec import Decoder, Encoder
from bridge.contract import load_contract
from bridge.mcap_log import LogInitializationError, LogReader, Recorder, recover
from bridge.mcap_log import schemas as S
from bridge.mcap_log.decoded import record_decoded
from bridge.mcap_log.framesock import FrameTapSender
from bridge.mcap_log.procsink import RecorderProcess
from bridge.vocab import ControllerEventKind, DamperMode

CONTRACT = load_contract()
TAP = "frametap:127.0.0.1:0"


def _stream(n: int) -> list[can.Message]:
    """Sensor, command and status frames of two corners, with bad CRCs and repeats among them."""
    encs = [Encoder(CONTRACT, corner=c) for c in (0, 3)]
    t0 = time.time()
    out = []
    for k in range(n):
        enc = encs[k % 2]
        if k % 3 == 0:
            msg = enc.sensor(k, 0.0001 * (k % 400 - 200), None if k % 7 == 0 else 0.01 * (k % 50 - 25))
        elif k % 3 == 1:
            msg = enc.damper_command(k, 0.01 * (k % 300 - 150), -0.02 * (k % 200), list(DamperMode)[k % 4])
        else:
            msg = enc.status("CTRL_STATUS" if k % 2 else "PLANT_STATUS", k % 4, k % 64, k)
        if k % 41 == 5:
            msg.data[5] ^= 0x11
        msg.timestamp = t0 + k * 1e-4
        out.append(msg)
        if k % 53 == 7:
            out.append(msg)
    return out


def _decoded(path: Path) -> dict[str, list[tuple[Any, ...]]]:
    """The decoded and raw topics of a log, without their wall-clock stamps."""
    out: dict[str, list[tuple[Any, ...]]] = {}
    with LogReader(path) as log:
        topics = [S.TOPIC_SENSOR, S.TOPIC_COMMAND, S.TOPIC_STATUS, S.TOPIC_CAN_RX, S.TOPIC_CAN_TX]
        for m in log.messages(topics):
            fields = tuple((f.name, v) for f, v in m.message.ListFields() if f.name != "timestamp_ns")
            out.setdefault(m.topic, []).append(tuple((k, "nan" if v != v else v) for k, v in fields))
    return out


def test_records_the_bus_as_the_in_process_recorder_does(tmp_path: Path) -> None:
    frames = _stream(3000)
    ours, ref = tmp_path / "ours.mcap", tmp_path / "ref.mcap"
    t_ns = time.time_ns()
    with RecorderProcess(ours, CONTRACT, {"run": "test"}, source=TAP) as rec:
        assert rec.source_address is not None and rec.source_address != TAP
        tap = FrameTapSender(rec.source_address)
        for i, msg in enumerate(frames):
            tap.send(msg, "tx" if i % 10 == 0 else "rx")
            if i % 500 == 0:
                time.sleep(0.02)  # let the recorder drain: the kernel drops what overflows (counted)
        rec.controller_state(t_ns, counter=5, y_m=0.01, z_mps=-0.2, z_source="sensor", mode="ACTIVE",
                             state="ACTIVE", faults=0, latency_ns=1234, corner=3)
        rec.controller_event(t_ns + 1, ControllerEventKind.SUPERSEDED, 5, "behind")
        rec.event(t_ns + 2, "warning", "test", "something happened")
        rec.frame(frames[0], "rx")  # ignored: the process reads the bus itself
        tap.close()
        time.sleep(0.1)
    assert rec.completed and rec.dropped == 0, rec.outcome()
    proc = rec.stats()["process"]
    assert proc["socket_drops"] == 0 and proc["frames_seen"] == len(frames) == proc["raw_written"]
    with Recorder(ref, CONTRACT, {"run": "test"}) as r:  # the same frames through the in-process path
        dec = Decoder(CONTRACT)
        for i, msg in enumerate(frames):
            r.frame(msg, "tx" if i % 10 == 0 else "rx")
            record_decoded(r, dec, msg)
    got, want = _decoded(ours), _decoded(ref)
    assert got.keys() == want.keys() and all(len(v) > 100 for v in want.values())
    for topic in want:
        assert sorted(got[topic]) == sorted(want[topic]), topic
    assert proc["decode_rejects"]["BAD_CRC"] > 0 and proc["decode_rejects"]["COUNTER_REPEATED"] > 0
    with LogReader(ours) as log:
        assert log.complete and log.run_metadata()["run"] == "test" and log.dbc_text() == CONTRACT.dbc_text
        states = [m.message for m in log.messages([S.TOPIC_CONTROLLER])]
        assert len(states) == 1 and states[0].latency_ns == 1234 and states[0].corner == 3
        assert [(e.kind, e.counter) for e in log.controller_events()] == [(ControllerEventKind.SUPERSEDED, 5)]
        assert [m.message.message for m in log.messages([S.TOPIC_EVENTS])] == ["something happened"]
        stats = log.metadata()["mrhil_recorder"]
        assert int(stats["raw_written"]) == len(frames) and int(stats["handover_lost"]) == 0
        stamps = [msg.timestamp for _, msg in log.frames()]  # kernel receive stamps, in order
        assert stamps == sorted(stamps) and abs(stamps[0] - t_ns / 1e9) < 60


def test_forwarded_frames_keep_their_own_time_stamps(tmp_path: Path) -> None:
    frames = _stream(400)
    with RecorderProcess(tmp_path / "fw.mcap", CONTRACT) as rec:  # no source: frame() forwards
        for msg in frames:
            rec.frame(msg, "rx")
        rec.wake()
    assert rec.completed and rec.dropped == 0
    with LogReader(tmp_path / "fw.mcap") as log:
        got = [(msg.timestamp, msg.arbitration_id, bytes(msg.data)) for _, msg in log.frames()]
        assert log.topics()[S.TOPIC_SENSOR] > 0
    assert got == [(pytest.approx(m.timestamp, abs=1e-6), m.arbitration_id, bytes(m.data)) for m in frames]


class _Plant(threading.Thread):
    """Sends a SENSOR frame every ``period_s`` and times each command's arrival (its echo)."""

    def __init__(self, bus: can.BusABC, period_s: float, n: int) -> None:
        super().__init__(daemon=True)
        self.bus, self.period_s, self.n = bus, period_s, n
        self.sent_at: dict[int, float] = {}
        self.latency: dict[int, float] = {}
        self.stop_flag = threading.Event()
        self.dec = Decoder(CONTRACT)

    def run(self) -> None:
        enc = Encoder(CONTRACT, corner=0)
        t0 = time.perf_counter()
        for k in range(self.n):
            if self.stop_flag.is_set():
                return
            while time.perf_counter() < t0 + k * self.period_s:
                self._collect(max(0.0, t0 + k * self.period_s - time.perf_counter()))
            self.sent_at[k] = time.perf_counter()
            self.bus.send(enc.sensor(k, 0.001, 0.0))  # at rest: every sample plausible
        end = time.perf_counter() + 1.0
        while time.perf_counter() < end and len(self.latency) < self.n:
            self._collect(0.01)

    def _collect(self, timeout: float) -> None:
        msg = self.bus.recv(timeout)
        while msg is not None:
            _, frame = self.dec.decode(msg)
            echo = getattr(frame, "counter_echo", None)
            if echo is not None and echo in self.sent_at and echo not in self.latency:
                self.latency[echo] = time.perf_counter() - self.sent_at[echo]
            msg = self.bus.recv(0)


def test_a_stopped_recorder_never_delays_a_command_and_the_loss_is_reported(tmp_path: Path) -> None:
    from controller.config import ControllerConfig
    from controller.loop import ControlLoop

    ch = f"virtual:stall-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(ch, contract=CONTRACT, kinds=("SENSOR",))
    plant_bus = open_bus(ch, contract=CONTRACT, kinds=("DAMPER_CMD",))
    period = 0.002
    n = 1500  # 3 s: 1 s recording, 1 s stopped, 1 s resumed
    cfg = ControllerConfig(K1=0.0, K2=2.0, sensor_rate_hz=1 / period, timeout_periods=1e9,
                           answer_newest=False, status_period_s=1e6)
    path = tmp_path / "stall.mcap"
    # a small pipe (4 pages) and forwarded frames: it fills within ~30 periods of the stop
    rec = RecorderProcess(path, CONTRACT, {"test": "sigstop"}, pipe_bytes=16384, handover_s=0.0)
    plant = _Plant(plant_bus, period, n)
    loop = ControlLoop(cfg, CONTRACT, ctl_bus, recorder=rec)
    loop.warm_up()
    runner = threading.Thread(target=lambda: loop.run(duration_s=n * period + 2.0), daemon=True)
    stopped = False
    try:
        runner.start()
        plant.start()
        time.sleep(n * period / 3)
        dropped_before = rec.dropped
        os.kill(rec.pid, signal.SIGSTOP)
        stopped = True
        stop_k = max(plant.sent_at) + 5
        time.sleep(n * period / 3)
        cont_k = max(plant.sent_at) - 5
        dropped_stalled = rec.dropped
        os.kill(rec.pid, signal.SIGCONT)
        stopped = False
        plant.join(30)
        loop.stop()
        runner.join(30)
    finally:
        if stopped:
            os.kill(rec.pid, signal.SIGCONT)
        plant.stop_flag.set()
        rec.close()
        ctl_bus.shutdown()
        plant_bus.shutdown()
    # every sensor sample was answered, those sent while the recorder was stopped included
    assert sorted(plant.latency) == list(range(n))
    stalled = np.array([plant.latency[k] for k in range(stop_k, cont_k)])
    free = np.array([plant.latency[k] for k in range(n) if not stop_k - 10 <= k < cont_k + 10])
    assert len(stalled) > 300 and len(free) > 600
    # the stall costs no period: the typical command is well inside one, and no more are late while
    # the recorder is stopped than while it runs (a loaded VM makes a few late on its own, both
    # ways); a write that waited for the stopped recorder would hold every command once the pipe
    # filled, until SIGCONT: most of them late, by up to the whole stop
    late_stalled, late_free = np.mean(stalled > period), np.mean(free > period)
    detail = (np.percentile(stalled, [50, 99]), late_stalled, late_free)
    assert np.median(stalled) < period and late_stalled <= late_free + 0.15, detail
    assert stalled.max() < n * period / 12, detail  # well under the 1 s stop
    # the loss: counted while stopped, handed over once resumed, in the file and its summary
    assert dropped_stalled > dropped_before and rec.dropped >= dropped_stalled
    assert rec.completed, rec.outcome()
    with LogReader(path) as log:
        texts = [m.message.message for m in log.messages([S.TOPIC_EVENTS])]
        assert any("records of the control process were lost" in t for t in texts), texts
        assert int(log.metadata()["mrhil_recorder"]["handover_lost"]) == rec.dropped
        counters = [m.message.counter for m in log.messages([S.TOPIC_CONTROLLER])]
        assert counters == sorted(counters) and len(counters) + rec.dropped >= n  # states, minus the lost
        assert max(counters) >= cont_k  # recording went on after SIGCONT


def test_a_killed_recorder_costs_only_counted_records(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    rec = RecorderProcess(path, CONTRACT, {}, flush_interval_s=0.05)
    frames = _stream(200)
    for msg in frames:
        rec.frame(msg)
    rec.wake()
    time.sleep(0.5)  # a flush: the chunks so far are on disk
    os.kill(rec.pid, signal.SIGKILL)
    time.sleep(0.2)
    for i in range(500):  # the pipe is broken: every call returns, each record counted
        rec.controller_state(time.time_ns(), counter=i, y_m=0.0)
    rec.wake()
    assert rec.dropped >= 500
    rec.close(timeout_s=5)
    assert not rec.completed and rec.error is not None and ".part" in rec.outcome()
    report = recover(str(path) + ".part", tmp_path / "recovered.mcap")
    assert report.messages_by_topic.get(S.TOPIC_CAN_RX, 0) > 0


@pytest.mark.parametrize("source, match", [
    ("frametap:10.1.2.3:5000", "not a loopback address"),
    ("frametap:127.0.0.1:notaport", "notaport"),
    ("socketcan:mrhil-no-such-if0", "mrhil-no-such-if0"),
    ("pcan:PCAN_USBBUS1", "pcan:PCAN_USBBUS1"),
])
def test_a_bad_source_is_an_initialization_error_naming_it(tmp_path: Path, source: str, match: str) -> None:
    path = tmp_path / "bad.mcap"
    with pytest.raises(LogInitializationError, match=match):
        RecorderProcess(path, CONTRACT, {}, source=source)
    assert not path.exists() and not Path(str(path) + ".part").exists()


def test_a_control_run_recorded_out_of_process_replays_and_views(tmp_path: Path) -> None:
    """The file of a control loop recorded by the process: replay reproduces its commands bit for
    bit, and the views read it (controller states, decoded commands)."""
    from bridge.views_mcap import load_log
    from controller.config import ControllerConfig
    from controller.loop import ControlLoop
    from controller.replay import config_metadata, replay_through_controller

    ch = f"virtual:replay-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(ch, contract=CONTRACT, kinds=("SENSOR",))
    plant_bus = open_bus(ch, contract=CONTRACT, kinds=("DAMPER_CMD",))
    cfg = ControllerConfig(K1=-1.0, K2=2.0, sensor_rate_hz=500.0, timeout_periods=1e9, answer_newest=False,
                           status_period_s=1e6)
    path = tmp_path / "run.mcap"
    n = 300
    rec = RecorderProcess(path, CONTRACT, config_metadata(cfg))  # no source: the frames are forwarded
    plant = _Plant(plant_bus, cfg.period_s, n)
    loop = ControlLoop(cfg, CONTRACT, ctl_bus, recorder=rec)
    loop.warm_up()
    runner = threading.Thread(target=lambda: loop.run(duration_s=n * cfg.period_s + 2.0), daemon=True)
    try:
        runner.start()
        plant.start()
        plant.join(30)
        loop.stop()
        runner.join(30)
    finally:
        rec.close()
        ctl_bus.shutdown()
        plant_bus.shutdown()
    assert rec.completed and rec.dropped == 0 and len(plant.latency) == n
    report = replay_through_controller(path)
    assert report.sensor_frames == n and report.recorded_commands == n and report.identical, report
    loaded = load_log(path)
    assert loaded.complete


def test_open_recorder_goes_out_of_process_where_another_process_sees_the_bus(tmp_path: Path) -> None:
    from bridge.mcap_log import open_recorder
    from bridge.mcap_log.procsink import out_of_process_source

    assert out_of_process_source("socketcan", "can0") == "socketcan:can0"
    assert out_of_process_source("virtual", "mrhil-hil") is None
    assert out_of_process_source("pcan", "PCAN_USBBUS1") is None
    in_proc = open_recorder(tmp_path / "a.mcap", CONTRACT, {}, interface="virtual", channel="x")
    assert isinstance(in_proc, Recorder)
    in_proc.close()
    forced = open_recorder(tmp_path / "b.mcap", CONTRACT, {}, interface="virtual", channel="x",
                           out_of_process=True)
    assert isinstance(forced, RecorderProcess)
    forced.close()
    assert forced.completed
    with pytest.raises(LogInitializationError, match="mrhil-no-such-if0"):
        open_recorder(tmp_path / "c.mcap", CONTRACT, {}, interface="socketcan", channel="mrhil-no-such-if0")


def test_sigterm_to_the_process_group_finishes_the_file_after_the_controller(tmp_path: Path) -> None:
    """systemd stops a unit with SIGTERM to every process: the recorder keeps taking records for a
    grace period (the controller's last fail-safe command and STOPPED event), then finishes."""
    path = tmp_path / "term.mcap"
    rec = RecorderProcess(path, CONTRACT, {})
    os.kill(rec.pid, signal.SIGTERM)
    rec.controller_event(time.time_ns(), ControllerEventKind.STOPPED, 7, "fail-safe sent")
    rec.wake()
    rec.close(timeout_s=20)
    assert rec.completed, rec.outcome()
    with LogReader(path) as log:
        assert [(e.kind, e.counter) for e in log.controller_events()] == [(ControllerEventKind.STOPPED, 7)]


def test_a_killed_controller_leaves_a_finished_file_saying_so(tmp_path: Path) -> None:
    """The control process dies (SIGKILL): the pipe's end of file without a FINAL record and the
    re-parenting tell the recorder, which finishes the log, says in it that the controller died,
    and renames ``PATH.part`` to ``PATH`` itself (no ``.part`` left for a reader to miss)."""
    import subprocess
    import sys

    path = tmp_path / "orphan.mcap"
    code = (
        "import sys, time\n"
        "from bridge.contract import load_contract\n"
        "from bridge.mcap_log import RecorderProcess\n"
        f"rec = RecorderProcess({str(path)!r}, load_contract(), {{}})\n"
        "for i in range(50):\n"
        "    rec.controller_state(time.time_ns(), counter=i, y_m=0.0)\n"
        "rec.wake()\n"
        "print(rec.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        child = int(proc.stdout.readline())
        time.sleep(0.3)  # the states are in the pipe
    finally:
        proc.kill()
        proc.wait(10)
    part = Path(str(path) + ".part")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not path.exists():  # the orphan is reaped by whoever adopts it
        time.sleep(0.1)
    if not path.exists():
        pytest.fail(f"the recorder process {child} did not finish and rename {part} after its parent died "
                    f"(part exists: {part.exists()})")
    assert not part.exists()
    with LogReader(path) as log:
        assert log.complete and log.topics()[S.TOPIC_CONTROLLER] == 50
        texts = [m.message.message for m in log.messages([S.TOPIC_EVENTS])]
    assert any(f"control process (pid {proc.pid}) ended without closing" in t for t in texts), texts


@pytest.mark.parametrize(("sched", "policy_name"), [(None, "SCHED_IDLE"), ("batch", "SCHED_BATCH")])
def test_the_recorder_runs_in_the_background_whatever_the_parents_policy(
        tmp_path: Path, sched: str | None, policy_name: str) -> None:
    """A real-time controller's SCHED_FIFO would be inherited by the process it starts, and at the
    loop's nice 0 it would take CPUs the loop needs: the recorder runs SCHED_IDLE by default
    (``sched="batch"``: SCHED_BATCH) at nice 10 (the parent SCHED_FIFO where this test may set it,
    else as it is), the parent keeps its own, and what the recorder applied is reported."""
    import subprocess
    import sys

    from bridge.mcap_log.recproc import RECORDER_NICE

    kw = "" if sched is None else f", sched={sched!r}"
    code = (
        "import contextlib, os, time\n"
        "from bridge.contract import load_contract\n"
        "from bridge.mcap_log import RecorderProcess\n"
        "with contextlib.suppress(PermissionError):\n"
        "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\n"
        f"rec = RecorderProcess({str(tmp_path / 'p.mcap')!r}, load_contract(), {{}}{kw})\n"
        "print(os.sched_getscheduler(0), os.sched_getscheduler(rec.pid),\n"
        "      os.getpriority(os.PRIO_PROCESS, 0), os.getpriority(os.PRIO_PROCESS, rec.pid), flush=True)\n"
        "print(rec.policy, flush=True)\n"
        "rec.close()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         check=True)
    numbers, reported = out.stdout.splitlines()[:2]
    parent, child, parent_nice, child_nice = map(int, numbers.split())
    assert parent in (os.SCHED_FIFO, os.SCHED_OTHER) and parent_nice == os.getpriority(os.PRIO_PROCESS, 0)
    assert child == getattr(os, policy_name) and child_nice >= RECORDER_NICE
    assert reported.startswith(f"{policy_name} nice {child_nice} cpus ")
    with LogReader(tmp_path / "p.mcap") as log:
        assert log.run_metadata()["recorder_process"] == reported


def test_a_recorder_policy_it_does_not_know_is_refused_before_anything_starts(tmp_path: Path) -> None:
    with pytest.raises(LogInitializationError, match="sched 'fifo' is not one of idle, batch"):
        RecorderProcess(tmp_path / "p.mcap", load_contract(), {}, sched="fifo")
    assert list(tmp_path.iterdir()) == []


def test_recorder_cpus_are_the_ones_the_loop_is_not_pinned_to() -> None:
    from bridge.mcap_log.procsink import recorder_cpus

    assert recorder_cpus((3,), {0, 1, 2, 3}) == (0, 1, 2)
    assert recorder_cpus((1, 2), {0, 1, 2, 3}) == (0, 3)
    assert recorder_cpus(None, {0, 1}) is None and recorder_cpus((), {0, 1}) is None  # loop not pinned
    assert recorder_cpus((0,), {0}) is None  # one CPU: nowhere else to go, the parent's
    assert recorder_cpus((5,), {0, 1}) == (0, 1)  # pinned outside the allowed set: all of them


def test_the_recorder_process_runs_on_the_cpus_it_is_given_and_says_so_in_the_file(tmp_path: Path) -> None:
    """``cpu_affinity``: the recorder process keeps to those CPUs (mrhil control gives it the ones its
    loop is not pinned to); what it applied is :attr:`policy`, in its stats and in the file."""
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[-1]
    path = tmp_path / "aff.mcap"
    with RecorderProcess(path, CONTRACT, {"run": "aff"}, cpu_affinity=[cpu]) as rec:
        assert os.sched_getaffinity(rec.pid) == {cpu}
        assert os.sched_getaffinity(0) == set(allowed)  # the parent keeps its own
        assert rec.policy.endswith(f"cpus [{cpu}]") and "nice" in rec.policy, rec.policy
        assert rec.stats()["policy"] == rec.policy
    with RecorderProcess(tmp_path / "any.mcap", CONTRACT, {}) as other:
        assert os.sched_getaffinity(other.pid) == set(allowed)  # None: the parent's CPUs
    with LogReader(path) as log:
        assert log.run_metadata()["recorder_process"] == rec.policy


def test_the_recorder_process_rotates_into_complete_files(tmp_path: Path) -> None:
    """rotate_bytes / rotate_s as RotatingRecorder: STEM-000.mcap, ... each a complete log with the
    DBC and its rotation index; every frame in exactly one file; an earlier series is removed."""
    from bridge.mcap_log.rotate import part_path, recording_files, rotation_metadata

    series = tmp_path / "run.mcap"
    stale = part_path(series, 99)
    stale.write_bytes(b"old")
    frames = _stream(6000)
    with RecorderProcess(series, CONTRACT, {"run": "rot"}, source=TAP, rotate_bytes=160 * 1024) as rec:
        assert rec.source_address is not None
        tap = FrameTapSender(rec.source_address)
        for i, msg in enumerate(frames):
            tap.send(msg)
            if i % 300 == 0:
                time.sleep(0.03)
        rec.controller_state(time.time_ns(), counter=1, y_m=0.0)
        tap.close()
        time.sleep(0.1)
    assert rec.completed and rec.stats()["process"]["socket_drops"] == 0, rec.outcome()
    files = recording_files(series)
    assert len(files) >= 3 and files == rec.files and rec.path == os.fspath(files[-1]) and not stale.exists()
    total = 0
    for i, f in enumerate(files):
        with LogReader(f) as log:
            assert log.complete and log.dbc_text() == CONTRACT.dbc_text and log.run_metadata()["run"] == "rot"
            rot = rotation_metadata(log.run_metadata())
            assert rot is not None and rot["index"] == i and rot["first"] == "run-000.mcap"
            total += log.topics()[S.TOPIC_CAN_RX]
    assert total == len(frames)
    with pytest.raises(LogInitializationError, match="rotate_bytes"):
        RecorderProcess(series, CONTRACT, {}, rotate_bytes=100)


def test_frames_sent_from_this_host_are_tx_only_for_the_kinds_the_node_sends(tmp_path: Path) -> None:
    """On SocketCAN every frame sent by a socket of this host arrives flagged as local - the plant's
    sensors on the same host too: ``tx_kinds`` says which of them the recording node sent."""
    encs = Encoder(CONTRACT, corner=0)
    frames = [encs.sensor(k, 0.0, 0.0) if k % 2 else encs.damper_command(k, 0.0, 0.0) for k in range(200)]
    for tx_kinds, want_tx in ((("DAMPER_CMD", "CTRL_STATUS"), 100), (None, 200)):
        path = tmp_path / f"dir-{want_tx}.mcap"
        with RecorderProcess(path, CONTRACT, {}, source=TAP, tx_kinds=tx_kinds) as rec:
            assert rec.source_address is not None
            tap = FrameTapSender(rec.source_address)
            for msg in frames:
                tap.send(msg, "local")
            tap.send(frames[1], "rx")  # from the wire: rx whatever its kind
            tap.close()
            time.sleep(0.1)
        with LogReader(path) as log:
            tx = [msg.arbitration_id for d, msg in log.frames() if d == "tx"]
            assert len(tx) == want_tx and log.topics()[S.TOPIC_CAN_RX] == 201 - want_tx
            if tx_kinds is not None:
                assert set(tx) == {CONTRACT.frame_id("DAMPER_CMD", 0)}
    with pytest.raises(LogInitializationError, match="NO_SUCH_KIND"):
        RecorderProcess(tmp_path / "x.mcap", CONTRACT, {}, source=TAP, tx_kinds=("NO_SUCH_KIND",))
