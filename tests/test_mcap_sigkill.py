"""Kill a recorder with SIGKILL mid-run, recover the file, and check what was lost.

What is checked here is order and counts, not speed: a recorder killed mid-write leaves a file whose
recovered frames are an in-order prefix of what was written, and one killed after it went idle has
lost nothing (its writer flushes the chunk in progress within ``flush_interval_s`` without being
closed; the test polls for that with a hang guard, it does not time it). How many seconds a kill in
full flow loses is a benchmark: ``benchmarks/recorder_sigkill.py``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from mcap.reader import make_reader

from bridge.mcap_log import LogReader, recover
from bridge.mcap_log import schemas as S

CHILD = textwrap.dedent(
    """
    import sys, time, can
    from bridge.mcap_log import Recorder
    rec = Recorder(sys.argv[1], None, metadata={"run": "sigkill"}, dbc_text="VERSION \\"x\\"")
    pause_after = int(sys.argv[2])    # batches; 0: never pause
    msg = can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False)
    i = batches = 0
    print("started", flush=True)
    while True:                       # ~5,000 frames/s until killed (or paused)
        for _ in range(50):
            msg.timestamp = time.time()
            msg.data[0] = i % 256
            msg.data[1] = (i // 256) % 256
            rec.frame(msg)
            i += 1
        rec.plant_state(time.time_ns(), step=i, y_m=0.001 * i)
        batches += 1
        if batches == pause_after:
            print(f"paused {i}", flush=True)
            time.sleep(3600)          # idle, never closed: killed here
        time.sleep(0.01)
    """
)


def _kill(child: subprocess.Popen[str]) -> None:
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL


def _frame_numbers(path: Path) -> list[int]:
    """The sequence number the child wrote into each recovered frame (bytes 0-1), in file order."""
    with LogReader(path) as log:
        return [m.data[0] + 256 * m.data[1] for _, m in log.frames(directions=("rx",))]


def test_sigkill_mid_write_leaves_a_recoverable_in_order_prefix(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    part = Path(str(path) + ".part")
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), "0"], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "started"
        time.sleep(1.5)
        _kill(child)
    finally:
        if child.poll() is None:
            child.kill()
    assert part.exists() and not path.exists()

    # the killed file has no summary: LogReader falls back to scanning it
    with LogReader(part) as damaged:
        assert not damaged.complete
        assert damaged.run_metadata()["run"] == "sigkill"

    report = recover(part)
    assert report.out_path == str(path)
    assert not report.had_footer
    assert report.metadata_records == 1 and report.attachments == 1
    assert report.messages_by_topic[S.TOPIC_CAN_RX] > 1000
    assert report.last_ns is not None
    assert "lost" in report.summary()
    # what survived is exactly the first frames written, in order: nothing from the middle lost
    numbers = _frame_numbers(path)
    assert len(numbers) == report.messages_by_topic[S.TOPIC_CAN_RX]
    assert numbers == [k % 65536 for k in range(len(numbers))]

    # the repaired copy is a complete MCAP file with every recovered message
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == report.messages_recovered
        counters = [m.data for _, _, m in reader.iter_messages(topics=[S.TOPIC_CAN_RX])]
    assert len(counters) == report.messages_by_topic[S.TOPIC_CAN_RX]


def test_sigkill_after_the_flush_interval_loses_nothing(tmp_path: Path) -> None:
    path = tmp_path / "idle.mcap"
    part = Path(str(path) + ".part")
    batches = 40  # 2,000 frames and 40 plant states
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(batches)], stdout=subprocess.PIPE,
                             text=True)
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "started"
        word, written = child.stdout.readline().split()
        assert word == "paused" and int(written) == 50 * batches
        # the writer, idle now, flushes on its own: poll copies of the file until all of it is there
        probe = tmp_path / "probe.mcap.part"
        t_end = time.monotonic() + 30.0  # a hang guard, not a speed requirement
        while True:
            shutil.copyfile(part, probe)
            got = recover(probe, tmp_path / "probe.mcap").messages_by_topic.get(S.TOPIC_CAN_RX, 0)
            if got == int(written) or time.monotonic() > t_end:
                break
            time.sleep(0.05)
        assert got == int(written), f"{got} of {written} frames on disk while the recorder idled"
        _kill(child)
    finally:
        if child.poll() is None:
            child.kill()
    report = recover(part)
    assert report.messages_by_topic[S.TOPIC_CAN_RX] == int(written)
    assert report.messages_by_topic[S.TOPIC_PLANT] == batches
    assert _frame_numbers(path) == list(range(int(written)))  # all of it, in order, once


def test_recover_skips_a_corrupted_chunk_and_says_so(tmp_path: Path) -> None:
    import can

    from bridge.mcap_log import Recorder

    path = tmp_path / "c.mcap"
    with Recorder(path, None, chunk_size=4096, flush_interval_s=10.0) as rec:
        for i in range(3000):
            rec.frame(can.Message(timestamp=1.0 + i * 1e-3, arbitration_id=0x110, data=bytes([i % 256] * 8)))
    raw = bytearray(path.read_bytes())
    # zero 16 bytes inside the payload of the middle chunk record (opcode 0x06)
    chunks, pos = [], 8
    while pos + 9 <= len(raw) and raw[pos] != 0x0F:  # up to DataEnd
        length = int.from_bytes(raw[pos + 1 : pos + 9], "little")
        if raw[pos] == 0x06:
            chunks.append((pos, length))
        pos += 9 + length
    assert len(chunks) > 5
    start, length = chunks[len(chunks) // 3]
    mid = start + 9 + length // 2
    raw[mid : mid + 16] = bytes(16)
    del raw[int(len(raw) * 0.6) :]  # and cut the file like a crash would
    damaged = tmp_path / "c_damaged.mcap"
    damaged.write_bytes(bytes(raw))
    report = recover(damaged, tmp_path / "c_fixed.mcap")
    assert report.damaged_chunks >= 1
    assert report.lost_bytes > 0 and report.truncated_tail_bytes > 0
    assert 0 < report.messages_recovered < 3000
    assert report.estimated_lost_messages > 0 and report.estimated_lost_span_s > 0
    got = [m.message.data[0] for m in LogReader(tmp_path / "c_fixed.mcap")]
    assert len(got) == report.messages_recovered
    # every surviving message is intact: its payload byte matches its position in the series
    times = [m.log_time_ns for m in LogReader(tmp_path / "c_fixed.mcap")]
    assert all(b == round((t / 1e9 - 1.0) * 1e3) % 256 for b, t in zip(got, times, strict=True))
