"""Hot-path encode/decode of the mrhil CAN frames, precompiled from the DBC.

At construction the :class:`Encoder` and :class:`Decoder` turn each signal of the contract into an
integer shift/mask plan (start bit, length, sign, scale, offset and raw limits, all read from the
``cantools`` signal definitions in :mod:`bridge.contract`). A payload is one little-endian 64-bit
integer; a signal is ``raw = (word >> start) & mask`` (sign-extended), ``physical = raw * scale +
offset``, and encoding is ``raw = round((physical - offset) / scale)`` -- the same arithmetic as
``cantools``, so the results are bit-identical (``tests/test_codec_roundtrip.py``).

Protection is AUTOSAR E2E profile 2 (:mod:`bridge.e2e`): CRC in byte 0, alive counter in the low
nibble of byte 1, one data ID per message and counter value.

Decisions
---------
* :meth:`Decoder.decode` never raises. It returns ``(Reject, frame)``; ``frame`` is ``None`` unless
  the reject is ``Reject.OK``. Checks, in order: ``UNKNOWN_ID`` (id not in the contract, error
  frame, or wrong id format), ``WRONG_DLC`` (not 8 data bytes, or a remote frame), ``BAD_CRC``,
  ``COUNTER_REPEATED`` / ``COUNTER_SKIPPED`` (alive counter delta 0, or above ``max_delta_counter``;
  the first frame of an id is accepted, a skip resynchronises to the new counter), ``OUT_OF_RANGE``
  (raw value outside the DBC ``[min|max]`` or an undefined enum value). Every result is counted in
  ``Decoder.counts``.
* The encoder **saturates** physical values to the DBC range (currents to ``[-5, 5]`` A, etc.) and
  counts that in ``Encoder.saturations`` (``Encoder.clipped`` tells whether the last frame clipped).
  It **raises** :class:`bridge.errors.EncodeError` (a ``ValueError``) naming the value for NaN or
  infinity (``Reject.NOT_FINITE``) and for integer fields outside their range (``state``,
  ``faults``: ``Reject.OUT_OF_RANGE``); it counts these in ``Encoder.counts`` and does not advance
  the alive counter, so no frame with a NaN can be produced. Counters (``counter``,
  ``counter_echo``) wrap modulo 2^16; ``overruns`` saturates at 2^24 - 1.
* Frames are ``slots`` dataclasses, not frozen (a frozen one cost ~0.8 us more per decode here); treat
  them as immutable values. Each call allocates only the returned ``can.Message`` / frame.
* Encoded frames are :class:`CodecMessage`, a ``can.Message`` subclass with the same fields and
  behaviour whose ``__deepcopy__`` copies the slots directly: python-can's ``virtual`` bus deep-copies
  every frame once per receiver, and the generic copy (``copy.deepcopy`` of the data bytearray and
  a checked ``Message.__init__``) was ~4.7 us of the ~10 us a send cost with two receivers.
"""

from __future__ import annotations

import enum
import math
import operator
from dataclasses import dataclass
from typing import Any

import can

from bridge.contract import KINDS, Contract, MessageSpec, SignalSpec
from bridge.e2e import COUNTER_MODULO, profile2_crc8
from bridge.errors import ContractError, EncodeError
from bridge.vocab import DamperMode  # re-exported: the codec's frames carry it


