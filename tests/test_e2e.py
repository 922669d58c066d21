"""AUTOSAR E2E profile 2: our table-driven CRC against crccheck and cantools.autosar."""

from __future__ import annotations

import crccheck
import pytest
from cantools.autosar import check_profile2_crc, compute_profile2_crc
from hypothesis import given
from hypothesis import strategies as st

from bridge.contract import load_contract
from bridge.e2e import (
    COUNTER_MODULO,
    Profile2,
    counter_delta,
    crc8h2f,
    parse_data_id_list,
    profile2_crc,
    profile2_crc8,
)
from bridge.errors import ContractError

payloads = st.binary(min_size=2, max_size=64)
data_ids = st.integers(0, 255)


def test_crc8h2f_check_value() -> None:
    # AUTOSAR SWS CRC Library: CRC8H2F check value over "123456789" is 0xDF.
    assert crc8h2f(b"123456789") == 0xDF


@given(st.binary(max_size=64))
def test_crc8h2f_matches_crccheck(data: bytes) -> None:
    assert crc8h2f(data) == crccheck.crc.Crc8Autosar().calc(data)


@given(payloads, data_ids)
def test_profile2_crc_matches_cantools(payload: bytes, data_id: int) -> None:
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


@given(st.binary(min_size=8, max_size=8), data_ids)
def test_unrolled_crc_matches(payload: bytes, data_id: int) -> None:
    assert profile2_crc8(payload, data_id) == profile2_crc(payload, data_id)


def test_profile2_crc_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        profile2_crc(b"\x00", 1)
    with pytest.raises(ValueError, match="256"):
        profile2_crc(b"\x00\x00", 256)


@given(st.binary(min_size=8, max_size=8), st.integers(0, 100), st.data())
def test_protect_then_cantools_check_and_bit_flips(payload: bytes, counter: int, data: st.DataObject) -> None:
    contract = load_contract()
    spec = contract.message("SENSOR", 3)
    buf = bytearray(payload)
    spec.e2e.protect(buf, counter)
    assert buf[1] & 0x0F == counter % COUNTER_MODULO
    assert buf[1] >> 4 == payload[1] >> 4  # high nibble untouched
    assert spec.e2e.check_crc(buf)
    # cantools' message-based check uses the DataIDList load_contract attached to the message.
    assert check_profile2_crc(bytes(buf), contract.cantools_message("SENSOR", 3)) is True
    bit = data.draw(st.integers(0, 63))
    corrupt = bytearray(buf)
    corrupt[bit // 8] ^= 1 << (bit % 8)
    assert not spec.e2e.check_crc(corrupt)  # CRC8 detects every single-bit error


@pytest.mark.matrix(
    case="frame of another id replayed",
    injected="a payload protected for SENSOR corner 0 checked as corner 1",
    expected="E2E CRC check fails (data ID bound into the CRC)",
    data_lost="the misrouted frame",
)
def test_data_id_is_bound_into_the_crc() -> None:
    # The same payload protected for another message must fail that message's check.
    contract = load_contract()
    a, b = contract.message("SENSOR", 0).e2e, contract.message("SENSOR", 1).e2e
    assert a.data_ids != b.data_ids
    buf = bytearray(8)
    a.protect(buf, 5)
    assert a.check_crc(buf)
    assert not b.check_crc(buf)


def test_counter_delta_wraps() -> None:
    assert counter_delta(15, 0) == 1
    assert counter_delta(3, 3) == 0
    assert counter_delta(3, 2) == 15
    assert counter_delta(14, 1) == 3


def test_parse_data_id_list() -> None:
    ids = parse_data_id_list(",".join(str(i) for i in range(16)))
    assert ids == tuple(range(16))
    assert parse_data_id_list(", ".join(f"0x{i:02X}" for i in range(16, 32))) == tuple(range(16, 32))
    with pytest.raises(ContractError, match="needs 16"):
        parse_data_id_list("1,2,3", "SENSOR_FL")
    with pytest.raises(ContractError, match="'zz'"):
        parse_data_id_list(",".join(["zz"] + ["1"] * 15), "SENSOR_FL")
    with pytest.raises(ContractError, match="'300'"):
        parse_data_id_list(",".join(["300"] + ["1"] * 15), "SENSOR_FL")
    with pytest.raises(ContractError):
        Profile2((1, 2, 3))
