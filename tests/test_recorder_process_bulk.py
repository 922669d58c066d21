"""The recorder process's bulk paths equal the per-object ones: protobuf bytes, decoding, MCAP files."""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from bridge.codec import DamperCommandFrame, Decoder, Encoder, Reject, SensorFrame, StatusFrame
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, recover
from bridge.mcap_log import schemas as S
from bridge.mcap_log.bulkdecode import REJECT_NAMES, BulkDecoder
from bridge.mcap_log.bulkwriter import BulkWriter
from bridge.mcap_log.protobulk import ColumnSpec, encode_records, max_record_bytes, string_table
from bridge.mcap_log.recorder import register_channels
from bridge.vocab import DamperMode

CONTRACT = load_contract()


def _records(buf: np.ndarray, offsets: np.ndarray) -> list[tuple[int, int, int, bytes]]:
    """(channel, log time, publish time, data) of each MCAP Message record at ``offsets``."""
    out = []
    raw = buf.tobytes()
    for o in offsets.tolist():
        op, length, ch, seq, log, pub = struct.unpack_from("<BQHIQQ", raw, o)
        assert op == 0x05 and seq == 0
        out.append((ch, log, pub, raw[o + 31: o + 9 + length]))
    return out


def _encode(spec: ColumnSpec, values: np.ndarray, present: np.ndarray, blob: np.ndarray,
            blob_len: np.ndarray, strings: list[str]) -> list[tuple[int, int, int, bytes]]:
    n = len(values)
    table, lens = string_table(strings)
    buf = np.zeros(n * max_record_bytes(spec, blob.shape[1], table.shape[1]), dtype=np.uint8)
    offsets = np.zeros(n, dtype=np.int64)
    ch = np.arange(n, dtype=np.int64) % 3 + 1
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 1000
    end = encode_records(buf, 0, ch, t, t + 7, spec.numbers, spec.kinds, values, present, blob, blob_len,
                         table, lens, offsets)
    assert end <= len(buf)
    recs = _records(buf, offsets)
    assert [r[0] for r in recs] == ch.tolist() and [r[1] for r in recs] == t.tolist()
    assert [r[2] for r in recs] == (t + 7).tolist()
    return recs


def test_can_frames_encode_as_serialize_to_string() -> None:
    rng = np.random.default_rng(7)
    spec = ColumnSpec.of(S.CanFrame.DESCRIPTOR)
    n = 600
    values, present = spec.empty(n)
    col = spec.index
    cols = {"timestamp_ns": rng.integers(0, 2**62, n), "id": rng.integers(0, 2**29, n),
            "dlc": rng.integers(0, 65, n), "direction": rng.integers(0, 3, n),
            "channel": rng.integers(0, 3, n), "sim_time_ns": rng.integers(-(2**40), 2**40, n)}
    flags = ("is_extended", "is_fd", "is_error", "is_remote", "bitrate_switch", "error_state_indicator")
    for flag in flags:
        cols[flag] = rng.integers(0, 2, n)
    cols["id"][:50] = 0  # zero fields are left out, as proto3 does
    cols["sim_time_ns"][:20] = 0  # an optional 0 that is present is written
    for name, v in cols.items():
        values[:, col[name]] = v
    present[:, col["sim_time_ns"]] = rng.integers(0, 2, n)
    present[:20, col["sim_time_ns"]] = 1
    blob = rng.integers(0, 256, (n, 64)).astype(np.uint8)
    strings = ["", "vcan0", "can1"]
    recs = _encode(spec, values, present, blob, cols["dlc"].astype(np.int64), strings)
    for i, (_, _, _, data) in enumerate(recs):
        fields = {k: (bool(v[i]) if k in flags else int(v[i])) for k, v in cols.items()
                  if k not in ("channel", "sim_time_ns")}
        msg = S.CanFrame(**fields, data=bytes(blob[i, : cols["dlc"][i]]), channel=strings[cols["channel"][i]])
        if present[i, col["sim_time_ns"]]:
            msg.sim_time_ns = int(cols["sim_time_ns"][i])
        assert data == msg.SerializeToString(), i
        assert S.CanFrame.FromString(data) == msg


