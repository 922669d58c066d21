"""E2E profile 2 edges the property tests do not reach (mutation run over ``bridge/e2e.py``, issue #14).

- ``check_crc`` answers False, never raises, for payloads too short to hold CRC and counter (0 or 1
  byte), and True for a 2-byte payload that ``protect`` wrote;
- ``parse_data_id_list`` accepts 0 and 255 and refuses 256 and -1, naming the entry.
"""

from __future__ import annotations

import pytest

from bridge.e2e import Profile2, parse_data_id_list
from bridge.errors import ContractError

P = Profile2.from_list(range(16))


@pytest.mark.parametrize("payload", [b"", b"\x00", bytearray(b"\xff")])
def test_check_crc_is_false_for_too_short_payloads(payload: bytes) -> None:
    assert P.check_crc(payload) is False


def test_a_two_byte_protected_payload_checks() -> None:
    buf = bytearray(b"\x00\x50")
    P.protect(buf, 21)  # counter 21 mod 16 = 5 into the low nibble; the high nibble is kept
    assert buf[1] == 0x55 and P.check_crc(buf)
    buf[1] ^= 0x10
    assert not P.check_crc(buf)


def test_data_id_list_bounds() -> None:
    assert parse_data_id_list(", ".join(["0"] * 15 + ["255"])) == (0,) * 15 + (255,)
    for bad in ("256", "-1"):
        with pytest.raises(ContractError, match=rf"MSG: E2E_DataIDList entry '{bad}' is outside 0\.\.255"):
            parse_data_id_list(", ".join(["1"] * 15 + [bad]), "MSG")


@pytest.mark.parametrize("ids", [(-1,) + (0,) * 15, (0,) * 15 + (256,), (0,) * 15, (0,) * 17])
def test_profile2_refuses_bad_data_ids(ids: tuple[int, ...]) -> None:
    with pytest.raises(ContractError, match=r"16 data IDs in 0\.\.255"):
        Profile2(ids)
    assert Profile2((0,) * 15 + (255,)).data_ids[-1] == 255
