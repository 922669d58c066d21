"""Every reader (replay, view, export, import, recover) on damaged, foreign and garbage input
(issue #11): a one-line error that names the file and the problem (exit 1), or - where the command can
go on - damaged chunks skipped and counted. Never a traceback, never an "internal error".

Inputs: a controller log with one corrupted zstd chunk, a foreign MCAP whose mrhil topics carry a
JSON channel (written with the mcap library), log times just past and just below 2^63 ns, random
bytes, an empty file; for import random and empty .blf / .log / .asc files.

Before: the corrupted chunk crashed ``replay --controller``, ``view`` and ``export``; the foreign MCAP
crashed ``replay`` / ``export`` (AttributeError); huge log times crashed ``view`` (OverflowError);
a random or empty BLF crashed ``import``.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from test_controller_replay import CFG, record_run

from bridge.cli import main

_CHUNK = 0x06
_FOOTER = 0x02


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("damaged")
    good = d / "good.mcap"
    record_run(good, CFG)
    out = {"good": good}
    out["corrupt"] = _corrupt_one_chunk(good, d / "corrupt.mcap")
    out["foreign"] = _foreign(d / "foreign.mcap")
    out["past_int64"] = _retimed(good, d / "past_int64.mcap", 2**63)
    out["near_int64"] = _retimed(good, d / "near_int64.mcap", 2**63 - 10**9)
    (d / "random.mcap").write_bytes(os.urandom(5000))
    out["random"] = d / "random.mcap"
    (d / "empty.mcap").write_bytes(b"")
    out["empty"] = d / "empty.mcap"
    return out


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, offset, body length) of the data section's records, up to the footer."""
    out, pos = [], 8
    while pos < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((op, pos, length))
        pos += 9 + length
        if op == _FOOTER:
            break
    return out


