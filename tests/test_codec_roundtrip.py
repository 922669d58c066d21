"""Round-trip property tests of every frame: our precompiled codec against cantools + cantools E2E.

For each frame kind and corner, the bytes we encode must equal ``cantools`` ``Message.encode`` of the
same values (saturated to the DBC range) protected by ``cantools.autosar.apply_profile2_crc``; and
our decode of any CRC-valid payload must equal ``cantools`` ``Message.decode`` of it, or be a typed
rejection exactly when a raw value lies outside the DBC range.
"""

from __future__ import annotations

import math

import can
import pytest
from cantools.autosar import apply_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.codec import (
    DamperCommandFrame,
    DamperMode,
    Decoder,
    Encoder,
    Reject,
    SensorFrame,
    StatusFrame,
)
from bridge.contract import load_contract
from bridge.errors import EncodeError

CONTRACT = load_contract()
corners = st.integers(0, CONTRACT.corners - 1)
alives = st.integers(0, 15)


def sig(kind: str, name: str):
    return CONTRACT.message(kind).signals[name]


def physical(kind: str, name: str, margin: float) -> st.SearchStrategy[float]:
    """Floats across the signal's range, its exact edges, and beyond them by up to ``margin``."""
    s = sig(kind, name)
    lo, hi = s.minimum, s.maximum
    return st.one_of(
        st.floats(lo, hi),
        st.sampled_from([lo, hi, 0.0, lo + s.scale, hi - s.scale, lo - s.scale / 2, hi + s.scale / 2]),
        st.floats(lo - margin, hi + margin),
        st.floats(-1e300, 1e300),
    )


def clamp(kind: str, name: str, value: float) -> float:
    s = sig(kind, name)
    return min(max(value, s.minimum), s.maximum)


def expected_bytes(kind: str, corner: int, values: dict[str, float | int], alive: int) -> bytes:
    msg = CONTRACT.cantools_message(kind, corner)
    payload = msg.encode({"E2E_CRC": 0, "E2E_AliveCounter": alive, **values}, strict=True)
    protected = apply_profile2_crc(payload, msg)
    assert protected is not None
    return bytes(protected)


def advance(enc: Encoder, kind: str, alive: int) -> None:
    """Bring the encoder's alive counter for ``kind`` to ``alive`` by encoding throw-away frames."""
    for _ in range(alive):
        if kind == "SENSOR":
            enc.sensor(0, 0.0)
        elif kind == "DAMPER_CMD":
            enc.damper_command(0, 0.0, 0.0, DamperMode.PASSIVE)
        else:
            enc.status(kind, 0)


@settings(max_examples=300, deadline=None)
@given(
    corner=corners,
    alive=alives,
    counter=st.integers(0, 10**7),
    y=physical("SENSOR", "Displacement", 3.0),
    z=st.none() | physical("SENSOR", "Velocity", 30.0),
)
def test_sensor_encode_matches_cantools(corner, alive, counter, y, z) -> None:
    enc = Encoder(CONTRACT, corner)
    advance(enc, "SENSOR", alive)
    msg = enc.sensor(counter, y, z)
    values = {
        "VelocityValid": int(z is not None),
        "Displacement": clamp("SENSOR", "Displacement", y),
        "Velocity": 0 if z is None else clamp("SENSOR", "Velocity", z),
        "SampleCounter": counter % 65536,
    }
    assert bytes(msg.data) == expected_bytes("SENSOR", corner, values, alive)
    assert msg.arbitration_id == CONTRACT.frame_id("SENSOR", corner) and msg.dlc == 8
    assert not msg.is_extended_id and not msg.is_fd

    reject, frame = Decoder(CONTRACT).decode(msg)
    assert reject is Reject.OK and isinstance(frame, SensorFrame)
    ref = CONTRACT.cantools_message("SENSOR", corner).decode(msg.data, decode_choices=False)
    assert frame.displacement_m == ref["Displacement"]
    assert (
        abs(frame.displacement_m - values["Displacement"]) <= sig("SENSOR", "Displacement").scale / 2 + 1e-12
    )
    assert frame.counter == ref["SampleCounter"] == counter % 65536
    assert frame.corner == corner and frame.alive == alive
    assert frame.velocity_valid is (z is not None)
    if z is None:
        assert frame.velocity_mps is None
    else:
        assert frame.velocity_mps == ref["Velocity"]
    # "clipped" means outside the range by more than the rounding half-step
    far = abs(values["Displacement"] - y) > sig("SENSOR", "Displacement").scale or (
        z is not None and abs(values["Velocity"] - z) > sig("SENSOR", "Velocity").scale
    )
    outside = values["Displacement"] != y or (z is not None and values["Velocity"] != z)
    assert (not far or enc.clipped) and (not enc.clipped or outside)


