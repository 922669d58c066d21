"""The MCAP recorder: round trip through the plain mcap reader, metadata, DBC attachment, errors."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import can
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bridge.contract import load_contract
from bridge.mcap_log import LogInitializationError, LogReader, Recorder, recover
from bridge.mcap_log import schemas as S


def _frames(n: int) -> list[can.Message]:
    t0 = time.time()
    return [
        can.Message(
            timestamp=t0 + i * 1e-4,
            arbitration_id=0x110 + (i % 4),
            is_extended_id=False,
            data=bytes((i + k) % 256 for k in range(8)),
        )
        for i in range(n)
    ]


def _sensor(counter: int, velocity: float | None) -> SimpleNamespace:
    return SimpleNamespace(
        corner=1,
        counter=counter,
        displacement_m=0.001 * counter,
        velocity_mps=velocity,
        velocity_valid=velocity is not None,
        alive=counter % 15,
    )


def test_round_trip_with_plain_mcap_reader(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    frames = _frames(500)
    t0 = time.time_ns()
    meta = {"config": {"h": 0.001}, "gains": {"K1": -1.5, "K2": 2.0}, "q": [0.98, 0.97]}
    contract = load_contract()
    with Recorder(path, contract, metadata=meta) as rec:
        for i, msg in enumerate(frames):
            rec.frame(msg, direction="rx" if i % 2 == 0 else "tx")
        rec.sensor(t0, _sensor(7, None))
        rec.sensor(t0 + 1, _sensor(8, -0.25))
        cmd = SimpleNamespace(
            corner=1,
            counter_echo=8,
            current1_a=0.5,
            current2_a=-1.25,
            mode=SimpleNamespace(name="ACTIVE"),
            alive=3,
        )
        rec.command(t0 + 2, cmd)
        rec.plant_state(
            t0 + 3,
            step=42,
            y_m=0.01,
            z_mps=-0.2,
            x_m=0.03,
            road_m=0.02,
            u1=1.0,
            u2=-2.0,
            current1_a=0.1,
            current2_a=0.2,
            fail_safe=True,
        )
        rec.controller_state(
            t0 + 4,
            counter=8,
            y_m=0.01,
            z_mps=-0.2,
            z_source="estimator",
            u1=1.0,
            u2=-2.0,
            current1_raw_a=6.0,
            current2_raw_a=0.2,
            current1_a=5.0,
            current2_a=0.2,
            clipped=True,
            mode="ACTIVE",
            state="ACTIVE",
            faults=5,
            latency_ns=123_456,
        )
        rec.event(t0 + 5, "warning", "safety", "sensor stale")
    assert not path.with_name("run.mcap.part").exists()
    assert rec.dropped == 0 and rec.rejected == 0 and not rec.failed
    assert rec.written == 500 + 6

    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        by_topic: dict[str, list] = {}
        for _schema, channel, message, proto in reader.iter_decoded_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message.log_time, proto))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}

    rx = [p for _, p in by_topic[S.TOPIC_CAN_RX]]
    tx = [p for _, p in by_topic[S.TOPIC_CAN_TX]]
    assert len(rx) == 250 and len(tx) == 250
    for i, proto in enumerate(rx + tx):
        src = frames[2 * i] if i < 250 else frames[2 * (i - 250) + 1]
        assert proto.id == src.arbitration_id
        assert bytes(proto.data) == bytes(src.data)
        assert proto.dlc == 8
        assert abs(proto.timestamp_ns - src.timestamp * 1e9) < 1_000
    assert all(p.direction == S.Direction.Value("TX") for p in tx)

    s7, s8 = (p for _, p in by_topic[S.TOPIC_SENSOR])
    assert s7.counter == 7 and not s7.velocity_valid and math.isnan(s7.velocity_mps)
    assert s8.velocity_mps == -0.25 and s8.velocity_valid
    (c,) = (p for _, p in by_topic[S.TOPIC_COMMAND])
    assert c.mode == "ACTIVE" and c.current2_a == -1.25 and c.counter_echo == 8
    (pl,) = (p for _, p in by_topic[S.TOPIC_PLANT])
    assert pl.step == 42 and pl.fail_safe and pl.u2 == -2.0
    (ct,) = (p for _, p in by_topic[S.TOPIC_CONTROLLER])
    assert ct.current1_raw_a == 6.0 and ct.current1_a == 5.0 and ct.clipped and ct.latency_ns == 123_456
    (ev,) = (p for _, p in by_topic[S.TOPIC_EVENTS])
    assert ev.level == 3 and ev.name == "safety" and ev.message == "sensor stale"
    assert ev.timestamp.seconds * 1_000_000_000 + ev.timestamp.nanos == t0 + 5

    run = metadata["mrhil"]
    assert run["software_version"]
    assert run["gains"] == '{"K1": -1.5, "K2": 2.0}'
    assert run["q"] == "[0.98, 0.97]"
    assert attachments["mrhil.dbc"].data.decode() == contract.dbc_text

    with LogReader(path) as log:
        assert log.complete
        assert log.dbc_text() == contract.dbc_text
        got = [m for _, m in log.frames(directions=("rx",))]
        assert [m.arbitration_id for m in got] == [f.arbitration_id for f in frames[::2]]


def test_unwritable_path_is_reported_at_open(tmp_path: Path) -> None:
    bad = tmp_path / "no" / "such" / "dir" / "run.mcap"
    with pytest.raises(LogInitializationError, match=re.escape(str(bad))):
        Recorder(bad, None)


def test_bad_fields_are_counted_not_raised(tmp_path: Path) -> None:
    with Recorder(tmp_path / "r.mcap", None) as rec:
        rec.plant_state(1, step=1, y_mm=3.0)  # misspelt field
        rec.controller_state(2, counter="not a number")
        rec.frame("not a message")  # type: ignore[arg-type]
        rec.event(3, "info", "t", "still fine")
    assert rec.rejected == 2
    assert rec.dropped == 1
    assert "y_mm" in (rec.first_rejection or "")
    assert [m.topic for m in LogReader(tmp_path / "r.mcap")] == [S.TOPIC_EVENTS]


def test_full_queue_drops_and_counts(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "q.mcap", None, queue_size=1)
    n = 20_000
    for msg in _frames(n):
        rec.frame(msg)
    rec.close()
    assert rec.dropped > 0
    assert rec.written + rec.dropped == n
    assert sum(1 for _ in LogReader(tmp_path / "q.mcap")) == rec.written


def test_disk_full_during_run_stops_recorder_without_raising(tmp_path: Path) -> None:
    """A file-size limit makes writes fail with EFBIG mid-run, like a full disk."""
    path = tmp_path / "full.mcap"
    script = textwrap.dedent(
        f"""
        import resource, signal, time, can
        from bridge.mcap_log import Recorder
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        rec = Recorder({str(path)!r}, None)
        resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, 60_000))
        errors = []
        rec._on_error = errors.append
        msg = can.Message(arbitration_id=0x110, data=bytes(range(8)), is_extended_id=False)
        t_end = time.time() + 5
        while not rec.failed and time.time() < t_end:
            for _ in range(200):
                msg.timestamp = time.time()
                rec.frame(msg)          # must never raise
            time.sleep(0.001)
        rec.frame(msg)
        rec.close()
        print("failed", rec.failed, "callback", len(errors), "dropped", rec.dropped)
        print("error", rec.error)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "failed True callback 1" in out.stdout
    assert "full.mcap.part" in out.stdout and "recover" in out.stdout
    assert not path.exists() and path.with_name("full.mcap.part").exists()
    report = recover(path.with_name("full.mcap.part"))
    assert report.messages_recovered > 0
    assert os.path.getsize(report.out_path or "") > 0


