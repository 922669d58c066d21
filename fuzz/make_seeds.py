"""Write the small valid seed inputs of each fuzz target into ``fuzz/corpus/<target>/seed-*``.

    .venv/bin/python fuzz/make_seeds.py          # (re)writes the seeds; fuzzer finds are left alone

Seeds (none has an ``.mcap`` suffix: the repository ignores ``*.mcap``):

* decoder: frame sequences in the input format of ``targets.frames_from_bytes`` -- a valid SENSOR run,
  commands and heartbeats, a bad CRC, short and long payloads, an unknown and an extended id, remote,
  error and FD frames;
* mcap: a log written by the real ``Recorder`` (raw frames, decoded signals, plant/controller state,
  a controller event) and a copy cut in half (a crash); minimal logs written with ``mcap.Writer``
  (zstd, lz4, uncompressed, unchunked) and a foreign one (a JSON channel, an unknown protobuf
  schema, a schema-less channel);
* formats: the frames of a small log exported to ``.log``, ``.asc`` and ``.blf`` (the leading
  selector byte picks the suffix, as ``targets.formats_target`` reads it).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import can

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

from bridge.codec import DamperMode, Encoder  # noqa: E402
from bridge.contract import load_contract  # noqa: E402
from bridge.vocab import ControllerEventKind  # noqa: E402

CORPUS = HERE / "corpus"


def frame_record(msg: can.Message, known: list[int], fix_crc: bool = False) -> bytes:
    """One frame in the ``frames_from_bytes`` format (inverse of its parser)."""
    fid = msg.arbitration_id
    data = bytes(msg.data)
    flags = (4 * msg.is_extended_id) | (8 * msg.is_remote_frame) | (16 * msg.is_error_frame)
    flags |= (32 * msg.is_fd) | (64 * fix_crc)
    if fid in known and not msg.is_extended_id:
        head = bytes([flags | 3, known.index(fid)])
    elif fid <= 0x7FF:
        head = bytes([flags | 1]) + fid.to_bytes(2, "little")
    else:
        head = bytes([flags | 2]) + fid.to_bytes(4, "little")
    return head + bytes([len(data)]) + data + bytes([len(data) % 16])


def decoder_seeds() -> dict[str, bytes]:
    c = load_contract()
    known = sorted(c.by_frame_id)
    enc = Encoder(c, corner=0)
    sensor = [enc.sensor(k, 0.01 * k, -0.1 * k) for k in range(6)]
    bad = enc.sensor(6, 0.05, 0.2)
    bad.data[0] ^= 0xFF
    cmd = [enc.damper_command(k, 0.5, -1.0, DamperMode.ACTIVE) for k in range(3)]
    status = [enc.status("PLANT_STATUS", 2, 0, 0), enc.status("CTRL_STATUS", 2, 3, 1)]
    rec = lambda ms, fix=False: b"".join(frame_record(m, known, fix) for m in ms)  # noqa: E731
    odd = [
        can.Message(arbitration_id=known[0], data=b"\x00" * 3, is_extended_id=False),
        can.Message(arbitration_id=known[0], data=b"\x00" * 12, is_extended_id=False, is_fd=True),
        can.Message(arbitration_id=0x7FF, data=b"\xff" * 8, is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF, data=b"\x01" * 8, is_extended_id=True),
        can.Message(arbitration_id=known[0], is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=known[0], is_error_frame=True, data=b"\x00" * 8, is_extended_id=False),
    ]
    return {
        "seed-sensor-run": rec(sensor),
        "seed-sensor-badcrc": rec([*sensor[:3], bad, *sensor[3:]]),
        "seed-commands-status": rec(cmd + status),
        "seed-fixcrc-random": rec([can.Message(arbitration_id=sensor[0].arbitration_id, is_extended_id=False,
                                               data=bytes([0, k, 0xFF, 0x7F, 0x00, 0x80, k, 0xFF]))
                                   for k in range(4)], True),
        "seed-odd-frames": rec(odd),
    }


def write_log(path: Path, with_dbc: bool, compression: str = "zstd", chunk_size: int = 2048,
              n: int = 12) -> None:
    from bridge.mcap_log import Recorder

    c = load_contract()
    enc = Encoder(c, corner=0)
    from bridge.codec import Decoder

    dec = Decoder(c)
    with Recorder(path, c if with_dbc else None, metadata={"seed": "fuzz"}, chunk_size=chunk_size,
                  compression=compression, flush_interval_s=10.0) as rec:
        for k in range(n):
            t = 1_000_000_000 + k * 10_000_000
            msg = enc.sensor(k, 0.001 * k, 0.01 * k)
            msg.timestamp = t / 1e9
            rec.frame(msg, "rx")
            _, f = dec.decode(msg)
            rec.sensor(t, f)
            cmd = enc.damper_command(k, 0.1, 0.2, DamperMode.ACTIVE)
            cmd.timestamp = t / 1e9 + 1e-4
            rec.frame(cmd, "tx")
            rec.plant_state(t, y_m=0.001 * k, z_mps=0.01 * k)
            rec.controller_state(t, counter=k, y_m=0.001 * k, latency_ns=1000)
        rec.controller_event(1_000_000_000, ControllerEventKind.SUPERSEDED, 3, "seed")


def minimal_log(compression: str, chunked: bool = True, foreign: bool = False) -> bytes:
    """A few-KB MCAP written with ``mcap.Writer``: raw frames on ``/can/rx`` (``mrhil.CanFrame``, tiny
    schema data: the reader decodes known names with the compiled classes), a controller event, and
    with ``foreign`` a JSON channel and a protobuf channel of an unknown schema (a foreign MCAP)."""
    import io

    from mcap.writer import CompressionType, Writer

    from bridge.mcap_log import schemas as S

    buf = io.BytesIO()
    w = Writer(buf, chunk_size=512, compression=CompressionType[compression.upper()], use_chunking=chunked)
    w.start(profile="", library="mrhil-fuzz-seed")
    can_schema = w.register_schema(name="mrhil.CanFrame", encoding="protobuf", data=b"")
    rx = w.register_channel(topic=S.TOPIC_CAN_RX, message_encoding="protobuf", schema_id=can_schema)
    ev_schema = w.register_schema(name="mrhil.ControllerEvent", encoding="protobuf", data=b"")
    ev = w.register_channel(topic=S.TOPIC_CONTROLLER_EVENTS, message_encoding="protobuf", schema_id=ev_schema)
    enc = Encoder(load_contract(), corner=0)
    for k in range(8):
        msg = enc.sensor(k, 0.001 * k, 0.01 * k)
        frame = S.CanFrame(timestamp_ns=1_000_000_000 + k * 10_000_000, id=msg.arbitration_id, dlc=8,
                           data=bytes(msg.data))
        t = frame.timestamp_ns
        w.add_message(rx, log_time=t, publish_time=t, data=frame.SerializeToString())
    evt = S.ControllerEvent(timestamp_ns=1_000_000_000, kind=1, counter=3, text="seed")
    w.add_message(ev, log_time=1_000_000_000, publish_time=1_000_000_000, data=evt.SerializeToString())
    if foreign:
        js = w.register_schema(name="pose", encoding="jsonschema", data=b'{"type": "object"}')
        jc = w.register_channel(topic="/pose", message_encoding="json", schema_id=js)
        w.add_message(jc, log_time=2_000_000_000, publish_time=2_000_000_000, data=b'{"x": 1}')
        unk = w.register_schema(name="other.Thing", encoding="protobuf", data=b"\x0a\x00")
        uc = w.register_channel(topic=S.TOPIC_CAN_TX, message_encoding="protobuf", schema_id=unk)
        w.add_message(uc, log_time=2_000_000_001, publish_time=2_000_000_001, data=b"\x08\x01")
        nc = w.register_channel(topic="/raw", message_encoding="", schema_id=0)
        w.add_message(nc, log_time=2_000_000_002, publish_time=2_000_000_002, data=b"raw")
    w.add_metadata("mrhil", {"seed": "fuzz"})
    w.add_attachment(1, 1, "note.txt", "text/plain", b"seed")
    w.finish()
    return buf.getvalue()


def mcap_seeds() -> dict[str, bytes]:
    out: dict[str, bytes] = {
        "seed-min-zstd": minimal_log("zstd"),
        "seed-min-lz4": minimal_log("lz4"),
        "seed-min-none": minimal_log("none"),
        "seed-min-unchunked": minimal_log("none", chunked=False),
        "seed-foreign": minimal_log("zstd", foreign=True),
    }
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "recorder.mcap"
        write_log(p, with_dbc=False, n=6)  # a real Recorder log (every mrhil schema registered)
        full = p.read_bytes()
        out["seed-recorder-zstd"] = full
        out["seed-recorder-cut-half"] = full[: len(full) // 2]
    return out


def formats_seeds() -> dict[str, bytes]:
    from bridge.formats import export_frames

    out: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "src.mcap"
        write_log(log, with_dbc=False, n=5)
        for sel, suffix in enumerate((".log", ".asc", ".blf")):
            p = Path(d) / f"x{suffix}"
            export_frames(log, p)
            out[f"seed-export{suffix.replace('.', '-')}"] = bytes([sel]) + p.read_bytes()
    return out


def main() -> int:
    for target, seeds in (("decoder", decoder_seeds()), ("mcap", mcap_seeds()), ("formats", formats_seeds())):
        d = CORPUS / target
        d.mkdir(parents=True, exist_ok=True)
        for name, data in seeds.items():
            (d / name).write_bytes(data)
            print(f"make_seeds: {d / name}: {len(data)} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
