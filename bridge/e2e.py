"""AUTOSAR E2E profile 2 protection for the mrhil CAN frames.

Profile 2 (AUTOSAR E2E Protocol Specification, "E2E Profile 2") as used by ``bridge/mrhil.dbc``:

* byte 0 holds the CRC, the low nibble of byte 1 the alive (sequence) counter ``c`` in 0..15;
* the CRC is CRC8H2F -- polynomial 0x2F, initial value 0xFF, final XOR 0xFF, not reflected --
  computed over bytes ``1 .. n-1`` of the payload followed by one byte, the data ID
  ``data_ids[c]`` taken from the message's 16-entry ``E2E_DataIDList`` (DBC attribute);
* the sender increments ``c`` by 1 modulo 16 for every frame; the receiver rejects a repeat
  (``delta == 0``) and, beyond its ``max_delta``, a skip.

This matches ``cantools.autosar.compute_profile2_crc(payload, data_id)`` bit for bit (tested in
``tests/test_e2e.py``); the table-driven code here is used on the hot path because it is several
times faster than ``crccheck``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from bridge.errors import ContractError

__all__ = [
    "COUNTER_MODULO",
    "CRC8H2F_TABLE",
    "Profile2",
    "counter_delta",
    "crc8h2f",
    "parse_data_id_list",
    "profile2_crc",
    "profile2_crc8",
]

COUNTER_MODULO = 16
"""Profile 2 alive counters run 0..15 and wrap."""

_POLY = 0x2F
_INIT = 0xFF
_XOR_OUT = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8H2F_TABLE: tuple[int, ...] = _make_table(_POLY)
"""CRC8H2F lookup table: ``table[b]`` is the CRC register after shifting byte ``b`` through."""


def crc8h2f(data: bytes | bytearray | memoryview, init: int = _INIT, xor_out: int = _XOR_OUT) -> int:
    """CRC8H2F of ``data`` (poly 0x2F, init 0xFF, final XOR 0xFF, no reflection).

    The check value of ``b"123456789"`` is 0xDF (AUTOSAR SWS CRC Library).
    """
    table = CRC8H2F_TABLE
    crc = init
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ xor_out


def profile2_crc(payload: bytes | bytearray | memoryview, data_id: int) -> int:
    """E2E profile 2 CRC of ``payload``: CRC8H2F over ``payload[1:]`` then the byte ``data_id``.

    ``payload[0]`` (the CRC slot) is not covered. Raises ``ValueError`` if ``payload`` has fewer
    than 2 bytes or ``data_id`` is not in 0..255.
    """
    if len(payload) < 2:
        raise ValueError(f"E2E profile 2 needs at least 2 payload bytes, got {len(payload)}")
    if not 0 <= data_id <= 0xFF:
        raise ValueError(f"E2E profile 2 data ID must be in 0..255, got {data_id!r}")
    table = CRC8H2F_TABLE
    crc = _INIT
    for i in range(1, len(payload)):
        crc = table[crc ^ payload[i]]
    crc = table[crc ^ data_id]
    return crc ^ _XOR_OUT


def profile2_crc8(buf: bytes | bytearray, data_id: int) -> int:
    """:func:`profile2_crc` for exactly 8-byte payloads, unrolled for the codec hot path; no checks."""
    t = CRC8H2F_TABLE
    crc = t[t[t[t[0xFF ^ buf[1]] ^ buf[2]] ^ buf[3]] ^ buf[4]]
    crc = t[t[t[t[crc ^ buf[5]] ^ buf[6]] ^ buf[7]] ^ data_id]
    return crc ^ 0xFF


def counter_delta(previous: int, current: int) -> int:
    """Forward distance from alive counter ``previous`` to ``current`` modulo 16 (0 = repeated)."""
    return (current - previous) % COUNTER_MODULO


def parse_data_id_list(text: str, message: str = "?") -> tuple[int, ...]:
    """Parse a DBC ``E2E_DataIDList`` attribute: 16 comma-separated integers (``0x`` hex or decimal).

    Raises :class:`bridge.errors.ContractError` naming ``message`` and the bad entry.
    """
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if len(parts) != COUNTER_MODULO:
        raise ContractError(
            f"message {message}: E2E_DataIDList needs {COUNTER_MODULO} data IDs, got {len(parts)}: {text!r}"
        )
    ids = []
    for part in parts:
        try:
            value = int(part, 0)
        except ValueError as err:
            raise ContractError(f"message {message}: E2E_DataIDList entry {part!r} is no integer") from err
        if not 0 <= value <= 0xFF:
            raise ContractError(f"message {message}: E2E_DataIDList entry {part!r} is outside 0..255")
        ids.append(value)
    return tuple(ids)


@dataclass(frozen=True, slots=True)
class Profile2:
    """E2E profile 2 configuration of one message: its 16 data IDs, indexed by the alive counter."""

    data_ids: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.data_ids) != COUNTER_MODULO or not all(0 <= d <= 0xFF for d in self.data_ids):
            raise ContractError(f"E2E profile 2 needs 16 data IDs in 0..255, got {self.data_ids!r}")

    @classmethod
    def from_list(cls, data_ids: Sequence[int]) -> Profile2:
        return cls(tuple(int(d) for d in data_ids))

    def protect(self, buf: bytearray, counter: int) -> None:
        """Write ``counter`` (mod 16) into the low nibble of ``buf[1]``, then the CRC into ``buf[0]``."""
        counter %= COUNTER_MODULO
        buf[1] = (buf[1] & 0xF0) | counter
        buf[0] = profile2_crc(buf, self.data_ids[counter])

    def check_crc(self, payload: bytes | bytearray | memoryview) -> bool:
        """True if ``payload[0]`` is the profile 2 CRC of ``payload`` for its own alive counter."""
        if len(payload) < 2:
            return False
        return payload[0] == profile2_crc(payload, self.data_ids[payload[1] & 0x0F])
