"""Files that never lie (issue #11): an existing output is replaced only by a complete one, every
command exits non-zero when its final output was not written and says exactly what is on disk, and
import reads past bad lines and writes every good frame (the count printed is the count written).

Each case checks three things: the existing output is intact, the exit code is non-zero (or zero
where the output is complete), the message is true (compared with the file system afterwards).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest
from test_signals import DRIVER, Run

from bridge.cli import main
from bridge.codec import Encoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, Recorder
from bridge.mcap_log import schemas as S

CONTRACT = load_contract()
MRHIL = [sys.executable, "-m", "bridge"]
T0 = 1_700_000_000.0


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _small_log(path: Path, n: int = 20) -> None:
    """A complete MCAP of ``n`` SENSOR frames (the "earlier output" the failures must not touch)."""
    enc = Encoder(CONTRACT, corner=0)
    with Recorder(path, None, blocking=True) as rec:
        for k in range(n):
            msg = enc.sensor(k, 0.001 * k, 0.0)
            msg.timestamp = T0 + k * 0.01
            rec.frame(msg, "rx")


def _raw_count(path: Path) -> int:
    """Raw frames in ``path`` as read back (``/can/rx`` + ``/can/tx``)."""
    with LogReader(path) as reader:
        assert reader.complete
        return sum(1 for _ in reader.messages([S.TOPIC_CAN_RX, S.TOPIC_CAN_TX]))


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(args)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return rc, out, err


def _candump(path: Path, n: int) -> list[can.Message]:
    enc = Encoder(CONTRACT, corner=1)
    msgs = []
    with can.Logger(path) as logger:
        for k in range(n):
            msg = enc.sensor(k % 65536, 0.0001 * (k % 100), 0.0)
            msg.timestamp = T0 + k * 1e-3
            logger.on_message_received(msg)
            msgs.append(msg)
    return msgs


# ----------------------------------------------------------------------------------- live recording
def test_control_record_to_a_directory_refuses_and_writes_nothing(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Before: exit 0, "recorded to DIR", only DIR.part on disk."""
    target = tmp_path / "dir"
    target.mkdir()
    (target / "keep.txt").write_text("earlier")
    rc, out, err = _run(["control", "--bus", f"virtual:{uuid.uuid4().hex[:8]}", "--duration", "0.2",
                         "--record", str(target)], capsys)
    assert rc == 1 and "is a directory" in err and str(target) in err
    assert "recorded" not in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir"]  # no dir.part
    assert (target / "keep.txt").read_text() == "earlier"


def _tiny_disk_command(mount: Path, inner: str) -> list[str]:
    """``inner`` (a shell command) with ``mount`` a 96 kB tmpfs: a private mount namespace as root (the
    disk really fills: ENOSPC), else a 96 kB file-size limit (EFBIG) - both real kernel errors."""
    if os.geteuid() == 0 and shutil.which("unshare"):
        return ["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=96k tmpfs {mount} && {inner}"]
    return ["sh", "-c", f"ulimit -f 96 && {inner}"]