def test_decoded_signals_encode_as_serialize_to_string() -> None:
    rng = np.random.default_rng(8)
    n = 300
    floats = np.concatenate([rng.normal(size=n - 4), [0.0, -0.0, float("nan"), float("inf")]])
    for cls, ints, dbls, strs in (
        (S.SensorSignals, ("corner", "counter", "alive", "velocity_valid"),
         ("displacement_m", "velocity_mps"), {}),
        (S.DamperCommand, ("corner", "counter_echo", "alive"), ("current1_a", "current2_a"),
         {"mode": [m.name for m in DamperMode]}),
        (S.StatusSignals, ("corner", "state", "faults", "overruns", "alive"), (),
         {"kind": ["CTRL_STATUS", "X"]}),
    ):
        spec = ColumnSpec.of(cls.DESCRIPTOR)
        values, present = spec.empty(n)
        col = spec.index
        expect: list[dict[str, Any]] = [{"timestamp_ns": 10**18 + i} for i in range(n)]
        values[:, col["timestamp_ns"]] = [e["timestamp_ns"] for e in expect]
        for name in ints:
            v = rng.integers(0, 2 if name == "velocity_valid" else 70000, n)
            values[:, col[name]] = v
            for i in range(n):
                expect[i][name] = bool(v[i]) if name == "velocity_valid" else int(v[i])
        for name in dbls:
            v = rng.permutation(floats)
            values[:, col[name]] = v.view(np.int64)
            for i in range(n):
                expect[i][name] = float(v[i])
        (sname, table), = strs.items() if strs else ((None, [""]),)
        if sname is not None:
            idx = rng.integers(0, len(table), n)
            values[:, col[sname]] = idx
            for i in range(n):
                expect[i][sname] = table[idx[i]]
        present[:, col["sim_time_ns"]] = 1
        recs = _encode(spec, values, present, np.zeros((1, 1), np.uint8), np.zeros(1, np.int64), table)
        for i, (_, _, _, data) in enumerate(recs):
            msg = cls(**expect[i], sim_time_ns=0)
            assert data == msg.SerializeToString(), (cls, i)


def _stream() -> list[can.Message]:
    """Frames of every kind and corner, with every way of being rejected."""
    rng = np.random.default_rng(3)
    encs = [Encoder(CONTRACT, corner=c) for c in range(4)]
    out: list[can.Message] = []
    for k in range(400):
        enc = encs[k % 4]
        choice = k % 9
        if choice < 3:
            msg = enc.sensor(k, float(rng.uniform(-0.05, 0.05)), None if k % 5 == 0 else float(rng.normal()))
        elif choice < 5:
            msg = enc.damper_command(k, float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)),
                                     list(DamperMode)[k % len(DamperMode)])
        elif choice == 5:
            msg = enc.status("CTRL_STATUS" if k % 2 else "PLANT_STATUS", k % 5, k % 512, k * 37)
        else:
            msg = enc.sensor(k, 0.001, 0.0)
        r = k % 23
        if r == 1:
            msg.data[3] ^= 0x40  # bad CRC
        elif r == 2:
            msg.data = msg.data[:7]  # wrong length
            msg.dlc = 7
        elif r == 3:
            msg.arbitration_id = 0x7F0  # unknown id
        elif r == 4:
            msg.is_remote_frame = True
        elif r == 5:
            msg.is_error_frame = True
        elif r == 6:
            msg.is_extended_id = True
        out.append(msg)
        if k % 31 == 0:
            out.append(out[-1])  # a repeat
        if k % 37 == 0:
            enc.sensor(0, 0.0)  # a skipped alive counter
            enc.sensor(0, 0.0)
    return out


