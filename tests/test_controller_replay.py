"""Replay mode 2: a recorded virtual-bus controller run replays bit for bit; a changed gain diverges."""

from __future__ import annotations

import math
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from bridge.codec import DamperCommandFrame, Decoder, Encoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, Recorder
from controller.config import ControllerConfig
from controller.loop import ControlLoop
from controller.replay import config_metadata, replay_through_controller

CONTRACT = load_contract()
# 20 Hz nominal: 50 ms periods give the reconstructed timeouts a wide margin against scheduling jitter
CFG = ControllerConfig(K1=0.8, K2=1.5, sensor_rate_hz=20.0, timeout_periods=4.0, velocity_source="frame",
                       q=0.98, rate_limit_a_per_s=40.0, degrade_after=2, fail_safe_after=4, recover_after=3)


_Rig = tuple[Any, Any, Recorder, ControlLoop, threading.Event, threading.Thread]


def _recording_loop(path: Path, cfg: ControllerConfig) -> _Rig:
    """A warmed-up loop recording to ``path`` on a fresh virtual channel, its thread not started yet;
    returns (controller bus, sensor bus, recorder, loop, stop event, thread)."""
    from bridge.bus import open_bus

    channel = f"virtual:rp-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(channel, contract=CONTRACT, kinds=("SENSOR",))
    sensor_bus = open_bus(channel, contract=CONTRACT)
    rec = Recorder(str(path), CONTRACT, metadata=config_metadata(cfg))
    loop = ControlLoop(cfg, CONTRACT, ctl_bus, recorder=rec)
    loop.warm_up()
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    return ctl_bus, sensor_bus, rec, loop, stop, th


def record_run(path: Path, cfg: ControllerConfig) -> int:
    """Run the loop with a recorder; a fake sensor sends 40 frames, pauses (timeouts), sends 20 more."""
    ctl_bus, sensor_bus, rec, loop, stop, th = _recording_loop(path, cfg)
    th.start()
    enc, dec = Encoder(CONTRACT, corner=0), Decoder(CONTRACT)
    echoes = 0

    def send(k: int) -> None:
        nonlocal echoes
        y = 0.05 * math.sin(0.3 * k)
        z = None if k % 3 == 0 else 0.015 * math.cos(0.3 * k)  # some frames without velocity
        sensor_bus.send(enc.sensor(k, y, z))
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            msg = sensor_bus.recv(0.05)
            if msg is None:
                continue
            _, frame = dec.decode(msg)
            if isinstance(frame, DamperCommandFrame) and frame.counter_echo == k:
                echoes += 1
                return

    try:
        for k in range(40):
            send(k)
            time.sleep(0.01)
        time.sleep(0.425)  # deadlines at +0.20, 0.25, ... 0.40 s: 5 timeouts, 25 ms from the next
        for k in range(40, 60):
            send(k)
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        stop.set()
        th.join(timeout=10.0)
        rec.close()
        ctl_bus.shutdown()
        sensor_bus.shutdown()
    assert echoes == 60
    return loop.metrics.timeouts