class CodecMessage(can.Message):
    """A ``can.Message`` built by the :class:`Encoder`; a deep copy is a plain slot copy."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> CodecMessage:
        new = _new_message(CodecMessage)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        new.channel = self.channel  # None, an int or a str: immutable
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new


_new_message = object.__new__

__all__ = [
    "CodecMessage",
    "DamperCommandFrame",
    "DamperMode",
    "Decoder",
    "Encoder",
    "Frame",
    "Reject",
    "SensorFrame",
    "StatusFrame",
]


class Reject(enum.Enum):
    """Outcome of a decode (or of a refused encode)."""

    OK = "ok"
    WRONG_DLC = "wrong_dlc"
    BAD_CRC = "bad_crc"
    COUNTER_REPEATED = "counter_repeated"
    COUNTER_SKIPPED = "counter_skipped"
    OUT_OF_RANGE = "out_of_range"
    NOT_FINITE = "not_finite"
    UNKNOWN_ID = "unknown_id"


@dataclass(slots=True)
class SensorFrame:
    """Decoded SENSOR frame. ``velocity_mps`` is ``None`` when ``velocity_valid`` is false."""

    corner: int
    counter: int
    displacement_m: float
    velocity_mps: float | None
    velocity_valid: bool
    alive: int


@dataclass(slots=True)
class DamperCommandFrame:
    """Decoded DAMPER_CMD frame; currents in amperes."""

    corner: int
    counter_echo: int
    current1_a: float
    current2_a: float
    mode: DamperMode
    alive: int


@dataclass(slots=True)
class StatusFrame:
    """Decoded CTRL_STATUS or PLANT_STATUS heartbeat (``kind`` says which)."""

    kind: str
    corner: int
    state: int
    faults: int
    overruns: int
    alive: int


Frame = SensorFrame | DamperCommandFrame | StatusFrame


class _Field:
    """One precompiled signal: bit position, mask, sign and scaling (from a :class:`SignalSpec`)."""

    __slots__ = (
        "length",
        "mask",
        "modulus",
        "name",
        "offset",
        "phys_max",
        "phys_min",
        "raw_max",
        "raw_min",
        "scale",
        "shift",
        "sign_bit",
    )

    def __init__(self, spec: SignalSpec) -> None:
        self.name = spec.name
        self.shift = spec.start
        self.length = spec.length
        self.mask = (1 << spec.length) - 1
        self.sign_bit = (1 << (spec.length - 1)) if spec.is_signed else 0
        self.modulus = 1 << spec.length
        self.scale = spec.scale
        self.offset = spec.offset
        self.raw_min = spec.raw_min
        self.raw_max = spec.raw_max
        self.phys_min = spec.raw_min * spec.scale + spec.offset
        self.phys_max = spec.raw_max * spec.scale + spec.offset

    def extract(self, word: int) -> int:
        """Raw (sign-extended) value of this field in ``word``."""
        raw = (word >> self.shift) & self.mask
        if raw & self.sign_bit:
            raw -= self.modulus
        return raw

    def place(self, raw: int) -> int:
        """``raw`` positioned in a payload word."""
        return (raw & self.mask) << self.shift

    def flat(self) -> tuple[Any, ...]:
        """``(shift, mask, sign_bit, modulus, scale, offset, raw_min, raw_max)`` for inlined hot paths."""
        return (
            self.shift,
            self.mask,
            self.sign_bit,
            self.modulus,
            self.scale,
            self.offset,
            self.raw_min,
            self.raw_max,
        )


_HOT_SIGNALS: dict[str, tuple[str, ...]] = {
    "SENSOR": ("VelocityValid", "Displacement", "Velocity", "SampleCounter"),
    "DAMPER_CMD": ("Mode", "Current1", "Current2", "CounterEcho"),
    "CTRL_STATUS": ("State", "Faults", "LoopOverruns"),
    "PLANT_STATUS": ("State", "Faults", "LoopOverruns"),
}
"""The signals each kind's codec reads and writes, in the order of ``_Plan.hot``."""


class _Plan:
    """All fields of one message, its id and its E2E data IDs."""

    __slots__ = (
        "alive",
        "alive_shift",
        "corner",
        "data_ids",
        "enc",
        "fields",
        "flat",
        "frame_id",
        "hot",
        "is_extended_id",
        "kind",
        "name",
    )

    def __init__(self, spec: MessageSpec) -> None:
        self.kind = spec.kind
        self.corner = spec.corner
        self.name = spec.name
        self.frame_id = spec.frame_id
        self.is_extended_id = spec.is_extended_id
        self.data_ids = spec.e2e.data_ids
        self.fields = {name: _Field(sig) for name, sig in spec.signals.items()}
        self.hot: tuple[_Field, ...] = tuple(self.fields[name] for name in _HOT_SIGNALS[spec.kind])
        self.flat: tuple[tuple[Any, ...], ...] = tuple(f.flat() for f in self.hot)
        self.enc: tuple[tuple[Any, ...], ...] = tuple(
            (f.shift, f.mask, f.scale, f.offset, f.phys_min, f.phys_max) for f in self.hot
        )
        self.alive = 0
        self.alive_shift = self.fields["E2E_AliveCounter"].shift


