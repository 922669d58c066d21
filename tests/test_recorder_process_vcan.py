"""The recorder process on a real SocketCAN vcan0 (VM lane): its own CAN_RAW socket sees every frame,
kernel-stamped; frames sent from this host are tx only for the kinds the recording node sends."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from bridge.codec import Encoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, RecorderProcess
from bridge.mcap_log import schemas as S

CONTRACT = load_contract()
N = 2000


@pytest.mark.vcan
def test_the_recorder_process_records_every_frame_of_vcan(tmp_path: Path) -> None:
    from conftest import vcan_channel

    from bridge.bus import open_bus

    channel = vcan_channel()
    path = tmp_path / "vcan.mcap"
    plant, ctl = Encoder(CONTRACT, corner=0), Encoder(CONTRACT, corner=0)
    frames = [plant.sensor(k, 0.001, 0.0) if k % 2 == 0 else ctl.damper_command(k, 0.5, -0.5)
              for k in range(N)]
    bus = open_bus(f"socketcan:{channel}")
    try:
        with RecorderProcess(path, CONTRACT, {"lane": "vcan"}, source=f"socketcan:{channel}",
                             tx_kinds=("DAMPER_CMD", "CTRL_STATUS")) as rec:
            t0 = time.time()
            for k, msg in enumerate(frames):
                bus.send(msg)
                if k % 200 == 199:
                    time.sleep(0.02)  # a vcan TX queue is short
            time.sleep(0.3)
    finally:
        bus.shutdown()
    assert rec.completed, rec.outcome()
    proc = rec.stats()["process"]
    assert proc["socket_drops"] == 0 and proc["raw_written"] == N, proc
    with LogReader(path) as log:
        topics = log.topics()
        assert topics[S.TOPIC_CAN_TX] == N // 2 and topics[S.TOPIC_CAN_RX] == N // 2
        assert topics[S.TOPIC_SENSOR] == N // 2 and topics[S.TOPIC_COMMAND] == N // 2
        got = [(d, msg.arbitration_id, bytes(msg.data), msg.timestamp) for d, msg in log.frames()]
    for direction, sent in (("tx", frames[1::2]), ("rx", frames[0::2])):  # each in the order sent
        assert [(g[1], g[2]) for g in got if g[0] == direction] == [
            (m.arbitration_id, bytes(m.data)) for m in sent], direction
    assert {g[0] for g in got if g[1] == CONTRACT.frame_id("DAMPER_CMD", 0)} == {"tx"}
    assert {g[0] for g in got if g[1] == CONTRACT.frame_id("SENSOR", 0)} == {"rx"}
    stamps = [g[3] for g in got]
    assert stamps == sorted(stamps) and t0 - 1 < stamps[0] < stamps[-1] < time.time()