@pytest.mark.parametrize("max_delta", [1, 3])
def test_bulk_decoder_equals_the_decoder_frame_for_frame(max_delta: int) -> None:
    frames = _stream()
    ref = Decoder(CONTRACT, max_delta_counter=max_delta)
    bulk = BulkDecoder(CONTRACT, max_delta_counter=max_delta)
    modes = list(DamperMode)
    n = len(frames)
    data = np.zeros((n, 64), dtype=np.uint8)
    for i, m in enumerate(frames):
        data[i, : len(m.data)] = np.frombuffer(bytes(m.data), dtype=np.uint8)
    cols = [np.array([getattr(m, a) for m in frames]) for a in
            ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame")]
    length = np.array([len(m.data) for m in frames], dtype=np.int64)
    half = n // 2  # two batches: the alive-counter state carries over
    parts = [bulk.decode(*(c[s] for c in cols), length[s], data[s]) for s in (slice(0, half), slice(half, n))]
    reject = np.concatenate([p[0] for p in parts])
    ints = np.concatenate([p[1] for p in parts])
    floats = np.concatenate([p[2] for p in parts])
    kinds = bulk.kind_of(cols[0])
    seen = set()
    for i, m in enumerate(frames):
        r, f = ref.decode(m)
        assert REJECT_NAMES[reject[i]] == r.name, (i, r)
        seen.add(r)
        if f is None:
            continue
        if isinstance(f, SensorFrame):
            assert kinds[i] == 0
            got = (int(ints[i, 0]), int(ints[i, 1]), float(floats[i, 0]), bool(ints[i, 2]), int(ints[i, 5]))
            assert got == (f.corner, f.counter, f.displacement_m, f.velocity_valid, f.alive)
            assert (np.isnan(floats[i, 1]) if f.velocity_mps is None else floats[i, 1] == f.velocity_mps)
        elif isinstance(f, DamperCommandFrame):
            assert kinds[i] == 1
            got = (int(ints[i, 0]), int(ints[i, 1]), modes[ints[i, 2]], float(floats[i, 0]),
                   float(floats[i, 1]), int(ints[i, 5]))
            assert got == (f.corner, f.counter_echo, f.mode, f.current1_a, f.current2_a, f.alive)
        else:
            assert isinstance(f, StatusFrame) and kinds[i] == 2
            assert (int(ints[i, 0]), int(ints[i, 1]), int(ints[i, 2]), int(ints[i, 3]),
                    "PLANT_STATUS" if ints[i, 4] else "CTRL_STATUS", int(ints[i, 5])) == (
                        f.corner, f.state, f.faults, f.overruns, f.kind, f.alive)
    assert bulk.lost == ref.lost
    assert {Reject.OK, Reject.BAD_CRC, Reject.WRONG_DLC, Reject.UNKNOWN_ID, Reject.COUNTER_REPEATED} <= seen
    assert bulk.reject_counts() == {r.name: ref.counts[r] for r in Reject if r.name in REJECT_NAMES}


def _bulk_file(path: Path, n: int) -> list[bytes]:
    """A BulkWriter file with ``n`` CanFrames in bulk plus single messages; returns the payloads."""
    spec = ColumnSpec.of(S.CanFrame.DESCRIPTOR)
    with open(path, "wb") as fh:
        w = BulkWriter(fh, chunk_size=4096)
        w.start("x-mrhil", "test")
        channels = register_channels(w)  # type: ignore[arg-type]
        w.add_metadata("mrhil", {"k": "v"})
        w.add_attachment(1, 2, "mrhil.dbc", "text/x-dbc", CONTRACT.dbc_text.encode())
        payloads = []
        for start in range(0, n, 100):
            m = min(100, n - start)
            values, present = spec.empty(m)
            t = 10**18 + (start + np.arange(m, dtype=np.int64)) * 1000
            values[:, spec.index["timestamp_ns"]] = t
            values[:, spec.index["id"]] = 0x110
            values[:, spec.index["dlc"]] = 8
            blob = np.full((m, 8), start % 256, dtype=np.uint8)
            table, lens = string_table([""])
            buf, pos = w.reserve(m * max_record_bytes(spec, 8, 1))
            offsets = np.zeros(m, dtype=np.int64)
            ch = np.full(m, channels[S.TOPIC_CAN_RX], dtype=np.int64)
            end = encode_records(buf, pos, ch, t, t, spec.numbers, spec.kinds, values, present, blob,
                                 np.full(m, 8, np.int64), table, lens, offsets)
            payloads += [r[3] for r in _records(buf, offsets)]
            w.commit(end, offsets, ch, t)
            ev = S.Log(level=2, message=f"batch {start}", name="test").SerializeToString()
            w.add_message(channels[S.TOPIC_EVENTS], 10**18 + start * 1000, ev, 10**18)
        w.finish()
    return payloads


def test_bulk_writer_files_read_everywhere(tmp_path: Path) -> None:
    path = tmp_path / "bulk.mcap"
    payloads = _bulk_file(path, 1000)
    with open(path, "rb") as fh:  # the mcap library, through the summary and the message indexes
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 1010 and len(summary.chunk_indexes) > 3
        got = [m.data for _, ch, m in reader.iter_messages(topics=[S.TOPIC_CAN_RX], log_time_order=True)]
        assert got == payloads
    with LogReader(path) as log:  # ours
        assert log.complete and log.topics()[S.TOPIC_CAN_RX] == 1000 and log.topics()[S.TOPIC_EVENTS] == 10
        assert log.run_metadata() == {"k": "v"} and log.dbc_text() == CONTRACT.dbc_text
        frames = list(log.frames())
        assert len(frames) == 1000 and frames[0][0] == "rx" and frames[0][1].data == bytes(8)
    cut = tmp_path / "cut.mcap"  # killed mid-run: no summary; recover reads the chunks written
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    with LogReader(cut) as log:
        assert not log.complete and 0 < log.topics()[S.TOPIC_CAN_RX] < 1000
    report = recover(cut, tmp_path / "fixed.mcap")
    assert 0 < report.messages_recovered < 1010 and report.messages_by_topic[S.TOPIC_CAN_RX] > 0


def test_bulk_writer_uncompressed_and_refuses_unknown_compression(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="brotli"):
        BulkWriter(io.BytesIO(), compression="brotli")
    buf = io.BytesIO()
    w = BulkWriter(buf, compression="none")
    w.start("", "")
    ch = w.register_channel("/t", "protobuf", w.register_schema("s", "protobuf", b""))
    w.add_message(ch, 5, b"abc", 6)
    w.finish()
    reader = make_reader(io.BytesIO(buf.getvalue()))
    assert [(m.log_time, m.publish_time, m.data) for _, _, m in reader.iter_messages()] == [(5, 6, b"abc")]
