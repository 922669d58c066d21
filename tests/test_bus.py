"""Bus opening, spec parsing, typed send/recv events and SocketCAN error-frame classification."""

from __future__ import annotations

import errno
import uuid

import can
import pytest

from bridge.bus import BusEventKind, classify_error_frame, open_bus, parse_bus_spec, recv, send
from bridge.codec import Decoder, Encoder, Reject
from bridge.contract import load_contract
from bridge.errors import BridgeError, BusInitializationError

CONTRACT = load_contract()


def channel_name() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


@pytest.mark.parametrize(
    ("spec", "interface", "channel", "options"),
    [
        ("virtual:hil", "virtual", "hil", {}),
        ("socketcan:vcan0", "socketcan", "vcan0", {}),
        ("pcan:PCAN_USBBUS1,bitrate=500000", "pcan", "PCAN_USBBUS1", {"bitrate": 500000}),
        (
            "socketcan:can0,fd=true,receive_own_messages=No,data_bitrate=0x1E8480,sjw=0.5,local_loopback=on",
            "socketcan",
            "can0",
            {
                "fd": True,
                "receive_own_messages": False,
                "data_bitrate": 2_000_000,
                "sjw": 0.5,
                "local_loopback": True,
            },
        ),
        (
            "slcan:/dev/ttyACM0@115200,tty_baudrate=115200",
            "slcan",
            "/dev/ttyACM0@115200",
            {"tty_baudrate": 115200},
        ),
        ("udp_multicast:239.74.163.2,hop_limit=1", "udp_multicast", "239.74.163.2", {"hop_limit": 1}),
        ("kvaser:0,app_name=my app", "kvaser", "0", {"app_name": "my app"}),
        ("neovi:", "neovi", None, {}),
    ],
)
def test_parse_bus_spec(spec, interface, channel, options) -> None:
    parsed = parse_bus_spec(spec)
    assert (parsed.interface, parsed.channel, dict(parsed.options)) == (interface, channel, options)
    for key, value in options.items():
        assert type(parsed.options[key]) is type(value)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("", "INTERFACE:CHANNEL"),
        ("virtual", "INTERFACE:CHANNEL"),
        ("nosuch:chan", "unknown interface 'nosuch'"),
        (":chan", "unknown interface ''"),
        ("virtual:a,bitrate", "option 'bitrate' is not key=value"),
        ("virtual:a,=3", "option '=3'"),
        ("virtual:a,x=1,x=2", "'x' given twice"),
        ("virtual:a,channel=b", "before the ':'"),
    ],
)
def test_bad_specs_name_the_spec(spec, match) -> None:
    with pytest.raises(BusInitializationError, match=match) as info:
        open_bus(spec)
    assert repr(spec) in str(info.value)
    assert isinstance(info.value, BridgeError)


def test_driver_failure_is_wrapped_with_cause() -> None:
    # No AF_CAN here and no such interface in the VM: python-can fails either way.
    with pytest.raises(BusInitializationError, match="socketcan:mrhil_nonexistent0") as info:
        open_bus("socketcan:mrhil_nonexistent0")
    assert info.value.__cause__ is not None
    with pytest.raises(BusInitializationError, match="needs a contract"):
        open_bus("virtual:x", kinds=("SENSOR",))
    with pytest.raises(BusInitializationError, match="'WHEELS'"):
        open_bus("virtual:x", contract=CONTRACT, kinds=("WHEELS",))


def test_virtual_round_trip_with_contract_filters() -> None:
    name = channel_name()
    with (
        open_bus(f"virtual:{name}", contract=CONTRACT, kinds=("SENSOR",)) as controller_side,
        open_bus(f"virtual:{name}") as plant_side,
    ):
        enc = Encoder(CONTRACT, 0)
        sent = []
        for corner in range(4):
            e = Encoder(CONTRACT, corner)
            msg = e.sensor(corner, 0.01 * corner, 0.1 * corner)
            sent.append(bytes(msg.data))
            assert send(plant_side, msg) is None
        assert send(plant_side, enc.damper_command(0, 1.0, 1.0)) is None  # filtered out
        assert send(plant_side, enc.status("PLANT_STATUS", 1)) is None  # filtered out
        assert send(plant_side, can.Message(arbitration_id=0x7FF, data=b"x", is_extended_id=False)) is None
        got = []
        while True:
            msg, event = recv(controller_side, timeout=0.05)
            assert event is None
            if msg is None:
                break
            got.append(msg)
        assert [bytes(m.data) for m in got] == sent
        assert [m.arbitration_id for m in got] == [CONTRACT.frame_id("SENSOR", c) for c in range(4)]
        dec = Decoder(CONTRACT)
        frames = [dec.decode(m) for m in got]
        assert all(r is Reject.OK for r, _ in frames)
        assert [f.corner for _, f in frames] == [0, 1, 2, 3]


