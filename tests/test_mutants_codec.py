"""Codec edges the round-trip tests do not reach (mutation run over ``bridge/codec.py``, issue #14).

- an integer status field outside its DBC range is refused, naming the value, the message and the
  field, and counted once;
- saturation: each clipped value counts exactly one saturation under its own name, lands at the
  limit of its own field (current 1 never in current 2's bits), and ``clipped`` is reset by the
  next frame;
- non-zero DBC offsets (a copy of the DBC with ``Current1``/``Current2`` offset by +0.5 A): the bytes
  equal cantools' encoding and decode back to the value (the project's own DBC has zero offsets, so
  the round-trip tests cannot see an offset applied with the wrong sign).
"""

from __future__ import annotations

import re
from importlib import resources

import pytest
from cantools.autosar import apply_profile2_crc

from bridge.codec import DamperCommandFrame, DamperMode, Decoder, Encoder, Reject, SensorFrame
from bridge.contract import load_contract
from bridge.errors import EncodeError

CONTRACT = load_contract()


@pytest.mark.parametrize(("kwargs", "field"), [({"state": 256}, "State"), ({"state": -1}, "State"),
                                               ({"state": 0, "faults": 1 << 16}, "Faults")])
def test_an_out_of_range_status_integer_is_refused_naming_it(kwargs: dict[str, int], field: str) -> None:
    enc = Encoder(CONTRACT)
    name, value = next((k, v) for k, v in kwargs.items() if k != "state" or field == "State")
    pattern = rf"{name}={value} is outside \d+\.\.\d+ \(CTRL_STATUS\w*\.{field}\)"
    for n in (1, 2):
        with pytest.raises(EncodeError, match=pattern):
            enc.status("CTRL_STATUS", **kwargs)
        assert enc.counts[Reject.OUT_OF_RANGE] == n


def test_each_saturation_is_counted_once_under_its_name_and_clipped_resets() -> None:
    enc, dec = Encoder(CONTRACT), Decoder(CONTRACT)
    y_hi = CONTRACT.message("SENSOR").signals["Displacement"].maximum
    _, f = dec.decode(enc.sensor(0, 10.0, 0.1))
    assert enc.clipped and enc.saturations["displacement_m"] == 1 and enc.saturations["velocity_mps"] == 0
    assert isinstance(f, SensorFrame) and f.displacement_m == pytest.approx(y_hi, abs=1e-5)
    enc.sensor(1, 0.0, 0.0)
    assert not enc.clipped  # reset by the next frame
    enc.sensor(2, 0.0, -1e3)
    assert enc.clipped and enc.saturations["velocity_mps"] == 1 and enc.saturations["displacement_m"] == 1
    enc.sensor(3, -10.0)
    assert enc.saturations["displacement_m"] == 2


@pytest.mark.parametrize(("i1", "i2"), [(10.0, 0.0), (-10.0, 0.3), (0.3, 10.0), (0.0, -10.0), (9.0, -9.0)])
def test_a_saturated_current_lands_at_its_own_fields_limit(i1: float, i2: float) -> None:
    enc, dec = Encoder(CONTRACT), Decoder(CONTRACT)
    lo1, hi1 = CONTRACT.current_range(1)
    lo2, hi2 = CONTRACT.current_range(2)
    reject, f = dec.decode(enc.damper_command(7, i1, i2, DamperMode.ACTIVE))
    assert reject is Reject.OK and isinstance(f, DamperCommandFrame)
    assert f.current1_a == pytest.approx(min(max(i1, lo1), hi1), abs=1e-4)
    assert f.current2_a == pytest.approx(min(max(i2, lo2), hi2), abs=1e-4)
    assert enc.saturations["current1_a"] == int(not lo1 <= i1 <= hi1)
    assert enc.saturations["current2_a"] == int(not lo2 <= i2 <= hi2)
    assert enc.clipped
    enc.damper_command(8, 0.0, 0.0)
    assert not enc.clipped


def _shifted_contract():
    """The project DBC with ``Current1`` offset by +0.5 A and narrowed to [-3.5, 4.5] A (``Current2``
    unchanged), and ``Displacement`` offset by +0.01 m and narrowed to [-1, 1] m (inside its bits)."""
    dbc = resources.files("bridge").joinpath("mrhil.dbc").read_text()
    dbc, n1 = re.subn(r"(SG_ Current1 : \d+\|\d+@1- )\(0\.0002,0\) \[-5\|5\]", r"\1(0.0002,0.5) [-3.5|4.5]",
                      dbc)
    dbc, n2 = re.subn(r"(SG_ Displacement : \d+\|\d+@1- )\(1E-005,0\) \[-2\.62144\|2\.62143\]",
                      r"\1(1E-005,0.01) [-1|1]", dbc)
    assert n1 >= 4 and n2 >= 4, "the DBC's signals changed: update this test's patterns"
    return load_contract(dbc_text=dbc)


@pytest.mark.parametrize(("i1", "i2"), [(1.0, -2.0), (-3.0, 4.75), (0.5, 0.5), (10.0, -9.0), (-10.0, 9.0)])
def test_offsets_and_own_ranges_encode_like_cantools_and_decode_back(i1: float, i2: float) -> None:
    contract = _shifted_contract()
    enc, dec = Encoder(contract), Decoder(contract)
    assert contract.current_range(1) == (-3.5, 4.5) and contract.current_range(2) == (-5.0, 5.0)
    msg = enc.damper_command(3, i1, i2, DamperMode.ACTIVE)
    c1, c2 = min(max(i1, -3.5), 4.5), min(max(i2, -5.0), 5.0)
    cm = contract.cantools_message("DAMPER_CMD", 0)
    values = {"E2E_CRC": 0, "E2E_AliveCounter": msg.data[1] & 0x0F, "Mode": 1, "Current1": c1,
              "Current2": c2, "CounterEcho": 3}  # ACTIVE = 1 in the DBC's DamperMode table
    want = apply_profile2_crc(cm.encode(values, strict=True), cm)
    assert want is not None and bytes(msg.data) == bytes(want)
    reject, f = dec.decode(msg)
    assert reject is Reject.OK and isinstance(f, DamperCommandFrame)
    assert (f.current1_a, f.current2_a) == (pytest.approx(c1, abs=1e-4), pytest.approx(c2, abs=1e-4))


@pytest.mark.parametrize("velocity", [None, 0.25])
def test_displacement_offset_decodes_back_and_beyond_its_range_is_rejected(velocity: float | None) -> None:
    narrow = _shifted_contract()
    enc, dec = Encoder(narrow), Decoder(narrow)
    reject, f = dec.decode(enc.sensor(5, 0.5, velocity))
    assert reject is Reject.OK and isinstance(f, SensorFrame)
    assert f.displacement_m == pytest.approx(0.5, abs=1e-5)
    # 2 m fits the project DBC's 19 bits but not the narrowed range: same ids and data IDs, so the
    # frame passes the E2E checks and must be rejected for its value
    reject, f = Decoder(narrow).decode(Encoder(CONTRACT).sensor(6, 2.0, velocity))  # first frame per id
    assert (reject, f) == (Reject.OUT_OF_RANGE, None)


def test_a_non_integer_status_field_is_refused_naming_it() -> None:
    enc = Encoder(CONTRACT)
    with pytest.raises(EncodeError, match=r"state=1\.5 is not an integer \(CTRL_STATUS\w*\)"):
        enc.status("CTRL_STATUS", 1.5)  # type: ignore[arg-type]
    with pytest.raises(EncodeError, match=r"faults='x' is not an integer"):
        enc.status("CTRL_STATUS", 0, "x")  # type: ignore[arg-type]
