"""MCAP raw frames <-> candump .log, .asc and .blf through python-can's readers and writers."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from bridge.codec import Encoder
from bridge.contract import load_contract
from bridge.formats import FormatError, export_frames, import_frames
from bridge.mcap_log import LogReader, Recorder
from bridge.mcap_log import schemas as S

T0 = 1_700_000_000.0


def _frames() -> list[tuple[str, can.Message]]:
    out = []
    for i in range(60):
        ext = i % 5 == 0
        fd = i % 7 == 3
        n = 12 if fd else (i % 9)
        msg = can.Message(
            timestamp=T0 + i * 0.00125,
            arbitration_id=(0x1ABCDE0 + i) if ext else (0x100 + i),
            is_extended_id=ext,
            is_fd=fd,
            bitrate_switch=fd,
            data=bytes((i * 7 + k) % 256 for k in range(n)),
            channel=0,
        )
        out.append(("tx" if i % 3 == 0 else "rx", msg))
    return out


@pytest.fixture
def mcap_log(tmp_path: Path) -> Path:
    path = tmp_path / "src.mcap"
    with Recorder(path, None) as rec:
        for direction, msg in _frames():
            rec.frame(msg, direction)
    return path


def _key(msg: can.Message) -> tuple:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.is_fd)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_export_then_import_round_trip(mcap_log: Path, tmp_path: Path, suffix: str) -> None:
    out = tmp_path / f"frames{suffix}"
    assert export_frames(mcap_log, out) == 60
    expected = [m for _, m in _frames()]
    back = list(can.LogReader(out))
    assert [_key(m) for m in back] == [_key(m) for m in expected]
    if suffix != ".asc":  # ASC stores times relative to its start
        assert all(abs(b.timestamp - e.timestamp) < 2e-6 for b, e in zip(back, expected, strict=True))
    if suffix in (".asc", ".blf"):  # these formats store the direction
        assert [m.is_rx for m in back] == [d == "rx" for d, _ in _frames()]

    again = tmp_path / f"again{suffix}.mcap"
    report = import_frames(out, again)
    assert report.frames == 60 and report.dropped == 0
    with LogReader(again) as reader:
        got = [m for _, m in reader.frames()]
        assert reader.run_metadata()["imported_from"].endswith(out.name)
    assert sorted(_key(m) for m in got) == sorted(_key(m) for m in expected)


def test_import_decodes_contract_frames(tmp_path: Path) -> None:
    contract = load_contract()
    enc = Encoder(contract, corner=2)
    log = tmp_path / "cand.log"
    with can.Logger(log) as logger:
        for i in range(20):
            msg = enc.sensor(i, 0.001 * i, velocity_mps=None if i % 2 else 0.5)
            msg.timestamp = T0 + i * 1e-3
            logger.on_message_received(msg)
    report = import_frames(log, tmp_path / "cand.mcap", contract=contract)
    assert report.frames == 20 and report.decoded == 20
    sensors = [m.message for m in LogReader(tmp_path / "cand.mcap").messages([S.TOPIC_SENSOR])]
    assert [s.counter for s in sensors] == list(range(20))
    assert all(s.corner == 2 for s in sensors)
    assert sensors[3].displacement_m == pytest.approx(0.003, abs=1e-5)
    assert LogReader(tmp_path / "cand.mcap").dbc_text() == contract.dbc_text


def test_bad_formats_are_named(mcap_log: Path, tmp_path: Path) -> None:
    with pytest.raises(FormatError, match=r"\.xyz"):
        export_frames(mcap_log, tmp_path / "out.xyz")
    assert not list(tmp_path.glob(".export-*"))
    with pytest.raises(FormatError, match=r"nothing\.log"):
        import_frames(tmp_path / "nothing.log", tmp_path / "n.mcap")