def test_kw_overrides_and_explicit_filters() -> None:
    name = channel_name()
    only_cmd = [{"can_id": CONTRACT.frame_id("DAMPER_CMD", 2), "can_mask": 0x7FF, "extended": False}]
    with (
        open_bus(f"virtual:{name}", contract=CONTRACT, kinds="SENSOR", can_filters=only_cmd) as rx,
        open_bus(f"virtual:{name},receive_own_messages=false") as tx,
    ):
        assert rx.filters == only_cmd
        send(tx, Encoder(CONTRACT, 2).sensor(0, 0.0))
        send(tx, Encoder(CONTRACT, 2).damper_command(0, 0.0, 0.0))
        msg, _ = recv(rx, timeout=0.1)
        assert msg is not None and msg.arbitration_id == CONTRACT.frame_id("DAMPER_CMD", 2)
        assert recv(rx, timeout=0.02) == (None, None)


def test_full_virtual_queue_is_a_tx_queue_full_event() -> None:
    name = channel_name()
    with open_bus(f"virtual:{name},rx_queue_size=2") as rx, open_bus(f"virtual:{name}") as tx:
        enc = Encoder(CONTRACT, 0)
        events = [send(tx, enc.sensor(i, 0.0)) for i in range(4)]
        assert events[:2] == [None, None]
        assert all(e is not None and e.kind is BusEventKind.TX_QUEUE_FULL for e in events[2:])
        assert rx.recv(0.1) is not None


class _FailingBus:
    channel_info = "fake"

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc

    def send(self, msg, timeout=None):
        raise self.exc


@pytest.mark.parametrize(
    ("exc", "kind"),
    [
        (
            can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS),
            "TX_QUEUE_FULL",
        ),
        (can.CanOperationError("Transmit buffer full"), "TX_QUEUE_FULL"),
        (OSError(errno.ENOBUFS, "No buffer space available"), "TX_QUEUE_FULL"),
        (can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN), "INTERFACE_DOWN"),
        (can.CanTimeoutError("timed out"), "TX_TIMEOUT"),
        (can.CanOperationError("Cannot operate on a closed bus"), "SEND_FAILED"),
        (OSError(errno.EIO, "I/O error"), "SEND_FAILED"),
        (ValueError("file descriptor cannot be a negative integer (-1)"), "SEND_FAILED"),
    ],
)
def test_send_failures_become_events(exc, kind) -> None:
    event = send(_FailingBus(exc), can.Message(arbitration_id=1))  # type: ignore[arg-type]
    assert event is not None and event.kind is BusEventKind[kind]
    assert event.timestamp_ns > 0 and event.channel == "fake"
    assert str(exc) in event.detail


def test_send_does_not_swallow_programming_errors() -> None:
    with pytest.raises(ZeroDivisionError):
        send(_FailingBus(ZeroDivisionError()), can.Message(arbitration_id=1))  # type: ignore[arg-type]


def err_frame(cls: int, data: list[int] | bytes = b"\0" * 8, ts: float = 12.5) -> can.Message:
    return can.Message(
        arbitration_id=cls, is_error_frame=True, data=bytes(data), timestamp=ts, is_extended_id=False
    )


@pytest.mark.parametrize(
    ("cls", "data", "kind"),
    [
        (0x040, [0] * 8, "BUS_OFF"),
        (0x044, [0, 0x20, 0, 0, 0, 0, 0, 0], "BUS_OFF"),  # bus-off wins over passive
        (0x004, [0, 0x20, 0, 0, 0, 0, 0, 0], "ERROR_PASSIVE"),
        (0x004, [0, 0x10, 0, 0, 0, 0, 0, 0], "ERROR_PASSIVE"),
        (0x004, [0, 0x08, 0, 0, 0, 0, 0, 0], "ERROR_WARNING"),
        (0x004, [0, 0x01, 0, 0, 0, 0, 0, 0], "CONTROLLER_OVERFLOW"),
        (0x004, [0, 0x40, 0, 0, 0, 0, 0, 0], "ERROR_ACTIVE"),
        (0x100, [0] * 8, "RESTARTED"),
        (0x001, [0] * 8, "TX_TIMEOUT"),
        (0x020, [0] * 8, "ACK_MISSING"),
        (0x088, [0, 0, 0x04, 0x0A, 0, 0, 0, 0], "PROTOCOL_VIOLATION"),
        (0x010, [0, 0, 0, 0, 0x04, 0, 0, 0], "TRANSCEIVER"),
        (0x002, [7, 0, 0, 0, 0, 0, 0, 0], "LOST_ARBITRATION"),
        (0x080, [0] * 8, "BUS_ERROR"),
        (0x000, [0] * 8, "ERROR_FRAME"),
        (0x400, [0] * 8, "ERROR_FRAME"),
    ],
)
def test_classify_error_frames(cls, data, kind) -> None:
    event = classify_error_frame(err_frame(cls, data))
    assert event is not None and event.kind is BusEventKind[kind]
    assert event.timestamp_ns == 12_500_000_000


def test_error_frame_details_and_counters() -> None:
    event = classify_error_frame(err_frame(0x204 | 0x008, [0, 0x20, 0x04, 0x0A, 0, 0, 128, 3]))
    assert event.kind is BusEventKind.ERROR_PASSIVE
    assert event.classes == ("CRTL", "PROT", "CNT")
    assert event.controller == ("TX_PASSIVE",)
    assert (event.tx_errors, event.rx_errors) == (128, 3)
    assert "stuff" in event.detail and "tx errors 128" in event.detail
    assert classify_error_frame(err_frame(0x040)).tx_errors is None