def test_replay_is_bit_identical_and_what_if_diverges(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    live_timeouts = record_run(log, CFG)
    assert live_timeouts >= 4

    report = replay_through_controller(log)
    assert report.config_source == "log metadata" and report.config == CFG
    assert report.sensor_frames == 60
    assert report.timeouts == live_timeouts
    assert report.recorded_commands == report.replayed_commands >= 60 + 4
    assert report.identical, report.summary()
    assert report.matched == report.recorded_commands

    what_if = replay_through_controller(log, changes={"K2": 3.0})
    assert not what_if.identical
    div = what_if.first_divergence
    assert div is not None and div.expected != div.got
    assert div.index < 5 and div.cause == "sensor"
    assert div.expected_fields["counter_echo"] == div.got_fields["counter_echo"]
    assert div.expected_fields["current2_a"] != pytest.approx(div.got_fields["current2_a"])
    assert "first divergence at command #" in what_if.summary()


def test_replay_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli import main

    log = tmp_path / "cli.mcap"
    record_run(log, CFG.replace(K1=0.0))
    assert main(["replay", str(log), "--controller"]) == 0
    assert "bit-identical" in capsys.readouterr().out
    assert main(["replay", str(log), "--controller", "--K1", "2.0"]) == 0  # what-if: divergence expected
    assert "first divergence" in capsys.readouterr().out
    assert main(["replay", str(tmp_path / "nope.mcap"), "--controller"]) == 2


def write_offline_segments(path: Path, segments: list[tuple[str, int, float]]) -> None:
    """A log like ``mrhil hil`` writes: one fresh controller per segment, all frames recorded as rx."""
    import json

    from controller.core import Controller

    base = CFG.replace(sensor_rate_hz=100.0, velocity_source="fractional")
    meta = {**config_metadata(base.replace(K2=segments[-1][2])),
            "segments": json.dumps([{"name": n, "periods": p, "K1": base.K1, "K2": k2}
                                    for n, p, k2 in segments])}
    sensor_enc = Encoder(CONTRACT, corner=0)
    t = 1_700_000_000.0
    k = 0
    with Recorder(str(path), CONTRACT, metadata=meta, blocking=True) as rec:
        for _, periods, k2 in segments:
            ctl = Controller(base.replace(K2=k2), CONTRACT)
            enc, dec = Encoder(CONTRACT, corner=0), Decoder(CONTRACT)
            for _ in range(periods):
                smsg = sensor_enc.sensor(k, 0.05 * math.sin(0.2 * k), None)
                smsg.timestamp = t
                rec.frame(smsg, "rx")
                reject, frame = dec.decode(smsg)
                out = ctl.on_sensor(reject, frame, int(t * 1e9))
                cmsg = ctl.encode(out, enc)
                cmsg.timestamp = t + 1e-4
                rec.frame(cmsg, "rx")  # a bus monitor records every frame as rx
                t += 0.01
                k += 1


def test_segmented_log_replays_each_segment_with_its_own_controller(tmp_path: Path) -> None:
    log = tmp_path / "seg.mcap"
    write_offline_segments(log, [("before", 30, 0.0), ("after", 50, 2.5)])
    report = replay_through_controller(log)
    assert report.segments == ["before", "after"]
    assert report.identical and report.matched == 80, report.summary()
    only = replay_through_controller(log, segment="after", changes={"K2": 1.0})
    assert only.sensor_frames == 50 and not only.identical
    assert only.first_divergence is not None and only.first_divergence.index >= 30
    # without the segment split (one controller for everything) the log does not replay
    from controller.replay import _replay_segment

    with LogReader(log) as reader:
        frames = [m for _, m in reader.frames()]
    sid, cid = CONTRACT.frame_id("SENSOR", 0), CONTRACT.frame_id("DAMPER_CMD", 0)
    whole = _replay_segment([m for m in frames if m.arbitration_id == sid],
                            [m for m in frames if m.arbitration_id == cid], report.config, CONTRACT, 0, 0)
    assert whole.divergence is not None


def test_replay_cli_modes_1_and_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.bus import open_bus
    from bridge.cli import main

    log = tmp_path / "m13.mcap"
    write_offline_segments(log, [("all", 20, 1.0)])
    channel = f"virtual:m1-{uuid.uuid4().hex[:8]}"
    listener = open_bus(channel, contract=CONTRACT)
    try:
        assert main(["replay", str(log), "--bus", channel, "--speed", "0"]) == 0
        got = []
        while (msg := listener.recv(0.2)) is not None:
            got.append(msg.arbitration_id)
    finally:
        listener.shutdown()
    sid, cid = CONTRACT.frame_id("SENSOR", 0), CONTRACT.frame_id("DAMPER_CMD", 0)
    assert got == [sid, cid] * 20  # every recorded frame, in order
    rrd = tmp_path / "m13.rrd"
    assert main(["replay", str(log), "--rerun", str(rrd)]) == 0
    assert rrd.stat().st_size > 0
    assert main(["replay", str(log), "--bus", channel, "--id-map", "garbage"]) == 2
    capsys.readouterr()


def test_timeouts_come_from_the_recorded_commands_not_the_clock(tmp_path: Path) -> None:
    """A live loop that was late (a timeout processed although the next frame's timestamp says it had
    arrived in time) and a window mixing a bad-CRC frame with timeouts replay bit for bit; the
    timestamp-deadline rule alone gets the first case wrong."""
    from controller.core import Controller
    from controller.replay import _replay_segment

    cfg = CFG.replace(sensor_rate_hz=100.0)  # timeout 4 periods = 40 ms
    log = tmp_path / "late.mcap"
    sensor_enc = Encoder(CONTRACT, corner=0)
    ctl = Controller(cfg, CONTRACT)
    enc, dec = Encoder(CONTRACT, corner=0), Decoder(CONTRACT)
    t = 1_700_000_000.0
    with Recorder(str(log), CONTRACT, metadata=config_metadata(cfg), blocking=True) as rec:
        def emit(out: object, t_tx: float) -> None:
            if out is None:  # a frame that brought no new sample in a period already answered
                return
            cmsg = ctl.encode(out, enc)
            cmsg.timestamp = t_tx
            rec.frame(cmsg, "tx")

        for k in range(30):
            if k == 10:  # late loop: two timeouts although frame 10 comes only 10 ms after frame 9
                for i in range(2):  # sent after frame 10's rx timestamp, before the loop read it
                    emit(ctl.on_timeout(int((t + (i + 1) * 2e-5) * 1e9)), t + (i + 1) * 2e-5)
            smsg = sensor_enc.sensor(k, 0.01 * k, 0.1)
            if k == 20:
                smsg.data[0] ^= 0xFF  # bad CRC, then a timeout in the same window
            smsg.timestamp = t
            rec.frame(smsg, "rx")
            reject, frame = dec.decode(smsg)
            emit(ctl.on_sensor(reject, frame, int(t * 1e9)), t + 1e-4)
            if k == 20:
                emit(ctl.on_timeout(int((t + 0.05) * 1e9)), t + 0.05)
                t += 0.05
            t += 0.01
    report = replay_through_controller(log)
    assert report.identical, report.summary()
    assert report.timeouts == 3
    with LogReader(log) as reader:
        frames = [m for _, m in reader.frames()]
    sid, cid = CONTRACT.frame_id("SENSOR", 0), CONTRACT.frame_id("DAMPER_CMD", 0)
    by_clock = _replay_segment([m for m in frames if m.arbitration_id == sid],
                               [m for m in frames if m.arbitration_id == cid], cfg, CONTRACT, 0, 0,
                               timeouts_from="deadline")
    assert by_clock.divergence is not None and by_clock.divergence.index == 10


def test_a_backlog_the_loop_skipped_replays_bit_for_bit(tmp_path: Path) -> None:
    """Frames queued while the loop was not reading (a backlog): live, only the newest of them was
    commanded; the replay runs all of them through its controller, encodes only what was sent, and
    matches every command bit for bit (a changed gain still diverges)."""
    log = tmp_path / "backlog.mcap"
    cfg = CFG.replace(timeout_periods=20.0)
    ctl_bus, sensor_bus, rec, loop, stop, th = _recording_loop(log, cfg)
    enc, dec = Encoder(CONTRACT, corner=0), Decoder(CONTRACT)

    def wait_echo(k: int) -> None:
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            msg = sensor_bus.recv(0.05)
            _, frame = dec.decode(msg) if msg is not None else (None, None)
            if isinstance(frame, DamperCommandFrame) and frame.counter_echo == k:
                return
        raise AssertionError(f"no command echoing {k}")

    def y(k: int) -> float:
        return 0.05 * math.sin(0.3 * k)

    try:
        for k in range(12):  # the backlog: queued before the loop reads, all older than a period
            sensor_bus.send(enc.sensor(k, y(k), 0.01 * k))
        time.sleep(3 * cfg.period_s)
        th.start()
        wait_echo(11)
        for k in range(12, 30):
            sensor_bus.send(enc.sensor(k, y(k), None if k % 4 == 0 else 0.01 * k))
            wait_echo(k)
    finally:
        stop.set()
        th.join(timeout=10.0)
        rec.close()
        ctl_bus.shutdown()
        sensor_bus.shutdown()
    assert loop.metrics.superseded == 11
    report = replay_through_controller(log)
    assert report.identical, report.summary()
    assert report.superseded == 11 and report.replayed_commands == report.recorded_commands
    assert report.recorded_commands >= 19
    what_if = replay_through_controller(log, changes={"K1": 2.0})
    assert not what_if.identical and what_if.first_divergence is not None
