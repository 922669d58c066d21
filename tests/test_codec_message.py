"""CodecMessage: the Encoder's frames behave as can.Message, and copy the way python-can copies."""

from __future__ import annotations

import copy
import pickle
import uuid

import can

from bridge.codec import CodecMessage, Decoder, Encoder, Reject
from bridge.contract import load_contract

_FIELDS = [s for s in can.Message.__slots__ if s != "__weakref__"]


def _fields(msg: can.Message) -> dict[str, object]:
    return {name: getattr(msg, name) for name in _FIELDS}


def test_encoded_frame_has_the_fields_can_message_would_give() -> None:
    enc = Encoder(load_contract(), corner=1)
    msg = enc.damper_command(7, 0.5, -1.25)
    assert isinstance(msg, can.Message) and type(msg) is CodecMessage
    ref = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                      data=bytes(msg.data), is_fd=msg.is_fd, bitrate_switch=msg.is_fd, check=True)
    assert _fields(msg) == _fields(ref)
    assert msg.equals(ref, timestamp_delta=None)


def test_deepcopy_is_independent_and_equal_to_the_generic_copy() -> None:
    msg = Encoder(load_contract(), corner=0).sensor(3, 0.012, -0.4)
    msg.timestamp, msg.channel = 12.5, "vcan0"
    dup = copy.deepcopy(msg)
    generic = can.Message.__deepcopy__(msg, {})
    assert type(dup) is CodecMessage and dup is not msg and dup.data is not msg.data
    assert _fields(dup) == _fields(generic)
    dup.data[2] ^= 0xFF
    assert msg.data != dup.data  # the copy owns its payload


def test_pickles_for_multiprocessing() -> None:
    msg = Encoder(load_contract(), corner=2).damper_command(1, 0.1, 0.2)
    back = pickle.loads(pickle.dumps(msg))
    assert type(back) is CodecMessage and _fields(back) == _fields(msg)


def test_through_the_virtual_bus_and_back_into_the_decoder() -> None:
    contract = load_contract()
    name = f"virtual:codec-{uuid.uuid4().hex[:8]}"
    from bridge.bus import open_bus, send

    a = open_bus(name, contract=None, kinds=None)
    b = open_bus(name, contract=None, kinds=None)
    try:
        msg = Encoder(contract, corner=0).sensor(5, 0.02, 0.3)
        assert send(a, msg) is None
        got = b.recv(1.0)
        assert got is not None and got is not msg and bytes(got.data) == bytes(msg.data)
        reject, frame = Decoder(contract).decode(got)
        assert reject is Reject.OK and frame is not None and frame.counter == 5
    finally:
        a.shutdown()
        b.shutdown()