def test_full_disk_at_open_is_reported_at_once(tmp_path: Path) -> None:
    path = tmp_path / "tiny.mcap"
    script = textwrap.dedent(
        f"""
        import resource, signal
        from bridge.contract import load_contract
        from bridge.mcap_log import LogInitializationError, Recorder
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        contract = load_contract()
        resource.setrlimit(resource.RLIMIT_FSIZE, (2_000, 2_000))  # the DBC attachment does not fit
        try:
            Recorder({str(path)!r}, contract)
        except LogInitializationError as err:
            print("raised:", err)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "raised: cannot write MCAP log" in out.stdout and "tiny.mcap.part" in out.stdout
    assert not path.exists() and not path.with_name("tiny.mcap.part").exists()


def test_recorder_is_a_can_listener(tmp_path: Path) -> None:
    from bridge.bus import open_bus

    spec = f"virtual:listener_{id(tmp_path)}"
    rx, tx = open_bus(spec), open_bus(spec)
    try:
        with Recorder(tmp_path / "l.mcap", None) as rec:
            notifier = can.Notifier(rx, [rec], timeout=0.05)
            for i in range(50):
                tx.send(can.Message(arbitration_id=0x120, is_extended_id=False, data=bytes([i])))
            deadline = time.monotonic() + 5
            while rec.written + len(rec._queue) < 50 and time.monotonic() < deadline:
                time.sleep(0.01)
            notifier.stop()
    finally:
        rx.shutdown()
        tx.shutdown()
    got = [m.message.data[0] for m in LogReader(tmp_path / "l.mcap").messages([S.TOPIC_CAN_RX])]
    assert got == list(range(50))


def test_controller_events_are_typed_on_their_own_channel(tmp_path: Path) -> None:
    from bridge.mcap_log import ControllerEventRecord
    from bridge.vocab import ControllerEventKind as Kind

    # the proto enum mirrors bridge.vocab name for name
    proto_kinds = {v.name: v.number for v in S.ControllerEvent.DESCRIPTOR.enum_types_by_name["Kind"].values}
    assert proto_kinds == {k.name: int(k) for k in Kind}
    path = tmp_path / "ev.mcap"
    with Recorder(path, load_contract()) as rec:
        rec.controller_event(1_000, Kind.SUPERSEDED, 65535, "behind")
        rec.event(1_500, "info", "controller", "a free-text event")
        rec.controller_event(2_000, Kind.NOTE, 0, "note")
    assert rec.written == 3 and rec.rejected == 0
    with LogReader(path) as reader:
        assert reader.topics()[S.TOPIC_CONTROLLER_EVENTS] == 2
        assert list(reader.controller_events()) == [
            ControllerEventRecord(1_000, Kind.SUPERSEDED, 65535, "behind"),
            ControllerEventRecord(2_000, Kind.NOTE, 0, "note"),
        ]
        assert [e.t_ns for e in reader.controller_events([Kind.SUPERSEDED])] == [1_000]


def test_default_time_base_is_the_wall_clock_and_says_so(tmp_path: Path) -> None:
    """Without a time base: log time = publish time = the call's t_ns; no sim_time_ns where none can be
    derived (no sensor period); the metadata names the base as JSON."""
    import json

    path = tmp_path / "wall.mcap"
    t0 = time.time_ns()
    with Recorder(path, None) as rec:
        rec.sensor(t0, _sensor(3, 0.1))
        rec.plant_state(t0 + 10, step=5, y_m=0.0, sim_time_ns=5_000_000)
        rec.event(t0 + 20, "info", "test", "hello")
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        got = [(c.topic, m.log_time, m.publish_time, p) for _s, c, m, p in reader.iter_decoded_messages()]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["mrhil"]
    assert [(t, lt, pt) for t, lt, pt, _ in got] == [
        (S.TOPIC_SENSOR, t0, t0), (S.TOPIC_PLANT, t0 + 10, t0 + 10), (S.TOPIC_EVENTS, t0 + 20, t0 + 20)]
    sensor, plant, _ = (p for *_, p in got)
    assert not sensor.HasField("sim_time_ns")  # no sensor period given: not derivable
    assert plant.sim_time_ns == 5_000_000  # given explicitly
    base = json.loads(meta["time_base"])
    assert base["log_time"] == "wall" and base["publish_time"] == "wall"
