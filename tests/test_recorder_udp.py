"""The recorder process on python-can's udp_multicast bus: it joins the group itself (no frame goes
through the control process), records what the in-process recorder records, keeps only the frames
its filters match, counts datagrams that are not python-can messages, and reads several ports.

The bus tests run inside a private network namespace (``tests/netns.py``: only ``lo``), re-run
there by the test itself; the parsing tests run anywhere.
"""

from __future__ import annotations

import random
import socket
import struct
import threading
import time
from pathlib import Path

import can
import netns
import pytest
from test_recorder_process import _decoded, _stream

from bridge.bus import open_bus, send
from bridge.codec import Decoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, Recorder
from bridge.mcap_log import schemas as S
from bridge.mcap_log.decoded import record_decoded
from bridge.mcap_log.framesock import CAN_EFF_FLAG, kernel_filters, parse_source
from bridge.mcap_log.procsink import RecorderProcess, open_recorder, out_of_process_source

CONTRACT = load_contract()
TX_KINDS = ("DAMPER_CMD", "CTRL_STATUS")


def _inside(test: str) -> bool:
    if netns.inside():
        return True
    netns.run_test_inside(f"tests/{Path(__file__).name}::{test}")
    return False


def _group() -> tuple[str, int]:
    return f"239.75.{random.randint(1, 254)}.{random.randint(1, 254)}", random.randint(40000, 60000)


def _kind(msg: can.Message) -> str | None:
    spec = CONTRACT.by_frame_id.get(msg.arbitration_id)
    return None if spec is None else spec.kind


def _paced(bus: can.BusABC, frames: list[can.Message]) -> None:
    for i, msg in enumerate(frames):
        assert send(bus, msg) is None
        if i % 200 == 0:
            time.sleep(0.01)  # the receivers drain: a full receive buffer drops (counted)


def _collect(bus: can.BusABC, out: list[can.Message]) -> None:
    while (msg := bus.recv(0.5)) is not None:
        out.append(msg)


def test_udp_source_records_what_the_in_process_recorder_records(tmp_path: Path) -> None:
    """The same datagrams, recorded by the recorder process off its own socket and by the in-process
    recorder off a python-can bus: the decoded and raw topics are equal (tx: the node's kinds)."""
    if not _inside("test_udp_source_records_what_the_in_process_recorder_records"):
        return
    group, port = _group()
    spec = f"udp_multicast:{group},port={port}"
    frames = _stream(3000)
    ours, ref = tmp_path / "ours.mcap", tmp_path / "ref.mcap"
    rx = open_bus(spec, contract=CONTRACT, can_filters=None)
    tx = open_bus(spec, contract=CONTRACT, kinds=())
    try:
        got_rx: list[can.Message] = []
        reader = threading.Thread(target=_collect, args=(rx, got_rx), daemon=True)
        with RecorderProcess(ours, CONTRACT, {"run": "udp"}, source=spec, tx_kinds=TX_KINDS) as rec:
            assert rec.source_address == spec
            reader.start()
            _paced(tx, frames)
            reader.join(10.0)
            rec.frame(frames[0], "rx")  # ignored: the process reads the bus itself
    finally:
        rx.shutdown()
        tx.shutdown()
    assert rec.completed and rec.dropped == 0, rec.outcome()
    proc = rec.stats()["process"]
    assert proc["socket_drops"] == 0 and proc["bad_datagrams"] == 0
    assert proc["frames_seen"] == len(frames) == proc["raw_written"] == len(got_rx)
    with Recorder(ref, CONTRACT, {"run": "udp"}) as r:
        dec = Decoder(CONTRACT)
        for msg in got_rx:
            r.frame(msg, "tx" if _kind(msg) in TX_KINDS else "rx")
            record_decoded(r, dec, msg)
    got, want = _decoded(ours), _decoded(ref)
    assert got.keys() == want.keys() and all(len(v) > 100 for v in want.values())
    for topic in want:
        assert sorted(got[topic]) == sorted(want[topic]), topic
    with LogReader(ours) as log:
        stamps = [msg.timestamp for _, msg in log.frames()]
        kernel = [m.timestamp for m in got_rx]
    assert stamps == sorted(stamps)  # kernel receive stamps, within a few ms of python-can's own socket
    assert max(abs(a - b) for a, b in zip(sorted(stamps), sorted(kernel), strict=True)) < 0.5


def test_udp_filters_error_frames_and_bad_datagrams(tmp_path: Path) -> None:
    """With the contract's filters: a foreign id is not recorded, an error frame is; a datagram that
    is not a python-can message is counted and the recording goes on."""
    if not _inside("test_udp_filters_error_frames_and_bad_datagrams"):
        return
    group, port = _group()
    spec = f"udp_multicast:{group},port={port}"
    good = _stream(300)
    foreign = [can.Message(arbitration_id=0x7AB, data=b"\x01\x02", is_extended_id=False),
               can.Message(arbitration_id=0x1ABCDE, data=b"\x03", is_extended_id=True)]
    err = can.Message(arbitration_id=0x4, is_error_frame=True, data=bytes(8), is_extended_id=False)
    tx = open_bus(spec, contract=CONTRACT, kinds=())
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with RecorderProcess(tmp_path / "f.mcap", CONTRACT, {}, source=spec,
                             can_filters=CONTRACT.receive_filters(None)) as rec:
            _paced(tx, good[:150])
            for msg in foreign:
                send(tx, msg)
            raw.sendto(b"not msgpack \xc1\xff", (group, port))
            raw.sendto(b"\x93\x01\x02\x03", (group, port))  # msgpack, but not a message
            send(tx, err)
            _paced(tx, good[150:])
            time.sleep(0.2)
    finally:
        raw.close()
        tx.shutdown()
    assert rec.completed, rec.outcome()
    proc = rec.stats()["process"]
    assert proc["bad_datagrams"] == 2 and proc["frames_seen"] == len(good) + 1
    with LogReader(tmp_path / "f.mcap") as log:
        ids = [(msg.arbitration_id, msg.is_error_frame) for _, msg in log.frames()]
    assert (0x7AB, False) not in ids and (0x1ABCDE, False) not in ids
    assert sum(1 for _id, is_err in ids if is_err) == 1 and len(ids) == len(good) + 1


