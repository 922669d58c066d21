"""`mrhil record` out of process: on a bus a second process can see (here python-can's udp_multicast)
the command starts a recorder process that reads the bus on its own socket; the command only waits.

Every frame of the contract is recorded (none lost), a foreign id only with --all-ids, decoded topics
unless --no-decode, rotation as asked; SIGINT / SIGTERM / --duration end it as they end the in-process
path (130 / 0 / 0), and --recorder in-process records the same frames. A recorder process that dies
is an error naming it; --recorder process on a bus no second process can see is a usage error.

The bus tests run inside a private network namespace (``tests/netns.py``: only ``lo``), re-run there
by the test itself; the usage-error tests run anywhere.
"""

from __future__ import annotations

import os
import random
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import netns
from test_recorder_process import _decoded, _stream

from bridge.bus import open_bus, send
from bridge.cli import main
from bridge.codec import Decoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, Recorder
from bridge.mcap_log import schemas as S
from bridge.mcap_log.decoded import record_decoded

CONTRACT = load_contract()
MRHIL = [sys.executable, "-m", "bridge"]
ROOT = Path(__file__).resolve().parent.parent
FOREIGN = [can.Message(arbitration_id=0x7AB, data=b"\x01\x02", is_extended_id=False),
           can.Message(arbitration_id=0x1ABCDE, data=b"\x03", is_extended_id=True)]
START_S = 120.0  # the recorder process imports numpy/numba and loads the DBC: slow on a loaded CI VM


def _inside(test: str) -> bool:
    if netns.inside():
        return True
    netns.run_test_inside(f"tests/{Path(__file__).name}::{test}")
    return False


def _spec() -> str:
    group = f"239.76.{random.randint(1, 254)}.{random.randint(1, 254)}"
    return f"udp_multicast:{group},port={random.randint(40000, 60000)}"


def _start(spec: str, out: Path, *extra: str) -> subprocess.Popen[str]:
    """``mrhil record --bus spec --out out ...``, returned once it says it records."""
    proc = subprocess.Popen([*MRHIL, "record", "--bus", spec, "--out", str(out), *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], START_S)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("recording "):
        proc.kill()
        out_rest, err = proc.communicate()
        raise AssertionError(f"mrhil record did not start: {line}{out_rest}{err}")
    return proc


def _finish(proc: subprocess.Popen[str], sig: int | None = None) -> tuple[int, str, str]:
    if sig is not None:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


def _recorder_children(pid: int) -> list[int]:
    """The pids of ``python -m bridge.mcap_log.recproc`` children of ``pid``."""
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(k) for k in (task / "children").read_text().split()]
    return [k for k in kids if b"bridge.mcap_log.recproc" in Path(f"/proc/{k}/cmdline").read_bytes()]