@settings(max_examples=300, deadline=None)
@given(
    corner=corners,
    alive=alives,
    echo=st.integers(0, 10**6),
    i1=physical("DAMPER_CMD", "Current1", 5.0),
    i2=physical("DAMPER_CMD", "Current2", 5.0),
    mode=st.sampled_from(list(DamperMode)),
)
def test_damper_command_encode_matches_cantools(corner, alive, echo, i1, i2, mode) -> None:
    enc = Encoder(CONTRACT, corner)
    advance(enc, "DAMPER_CMD", alive)
    msg = enc.damper_command(echo, i1, i2, mode)
    values = {
        "Mode": mode.name,
        "Current1": clamp("DAMPER_CMD", "Current1", i1),
        "Current2": clamp("DAMPER_CMD", "Current2", i2),
        "CounterEcho": echo % 65536,
    }
    assert bytes(msg.data) == expected_bytes("DAMPER_CMD", corner, values, alive)
    reject, frame = Decoder(CONTRACT).decode(msg)
    assert reject is Reject.OK and isinstance(frame, DamperCommandFrame)
    ref = CONTRACT.cantools_message("DAMPER_CMD", corner).decode(msg.data)
    assert frame.current1_a == ref["Current1"] and frame.current2_a == ref["Current2"]
    assert frame.mode is mode and str(ref["Mode"]) == mode.name
    assert frame.counter_echo == echo % 65536 and frame.corner == corner and frame.alive == alive
    lo, hi = CONTRACT.current_range(1)
    assert lo <= frame.current1_a <= hi
    assert abs(frame.current1_a - values["Current1"]) <= CONTRACT.current_resolution(1) / 2 + 1e-12
    step = CONTRACT.current_resolution(1)
    far = abs(values["Current1"] - i1) > step or abs(values["Current2"] - i2) > step
    outside = values["Current1"] != i1 or values["Current2"] != i2
    assert (not far or enc.clipped) and (not enc.clipped or outside)


@settings(max_examples=200, deadline=None)
@given(
    kind=st.sampled_from(["CTRL_STATUS", "PLANT_STATUS"]),
    corner=corners,
    alive=alives,
    state=st.integers(0, 255),
    faults=st.integers(0, 0xFFFF),
    overruns=st.one_of(
        st.integers(0, 2**24 - 1), st.integers(0, 2**40), st.sampled_from([0, 2**24 - 1, 2**24])
    ),
)
def test_status_encode_matches_cantools(kind, corner, alive, state, faults, overruns) -> None:
    enc = Encoder(CONTRACT, corner)
    advance(enc, kind, alive)
    msg = enc.status(kind, state, faults, overruns)
    over_max = sig(kind, "LoopOverruns").raw_max
    values = {"State": state, "Faults": faults, "LoopOverruns": min(overruns, over_max)}
    assert bytes(msg.data) == expected_bytes(kind, corner, values, alive)
    reject, frame = Decoder(CONTRACT).decode(msg)
    assert reject is Reject.OK and isinstance(frame, StatusFrame)
    assert (frame.kind, frame.corner, frame.state, frame.faults, frame.overruns, frame.alive) == (
        kind,
        corner,
        state,
        faults,
        min(overruns, over_max),
        alive,
    )


