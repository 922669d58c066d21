"""Decode a whole batch of raw frames at once for the recorder process (numba), as the Decoder does.

The recorder process decodes every frame it records. :meth:`bridge.codec.Decoder.decode` costs
~2 us of Python a frame plus the ``can.Message`` it needs, which was most of the recorder's budget
(``docs/architecture.md``, "Recording"). :class:`BulkDecoder` runs the same checks, in the same
order, on arrays: unknown id / error frame / id format -> ``UNKNOWN_ID``; remote frame or not 8 data
bytes -> ``WRONG_DLC``; E2E profile 2 CRC (CRC8H2F over bytes 1..7 and ``data_ids[alive]``) ->
``BAD_CRC``; the alive counter against the last one of that id (delta 0 -> ``COUNTER_REPEATED``,
above ``max_delta_counter`` -> ``COUNTER_SKIPPED``; the first frame of an id is accepted and every
CRC-valid frame becomes the reference); raw values outside the DBC range or an undefined mode ->
``OUT_OF_RANGE``; ``physical = raw * scale + offset``.

Everything it knows comes from the contract's public specs (``Contract.by_frame_id``: signal start,
length, sign, scale, offset, raw limits, the E2E data IDs, the Mode value table): the DBC stays the
single source of truth, and ``tests/test_recorder_process_bulk.py`` checks the results equal the
Decoder's, frame for frame, on streams with bad CRCs, repeats, skips, wrong lengths and unknown ids.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from bridge.e2e import COUNTER_MODULO, CRC8H2F_TABLE

if TYPE_CHECKING:
    from bridge.contract import Contract

__all__ = ["KIND_COMMAND", "KIND_SENSOR", "KIND_STATUS", "REJECT_NAMES", "BulkDecoder", "decode_frames"]

KIND_SENSOR, KIND_COMMAND, KIND_STATUS = 0, 1, 2
_KIND_OF = {"SENSOR": KIND_SENSOR, "DAMPER_CMD": KIND_COMMAND, "CTRL_STATUS": KIND_STATUS,
            "PLANT_STATUS": KIND_STATUS}
_HOT = {"SENSOR": ("VelocityValid", "Displacement", "Velocity", "SampleCounter"),
        "DAMPER_CMD": ("Mode", "Current1", "Current2", "CounterEcho"),
        "CTRL_STATUS": ("State", "Faults", "LoopOverruns", "State"),
        "PLANT_STATUS": ("State", "Faults", "LoopOverruns", "State")}
#: reject codes of :func:`decode_frames` -> ``bridge.codec.Reject`` names
REJECT_NAMES = ("OK", "UNKNOWN_ID", "WRONG_DLC", "BAD_CRC", "COUNTER_REPEATED", "COUNTER_SKIPPED",
                "OUT_OF_RANGE")
_OK, _UNKNOWN, _DLC, _CRC, _REPEAT, _SKIP, _RANGE = range(7)


@njit(cache=True)
def _extract(word: np.uint64, f: np.ndarray) -> int:
    """Raw signed value of field ``f = (shift, mask, sign_bit, modulus, raw_min, raw_max)`` in ``word``."""
    raw = np.int64((word >> np.uint64(f[0])) & np.uint64(f[1]))
    if raw & f[2]:
        raw -= f[3]
    return raw


@njit(cache=True)
def decode_frames(ids: np.ndarray, eff: np.ndarray, rtr: np.ndarray, err: np.ndarray, length: np.ndarray,
                  data: np.ndarray, lut: np.ndarray, kinds: np.ndarray, corners: np.ndarray,
                  status_kind: np.ndarray, data_ids: np.ndarray, fields: np.ndarray, scales: np.ndarray,
                  mode_lut: np.ndarray, crc_table: np.ndarray, last_alive: np.ndarray, max_delta: int,
                  out_reject: np.ndarray, out_int: np.ndarray, out_f: np.ndarray) -> int:
    """Decode ``N`` frames in order; returns the frames lost to accepted alive-counter steps > 1.

    ids, eff, rtr, err, length: (N,) id, extended/remote/error flags, data length; data: (N, >=8)
    uint8; lut: (2048,) 11-bit id -> table row or -1; kinds, corners, status_kind: (T,) per row;
    data_ids: (T, 16); fields: (T, 4, 6) int64 (shift, mask, sign_bit, modulus, raw_min, raw_max) of
    the 4 hot signals; scales: (T, 4, 2) (scale, offset); mode_lut: raw mode -> DamperMode index or
    -1; last_alive: (T,) state carried between batches (-1: none yet). Out: out_reject (N,) code;
    out_int (N, 6) and out_f (N, 2), see :class:`BulkDecoder`.
    """
    lost = 0
    for i in range(ids.shape[0]):
        out_reject[i] = _UNKNOWN
        if err[i] or eff[i] or ids[i] >= lut.shape[0]:
            continue
        t = lut[ids[i]]
        if t < 0:
            continue
        if rtr[i] or length[i] != 8:
            out_reject[i] = _DLC
            continue
        alive = data[i, 1] & 0x0F
        crc = 0xFF
        for b in range(1, 8):
            crc = crc_table[crc ^ data[i, b]]
        crc = crc_table[crc ^ data_ids[t, alive]] ^ 0xFF
        if data[i, 0] != crc:
            out_reject[i] = _CRC
            continue
        word = np.uint64(0)
        for b in range(8):
            word |= np.uint64(data[i, b]) << np.uint64(8 * b)
        last = last_alive[t]
        last_alive[t] = alive
        if last >= 0:
            delta = (alive - last) % 16
            if delta != 1:
                if delta == 0:
                    out_reject[i] = _REPEAT
                    continue
                if delta > max_delta:
                    out_reject[i] = _SKIP
                    continue
                lost += delta - 1
        f = fields[t]
        k = kinds[t]
        out_int[i, 0] = corners[t]
        out_int[i, 5] = alive
        if k == 0:  # SENSOR: valid, y, z, counter
            y = _extract(word, f[1])
            if not f[1, 4] <= y <= f[1, 5]:
                out_reject[i] = _RANGE
                continue
            n = _extract(word, f[3])
            valid = (word >> np.uint64(f[0, 0])) & np.uint64(f[0, 1])
            z_phys = np.nan
            if valid:
                z = _extract(word, f[2])
                if not f[2, 4] <= z <= f[2, 5]:
                    out_reject[i] = _RANGE
                    continue
                z_phys = z * scales[t, 2, 0] + scales[t, 2, 1]
            out_int[i, 1] = n
            out_int[i, 2] = 1 if valid else 0
            out_f[i, 0] = y * scales[t, 1, 0] + scales[t, 1, 1]
            out_f[i, 1] = z_phys
        elif k == 1:  # DAMPER_CMD: mode, i1, i2, echo
            mode = mode_lut[(word >> np.uint64(f[0, 0])) & np.uint64(f[0, 1])]
            i1 = _extract(word, f[1])
            i2 = _extract(word, f[2])
            if mode < 0 or not (f[1, 4] <= i1 <= f[1, 5] and f[2, 4] <= i2 <= f[2, 5]):
                out_reject[i] = _RANGE
                continue
            out_int[i, 1] = _extract(word, f[3])
            out_int[i, 2] = mode
            out_f[i, 0] = i1 * scales[t, 1, 0] + scales[t, 1, 1]
            out_f[i, 1] = i2 * scales[t, 2, 0] + scales[t, 2, 1]
        else:  # status: state, faults, overruns
            s = _extract(word, f[0])
            fl = _extract(word, f[1])
            ov = _extract(word, f[2])
            if not (f[0, 4] <= s <= f[0, 5] and f[1, 4] <= fl <= f[1, 5] and f[2, 4] <= ov <= f[2, 5]):
                out_reject[i] = _RANGE
                continue
            out_int[i, 1] = s
            out_int[i, 2] = fl
            out_int[i, 3] = ov
            out_int[i, 4] = status_kind[t]
        out_reject[i] = _OK
    return lost


class BulkDecoder:
    """Batch decoding with :func:`decode_frames`, tables built from ``contract`` (see the module
    docstring). ``max_delta_counter`` as for the Decoder (1..14).

    :meth:`decode` returns ``(reject, ints, floats)`` per frame: reject codes (:data:`REJECT_NAMES`);
    ints ``(corner, a, b, c, status kind, alive)`` with SENSOR ``a`` = counter, ``b`` = velocity
    valid; DAMPER_CMD ``a`` = counter echo, ``b`` = DamperMode index (``list(DamperMode)``); status
    ``a`` = state, ``b`` = faults, ``c`` = overruns, status kind 0 CTRL_STATUS / 1 PLANT_STATUS;
    floats SENSOR (displacement m, velocity m/s or NaN), DAMPER_CMD (current1 A, current2 A).
    ``kind_of(reject, ids)`` gives each frame's kind code.
    """

    def __init__(self, contract: Contract, max_delta_counter: int = 1) -> None:
        from bridge.vocab import DamperMode

        if not 1 <= max_delta_counter < COUNTER_MODULO - 1:
            raise ValueError(f"max_delta_counter must be in 1..14, got {max_delta_counter!r}")
        specs = sorted(contract.by_frame_id.values(), key=lambda m: m.frame_id)
        specs = [m for m in specs if m.kind in _KIND_OF]
        n = len(specs)
        self.lut = np.full(2048, -1, dtype=np.int64)
        self.kinds = np.zeros(n, dtype=np.int64)
        self.corners = np.zeros(n, dtype=np.int64)
        self.status_kind = np.zeros(n, dtype=np.int64)
        self.data_ids = np.zeros((n, 16), dtype=np.int64)
        self.fields = np.zeros((n, 4, 6), dtype=np.int64)
        self.scales = np.zeros((n, 4, 2), dtype=np.float64)
        for t, m in enumerate(specs):
            if m.is_extended_id or not 0 <= m.frame_id < 2048:
                continue  # never matched: the Decoder would call its frames of the other format UNKNOWN_ID
            self.lut[m.frame_id] = t
            self.kinds[t] = _KIND_OF[m.kind]
            self.corners[t] = m.corner
            self.status_kind[t] = 1 if m.kind == "PLANT_STATUS" else 0
            self.data_ids[t, :] = list(m.e2e.data_ids)
            for j, name in enumerate(_HOT[m.kind]):
                s = m.signals[name]
                sign_bit = (1 << (s.length - 1)) if s.is_signed else 0
                self.fields[t, j] = (s.start, (1 << s.length) - 1, sign_bit, 1 << s.length,
                                     s.raw_min, s.raw_max)
                self.scales[t, j] = (s.scale, s.offset)
        mode = contract.message("DAMPER_CMD", 0).signals["Mode"]
        by_name = {str(name): raw for raw, name in mode.choices.items()}
        self.mode_lut = np.full(1 << mode.length, -1, dtype=np.int64)
        for idx, member in enumerate(DamperMode):
            raw = by_name.get(member.name)
            if raw is not None and mode.raw_min <= raw <= mode.raw_max:
                self.mode_lut[raw] = idx
        self.crc_table = np.array(CRC8H2F_TABLE, dtype=np.int64)
        self.last_alive = np.full(n, -1, dtype=np.int64)
        self.max_delta = int(max_delta_counter)
        self.counts = np.zeros(len(REJECT_NAMES), dtype=np.int64)
        self.lost = 0

    def decode(self, ids: np.ndarray, eff: np.ndarray, rtr: np.ndarray, err: np.ndarray, length: np.ndarray,
               data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decode a batch in order (the alive-counter state carries over to the next batch)."""
        n = len(ids)
        reject = np.empty(n, dtype=np.int64)
        ints = np.zeros((n, 6), dtype=np.int64)
        floats = np.zeros((n, 2), dtype=np.float64)
        self.lost += decode_frames(ids, eff, rtr, err, length, data, self.lut, self.kinds, self.corners,
                                   self.status_kind, self.data_ids, self.fields, self.scales, self.mode_lut,
                                   self.crc_table, self.last_alive, self.max_delta, reject, ints, floats)
        self.counts += np.bincount(reject, minlength=len(REJECT_NAMES))
        return reject, ints, floats

    def kind_of(self, ids: np.ndarray) -> np.ndarray:
        """The kind code of each frame id (meaningful where the frame decoded OK)."""
        rows = self.lut[np.clip(ids, 0, 2047)]
        return self.kinds[np.maximum(rows, 0)]

    def reject_counts(self) -> dict[str, int]:
        """``{Reject name: count}`` so far."""
        return {name: int(c) for name, c in zip(REJECT_NAMES, self.counts, strict=True)}