def test_control_on_a_full_disk_exits_1_and_says_what_is_left(tmp_path: Path) -> None:
    """Before: exit 0 and "recorded to X" while only X.part (cut short) existed."""
    disk = tmp_path / "disk"
    disk.mkdir()
    log = disk / "run.mcap"
    spec = f"virtual:full-{uuid.uuid4().hex[:8]}"
    py = " ".join([sys.executable, "-c", _shell_quote(DRIVER), "sensor", spec, "control", "--bus", spec,
                   "--sensor-rate", "200", "--duration", "8", "--record", str(log)])
    # inside the namespace: the earlier complete log, the run, then what is really on disk
    inner = (f"{sys.executable} -c {_shell_quote(_EARLIER.format(path=str(log)))} && "
             f"sha256sum {log} > {tmp_path}/before.txt; {py}; echo RC=$?; "
             f"sha256sum {log} > {tmp_path}/after.txt; "
             f"stat -c 'SIZE %s' {log}.part 2>/dev/null || echo 'NO PART'")
    res = subprocess.run(_tiny_disk_command(disk, inner), capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    out = res.stdout + res.stderr
    assert "Traceback" not in out, out
    rc = int(re.search(r"RC=(\d+)", out).group(1))  # type: ignore[union-attr]
    assert rc == 1, out
    assert "recorded to" not in out and f"wrote {log}" not in out, out
    assert re.search(r"No space left on device|File too large", out), out
    size = re.search(r"SIZE (\d+)", out)
    assert size is not None, out  # the partial log really is there ...
    assert f"left {log}.part ({size.group(1)} bytes)" in out, out  # ... and the message says so, exactly
    assert f"{log} (an earlier file) is unchanged" in out, out
    assert (tmp_path / "before.txt").read_text() == (tmp_path / "after.txt").read_text()


_EARLIER = """
import sys; sys.path.insert(0, 'tests')
from pathlib import Path
from test_files_never_lie import _small_log
_small_log(Path({path!r}), 5)
"""


def _shell_quote(text: str) -> str:
    import shlex

    return shlex.quote(text)


def _delete_mid_run(tmp_path: Path, argv: list[str], started: str) -> tuple[int, str, Path]:
    folder = tmp_path / "out"
    folder.mkdir()
    log = folder / "run.mcap"
    run = Run([*argv, str(log)], tmp_path)
    part = Path(str(log) + ".part")
    run.wait_for(lambda: run.line(started) and part.exists(), "the recording to start")
    shutil.rmtree(folder)
    rc = run.proc.wait(timeout=120)
    for t in run._threads:
        t.join(timeout=10)
    return rc, run.text(), log


@pytest.mark.parametrize("command", ["record", "control"])
def test_output_folder_deleted_mid_run_says_nothing_was_written(tmp_path: Path, command: str) -> None:
    """Before: "the partial file is left as X.part" - it was not."""
    spec = f"virtual:gone-{uuid.uuid4().hex[:8]}"
    if command == "record":
        argv, started = [*MRHIL, "record", "--bus", spec, "--duration", "3", "--out"], "recording"
    else:
        argv = [sys.executable, "-c", DRIVER, "sensor", spec, "control", "--bus", spec, "--duration", "4",
                "--record"]
        started = "LIVE"
    rc, text, log = _delete_mid_run(tmp_path, argv, started)
    assert rc == 1, text
    assert "Traceback" not in text
    assert not log.parent.exists()
    assert "nothing was written" in text and "left /" not in text and "is left" not in text, text


# ----------------------------------------------------------------------------------- import
def test_import_reads_past_bad_lines_and_writes_every_good_frame(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Before: stopped at the first bad line (973 good frames lost), exit 1, and a complete-looking
    partial MCAP replaced the existing output."""
    src = tmp_path / "run.log"
    _candump(src, 1000)
    lines = src.read_text().splitlines(keepends=True)
    bad_at = [3, 100, 400, 401, 650, 900, 1002]  # 1-based line numbers after insertion
    for n in bad_at:
        lines.insert(n - 1, "this is not a candump line\n" if n % 2 else "(1.0) vcan0 12G#zz\n")
    src.write_text("".join(lines))
    out = tmp_path / "run.mcap"
    rc, printed, err = _run(["record", "--import", str(src), "--out", str(out)], capsys)
    assert rc == 0
    written = _raw_count(out)
    assert written == 1000
    m = re.search(r"imported (\d+) frames", printed)
    assert m is not None and int(m.group(1)) == written  # the count printed is the count written
    assert f"{len(bad_at)} unreadable line(s) skipped" in printed
    for n in bad_at[:5]:  # the first few, with their line numbers
        assert f"line {n}:" in err
    assert "and 2 more" in err


def test_a_failed_import_leaves_the_existing_output_intact(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.mcap"
    _small_log(out)
    before = _digest(out)
    garbage = tmp_path / "garbage.log"
    garbage.write_bytes(os.urandom(4000))
    rc, _, err = _run(["record", "--import", str(garbage), "--out", str(out), "--force"], capsys)
    assert rc == 1 and "garbage.log" in err and "nothing was written" in err
    assert _digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["garbage.log", "out.mcap"]  # no temp, no .part


def test_import_never_replaces_an_existing_output_without_force(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "good.log"
    _candump(src, 50)
    out = tmp_path / "out.mcap"
    _small_log(out)
    before = _digest(out)
    rc, _, err = _run(["record", "--import", str(src), "--out", str(out)], capsys)
    assert rc == 1 and "exists" in err and "--force" in err and "nothing was written" in err
    assert _digest(out) == before
    rc, printed, _ = _run(["record", "--import", str(src), "--out", str(out), "--force"], capsys)
    assert rc == 0 and _raw_count(out) == 50 and "imported 50 frames" in printed


def test_import_of_a_full_disk_leaves_nothing_and_says_so(tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    src = tmp_path / "big.log"
    _candump(src, 20_000)
    out = disk / "big.mcap"
    inner = (f"{sys.executable} -m bridge record --import {src} --out {out}; echo RC=$?; "
             f"ls -A {disk}; echo END")
    res = subprocess.run(_tiny_disk_command(disk, inner), capture_output=True, text=True, timeout=300)
    text = res.stdout + res.stderr
    assert "Traceback" not in text, text
    assert "RC=1" in text and "nothing was written" in text and "; left /" not in text, text
    listing = text.split("RC=1", 1)[1].split("END", 1)[0].split()
    assert listing == [], text  # no output, no .part, no temp file


def test_truncated_blf_is_a_warning_with_the_offset(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """Before: a truncated BLF imported with exit 0 and no word about the cut."""
    full = tmp_path / "full.blf"
    with can.Logger(full) as logger:
        for msg in _frames_for_blf(3000):
            logger.on_message_received(msg)
    cut = tmp_path / "cut.blf"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "cut.mcap"
    rc, printed, err = _run(["record", "--import", str(cut), "--out", str(out)], capsys)
    assert rc == 0
    assert f"truncated at byte {len(data) // 2}" in err and f"says {len(data)} bytes" in err
    m = re.search(r"imported (\d+) frames", printed)
    assert m is not None and int(m.group(1)) == _raw_count(out) and 0 < int(m.group(1)) < 3000


def test_a_cut_text_log_is_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "cut.log"
    _candump(src, 100)
    text = src.read_bytes()
    src.write_bytes(text[: len(text) // 2 + 7])  # mid-line
    out = tmp_path / "cut.mcap"
    rc, printed, err = _run(["record", "--import", str(src), "--out", str(out)], capsys)
    assert rc == 0 and f"at byte {len(text) // 2 + 7}" in err and "no newline" in err
    m = re.search(r"imported (\d+) frames", printed)
    assert m is not None and int(m.group(1)) == _raw_count(out)


def _frames_for_blf(n: int) -> list[can.Message]:
    enc = Encoder(CONTRACT, corner=0)
    out = []
    for k in range(n):
        msg = enc.sensor(k % 65536, 0.0, 0.0)
        msg.timestamp = T0 + k * 1e-3
        out.append(msg)
    return out


# ----------------------------------------------------------------------------------- recover
def test_recover_never_overwrites_a_complete_file_without_force(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Before: ``record --recover X.part`` replaced a complete X (with an empty file, once)."""
    done = tmp_path / "run.mcap"
    _small_log(done, 30)
    before = _digest(done)
    part = tmp_path / "run.mcap.part"
    _small_log(tmp_path / "other.mcap", 40)
    data = (tmp_path / "other.mcap").read_bytes()
    part.write_bytes(data[: len(data) * 3 // 4])  # a damaged leftover of another run
    rc, _, err = _run(["record", "--recover", str(part)], capsys)
    assert rc == 1 and "exists" in err and "--force" in err and "nothing was written" in err
    assert _digest(done) == before
    assert not list(tmp_path.glob(".recover-*"))
    rc, printed, _ = _run(["record", "--recover", str(part), "--force"], capsys)
    assert rc == 0 and "recovered" in printed
    with LogReader(done) as reader:
        assert reader.complete and sum(1 for _ in reader.messages()) > 0
    assert _digest(done) != before


def test_import_count_equals_written_with_absurd_timestamps(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A frame the MCAP cannot hold (a log time past int64 ns, NaN) is a counted bad line, not a
    frame counted but never written."""
    src = tmp_path / "odd.log"
    _candump(src, 10)
    lines = src.read_text().splitlines(keepends=True)
    lines.insert(4, "(99999999999.000000) vcan0 123#00\n")
    lines.insert(6, "(nan) vcan0 123#00\n")
    src.write_text("".join(lines))
    out = tmp_path / "odd.mcap"
    rc, printed, err = _run(["record", "--import", str(src), "--out", str(out)], capsys)
    assert rc == 0 and "imported 10 frames" in printed and _raw_count(out) == 10
    assert "line 5: absurd timestamp" in err and "line 7: absurd timestamp" in err


def test_recorder_disk_state_is_read_from_the_file_system(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    rec = Recorder(path, None)
    rec.frame(can.Message(arbitration_id=1, data=b"\x01", timestamp=T0))
    time.sleep(0.2)
    assert rec.disk_state().startswith(f"left {path}.part (")
    Path(str(path) + ".part").unlink()
    assert rec.disk_state() == "nothing was written"
    rec.close()
    assert rec.error is not None and not rec.completed and "nothing was written" in rec.outcome()
