"""Bulk protobuf + MCAP ``Message`` record encoding of many fixed-schema messages at once.

The recorder process writes thousands of small messages a second (raw CAN frames and their decoded
signals). Building one protobuf object and one ``mcap.records.Message`` per frame cost ~6.5 us of
Python per message (profile in ``docs/architecture.md``, "Recording"); here a batch of ``N`` messages
of one schema is written by one numba kernel, straight into the uncompressed records area of an
MCAP chunk: for each row ``i`` an MCAP Message record (opcode 0x05, ``u64`` record length, ``u16``
channel id, ``u32`` sequence 0, ``u64`` log time, ``u64`` publish time) followed by the protobuf
payload of the row, encoded as ``SerializeToString`` does (fields in field-number order, proto3
implicit-presence fields left out when zero, ``optional`` ones written when present), so the bytes
are identical to the per-object path (``tests/test_recorder_process_bulk.py``).

Columns are described from the message's own descriptor (:class:`ColumnSpec`), so a field added to
``mrhil.proto`` is picked up without editing a table here. Values come in one ``int64`` matrix
``values[N, C]``: integers as they are, doubles as their IEEE-754 bits (``float64.view(int64)``),
strings as an index into a shared string table, and the one ``bytes`` field per schema from a
``blob[N, W]`` matrix with its lengths.

The kernel is a pure function over arrays (STYLE 7): it writes into ``out`` and returns the new end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
from google.protobuf.descriptor import Descriptor, FieldDescriptor
from numba import njit

__all__ = [
    "K_BLOB",
    "K_BOOL",
    "K_DOUBLE",
    "K_OPT_SINT",
    "K_SINT",
    "K_STR",
    "K_VARINT",
    "RECORD_HEADER_BYTES",
    "ColumnSpec",
    "encode_records",
    "max_record_bytes",
]

K_VARINT: Final = 0  # uint32/uint64/enum: varint, omitted when 0
K_SINT: Final = 1  # int64 (implicit presence): two's-complement varint (10 bytes if negative), omitted when 0
K_DOUBLE: Final = 2  # double: fixed64 of the IEEE bits, omitted when the bits are 0 (+0.0)
K_BOOL: Final = 3  # bool: varint 0/1, omitted when 0
K_OPT_SINT: Final = 4  # optional int64: written when present[i, c], whatever its value
K_BLOB: Final = 5  # bytes: blob[i, :blob_len[i]], omitted when empty
K_STR: Final = 6  # string: str_table[values[i, c], :str_len[...]], omitted when empty

RECORD_HEADER_BYTES: Final = 1 + 8 + 2 + 4 + 8 + 8
"""Bytes of an MCAP Message record before its data (opcode, length, channel, sequence, two times)."""

_WIRE = {K_VARINT: 0, K_SINT: 0, K_BOOL: 0, K_OPT_SINT: 0, K_DOUBLE: 1, K_BLOB: 2, K_STR: 2}


def _kind(field: FieldDescriptor) -> int:
    t = field.type
    if t in (FieldDescriptor.TYPE_UINT32, FieldDescriptor.TYPE_UINT64, FieldDescriptor.TYPE_ENUM):
        return K_VARINT
    if t == FieldDescriptor.TYPE_INT64:
        return K_OPT_SINT if field.has_presence else K_SINT
    if t == FieldDescriptor.TYPE_DOUBLE and not field.has_presence:
        return K_DOUBLE
    if t == FieldDescriptor.TYPE_BOOL and not field.has_presence:
        return K_BOOL
    if t == FieldDescriptor.TYPE_BYTES and not field.has_presence:
        return K_BLOB
    if t == FieldDescriptor.TYPE_STRING and not field.has_presence:
        return K_STR
    raise TypeError(f"field {field.full_name!r} (type {t}) has no bulk encoding")


@dataclass(frozen=True)
class ColumnSpec:
    """The columns of one protobuf message type, in field-number order.

    ``names[c]``, ``numbers[c]`` (field numbers), ``kinds[c]`` (``K_*``); ``index[name] = c``.
    Raises TypeError for a field type the kernel cannot encode (a float, a repeated or message field).
    """

    full_name: str
    names: tuple[str, ...]
    numbers: np.ndarray
    kinds: np.ndarray
    index: dict[str, int]

    @classmethod
    def of(cls, descriptor: Descriptor) -> ColumnSpec:
        fields = sorted(descriptor.fields, key=lambda f: f.number)
        for f in fields:
            if f.is_repeated:
                raise TypeError(f"field {f.full_name!r} is repeated: no bulk encoding")
        kinds = [_kind(f) for f in fields]
        if sum(k == K_BLOB for k in kinds) > 1:
            raise TypeError(f"{descriptor.full_name}: more than one bytes field")
        names = tuple(f.name for f in fields)
        return cls(descriptor.full_name, names, np.array([f.number for f in fields], dtype=np.int64),
                   np.array(kinds, dtype=np.int64), {n: i for i, n in enumerate(names)})

    def empty(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``(values, present)``: zeroed ``int64[n, C]`` and ``uint8[n, C]`` matrices to fill."""
        c = len(self.names)
        return np.zeros((n, c), dtype=np.int64), np.zeros((n, c), dtype=np.uint8)