def _mode_tables(contract: Contract) -> tuple[dict[Any, int], tuple[DamperMode | None, ...]]:
    """Map DamperMode (and its name) -> wire value, and wire value -> DamperMode, from the DBC."""
    sig = contract.message("DAMPER_CMD", 0).signals["Mode"]
    by_name = {str(name): raw for raw, name in sig.choices.items()}
    to_raw: dict[Any, int] = {}
    from_raw: list[DamperMode | None] = [None] * (1 << sig.length)
    for mode in DamperMode:
        if mode.name not in by_name:
            raise ContractError(f"DAMPER_CMD.Mode value table lacks {mode.name!r}: {dict(sig.choices)}")
        raw = by_name[mode.name]
        to_raw[mode] = raw
        to_raw[mode.name] = raw
        if sig.raw_min <= raw <= sig.raw_max:
            from_raw[raw] = mode
    return to_raw, tuple(from_raw)


_BAD = Reject.OUT_OF_RANGE


class Encoder:
    """Encodes the frames one node sends for one ``corner``; owns their E2E alive counters.

    Raises :class:`bridge.errors.EncodeError` for NaN/inf and out-of-range integer fields (see the
    module docstring); ``ValueError`` for a bad ``corner`` or status ``kind``.
    """

    def __init__(self, contract: Contract, corner: int = 0) -> None:
        contract.message("SENSOR", corner)  # validates corner
        self.contract = contract
        self.corner = corner
        self.counts: dict[Reject, int] = dict.fromkeys(Reject, 0)
        self.saturations: dict[str, int] = dict.fromkeys(
            ("displacement_m", "velocity_mps", "current1_a", "current2_a", "overruns"), 0
        )
        self.clipped = False
        self._fd = contract.fd
        self._plans = {kind: _Plan(contract.message(kind, corner)) for kind in KINDS}
        self._mode_raw, _ = _mode_tables(contract)
        self._sensor_plan = self._plans["SENSOR"]
        self._command_plan = self._plans["DAMPER_CMD"]

    def _refuse(self, reject: Reject, text: str) -> EncodeError:
        """Count ``reject`` and build the :class:`EncodeError` to raise."""
        self.counts[reject] += 1
        return EncodeError(text, reject)

    def _saturate(self, field: _Field, value: float, what: str, plan: _Plan) -> int:
        """Slow path of :meth:`_quantize`: value outside the range (or NaN/inf, or not a number)."""
        try:
            finite = math.isfinite(value)
        except TypeError:
            raise self._refuse(_BAD, f"{what}={value!r} is not a number ({plan.name})") from None
        if not finite:
            raise self._refuse(Reject.NOT_FINITE, f"{what}={value!r} is not finite; not encoding {plan.name}")
        q = (value - field.offset) / field.scale  # may overflow to +-inf for huge values: no exception
        if field.raw_min - 0.5 < q < field.raw_max + 0.5:  # a hair outside by float rounding only
            return min(max(round(q), field.raw_min), field.raw_max)
        self.saturations[what] += 1
        self.clipped = True
        return field.raw_max if q > field.raw_max else field.raw_min

    def _quantize(self, field: _Field, value: float, what: str, plan: _Plan) -> int:
        """``round((value - offset) / scale)``, saturated to the DBC range."""
        try:
            if field.phys_min <= value <= field.phys_max:
                return round((value - field.offset) / field.scale)
        except TypeError:
            pass
        return self._saturate(field, value, what, plan)

    def _integer(self, field: _Field, value: int, what: str, plan: _Plan) -> int:
        try:
            raw = operator.index(value)
        except TypeError:
            raise self._refuse(_BAD, f"{what}={value!r} is not an integer ({plan.name})") from None
        if not field.raw_min <= raw <= field.raw_max:
            self.counts[Reject.OUT_OF_RANGE] += 1
            raise EncodeError(
                f"{what}={value!r} is outside {field.raw_min}..{field.raw_max} ({plan.name}.{field.name})",
                Reject.OUT_OF_RANGE,
            )
        return raw

    def _counter(self, field: _Field, value: int, what: str, plan: _Plan) -> int:
        try:
            return operator.index(value) & field.mask
        except TypeError:
            raise self._refuse(_BAD, f"{what}={value!r} is not an integer ({plan.name})") from None

    def _emit(self, plan: _Plan, word: int) -> can.Message:
        alive = plan.alive
        buf = bytearray((word | (alive << plan.alive_shift)).to_bytes(8, "little"))
        buf[0] = profile2_crc8(buf, plan.data_ids[alive])
        plan.alive = (alive + 1) % COUNTER_MODULO
        self.counts[Reject.OK] += 1
        msg = _new_message(CodecMessage)  # the fields can.Message(..., check=False) would set
        msg.timestamp = 0.0
        msg.arbitration_id = plan.frame_id
        msg.is_extended_id = plan.is_extended_id
        msg.is_remote_frame = False
        msg.is_error_frame = False
        msg.channel = None
        msg.dlc = len(buf)
        msg.data = buf
        msg.is_fd = self._fd
        msg.is_rx = True
        msg.bitrate_switch = self._fd
        msg.error_state_indicator = False
        return msg

    def sensor(self, counter: int, displacement_m: float, velocity_mps: float | None = None) -> can.Message:
        """SENSOR frame: ``counter`` (wraps mod 2^16), displacement y [m], velocity z [m/s] or ``None``."""
        plan = self._sensor_plan
        (vs, vm, _, _, _, _), (ys, ym, yk, yo, ylo, yhi), z_f, (ns, nm, _, _, _, _) = plan.enc
        self.clipped = False
        try:  # fast path: in-range numbers; anything odd goes through the checked path
            word = (counter & nm) << ns
            if ylo <= displacement_m <= yhi:
                word |= (round((displacement_m - yo) / yk) & ym) << ys
            else:
                word |= plan.hot[1].place(self._saturate(plan.hot[1], displacement_m, "displacement_m", plan))
            if velocity_mps is not None:
                zs, zm, zk, zo, zlo, zhi = z_f
                if zlo <= velocity_mps <= zhi:
                    word |= (round((velocity_mps - zo) / zk) & zm) << zs
                else:
                    word |= plan.hot[2].place(self._saturate(plan.hot[2], velocity_mps, "velocity_mps", plan))
                word |= (1 & vm) << vs
        except TypeError:
            return self._sensor_checked(counter, displacement_m, velocity_mps)
        return self._emit(plan, word)

    def _sensor_checked(self, counter: int, displacement_m: float, velocity_mps: float | None) -> can.Message:
        plan = self._sensor_plan
        f_valid, f_y, f_z, f_n = plan.hot
        self.clipped = False
        word = f_n.place(self._counter(f_n, counter, "counter", plan))
        word |= f_y.place(self._quantize(f_y, displacement_m, "displacement_m", plan))
        if velocity_mps is not None:
            word |= f_z.place(self._quantize(f_z, velocity_mps, "velocity_mps", plan))
            word |= f_valid.place(1)
        return self._emit(plan, word)

    def damper_command(
        self,
        counter_echo: int,
        current1_a: float,
        current2_a: float,
        mode: DamperMode | str = DamperMode.ACTIVE,
    ) -> can.Message:
        """DAMPER_CMD frame: currents I1 (K1*y) and I2 (K2*z) [A], saturated to the DBC range."""
        plan = self._command_plan
        (ms, mm, _, _, _, _), (s1, m1, k1, o1, lo1, hi1), (s2, m2, k2, o2, lo2, hi2), (es, em, _, _, _, _) = (
            plan.enc
        )
        self.clipped = False
        try:
            mode_raw = self._mode_raw[mode]
        except (KeyError, TypeError):
            raise self._refuse(_BAD, f"mode={mode!r} is not a DamperMode ({plan.name})") from None
        try:  # fast path: in-range numbers; anything odd goes through the checked path
            word = ((mode_raw & mm) << ms) | ((counter_echo & em) << es)
            if lo1 <= current1_a <= hi1:
                word |= (round((current1_a - o1) / k1) & m1) << s1
            else:
                word |= plan.hot[1].place(self._saturate(plan.hot[1], current1_a, "current1_a", plan))
            if lo2 <= current2_a <= hi2:
                word |= (round((current2_a - o2) / k2) & m2) << s2
            else:
                word |= plan.hot[2].place(self._saturate(plan.hot[2], current2_a, "current2_a", plan))
        except TypeError:
            return self._damper_checked(counter_echo, current1_a, current2_a, mode_raw)
        return self._emit(plan, word)

    def _damper_checked(
        self, counter_echo: int, current1_a: float, current2_a: float, mode_raw: int
    ) -> can.Message:
        plan = self._command_plan
        f_mode, f_i1, f_i2, f_echo = plan.hot
        self.clipped = False
        word = f_mode.place(mode_raw)
        word |= f_i1.place(self._quantize(f_i1, current1_a, "current1_a", plan))
        word |= f_i2.place(self._quantize(f_i2, current2_a, "current2_a", plan))
        word |= f_echo.place(self._counter(f_echo, counter_echo, "counter_echo", plan))
        return self._emit(plan, word)

    def status(self, kind: str, state: int, faults: int = 0, overruns: int = 0) -> can.Message:
        """CTRL_STATUS / PLANT_STATUS heartbeat: state (0..255), fault bits (16), overruns (saturating)."""
        if kind not in ("CTRL_STATUS", "PLANT_STATUS"):
            raise ValueError(f"status kind must be 'CTRL_STATUS' or 'PLANT_STATUS', got {kind!r}")
        plan = self._plans[kind]
        self.clipped = False
        f_state, f_faults, over = plan.hot
        word = f_state.place(self._integer(f_state, state, "state", plan))
        word |= f_faults.place(self._integer(f_faults, faults, "faults", plan))
        try:
            n = operator.index(overruns)
        except TypeError:
            raise self._refuse(_BAD, f"overruns={overruns!r} is not an integer ({plan.name})") from None
        if n < 0:
            raise self._refuse(_BAD, f"overruns={overruns!r} is negative ({plan.name})")
        if n > over.raw_max:
            n = over.raw_max
            self.saturations["overruns"] += 1
            self.clipped = True
        word |= over.place(n)
        return self._emit(plan, word)