def test_udp_source_reads_several_ports(tmp_path: Path) -> None:
    """A bus whose directions use ports of their own (the loop benchmark's pair): one recorder
    process joins both; commands are tx, sensor frames rx, none lost."""
    if not _inside("test_udp_source_reads_several_ports"):
        return
    group, port = _group()
    specs = [f"udp_multicast:{group},port={port}", f"udp_multicast:{group},port={port + 1}"]
    frames = _stream(1200)
    sensors = [m for m in frames if _kind(m) == "SENSOR"]
    commands = [m for m in frames if _kind(m) == "DAMPER_CMD"]
    buses = [open_bus(s, contract=CONTRACT, kinds=()) for s in specs]
    try:
        with RecorderProcess(tmp_path / "two.mcap", CONTRACT, {}, source=specs, tx_kinds=TX_KINDS) as rec:
            _paced(buses[0], sensors)
            _paced(buses[1], commands)
            time.sleep(0.2)
    finally:
        for bus in buses:
            bus.shutdown()
    assert rec.completed and rec.stats()["process"]["socket_drops"] == 0, rec.outcome()
    with LogReader(tmp_path / "two.mcap") as log:
        counts = log.topics()
    assert counts[S.TOPIC_CAN_RX] == len(sensors) and counts[S.TOPIC_CAN_TX] == len(commands)


@pytest.mark.parametrize(("spec", "words"), [
    ("udp_multicast:ff15::1,port=5000", "not an IPv4 multicast group"),
    ("udp_multicast:10.0.0.1,port=5000", "not an IPv4 multicast group"),
    ("udp_multicast:239.1.1.1,port=0", "outside 1..65535"),
    ("udp_multicast:239.1.1.1,port=x", "'x' is not an integer"),
    ("udp_multicast:239.1.1.1,ttl=3", "'ttl=3' is not port=PORT"),
    ("udp_multicast:nowhere", "'nowhere' is not an IP address"),
])
def test_bad_udp_sources_are_named(spec: str, words: str) -> None:
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")) as info:
        parse_source(spec)
    assert spec in str(info.value)


def test_udp_source_defaults_and_choice_of_recorder(tmp_path: Path) -> None:
    assert parse_source("udp_multicast:239.74.163.2").port == 43113  # python-can's default port
    assert out_of_process_source("udp_multicast", None) == "udp_multicast:239.74.163.2,port=43113"
    assert out_of_process_source("udp_multicast", "239.1.2.3", {"port": 5001}) == \
        "udp_multicast:239.1.2.3,port=5001"
    assert out_of_process_source("udp_multicast", "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173") is None
    in_proc = open_recorder(tmp_path / "v6.mcap", CONTRACT, {}, interface="udp_multicast",
                            channel="ff15:7079:7468:6f6e:6465:6d6f:6d63:6173")
    try:
        assert isinstance(in_proc, Recorder)
    finally:
        in_proc.close()


def test_kernel_filters_follow_python_cans_socketcan_packing() -> None:
    raw = kernel_filters([{"can_id": 0x123, "can_mask": 0x7FF, "extended": False},
                          {"can_id": 0x1ABCDE, "can_mask": 0x1FFFFFFF, "extended": True},
                          {"can_id": 0x10, "can_mask": 0x10}])
    assert struct.unpack("=6I", raw) == (0x123, 0x7FF | CAN_EFF_FLAG, 0x1ABCDE | CAN_EFF_FLAG,
                                         0x1FFFFFFF | CAN_EFF_FLAG, 0x10, 0x10)
    with pytest.raises(ValueError, match="can_mask"):
        kernel_filters([{"can_id": 1}])
    with pytest.raises(ValueError, match="at most 512"):
        kernel_filters([{"can_id": 1, "can_mask": 1}] * 513)


def test_mrhil_control_puts_its_recorder_off_the_loops_cpu_and_says_so(tmp_path: Path) -> None:
    """``mrhil control --cpu N --record F`` on udp_multicast: the recorder process runs on the other
    CPUs (all of them on a one-CPU machine), what it runs at is printed at start and kept in the MCAP."""
    if not _inside("test_mrhil_control_puts_its_recorder_off_the_loops_cpu_and_says_so"):
        return
    import os
    import subprocess
    import sys

    group, port = _group()
    allowed = sorted(os.sched_getaffinity(0))
    pin = allowed[-1]
    want = [c for c in allowed if c != pin] or allowed
    log = tmp_path / "ctl.mcap"
    out = subprocess.run([sys.executable, "-m", "bridge", "control", "--bus",
                          f"udp_multicast:{group},port={port}", "--cpu", str(pin), "--rt", "off",
                          "--duration", "1.0", "--record", str(log)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if "recorder process pid" in ln]
    assert len(lines) == 1 and lines[0].endswith(f"cpus {want}"), out.stderr
    with LogReader(log) as reader:
        assert reader.complete
        policy = reader.run_metadata()["recorder_process"]
    assert policy == lines[0].split(": ", 2)[-1] and "SCHED_IDLE" in policy