def test_classify_never_raises_on_odd_frames() -> None:
    assert classify_error_frame(can.Message(arbitration_id=0x40)) is None  # not an error frame
    short = classify_error_frame(err_frame(0x244, b"\x00\x20"))
    assert short.kind is BusEventKind.BUS_OFF and short.tx_errors == 0
    empty = can.Message(arbitration_id=0x4, is_error_frame=True, data=b"", timestamp=0.0)
    assert classify_error_frame(empty).kind is BusEventKind.ERROR_FRAME


def test_recv_returns_error_frames_as_events() -> None:
    name = channel_name()
    with (
        open_bus(f"virtual:{name}", contract=CONTRACT, kinds=("SENSOR",)) as rx,
        open_bus(f"virtual:{name}") as tx,
    ):
        tx.send(err_frame(0x040))
        msg, event = recv(rx, timeout=0.1)
        assert msg is None and event is not None and event.kind is BusEventKind.BUS_OFF
    # recv on a closed bus is an event, not a traceback
    msg, event = recv(rx, timeout=0.0)
    assert msg is None and event.kind is BusEventKind.RECEIVE_FAILED


def test_recv_without_waiting_looks_past_frames_the_filters_drop() -> None:
    """python-can's recv(0) returns None at the first queued frame its software filters drop
    (virtual bus), with a matching frame behind it; ours returns that frame, then None once the
    queue holds only dropped frames."""
    name = channel_name()
    with (
        open_bus(f"virtual:{name}", contract=CONTRACT, kinds=("SENSOR",)) as rx,
        open_bus(f"virtual:{name}") as tx,
    ):
        foreign = Encoder(CONTRACT, 0).status("PLANT_STATUS", 1)
        sensor = Encoder(CONTRACT, 2).sensor(7, 0.01, None)
        for m in (foreign, foreign, sensor, foreign):
            assert send(tx, m) is None
        msg, event = recv(rx, timeout=0.0)
        assert event is None and msg is not None and msg.arbitration_id == sensor.arbitration_id
        assert recv(rx, timeout=0.0) == (None, None)
        for m in (foreign, sensor):
            assert send(tx, m) is None
        assert rx.recv(timeout=0.0) is None  # what python-can alone does: the sensor frame waits
        msg, _ = recv(rx, timeout=0.0)
        assert msg is not None and msg.arbitration_id == sensor.arbitration_id


def test_fd_contract_on_virtual_bus() -> None:
    fd = load_contract(fd=True)
    name = channel_name()
    with (
        open_bus(f"virtual:{name}", contract=fd, kinds="SENSOR") as rx,
        open_bus(f"virtual:{name}", contract=fd) as tx,
    ):
        assert send(tx, Encoder(fd, 3).sensor(9, 0.1, None)) is None
        msg, event = recv(rx, timeout=0.1)
        assert event is None and msg is not None and msg.is_fd and msg.bitrate_switch
        reject, frame = Decoder(fd).decode(msg)
        assert reject is Reject.OK and frame.corner == 3 and frame.counter == 9


def test_send_only_bus_receives_no_contract_frames() -> None:
    name = channel_name()
    with (
        open_bus(f"virtual:{name}", contract=CONTRACT, kinds=()) as sender,
        open_bus(f"virtual:{name}") as other,
    ):
        for corner in range(4):
            enc = Encoder(CONTRACT, corner)
            for msg in (enc.sensor(0, 0.0), enc.damper_command(0, 0.0, 0.0), enc.status("CTRL_STATUS", 1)):
                assert send(other, msg) is None
        assert send(other, can.Message(arbitration_id=0x123, data=b"\x00", is_extended_id=False)) is None
        assert recv(sender, timeout=0.05) == (None, None)
        assert send(sender, Encoder(CONTRACT, 0).sensor(1, 0.0)) is None
        got, _ = recv(other, timeout=0.1)
        assert got is not None and got.arbitration_id == CONTRACT.frame_id("SENSOR", 0)


def test_every_bus_event_kind_carries_its_meaning() -> None:
    from bridge.bus import BUS_EVENT_MEANING, BusEvent, Severity
    from bridge.vocab import Fault

    assert set(BUS_EVENT_MEANING) == set(BusEventKind)
    recovered = {BusEventKind.RESTARTED, BusEventKind.ERROR_ACTIVE}
    for kind in BusEventKind:
        event = BusEvent(kind, 0, "x")
        assert (event.severity, event.fault) == BUS_EVENT_MEANING[kind]
        if kind is BusEventKind.BUS_OFF:
            assert event.fault is Fault.BUS_OFF and event.severity is Severity.FATAL
        elif kind in recovered:
            assert event.fault == Fault(0) and event.severity is Severity.INFO
        else:
            assert event.fault is Fault.BUS_ERROR and event.severity > Severity.INFO
