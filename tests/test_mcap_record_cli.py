"""`mrhil record`: live recording from a virtual bus, --recover, --import/--export round trip."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can

from bridge.bus import open_bus
from bridge.cli import main
from bridge.codec import DamperMode, Encoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader
from bridge.mcap_log import schemas as S


def test_record_live_bus_raw_and_decoded(tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    spec = f"virtual:record_cli_{id(tmp_path)}"
    result: dict[str, int] = {}
    worker = threading.Thread(
        target=lambda: result.setdefault(
            "rc", main(["record", "--bus", spec, "--out", str(out), "--duration", "1.5"])
        )
    )
    worker.start()
    deadline = time.monotonic() + 10
    while not Path(str(out) + ".part").exists():
        assert time.monotonic() < deadline, "recorder never started"
        time.sleep(0.01)
    contract = load_contract()
    enc = Encoder(contract, corner=1)
    tx = open_bus(spec)
    try:
        for i in range(100):
            tx.send(enc.sensor(i, 0.001 * i, velocity_mps=0.2))
            tx.send(enc.damper_command(i, 0.5, -0.5, DamperMode.ACTIVE))
            tx.send(can.Message(arbitration_id=0x7AB, is_extended_id=False, data=b"x"))  # not the contract's
        worker.join(15)
    finally:
        tx.shutdown()
    assert result.get("rc") == 0
    with LogReader(out) as log:
        topics = log.topics()
        assert log.dbc_text() == contract.dbc_text
        assert log.run_metadata()["bus"] == spec
        sensors = [m.message for m in log.messages([S.TOPIC_SENSOR])]
    assert topics[S.TOPIC_CAN_RX] == 200  # the kernel/software filter kept only contract ids
    assert topics[S.TOPIC_SENSOR] == 100 and topics[S.TOPIC_COMMAND] == 100
    assert [s.counter for s in sensors] == list(range(100)) and all(s.corner == 1 for s in sensors)


def test_record_usage_errors(tmp_path: Path) -> None:
    assert main(["record", "--bus", "virtual:x"]) == 2  # --out missing
    assert main(["record", "--bus", "virtual:x", "--out", str(tmp_path / "a.mcap"), "--duration", "-1"]) == 2
    assert main(["record", "--recover", str(tmp_path / "none.mcap")]) == 2
    assert (  # an unknown interface is a malformed bus spec: a usage error
        main(["record", "--bus", "nosuchinterface:0", "--out", str(tmp_path / "b.mcap"), "--duration", "1"])
        == 2
    )
    assert not (tmp_path / "b.mcap.part").exists()
    assert (
        main(["record", "--bus", "virtual:x", "--out", str(tmp_path / "no" / "dir.mcap"), "--duration", "1"])
        == 1
    )


def test_export_import_recover_via_cli(tmp_path: Path, capsys) -> None:
    contract = load_contract()
    enc = Encoder(contract, corner=0)
    log = tmp_path / "in.log"
    with can.Logger(log) as logger:
        for i in range(50):
            msg = enc.sensor(i, 0.01, velocity_mps=None)
            msg.timestamp = 1_700_000_000 + i * 1e-3
            logger.on_message_received(msg)
    assert main(["record", "--import", str(log), "--out", str(tmp_path / "in.mcap")]) == 0
    assert "50 frames" in capsys.readouterr().out
    assert main(["record", "--export", str(tmp_path / "in.mcap"), "--out", str(tmp_path / "out.blf")]) == 0
    assert len(list(can.LogReader(tmp_path / "out.blf"))) == 50
    raw = (tmp_path / "in.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(raw[: len(raw) - 200])
    assert (
        main(["record", "--recover", str(tmp_path / "cut.mcap"), "--out", str(tmp_path / "fixed.mcap")]) == 0
    )
    printed = capsys.readouterr().out
    assert "recovered" in printed and "lost" in printed
    assert LogReader(tmp_path / "fixed.mcap").complete