_OK = Reject.OK
_R_UNKNOWN = (Reject.UNKNOWN_ID, None)
_R_DLC = (Reject.WRONG_DLC, None)
_R_CRC = (Reject.BAD_CRC, None)
_R_REPEAT = (Reject.COUNTER_REPEATED, None)
_R_SKIP = (Reject.COUNTER_SKIPPED, None)
_R_RANGE = (Reject.OUT_OF_RANGE, None)


class Decoder:
    """Decodes contract frames of every kind and corner; tracks the alive counter per frame id.

    ``max_delta_counter`` (1..14): the largest accepted alive-counter step; a larger one is
    ``COUNTER_SKIPPED``. Frames accepted with a step > 1 add ``step - 1`` to ``lost``.
    ``decode`` never raises (see the module docstring). ``reset()`` forgets the counters.
    """

    def __init__(self, contract: Contract, max_delta_counter: int = 1) -> None:
        if not 1 <= max_delta_counter < COUNTER_MODULO - 1:
            raise ValueError(f"max_delta_counter must be in 1..14, got {max_delta_counter!r}")
        self.contract = contract
        self.max_delta_counter = max_delta_counter
        self.counts: dict[Reject, int] = dict.fromkeys(Reject, 0)
        self.lost = 0
        self._last: dict[int, int] = {}
        self._plans: dict[int, _Plan] = {fid: _Plan(spec) for fid, spec in contract.by_frame_id.items()}
        _, self._mode_from_raw = _mode_tables(contract)

    def reset(self) -> None:
        """Forget every alive counter (the next frame of each id is accepted as the first)."""
        self._last.clear()

    def decode(self, msg: can.Message) -> tuple[Reject, Frame | None]:
        """Decode ``msg``; returns ``(Reject.OK, frame)`` or ``(reject, None)``. Never raises.

        Hot path: the per-field shift/mask/scale plans are unpacked from flat tuples into locals.
        """
        result = self._decode(msg)
        self.counts[result[0]] += 1
        return result

    def _decode(self, msg: can.Message) -> tuple[Reject, Frame | None]:
        try:
            plan = self._plans.get(msg.arbitration_id)
            if plan is None or msg.is_error_frame or bool(msg.is_extended_id) != plan.is_extended_id:
                return _R_UNKNOWN
        except Exception:  # a malformed message object (unhashable id, missing attribute)
            return _R_UNKNOWN
        try:
            data = msg.data
            if msg.is_remote_frame or len(data) != 8:
                return _R_DLC
            alive = data[1] & 0x0F  # E2E profile 2 position (E2E_AliveCounter at 8|4, checked at load)
            if data[0] != profile2_crc8(data, plan.data_ids[alive]):
                return _R_CRC
            word = int.from_bytes(data, "little")
        except Exception:  # data not a byte sequence
            return _R_DLC
        last_by_id = self._last
        fid = plan.frame_id
        last = last_by_id.get(fid)
        last_by_id[fid] = alive
        if last is not None:
            delta = (alive - last) % COUNTER_MODULO
            if delta != 1:
                if delta == 0:
                    return _R_REPEAT
                if delta > self.max_delta_counter:
                    return _R_SKIP
                self.lost += delta - 1
        kind = plan.kind
        if kind == "SENSOR":
            (vs, vm, _, _, _, _, _, _), y_f, z_f, (ns, nm, nsb, nmod, _, _, _, _) = plan.flat
            ys, ym, ysb, ymod, yk, yo, ylo, yhi = y_f
            y = (word >> ys) & ym
            if y & ysb:
                y -= ymod
            if not ylo <= y <= yhi:
                return _R_RANGE
            n = (word >> ns) & nm
            if n & nsb:
                n -= nmod
            if (word >> vs) & vm:
                zs, zm, zsb, zmod, zk, zo, zlo, zhi = z_f
                z = (word >> zs) & zm
                if z & zsb:
                    z -= zmod
                if not zlo <= z <= zhi:
                    return _R_RANGE
                return _OK, SensorFrame(plan.corner, n, y * yk + yo, z * zk + zo, True, alive)
            return _OK, SensorFrame(plan.corner, n, y * yk + yo, None, False, alive)
        if kind == "DAMPER_CMD":
            (ms, mm, _, _, _, _, _, _), i1_f, i2_f, (es, em, esb, emod, _, _, _, _) = plan.flat
            mode = self._mode_from_raw[(word >> ms) & mm]
            s1, m1, sb1, mod1, k1, o1, lo1, hi1 = i1_f
            s2, m2, sb2, mod2, k2, o2, lo2, hi2 = i2_f
            i1 = (word >> s1) & m1
            if i1 & sb1:
                i1 -= mod1
            i2 = (word >> s2) & m2
            if i2 & sb2:
                i2 -= mod2
            if mode is None or not (lo1 <= i1 <= hi1 and lo2 <= i2 <= hi2):
                return _R_RANGE
            echo = (word >> es) & em
            if echo & esb:
                echo -= emod
            return _OK, DamperCommandFrame(plan.corner, echo, i1 * k1 + o1, i2 * k2 + o2, mode, alive)
        return self._status(plan, word, alive)

    def _status(self, plan: _Plan, word: int, alive: int) -> tuple[Reject, Frame | None]:
        fs, ff, fo = plan.hot
        state, faults, over = fs.extract(word), ff.extract(word), fo.extract(word)
        if not (
            fs.raw_min <= state <= fs.raw_max
            and ff.raw_min <= faults <= ff.raw_max
            and fo.raw_min <= over <= fo.raw_max
        ):
            return _R_RANGE
        return _OK, StatusFrame(plan.kind, plan.corner, state, faults, over, alive)
