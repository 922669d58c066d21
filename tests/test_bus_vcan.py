"""open_bus on a real SocketCAN vcan0: kernel receive filters from the contract (VM lane in CI)."""

from __future__ import annotations

import can
import pytest

from bridge.bus import BusEventKind, open_bus, recv, send
from bridge.codec import Decoder, Encoder, Reject
from bridge.contract import load_contract

pytestmark = pytest.mark.vcan

CONTRACT = load_contract()


def _vcan() -> str:
    from conftest import vcan_channel

    return vcan_channel()


def _drain(bus: can.BusABC, timeout: float = 0.2) -> list[can.Message]:
    got = []
    while True:
        msg, event = recv(bus, timeout=timeout)
        assert event is None, event
        if msg is None:
            return got
        got.append(msg)


def test_kernel_filters_pass_only_the_contract_kinds() -> None:
    ch = _vcan()
    with (
        open_bus(f"socketcan:{ch}", contract=CONTRACT, kinds=("SENSOR",)) as controller_side,
        open_bus(f"socketcan:{ch}", contract=CONTRACT, kinds=("DAMPER_CMD", "CTRL_STATUS")) as plant_side,
        open_bus(f"socketcan:{ch}") as sniffer,
    ):
        # python-can reports kernel filtering for SocketCAN: no software filter is applied
        assert controller_side._is_filtered is True  # type: ignore[attr-defined]
        sent_sensors, sent_cmds = [], []
        for corner in range(4):
            enc = Encoder(CONTRACT, corner)
            sensor = enc.sensor(corner, 0.02 * corner, None)
            cmd = enc.damper_command(corner, 0.5, -0.5)
            status = enc.status("PLANT_STATUS", 2)
            for m in (sensor, cmd, status):
                assert send(sniffer, m, timeout=0.1) is None
            sent_sensors.append(sensor)
            sent_cmds.append(cmd)
        assert send(sniffer, can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False)) is None
        assert (
            send(
                sniffer,
                can.Message(arbitration_id=CONTRACT.frame_id("SENSOR", 0), data=b"\x01", is_extended_id=True),
            )
            is None
        )  # same number, extended: filtered

        got = _drain(controller_side)
        assert [m.arbitration_id for m in got] == [m.arbitration_id for m in sent_sensors]
        assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent_sensors]
        assert all(not m.is_extended_id for m in got)
        dec = Decoder(CONTRACT)
        assert [dec.decode(m)[0] for m in got] == [Reject.OK] * 4

        got = _drain(plant_side)
        assert [m.arbitration_id for m in got] == [m.arbitration_id for m in sent_cmds]


def test_send_and_recv_events_on_vcan() -> None:
    ch = _vcan()
    with (
        open_bus(f"socketcan:{ch}", contract=CONTRACT, kinds=("SENSOR",)) as rx,
        open_bus(f"socketcan:{ch}") as tx,
    ):
        assert send(tx, Encoder(CONTRACT, 0).sensor(1, 0.0), timeout=0.1) is None
        msg, event = recv(rx, timeout=1.0)
        assert event is None and msg is not None and msg.timestamp > 0
    msg, event = recv(rx, timeout=0.0)  # closed bus: an event, not a traceback
    assert msg is None and event is not None and event.kind is BusEventKind.RECEIVE_FAILED


def test_unknown_interface_name_is_reported() -> None:
    from bridge.errors import BusInitializationError

    with pytest.raises(BusInitializationError, match="mrhil_nonexistent0"):
        open_bus("socketcan:mrhil_nonexistent0")


def test_send_only_bus_on_vcan_receives_nothing() -> None:
    ch = _vcan()
    with (
        open_bus(f"socketcan:{ch}", contract=CONTRACT, kinds=()) as sender,
        open_bus(f"socketcan:{ch}") as other,
    ):
        enc = Encoder(CONTRACT, 0)
        for msg in (enc.sensor(0, 0.0), enc.damper_command(0, 0.0, 0.0), enc.status("CTRL_STATUS", 1)):
            assert send(other, msg, timeout=0.1) is None
        assert _drain(sender, timeout=0.1) == []
        assert send(sender, enc.sensor(1, 0.0), timeout=0.1) is None
        got = _drain(other, timeout=0.2)
        assert [m.arbitration_id for m in got] == [CONTRACT.frame_id("SENSOR", 0)]