RAW_KINDS = ["SENSOR", "DAMPER_CMD", "CTRL_STATUS", "PLANT_STATUS"]


@st.composite
def raw_payloads(draw):
    """Any raw value of every signal (full bit width, in and out of the DBC range), CRC-protected."""
    kind = draw(st.sampled_from(RAW_KINDS))
    corner = draw(corners)
    spec = CONTRACT.message(kind, corner)
    raw = {}
    for name, s in spec.signals.items():
        if s.is_signed:
            lo, hi = -(1 << (s.length - 1)), (1 << (s.length - 1)) - 1
        else:
            lo, hi = 0, (1 << s.length) - 1
        raw[name] = draw(
            st.one_of(
                st.integers(lo, hi),
                st.sampled_from(
                    [lo, hi, s.raw_min, s.raw_max, max(lo, s.raw_min - 1), min(hi, s.raw_max + 1)]
                ),
            )
        )
    raw["E2E_CRC"] = 0
    msg = CONTRACT.cantools_message(kind, corner)
    payload = msg.encode(raw, scaling=False, strict=False)
    return kind, corner, raw, bytes(apply_profile2_crc(payload, msg))


@settings(max_examples=500, deadline=None)
@given(raw_payloads())
def test_decode_full_raw_range_matches_cantools(case) -> None:
    kind, corner, raw, data = case
    spec = CONTRACT.message(kind, corner)
    msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data)
    dec = Decoder(CONTRACT)
    reject, frame = dec.decode(msg)
    relevant = {
        "SENSOR": ["Displacement"] + (["Velocity"] if raw.get("VelocityValid") else []),
        "DAMPER_CMD": ["Mode", "Current1", "Current2"],
        "CTRL_STATUS": ["State", "Faults", "LoopOverruns"],
        "PLANT_STATUS": ["State", "Faults", "LoopOverruns"],
    }[kind]
    in_range = all(spec.signals[n].raw_min <= raw[n] <= spec.signals[n].raw_max for n in relevant)
    if kind == "DAMPER_CMD":
        in_range = in_range and raw["Mode"] in spec.signals["Mode"].choices
    assert dec.counts[reject] == 1 and sum(dec.counts.values()) == 1
    if not in_range:
        assert reject is Reject.OUT_OF_RANGE and frame is None
        return
    assert reject is Reject.OK
    ref = CONTRACT.cantools_message(kind, corner).decode(data, decode_choices=False)
    assert frame.alive == ref["E2E_AliveCounter"] and frame.corner == corner
    if kind == "SENSOR":
        assert frame.displacement_m == ref["Displacement"] and frame.counter == ref["SampleCounter"]
        assert frame.velocity_valid == bool(ref["VelocityValid"])
        assert frame.velocity_mps == (ref["Velocity"] if ref["VelocityValid"] else None)
    elif kind == "DAMPER_CMD":
        assert (frame.current1_a, frame.current2_a, int(frame.mode), frame.counter_echo) == (
            ref["Current1"],
            ref["Current2"],
            ref["Mode"],
            ref["CounterEcho"],
        )
    else:
        assert (frame.state, frame.faults, frame.overruns) == (
            ref["State"],
            ref["Faults"],
            ref["LoopOverruns"],
        )