def _send(spec: str, frames: list[can.Message], pause_every: int = 50, pause_s: float = 0.01) -> None:
    """``frames`` then the foreign ids, paced (a full receive buffer drops datagrams)."""
    tx = open_bus(spec, contract=CONTRACT, kinds=())
    try:
        for i, msg in enumerate([*frames[: len(frames) // 2], *FOREIGN, *frames[len(frames) // 2:]]):
            assert send(tx, msg) is None
            if i % pause_every == 0:
                time.sleep(pause_s)
        time.sleep(0.3)  # the recorders drain their sockets
    finally:
        tx.shutdown()


def _raw(paths: list[Path]) -> list[tuple[str, int, bool, bytes]]:
    out = []
    for path in paths:
        with LogReader(path) as log:
            out += [(d, m.arbitration_id, m.is_extended_id, bytes(m.data)) for d, m in log.frames()]
    return out


def _key(msg: can.Message, direction: str = "rx") -> tuple[str, int, bool, bytes]:
    return direction, msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


def _reference(path: Path, frames: list[can.Message]) -> Path:
    """What the in-process Recorder writes for ``frames`` (rx, decoded)."""
    with Recorder(path, CONTRACT, {}) as rec:
        dec = Decoder(CONTRACT)
        for msg in frames:
            rec.frame(msg, "rx")
            record_decoded(rec, dec, msg)
    return path


def _sorted(topics: dict[str, list[tuple[object, ...]]]) -> dict[str, list[tuple[object, ...]]]:
    return {k: sorted(v, key=repr) for k, v in topics.items()}


def test_records_every_contract_frame_out_of_process(tmp_path: Path) -> None:
    """SIGINT: exit 130; every contract frame raw (rx) and decoded as the in-process Recorder decodes
    them, the foreign ids not; a recorder process child did it; the summary counts the frames."""
    if not _inside("test_records_every_contract_frame_out_of_process"):
        return
    spec, out, frames = _spec(), tmp_path / "p.mcap", _stream(3000)
    proc = _start(spec, out)
    kids = _recorder_children(proc.pid)
    assert len(kids) == 1, kids
    _send(spec, frames)
    rc, text, err = _finish(proc, signal.SIGINT)
    assert rc == 130, (text, err)
    assert "stopped by SIGINT" in text and f"recorded {len(frames)} frames" in text, text
    assert not os.path.exists(f"/proc/{kids[0]}"), "the recorder process outlived the command"
    assert sorted(_raw([out])) == sorted(_key(m) for m in frames)
    got, want = _decoded(out), _decoded(_reference(tmp_path / "ref.mcap", frames))
    assert {S.TOPIC_SENSOR, S.TOPIC_COMMAND, S.TOPIC_STATUS} <= got.keys()
    assert _sorted(got) == _sorted(want)
    with LogReader(out) as log:
        meta = log.run_metadata()
        assert log.dbc_text() == CONTRACT.dbc_text
    assert meta["recorder"] == "process" and meta["bus"] == spec and meta["mode"] == "record"


def test_all_ids_no_decode_rotation_and_sigterm(tmp_path: Path) -> None:
    """--all-ids --no-decode --rotate-s, SIGTERM: exit 0; the foreign ids too, no decoded topic, a
    series of files that together hold every frame once."""
    if not _inside("test_all_ids_no_decode_rotation_and_sigterm"):
        return
    spec, out, frames = _spec(), tmp_path / "all.mcap", _stream(3000)
    proc = _start(spec, out, "--all-ids", "--no-decode", "--rotate-s", "0.4")
    _send(spec, frames, pause_every=50, pause_s=0.02)  # ~1.2 s: several files
    rc, text, err = _finish(proc, signal.SIGTERM)
    assert rc == 0, (text, err)
    assert "stopped by SIGTERM" in text and "decoded" not in text, text
    files = sorted(tmp_path.glob("all-*.mcap"))
    assert len(files) >= 2 and not out.exists(), files
    assert sorted(_raw(files)) == sorted(_key(m) for m in [*frames, *FOREIGN])
    for path in files:
        with LogReader(path) as log:
            topics = {t for t, n in log.topics().items() if n}
            assert log.run_metadata()["recorder"] == "process"
        assert not topics & {S.TOPIC_SENSOR, S.TOPIC_COMMAND, S.TOPIC_STATUS}, (path, topics)


def test_in_process_recorder_records_the_same_frames(tmp_path: Path) -> None:
    """Two commands on one group, --direction tx, ended by --duration (exit 0): the recorder process
    and --recorder in-process write the same raw (all tx on udp) and decoded messages."""
    if not _inside("test_in_process_recorder_records_the_same_frames"):
        return
    spec, frames = _spec(), _stream(2000)
    ours, theirs = tmp_path / "proc.mcap", tmp_path / "inproc.mcap"
    p_proc = _start(spec, ours, "--direction", "tx", "--duration", "8")
    p_in = _start(spec, theirs, "--direction", "tx", "--duration", "8", "--recorder", "in-process")
    assert _recorder_children(p_in.pid) == [] and len(_recorder_children(p_proc.pid)) == 1
    _send(spec, frames)
    for proc in (p_proc, p_in):
        rc, text, err = _finish(proc)
        assert rc == 0 and "stopped by" not in text, (text, err)
    want = sorted(_key(m, "tx") for m in frames)
    assert sorted(_raw([ours])) == want == sorted(_raw([theirs]))
    got, ref = _decoded(ours), _decoded(theirs)
    assert {S.TOPIC_SENSOR, S.TOPIC_COMMAND, S.TOPIC_STATUS} <= got.keys()
    assert _sorted(got) == _sorted(ref)
    with LogReader(theirs) as log:
        assert log.run_metadata()["recorder"] == "in-process"


def test_killed_recorder_process_is_an_error_saying_what_is_on_disk(tmp_path: Path) -> None:
    """SIGKILL of the recorder process: the command exits 1 at once, naming the recorder process, the
    signal and the .part file left for --recover."""
    if not _inside("test_killed_recorder_process_is_an_error_saying_what_is_on_disk"):
        return
    spec, out = _spec(), tmp_path / "k.mcap"
    proc = _start(spec, out)
    (kid,) = _recorder_children(proc.pid)
    _send(spec, _stream(500))
    os.kill(kid, signal.SIGKILL)
    rc, text, err = _finish(proc)  # no signal to the command: it must notice by itself
    assert rc == 1, (text, err)
    assert f"recorder process (pid {kid}) was killed by SIGKILL" in err, err
    assert f"{out}.part" in err and "--recover" in err and not out.exists(), err
    assert "wrote " not in text, text


def test_process_recorder_on_a_bus_no_second_process_sees_is_a_usage_error(tmp_path: Path,
                                                                             capsys: object) -> None:
    out = tmp_path / "v.mcap"
    assert main(["record", "--recorder", "process", "--bus", "virtual:rec15", "--out", str(out),
                 "--duration", "1"]) == 2
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert "'virtual:rec15'" in err and "--recorder process" in err, err
    assert not out.exists() and not Path(f"{out}.part").exists()


def test_socketcan_interface_that_cannot_be_opened_is_named(tmp_path: Path, capsys: object) -> None:
    """A socketcan interface that does not exist (or no CAN at all): exit 1 naming it, nothing left."""
    out = tmp_path / "s.mcap"
    assert main(["record", "--bus", "socketcan:nosuchcan9", "--out", str(out), "--duration", "1"]) == 1
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert "socketcan:nosuchcan9" in err and "recorder process" in err, err
    assert not out.exists() and not Path(f"{out}.part").exists()


def test_unwritable_out_is_named_and_nothing_starts(tmp_path: Path, capsys: object) -> None:
    """--out in a directory that does not exist: exit 1 naming the file; no recorder process left."""
    if not _inside("test_unwritable_out_is_named_and_nothing_starts"):
        return
    out = tmp_path / "no" / "dir.mcap"
    assert main(["record", "--bus", _spec(), "--out", str(out), "--duration", "1"]) == 1
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert f"{out}.part" in err, err
    assert _recorder_children(os.getpid()) == []
