"""``mrhil record --recover`` tells intact, recoverable and unrecoverable files apart (issue #13).

Each case has its own exit code (documented in ``record --help``), and only a recoverable file gets
a repaired copy, created with the process umask (0644 under umask 022).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import can
import pytest

from bridge.cli import main
from bridge.cli.record import EXIT_INTACT, EXIT_RECOVERED, EXIT_UNRECOVERABLE
from bridge.mcap_log import LogReader, Recorder
from bridge.mcap_log.recover import Condition, diagnose

N = 400


def _profile(path: Path) -> str:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return make_reader(fh).get_header().profile


def _write_log(path: Path, chunk_size: int = 2048) -> None:
    with Recorder(path, None, chunk_size=chunk_size) as rec:
        for i in range(N):
            rec.frame(can.Message(timestamp=1_700_000_000 + i * 1e-3, arbitration_id=0x100 + i % 4,
                                  data=bytes([i % 256] * 8), is_extended_id=False), "rx")


@pytest.fixture
def umask_022() -> object:
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_exit_codes_are_distinct_and_documented(capsys: pytest.CaptureFixture[str]) -> None:
    assert len({EXIT_RECOVERED, EXIT_INTACT, EXIT_UNRECOVERABLE, 1, 2}) == 5
    with pytest.raises(SystemExit):
        main(["record", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"{EXIT_RECOVERED} recovered" in text
    assert f"{EXIT_INTACT} intact" in text
    assert f"{EXIT_UNRECOVERABLE} unrecoverable" in text


def test_intact_file_has_nothing_to_recover(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "whole.mcap"
    _write_log(log)
    d = diagnose(log)
    assert d.condition is Condition.INTACT and d.messages == N
    assert main(["record", "--recover", str(log)]) == EXIT_INTACT
    out = capsys.readouterr().out
    assert "intact: nothing to recover" in out
    assert "no footer" not in out and "writer died" not in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["whole.mcap"]  # nothing written


def test_part_file_with_chunks_is_recovered(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            umask_022: object) -> None:
    whole = tmp_path / "whole.mcap"
    _write_log(whole)
    raw = whole.read_bytes()
    part = tmp_path / "run.mcap.part"
    part.write_bytes(raw[: len(raw) // 2])  # the writer died half-way
    d = diagnose(part)
    assert d.condition is Condition.RECOVERABLE and 0 < d.messages < N
    assert "no footer" in d.reason
    assert main(["record", "--recover", str(part)]) == EXIT_RECOVERED
    out = capsys.readouterr().out
    assert "recoverable" in out and f"recovered {d.messages} messages" in out
    fixed = tmp_path / "run.mcap"
    with LogReader(fixed) as reader:
        assert reader.complete and sum(1 for _ in reader.frames()) == d.messages
    assert stat.S_IMODE(fixed.stat().st_mode) == 0o644
    assert _profile(whole) == "x-mrhil"  # the recorder's profile (custom profiles take the x- prefix)
    assert _profile(fixed) == _profile(whole)  # and the repaired copy keeps it
    assert diagnose(fixed).condition is Condition.INTACT  # the copy is a complete file


def test_damaged_summary_is_recoverable_not_intact(tmp_path: Path) -> None:
    log = tmp_path / "whole.mcap"
    _write_log(log)
    raw = bytearray(log.read_bytes())
    raw[-60] ^= 0xFF  # inside the summary section / footer offsets
    bad = tmp_path / "bad_summary.mcap"
    bad.write_bytes(bytes(raw))
    d = diagnose(bad)
    assert d.condition is Condition.RECOVERABLE and d.messages == N


@pytest.mark.parametrize(("content", "why"), [
    (os.urandom(4096), "not an MCAP file"),
    (b"", "not an MCAP file"),
    (bytes((137, 77, 67, 65, 80, 48, 13, 10)) + b"\x00" * 64, "no message survived"),
])
def test_garbage_is_unrecoverable_with_the_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  content: bytes, why: str) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(content)
    assert main(["record", "--recover", str(junk)]) == EXIT_UNRECOVERABLE
    out = capsys.readouterr().out
    assert "unrecoverable" in out and why in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.mcap"]  # nothing written