def test_alive_counter_sequence_and_decoder_acceptance() -> None:
    enc, dec = Encoder(CONTRACT, 2), Decoder(CONTRACT)
    for i in range(40):
        msg = enc.sensor(i, 0.001 * i, None)
        assert msg.data[1] & 0x0F == i % 16
        reject, frame = dec.decode(msg)
        assert reject is Reject.OK and frame.counter == i
        msg = enc.damper_command(i, 0.1, -0.1)
        assert msg.data[1] & 0x0F == i % 16  # separate counter per message
        assert dec.decode(msg)[0] is Reject.OK
    assert dec.counts[Reject.OK] == 80 and enc.counts[Reject.OK] == 80


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_not_finite_is_refused_and_counted(bad) -> None:
    enc = Encoder(CONTRACT, 0)
    enc.damper_command(0, 0.0, 0.0)
    with pytest.raises(EncodeError, match="current2_a") as info:
        enc.damper_command(1, 0.0, bad)
    assert isinstance(info.value, ValueError) and info.value.reject is Reject.NOT_FINITE
    with pytest.raises(EncodeError, match="displacement_m"):
        enc.sensor(1, bad)
    with pytest.raises(EncodeError, match="velocity_mps"):
        enc.sensor(1, 0.0, bad)
    assert enc.counts[Reject.NOT_FINITE] == 3
    # a refused encode does not consume an alive counter value
    assert enc.damper_command(2, 0.0, 0.0).data[1] & 0x0F == 1


def test_encode_rejects_bad_integer_fields() -> None:
    enc = Encoder(CONTRACT, 0)
    with pytest.raises(EncodeError, match="state=256"):
        enc.status("CTRL_STATUS", 256)
    with pytest.raises(EncodeError, match="faults=-1"):
        enc.status("CTRL_STATUS", 0, -1)
    with pytest.raises(EncodeError, match="overruns=-3"):
        enc.status("CTRL_STATUS", 0, 0, -3)
    with pytest.raises(EncodeError, match=r"counter=1\.5"):
        enc.sensor(1.5, 0.0)
    with pytest.raises(EncodeError, match="mode='FAST'"):
        enc.damper_command(0, 0.0, 0.0, "FAST")
    with pytest.raises(EncodeError, match="displacement_m='x'"):
        enc.sensor(0, "x")
    with pytest.raises(ValueError, match="'SENSOR'"):
        enc.status("SENSOR", 0)
    assert enc.counts[Reject.OUT_OF_RANGE] == 6
    assert enc.damper_command(0, 0.0, 0.0, "TEST").data  # names are accepted too


def test_fd_contract_frames() -> None:
    fd = load_contract(fd=True)
    msg = Encoder(fd, 1).sensor(3, 0.05, 0.5)
    assert msg.is_fd and msg.bitrate_switch and msg.dlc == 8
    reject, frame = Decoder(fd).decode(msg)
    assert reject is Reject.OK and frame.displacement_m == pytest.approx(0.05)


def test_overridden_ids_are_used() -> None:
    c = load_contract(id_overrides={"DAMPER_CMD": 0x400})
    msg = Encoder(c, 3).damper_command(0, 1.0, 1.0)
    assert msg.arbitration_id == 0x403
    assert Decoder(c).decode(msg)[0] is Reject.OK
    assert Decoder(CONTRACT).decode(msg)[0] is Reject.UNKNOWN_ID


def test_bad_corner_and_mode_numbers_come_from_the_dbc(tmp_path) -> None:
    with pytest.raises(ValueError, match="corner 4"):
        Encoder(CONTRACT, 4)
    choices = CONTRACT.message("DAMPER_CMD").signals["Mode"].choices
    assert {name: raw for raw, name in choices.items()} == {m.name: int(m) for m in DamperMode}
    # A DBC that numbers the modes differently: the wire follows the DBC, the enum follows the name.
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "bridge" / "mrhil.dbc").read_text()
    text = text.replace(
        'Mode 3 "TEST" 2 "LISTEN_ONLY" 1 "ACTIVE" 0 "PASSIVE"',
        'Mode 3 "PASSIVE" 2 "TEST" 1 "LISTEN_ONLY" 0 "ACTIVE"',
    )
    path = tmp_path / "renumbered.dbc"
    path.write_text(text)
    other = load_contract(path)
    msg = Encoder(other, 0).damper_command(0, 0.0, 0.0, DamperMode.PASSIVE)
    assert other.cantools_message("DAMPER_CMD", 0).decode(msg.data, decode_choices=False)["Mode"] == 3
    reject, frame = Decoder(other).decode(msg)
    assert reject is Reject.OK and frame.mode is DamperMode.PASSIVE