def _corrupt_one_chunk(src: Path, dst: Path) -> Path:
    """``src`` with 50 bytes inside the compressed records of its middle chunk flipped (CRC and zstd fail)."""
    data = bytearray(src.read_bytes())
    chunks = [r for r in _records(bytes(data)) if r[0] == _CHUNK]
    assert len(chunks) >= 3
    _, pos, _ = chunks[len(chunks) // 2]
    at = pos + 9 + 8 + 8 + 8 + 4  # start, end, uncompressed size, CRC
    at += 4 + struct.unpack_from("<I", data, at)[0] + 8  # compression name, records length
    for i in range(at + 10, at + 60):
        data[i] ^= 0xA5
    dst.write_bytes(bytes(data))
    return dst


def _foreign(dst: Path) -> Path:
    with open(dst, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="someone else")
        sid = w.register_schema("Foo", "jsonschema", b'{"type": "object"}')
        topics = ("/can/rx", "/can/tx", "/plant/state", "/controller/state", "/events", "/controller/events")
        for topic in topics:
            cid = w.register_channel(topic, "json", sid)
            for k in range(5):
                w.add_message(cid, (k + 1) * 10**9, json.dumps({"a": k}).encode(), (k + 1) * 10**9)
        w.finish()
    return dst


def _retimed(src: Path, dst: Path, base: int) -> Path:
    """``src`` with every log time moved to ``base + k`` ns (k: its rank), publish times alike."""
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start("x-mrhil", "test")
        sids = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        cids = {c.id: w.register_channel(c.topic, c.message_encoding, sids.get(c.schema_id, 0), c.metadata)
                for c in summary.channels.values()}
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for k, (_, ch, msg) in enumerate(reader.iter_messages()):
            w.add_message(cids[ch.id], base + k * 1000, msg.data, base + k * 1000)
        w.finish()
    return dst


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(args)
    out, err = capsys.readouterr()
    text = out + err
    assert "Traceback" not in text and "internal error" not in text, text
    return rc, out, err


def _one_line_error(err: str, name: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "error:" in lines[0] and name in lines[0], err
    return lines[0]


def _commands(path: Path, tmp: Path) -> dict[str, list[str]]:
    return {
        "replay --controller": ["replay", str(path), "--controller"],
        "replay --bus": ["replay", str(path), "--bus", "virtual:damaged-replay", "--speed", "0"],
        "view": ["view", str(path), "--out", str(tmp / f"{path.stem}.rrd")],
        "export": ["record", "--export", str(path), "--out", str(tmp / f"{path.stem}.log")],
    }


@pytest.mark.parametrize("kind", ["foreign", "past_int64", "random", "empty"])
@pytest.mark.parametrize("command", ["replay --controller", "replay --bus", "view", "export"])
def test_unusable_logs_are_one_line_errors(logs: dict[str, Path], tmp_path: Path, kind: str, command: str,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    path = logs[kind]
    rc, _, err = _cli(_commands(path, tmp_path)[command], capsys)
    assert rc == 1, err
    line = _one_line_error(err, path.name)
    why = {"foreign": "foreign MCAP", "past_int64": "absurd log time", "random": "not an MCAP file",
           "empty": "not an MCAP file"}[kind]
    assert why in line, line
    assert not (tmp_path / f"{path.stem}.log").exists() and not (tmp_path / f"{path.stem}.rrd").exists()


@pytest.mark.parametrize("command", ["replay --bus", "view", "export"])
def test_a_corrupted_chunk_is_skipped_and_counted(logs: dict[str, Path], tmp_path: Path, command: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _cli(_commands(logs["corrupt"], tmp_path)[command], capsys)
    assert rc == 0, err
    text = out + err
    assert "damaged" in text, text
    if command == "replay --bus":
        assert "1 damaged chunk(s)" in text
    if command == "export":
        assert "1 damaged chunk(s) skipped" in err
        good = _cli(_commands(logs["good"], tmp_path)["export"], capsys)[1]
        n_good, n_cut = (int(t.split("exported ")[1].split()[0]) for t in (good, out))
        assert 0 < n_cut < n_good  # what survived, not everything and not nothing


def test_replay_through_the_controller_of_a_corrupted_log(logs: dict[str, Path],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """The damaged chunk's frames are missing, so the replay diverges (exit 1) - and says the log is
    damaged; no crash."""
    rc, out, err = _cli(["replay", str(logs["corrupt"]), "--controller"], capsys)
    assert rc == 1 and "divergence" in out and "damaged" in err, out + err
    rc, out, _ = _cli(["replay", str(logs["good"]), "--controller"], capsys)
    assert rc == 0 and "bit-identical" in out


def test_log_times_just_below_int64_still_read(logs: dict[str, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    for command, argv in _commands(logs["near_int64"], tmp_path).items():
        if command == "replay --controller":
            continue  # the retimed log no longer matches its controller: a divergence, tested above
        rc, _, err = _cli(argv, capsys)
        assert rc == 0, (command, err)


@pytest.mark.parametrize("kind", ["corrupt", "foreign", "past_int64", "random", "empty"])
def test_recover_names_each_case(logs: dict[str, Path], tmp_path: Path, kind: str,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli.record import EXIT_INTACT, EXIT_RECOVERED, EXIT_UNRECOVERABLE

    out_path = tmp_path / "fixed.mcap"
    rc, out, _ = _cli(["record", "--recover", str(logs[kind]), "--out", str(out_path)], capsys)
    expected = {"corrupt": EXIT_RECOVERED, "foreign": EXIT_INTACT, "past_int64": EXIT_INTACT,
                "random": EXIT_UNRECOVERABLE, "empty": EXIT_UNRECOVERABLE}[kind]
    assert rc == expected, out
    assert logs[kind].name in out
    assert out_path.exists() == (expected == EXIT_RECOVERED)


@pytest.mark.parametrize("suffix", [".blf", ".log", ".asc"])
@pytest.mark.parametrize("content", ["random", "empty"])
def test_import_of_garbage_is_a_one_line_error(tmp_path: Path, suffix: str, content: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / f"{content}{suffix}"
    src.write_bytes(os.urandom(3000) if content == "random" else b"")
    out = tmp_path / "out.mcap"
    rc, _, err = _cli(["record", "--import", str(src), "--out", str(out)], capsys)
    assert rc == 1
    _one_line_error(err, src.name)
    assert sorted(p.name for p in tmp_path.iterdir()) == [src.name]  # nothing written