def max_record_bytes(spec: ColumnSpec, blob_width: int, max_str: int) -> int:
    """Upper bound of one record's size in bytes (header + every field at its widest)."""
    per_field = 0
    for k in spec.kinds:
        per_field += 2 + (10 if k != K_BLOB and k != K_STR else 0)
    n_str = int((spec.kinds == K_STR).sum())
    return RECORD_HEADER_BYTES + per_field + blob_width + 2 * (2 + 10) + max_str * n_str


@njit(cache=True)
def _put_varint(out: np.ndarray, p: int, u: np.uint64) -> int:
    while u >= np.uint64(0x80):
        out[p] = np.uint8((u & np.uint64(0x7F)) | np.uint64(0x80))
        u = u >> np.uint64(7)
        p += 1
    out[p] = np.uint8(u)
    return p + 1


@njit(cache=True)
def _put_u64le(out: np.ndarray, p: int, u: np.uint64) -> int:
    for b in range(8):
        out[p + b] = np.uint8((u >> np.uint64(8 * b)) & np.uint64(0xFF))
    return p + 8


@njit(cache=True)
def encode_records(out: np.ndarray, pos: int, channel: np.ndarray, log_time: np.ndarray,
                   publish_time: np.ndarray, numbers: np.ndarray, kinds: np.ndarray, values: np.ndarray,
                   present: np.ndarray, blob: np.ndarray, blob_len: np.ndarray, str_table: np.ndarray,
                   str_len: np.ndarray, offsets: np.ndarray) -> int:
    """Write one MCAP Message record per row into ``out[pos:]``; returns the end position.

    out: uint8 buffer (the caller sizes it with :func:`max_record_bytes`); channel: (N,) channel ids;
    log_time, publish_time: (N,) int64 ns; numbers, kinds: (C,) field numbers and ``K_*`` kinds;
    values: (N, C) int64; present: (N, C) uint8 (``K_OPT_SINT`` only); blob: (N, W) uint8 with
    blob_len (N,); str_table: (S, L) uint8 with str_len (S,); offsets: (N,) int64 out, each record's
    start position in ``out``.
    """
    n = values.shape[0]
    ncol = numbers.shape[0]
    p = pos
    for i in range(n):
        start = p
        offsets[i] = start
        out[p] = np.uint8(0x05)
        ch = channel[i]
        out[p + 9] = np.uint8(ch & 0xFF)
        out[p + 10] = np.uint8((ch >> 8) & 0xFF)
        for b in range(4):
            out[p + 11 + b] = np.uint8(0)
        _put_u64le(out, p + 15, np.uint64(log_time[i]))
        _put_u64le(out, p + 23, np.uint64(publish_time[i]))
        p += 31
        for c in range(ncol):
            k = kinds[c]
            num = np.uint64(numbers[c])
            v = values[i, c]
            if k == 0 or k == 1 or k == 3:
                if v != 0:
                    p = _put_varint(out, p, num << np.uint64(3))
                    p = _put_varint(out, p, np.uint64(v))
            elif k == 4:
                if present[i, c] != 0:
                    p = _put_varint(out, p, num << np.uint64(3))
                    p = _put_varint(out, p, np.uint64(v))
            elif k == 2:
                if v != 0:
                    p = _put_varint(out, p, (num << np.uint64(3)) | np.uint64(1))
                    p = _put_u64le(out, p, np.uint64(v))
            elif k == 5:
                m = blob_len[i]
                if m > 0:
                    p = _put_varint(out, p, (num << np.uint64(3)) | np.uint64(2))
                    p = _put_varint(out, p, np.uint64(m))
                    for b in range(m):
                        out[p + b] = blob[i, b]
                    p += m
            else:
                m = str_len[v]
                if m > 0:
                    p = _put_varint(out, p, (num << np.uint64(3)) | np.uint64(2))
                    p = _put_varint(out, p, np.uint64(m))
                    for b in range(m):
                        out[p + b] = str_table[v, b]
                    p += m
        _put_u64le(out, start + 1, np.uint64(p - start - 9))
    return p


def string_table(strings: list[str] | tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``(table, lengths)``: the UTF-8 bytes of ``strings`` as a zero-padded ``uint8[S, L]`` matrix."""
    encoded = [s.encode() for s in strings] or [b""]
    width = max(1, max(len(e) for e in encoded))
    table = np.zeros((len(encoded), width), dtype=np.uint8)
    for i, e in enumerate(encoded):
        table[i, : len(e)] = np.frombuffer(e, dtype=np.uint8)
    return table, np.array([len(e) for e in encoded], dtype=np.int64)
