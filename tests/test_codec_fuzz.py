"""Fuzz the decoder: random ids, DLCs, bytes and flags never raise, and every call is counted."""

from __future__ import annotations

import random
from types import SimpleNamespace

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.codec import Decoder, Encoder, Reject, SensorFrame
from bridge.contract import load_contract

CONTRACT = load_contract()
KNOWN_IDS = sorted(CONTRACT.by_frame_id)

ids = st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF))
frames = st.builds(
    lambda fid, data, ext, rtr, err, fd: can.Message(
        arbitration_id=fid, data=data, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err, is_fd=fd
    ),
    ids,
    st.binary(min_size=0, max_size=64),
    st.booleans(),
    st.booleans() | st.just(False),
    st.booleans() | st.just(False),
    st.booleans(),
)


@pytest.mark.matrix(
    case="random frames (decoder, Hypothesis)",
    injected="up to 40 random frames x 400 examples",
    expected="decode never raises; every frame counted; OK only with a valid CRC",
    data_lost="n/a",
)
@settings(max_examples=400, deadline=None)
@given(st.lists(frames, min_size=1, max_size=40))
def test_random_frames_never_raise_and_are_counted(msgs) -> None:
    dec = Decoder(CONTRACT)
    for msg in msgs:
        reject, frame = dec.decode(msg)
        assert isinstance(reject, Reject)
        assert (frame is None) == (reject is not Reject.OK)
        if reject is Reject.OK:
            # only a contract id with an 8-byte payload whose E2E CRC checks can pass
            spec = CONTRACT.by_frame_id[msg.arbitration_id]
            assert len(msg.data) == 8 and spec.e2e.check_crc(msg.data) and not msg.is_error_frame
    assert sum(dec.counts.values()) == len(msgs)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_corrupted_valid_frames(data) -> None:
    corner = data.draw(st.integers(0, 3))
    enc = Encoder(CONTRACT, corner)
    msg = data.draw(
        st.sampled_from(
            [
                enc.sensor(7, 0.05, -0.3),
                enc.damper_command(7, 1.0, -2.0),
                enc.status("PLANT_STATUS", 2, 5, 9),
            ]
        )
    )
    buf = bytearray(msg.data)
    n_flips = data.draw(st.integers(1, 3))
    # any bit but the alive counter nibble (bits 8..11): a counter flip also changes the data ID the
    # CRC is computed with (profile 2 picks DataIDList[counter]), which can mask it by chance.
    positions = [b for b in range(64) if not 8 <= b < 12]
    for bit in data.draw(
        st.lists(st.sampled_from(positions), min_size=n_flips, max_size=n_flips, unique=True)
    ):
        buf[bit // 8] ^= 1 << (bit % 8)
    bad = can.Message(arbitration_id=msg.arbitration_id, data=buf, is_extended_id=False)
    dec = Decoder(CONTRACT)
    reject, frame = dec.decode(bad)
    # CRC8H2F has Hamming distance 4 up to 119 data bits: all 1..3-bit errors are detected
    assert reject is Reject.BAD_CRC and frame is None
    assert dec.counts[Reject.BAD_CRC] == 1


def test_dlc_and_id_checks() -> None:
    enc, dec = Encoder(CONTRACT, 0), Decoder(CONTRACT)
    good = enc.sensor(1, 0.0)
    short = can.Message(arbitration_id=good.arbitration_id, data=good.data[:7], is_extended_id=False)
    long_ = can.Message(arbitration_id=good.arbitration_id, data=good.data + b"\0", is_extended_id=False)
    ext = can.Message(arbitration_id=good.arbitration_id, data=good.data, is_extended_id=True)
    rtr = can.Message(arbitration_id=good.arbitration_id, is_remote_frame=True, dlc=8, is_extended_id=False)
    err = can.Message(
        arbitration_id=good.arbitration_id, is_error_frame=True, data=good.data, is_extended_id=False
    )
    unknown = can.Message(arbitration_id=0x7FF, data=good.data, is_extended_id=False)
    assert dec.decode(short)[0] is Reject.WRONG_DLC
    assert dec.decode(long_)[0] is Reject.WRONG_DLC
    assert dec.decode(rtr)[0] is Reject.WRONG_DLC
    assert dec.decode(ext)[0] is Reject.UNKNOWN_ID
    assert dec.decode(err)[0] is Reject.UNKNOWN_ID
    assert dec.decode(unknown)[0] is Reject.UNKNOWN_ID
    assert dec.decode(good)[0] is Reject.OK
    assert (
        dec.counts[Reject.WRONG_DLC] == 3
        and dec.counts[Reject.UNKNOWN_ID] == 3
        and dec.counts[Reject.OK] == 1
    )


@pytest.mark.matrix(
    case="malformed frame objects (decoder)",
    injected="objects with odd ids/data types",
    expected="decode never raises, rejects them",
    data_lost="n/a",
)
def test_malformed_objects_never_raise() -> None:
    dec = Decoder(CONTRACT)
    fid = KNOWN_IDS[0]
    weird = [
        SimpleNamespace(),  # no attributes at all
        SimpleNamespace(arbitration_id=[1], is_error_frame=False, is_extended_id=False),  # unhashable id
        SimpleNamespace(
            arbitration_id=fid, is_error_frame=False, is_extended_id=False, is_remote_frame=False, data=None
        ),
        SimpleNamespace(
            arbitration_id=fid,
            is_error_frame=False,
            is_extended_id=False,
            is_remote_frame=False,
            data=[300] * 8,
        ),
        SimpleNamespace(
            arbitration_id=fid,
            is_error_frame=False,
            is_extended_id=False,
            is_remote_frame=False,
            data="abcdefgh",
        ),
        None,
    ]
    results = [dec.decode(w)[0] for w in weird]  # type: ignore[arg-type]
    assert (
        results[0] is Reject.UNKNOWN_ID
        and results[1] is Reject.UNKNOWN_ID
        and results[-1] is Reject.UNKNOWN_ID
    )
    assert all(r is Reject.WRONG_DLC for r in results[2:5])
    assert sum(dec.counts.values()) == len(weird)


def test_counter_repeat_skip_and_resync() -> None:
    enc, dec = Encoder(CONTRACT, 1), Decoder(CONTRACT)
    msgs = [enc.damper_command(i, 0.0, 0.0) for i in range(8)]
    assert dec.decode(msgs[0])[0] is Reject.OK
    assert dec.decode(msgs[0])[0] is Reject.COUNTER_REPEATED
    assert dec.decode(msgs[1])[0] is Reject.OK
    assert dec.decode(msgs[3])[0] is Reject.COUNTER_SKIPPED  # msgs[2] lost
    assert dec.decode(msgs[4])[0] is Reject.OK  # resynchronised on msgs[3]
    assert dec.decode(msgs[2])[0] is Reject.COUNTER_SKIPPED  # stale frame: delta 14
    dec.reset()
    assert dec.decode(msgs[7])[0] is Reject.OK
    # counters are tracked per frame id: another corner's frames do not interfere
    other = Encoder(CONTRACT, 2).damper_command(0, 0.0, 0.0)
    assert dec.decode(other)[0] is Reject.OK
    assert dec.counts[Reject.COUNTER_SKIPPED] == 2 and dec.counts[Reject.COUNTER_REPEATED] == 1


def test_max_delta_counter_tolerates_losses_and_counts_them() -> None:
    enc, dec = Encoder(CONTRACT, 0), Decoder(CONTRACT, max_delta_counter=3)
    msgs = [enc.sensor(i, 0.0) for i in range(10)]
    assert dec.decode(msgs[0])[0] is Reject.OK
    assert dec.decode(msgs[3])[0] is Reject.OK  # 2 lost, tolerated
    assert dec.lost == 2
    assert dec.decode(msgs[8])[0] is Reject.COUNTER_SKIPPED  # 4 lost
    assert dec.lost == 2


def _noise(rng: random.Random) -> can.Message:
    """A frame with a contract id (11-bit, as the contract's) and a random payload (0..8 bytes) that is
    never a valid frame: an 8-byte payload is redrawn until its E2E CRC fails (a random one passes
    with p = 1/256)."""
    fid = rng.choice(KNOWN_IDS)
    data = rng.randbytes(rng.randrange(9))
    while len(data) == 8 and CONTRACT.by_frame_id[fid].e2e.check_crc(data):
        data = rng.randbytes(8)
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def _mixed_stream(seed: int, n_steps: int) -> tuple[list[can.Message], list[int], list[tuple[int, int]]]:
    """The stream of the test below and, tracked here without a decoder, the clean in-order frames.

    Each step encodes a SENSOR frame for a random corner (payload counter = step) and then, by a
    random draw: drops it (5 %), delivers it twice with a noise frame between the copies (5 %),
    delivers a noise frame and then it (5 %), or delivers it (85 %). Each frame id has its own
    sequence ``s = 0, 1, ...`` of encoded frames (the sender's alive counter follows it); a delivered
    frame is *clean and in order* iff it is the first delivered of its id or ``s`` is one more than
    the last delivered frame of that id (a frame after a drop is out of order; a second copy repeats).
    Returns (stream, indices of the clean frames in the stream, their (corner, counter)).
    """
    rng = random.Random(seed)
    encs = [Encoder(CONTRACT, c) for c in range(4)]
    stream: list[can.Message] = []
    clean: list[int] = []
    expected: list[tuple[int, int]] = []
    next_seq: dict[int, int] = {}
    last_delivered: dict[int, int] = {}

    def deliver(msg: can.Message, seq: int, corner: int, counter: int) -> None:
        fid = msg.arbitration_id
        if fid not in last_delivered or seq == last_delivered[fid] + 1:
            clean.append(len(stream))
            expected.append((corner, counter))
        last_delivered[fid] = seq
        stream.append(msg)

    for step in range(n_steps):
        corner = rng.randrange(4)
        msg = encs[corner].sensor(step, rng.uniform(-0.2, 0.2), rng.choice([None, rng.uniform(-2, 2)]))
        seq = next_seq.get(msg.arbitration_id, 0)
        next_seq[msg.arbitration_id] = seq + 1
        action = rng.random()
        if action < 0.05:
            continue  # dropped on the bus
        if action < 0.1:
            deliver(msg, seq, corner, step)  # duplicated: the first copy
        if action < 0.15:
            stream.append(_noise(rng))
        deliver(msg, seq, corner, step)
    return stream, clean, expected


def test_random_stream_with_drops_duplicates_and_noise() -> None:
    """A long mixed stream: every decode is counted, and the OK frames are exactly the clean in-order
    ones, in order (the generator tracks them by sequence number, independently of the decoder)."""
    stream, clean, expected = _mixed_stream(1234, 3000)
    dec = Decoder(CONTRACT)
    accepted: list[int] = []
    got: list[tuple[int, int]] = []
    for i, msg in enumerate(stream):
        reject, frame = dec.decode(msg)
        if reject is Reject.OK:
            assert isinstance(frame, SensorFrame)
            accepted.append(i)
            got.append((frame.corner, frame.counter))
    assert accepted == clean
    assert got == expected
    assert sum(dec.counts.values()) == len(stream)
    assert dec.counts[Reject.OK] == len(clean) > 2000
    # the stream exercises every kind of fault
    assert dec.counts[Reject.COUNTER_SKIPPED] > 0 and dec.counts[Reject.COUNTER_REPEATED] > 0
    assert dec.counts[Reject.WRONG_DLC] > 0 and dec.counts[Reject.BAD_CRC] > 0
