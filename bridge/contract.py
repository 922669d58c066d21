"""The mrhil CAN contract, loaded from the DBC file (the single source of truth).

``bridge/mrhil.dbc`` defines four message kinds, one message per kind and corner (``KIND_FL``,
``KIND_FR``, ``KIND_RL``, ``KIND_RR`` for corners 0..3):

=============  ===========  ==========================================================
kind           default id   payload (classical CAN, 8 bytes, little-endian signals)
=============  ===========  ==========================================================
DAMPER_CMD     0x100 + c    CRC, alive, Mode, Current1, Current2 (A), CounterEcho
SENSOR         0x110 + c    CRC, alive, VelocityValid, Displacement (m), Velocity (m/s),
                            SampleCounter
CTRL_STATUS    0x180 + c    CRC, alive, State, Faults, LoopOverruns
PLANT_STATUS   0x190 + c    CRC, alive, State, Faults, LoopOverruns
=============  ===========  ==========================================================

The optional SecOC messages (authenticators and the session handshake, kinds
:data:`bridge.secoc.layout.SECURITY_KINDS`) are loaded into ``Contract.security``
(:class:`bridge.secoc.layout.SecurityLayout`; None for a DBC without them); see docs/security.md.

Each message carries the DBC attributes ``MessageKind``, ``Corner``, ``E2E_Profile`` and
``E2E_DataIDList`` (AUTOSAR E2E profile 2, see :mod:`bridge.e2e`); the DAMPER_CMD current signals
carry ``ActuatorGain`` (feedback units per ampere), ``ActuatorGainUnit`` and ``FeedbackTerm``:
``u1 = ActuatorGain(Current1) * I1`` in m/s and ``u2 = ActuatorGain(Current2) * I2`` in m/s^2.

:func:`load_contract` validates all of that once at start-up and raises
:class:`bridge.errors.ContractError` naming the message, signal or override that is wrong.
"""

from __future__ import annotations

import importlib.resources
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cantools
import cantools.database
from cantools.database.can.formats.arxml.end_to_end_properties import AutosarEnd2EndProperties
from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics

from bridge.e2e import Profile2, parse_data_id_list
from bridge.errors import ContractError
from bridge.vocab import check_vocabulary

if TYPE_CHECKING:
    from bridge.secoc.layout import SecurityLayout

__all__ = [
    "KINDS",
    "SEQUENCE_COUNTERS",
    "Contract",
    "MessageSpec",
    "SignalSpec",
    "load_contract",
]

KINDS: tuple[str, ...] = ("SENSOR", "DAMPER_CMD", "CTRL_STATUS", "PLANT_STATUS")
"""The message kinds of the contract."""

_E2E_SIGNALS = ("E2E_CRC", "E2E_AliveCounter")
REQUIRED_SIGNALS: dict[str, tuple[str, ...]] = {
    "SENSOR": (*_E2E_SIGNALS, "VelocityValid", "Displacement", "Velocity", "SampleCounter"),
    "DAMPER_CMD": (*_E2E_SIGNALS, "Mode", "Current1", "Current2", "CounterEcho"),
    "CTRL_STATUS": (*_E2E_SIGNALS, "State", "Faults", "LoopOverruns"),
    "PLANT_STATUS": (*_E2E_SIGNALS, "State", "Faults", "LoopOverruns"),
}
"""Signals each kind must define; the codec addresses them by these names."""

SEQUENCE_COUNTERS: dict[str, str] = {"SENSOR": "SampleCounter", "DAMPER_CMD": "CounterEcho"}
"""The sequence-counter signal of each kind that has one (a DAMPER_CMD echoes its SENSOR's)."""

_KIND_LIST = ", ".join(KINDS)
_MAX_STD_ID = 0x7FF
_DEFAULT_DBC = "mrhil.dbc"


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One integer signal, as the codec needs it: raw bit field plus linear scaling.

    ``physical = raw * scale + offset``; ``raw_min``/``raw_max`` are the DBC ``[minimum|maximum]``
    converted to raw and clipped to what ``length`` bits can hold; ``minimum``/``maximum`` are the
    DBC limits clipped the same way (physical units).
    """

    name: str
    start: int
    length: int
    is_signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    raw_min: int
    raw_max: int
    unit: str
    choices: Mapping[int, str]

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One DBC message of the contract: its kind, corner, id, layout and E2E configuration."""

    kind: str
    corner: int
    name: str
    frame_id: int
    is_extended_id: bool
    length: int
    signals: Mapping[str, SignalSpec]
    e2e: Profile2
    cycle_time_ms: int | None


class Contract:
    """The loaded, validated CAN contract. Build it with :func:`load_contract`.

    Attributes: ``db`` (the ``cantools`` database, ids already overridden; for ``bridge`` and its
    tests only -- other packages ask the methods below), ``fd`` (CAN FD framing),
    ``corners`` (number of corners), ``messages`` (``{(kind, corner): MessageSpec}``),
    ``by_frame_id`` (``{frame_id: MessageSpec}``), ``security`` (the SecOC layout, or None when the
    DBC has no security messages).
    """

    def __init__(
        self,
        db: cantools.database.can.Database,
        messages: Mapping[tuple[str, int], MessageSpec],
        corners: int,
        fd: bool,
        dbc_text: str,
        source: str,
        gains: Mapping[int, tuple[float, str]],
        security: SecurityLayout | None = None,
    ) -> None:
        self.db = db
        self.security = security
        self.messages: dict[tuple[str, int], MessageSpec] = dict(messages)
        self.by_frame_id: dict[int, MessageSpec] = {m.frame_id: m for m in self.messages.values()}
        self.corners = corners
        self.fd = fd
        self.source = source
        self._dbc_text = dbc_text
        self._gains: dict[int, tuple[float, str]] = dict(gains)

    def __repr__(self) -> str:
        return f"Contract(source={self.source!r}, corners={self.corners}, fd={self.fd})"

    @property
    def kinds(self) -> tuple[str, ...]:
        return KINDS

    @property
    def dbc_text(self) -> str:
        """The DBC text of this contract (with any ID overrides applied), for attaching to logs."""
        return self._dbc_text

    def message(self, kind: str, corner: int = 0) -> MessageSpec:
        """The :class:`MessageSpec` of ``kind`` at ``corner``; raises ``ValueError`` naming a bad argument."""
        try:
            return self.messages[(kind, corner)]
        except KeyError:
            if kind not in KINDS:
                raise ValueError(f"unknown message kind {kind!r}; expected one of {_KIND_LIST}") from None
            raise ValueError(f"corner {corner!r} out of range 0..{self.corners - 1}") from None

    def frame_id(self, kind: str, corner: int = 0) -> int:
        """CAN id of ``kind`` (one of :data:`KINDS`) at ``corner``; ``ValueError`` for bad arguments."""
        return self.message(kind, corner).frame_id

    def counter_modulo(self, kind: str) -> int:
        """Modulo of ``kind``'s sequence counter, ``2**length`` of its DBC signal (it wraps to 0).

        SENSOR: ``SampleCounter``; DAMPER_CMD: ``CounterEcho`` (see :data:`SEQUENCE_COUNTERS`).
        Every corner has the same layout. Raises ``ValueError`` for a kind without one.
        """
        if kind not in SEQUENCE_COUNTERS:
            raise ValueError(
                f"message kind {kind!r} has no sequence counter; "
                f"expected one of {', '.join(SEQUENCE_COUNTERS)}"
            )
        return 1 << self.message(kind, 0).signals[SEQUENCE_COUNTERS[kind]].length

    def alive_modulo(self, kind: str) -> int:
        """Modulo of ``kind``'s E2E alive counter, ``2**length`` of ``E2E_AliveCounter`` (16 for profile 2).

        Raises ``ValueError`` for an unknown kind.
        """
        return 1 << self.message(kind, 0).signals["E2E_AliveCounter"].length

    def cantools_message(self, kind: str, corner: int = 0) -> cantools.database.can.Message:
        """The ``cantools`` message object of ``kind`` at ``corner``."""
        return self.db.get_message_by_name(self.message(kind, corner).name)

    def receive_filters(self, kinds: Iterable[str] | str | None = None) -> list[dict[str, Any]]:
        """python-can filter list (exact id match) for ``kinds`` (default: all kinds), all corners.

        The default (``None``, a monitor's view: every frame of the contract) also takes the SecOC
        security messages (``Contract.security``), so that a recording holds what verifying it needs.
        An empty ``kinds`` gives ``[]`` -- which python-can reads as "no filter": see
        :func:`bridge.bus.open_bus` for a send-only bus. Raises ``ValueError`` for an unknown kind.
        """
        if kinds is None:
            wanted: tuple[str, ...] = KINDS
        elif isinstance(kinds, str):
            wanted = (kinds,)
        else:
            wanted = tuple(kinds)
        for kind in wanted:
            if kind not in KINDS:
                raise ValueError(f"unknown message kind {kind!r}; expected one of {_KIND_LIST}")
        filters = []
        for kind in wanted:
            for corner in range(self.corners):
                spec = self.messages[(kind, corner)]
                mask = 0x1FFFFFFF if spec.is_extended_id else _MAX_STD_ID
                filters.append({"can_id": spec.frame_id, "can_mask": mask, "extended": spec.is_extended_id})
        if kinds is None and self.security is not None:
            filters.extend({"can_id": i, "can_mask": _MAX_STD_ID, "extended": False}
                           for i in self.security.frame_ids())
        return filters

    def _current_signal(self, channel: int) -> SignalSpec:
        if channel not in (1, 2):
            raise ValueError(f"actuator channel must be 1 (K1*y) or 2 (K2*z), got {channel!r}")
        return self.messages[("DAMPER_CMD", 0)].signals[f"Current{channel}"]

    def actuator_gain(self, channel: int) -> float:
        """Feedback units per ampere of channel ``channel``: (m/s)/A for 1 (u1 = K1*y), (m/s^2)/A for 2."""
        self._current_signal(channel)
        return self._gains[channel][0]

    def actuator_gain_unit(self, channel: int) -> str:
        """The unit string of :meth:`actuator_gain` as written in the DBC, e.g. ``"(m/s)/A"``."""
        self._current_signal(channel)
        return self._gains[channel][1]

    def current_range(self, channel: int) -> tuple[float, float]:
        """``(min_a, max_a)``: the coil current range of channel ``channel`` from the DBC, amperes."""
        sig = self._current_signal(channel)
        return (sig.minimum, sig.maximum)

    def current_resolution(self, channel: int) -> float:
        """Coil current resolution of channel ``channel``, amperes per bit."""
        return self._current_signal(channel).scale


def _raw_bounds(sig: Any, name: str) -> tuple[int, int]:
    length = sig.length
    if sig.is_signed:
        lo_cap, hi_cap = -(1 << (length - 1)), (1 << (length - 1)) - 1
    else:
        lo_cap, hi_cap = 0, (1 << length) - 1
    scale, offset = sig.scale, sig.offset
    lo = lo_cap if sig.minimum is None else round((sig.minimum - offset) / scale)
    hi = hi_cap if sig.maximum is None else round((sig.maximum - offset) / scale)
    lo, hi = max(lo, lo_cap), min(hi, hi_cap)
    if lo > hi:
        raise ContractError(f"signal {name}: range [{sig.minimum}|{sig.maximum}] is empty for {length} bits")
    return lo, hi


def _signal_spec(sig: Any, message: str) -> SignalSpec:
    where = f"{message}.{sig.name}"
    if sig.byte_order != "little_endian":
        raise ContractError(f"signal {where}: only little-endian (Intel) signals are supported")
    if sig.is_float or sig.conversion.is_float:
        raise ContractError(f"signal {where}: floating-point signals are not supported")
    if sig.is_multiplexer or sig.multiplexer_ids:
        raise ContractError(f"signal {where}: multiplexed signals are not supported")
    if not sig.scale > 0:
        raise ContractError(f"signal {where}: scale must be > 0, got {sig.scale!r}")
    raw_min, raw_max = _raw_bounds(sig, where)
    lo, hi = raw_min * sig.scale + sig.offset, raw_max * sig.scale + sig.offset
    return SignalSpec(
        name=sig.name,
        start=sig.start,
        length=sig.length,
        is_signed=bool(sig.is_signed),
        scale=sig.scale,
        offset=sig.offset,
        minimum=lo if sig.minimum is None else max(float(sig.minimum), lo),
        maximum=hi if sig.maximum is None else min(float(sig.maximum), hi),
        raw_min=raw_min,
        raw_max=raw_max,
        unit=sig.unit or "",
        choices={int(raw): str(getattr(name, "name", name)) for raw, name in (sig.choices or {}).items()},
    )


def _attr(obj: Any, name: str, where: str) -> Any:
    attrs = obj.dbc.attributes if obj.dbc is not None else {}
    if name not in attrs:
        raise ContractError(f"{where}: missing DBC attribute {name!r}")
    return attrs[name].value


def _layout_key(spec: MessageSpec) -> tuple[Any, ...]:
    return (spec.length, tuple(spec.signals.values()))


def _attach_autosar_e2e(msg: Any, profile: Profile2) -> None:
    """Expose the E2E configuration the cantools way, so ``cantools.autosar.check_profile2_crc(payload,
    msg)`` works on the contract's messages too (cantools reads it from ARXML only)."""
    e2e = AutosarEnd2EndProperties()
    e2e.category = "Profile2"
    e2e.data_ids = list(profile.data_ids)
    e2e.payload_length = msg.length
    specifics = msg.autosar if msg.autosar is not None else AutosarMessageSpecifics()
    specifics.e2e = e2e
    msg.autosar = specifics


def _check_override_value(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ContractError(f"id override {key!r}: value {value!r} is not an integer CAN id")
    if not 0 <= value <= _MAX_STD_ID:
        raise ContractError(f"id override {key!r}: value {value:#x} is outside the 11-bit range 0..0x7FF")
    return value


def _read_dbc(dbc_path: str | Path | None, dbc_text: str | None) -> tuple[str, str]:
    """``(text, source)`` of the DBC: the given text, the file ``dbc_path``, else the packaged one."""
    if dbc_text is not None:
        if dbc_path is not None:
            raise ContractError("give the DBC as dbc_path or as dbc_text, not both")
        return dbc_text, "<dbc text>"
    if dbc_path is None:
        ref = importlib.resources.files("bridge").joinpath(_DEFAULT_DBC)
        return ref.read_text(encoding="utf-8"), f"bridge/{_DEFAULT_DBC}"
    path = Path(dbc_path)
    try:
        return path.read_text(encoding="utf-8"), str(path)
    except OSError as err:
        raise ContractError(f"cannot read DBC file {str(path)!r}: {err.strerror or err}") from err
    except UnicodeDecodeError as err:
        raise ContractError(f"DBC file {str(path)!r} is not UTF-8 text: {err}") from err


def _parse_dbc(text: str, source: str) -> cantools.database.can.Database:
    try:
        loaded = cantools.database.load_string(text, database_format="dbc", strict=True)
    except Exception as err:  # cantools raises ParseError, Error, ValueError, ...
        raise ContractError(f"cannot parse DBC {source!r}: {err}") from err
    if not isinstance(loaded, cantools.database.can.Database):
        raise ContractError(f"DBC {source!r} did not load as a CAN database")
    return loaded


def _messages_by_kind(
    db: cantools.database.can.Database, corners: int, source: str
) -> dict[tuple[str, int], Any]:
    """``{(kind, corner): cantools message}``: exactly one message per kind and corner."""
    from bridge.secoc.layout import SECURITY_KINDS  # lazily: bridge.secoc imports this module

    raw: dict[tuple[str, int], Any] = {}
    for msg in db.messages:
        where = f"message {msg.name}"
        kind = _attr(msg, "MessageKind", where)
        corner = _attr(msg, "Corner", where)
        if kind in SECURITY_KINDS:
            continue  # see _security_messages
        if kind not in KINDS:
            raise ContractError(f"{where}: MessageKind {kind!r} is not one of {_KIND_LIST}")
        if not isinstance(corner, int) or not 0 <= corner < corners:
            raise ContractError(f"{where}: Corner {corner!r} outside 0..{corners - 1}")
        if (kind, corner) in raw:
            other = raw[(kind, corner)].name
            raise ContractError(f"{where}: duplicate {kind} for corner {corner} (also {other})")
        raw[(kind, corner)] = msg
    for kind in KINDS:
        for corner in range(corners):
            if (kind, corner) not in raw:
                raise ContractError(f"DBC {source!r} lacks a {kind} message for corner {corner}")
    return raw


def _security_messages(db: cantools.database.can.Database, corners: int) -> dict[tuple[str, int], Any]:
    """``{(kind, corner): cantools message}`` of the SecOC kinds (checked complete by
    :func:`bridge.secoc.layout.security_layout`); no duplicates, corners in range."""
    from bridge.secoc.layout import SECURITY_KINDS

    sec: dict[tuple[str, int], Any] = {}
    for msg in db.messages:
        where = f"message {msg.name}"
        kind = _attr(msg, "MessageKind", where)
        if kind not in SECURITY_KINDS:
            continue
        corner = _attr(msg, "Corner", where)
        if not isinstance(corner, int) or not 0 <= corner < corners:
            raise ContractError(f"{where}: Corner {corner!r} outside 0..{corners - 1}")
        if (kind, corner) in sec:
            other = sec[(kind, corner)].name
            raise ContractError(f"{where}: duplicate {kind} for corner {corner} (also {other})")
        sec[(kind, corner)] = msg
    return sec


def _apply_overrides(
    raw: Mapping[tuple[str, int], Any], overrides: Mapping[str, int], corners: int, source: str
) -> None:
    """Move ids: kind overrides (``base + corner``) first, then message-name overrides."""
    by_name = {m.name: m for m in raw.values()}
    for key, value in overrides.items():
        if key not in KINDS and key not in by_name:
            raise ContractError(
                f"id override {key!r}: not a message kind ({_KIND_LIST}) or a message name in {source!r}"
            )
        _check_override_value(key, value)
    for key, value in overrides.items():
        if key in KINDS:
            for corner in range(corners):
                new_id = value + corner
                if new_id > _MAX_STD_ID:
                    raise ContractError(
                        f"id override {key!r}: base {value:#x} + corner {corner} exceeds the 11-bit range"
                    )
                raw[(key, corner)].frame_id = new_id
    for key, value in overrides.items():
        if key in by_name:
            by_name[key].frame_id = value


def _check_unique_ids(raw: Mapping[tuple[str, int], Any], fd: bool) -> None:
    seen: dict[tuple[int, bool], str] = {}
    for msg in raw.values():
        ident = (msg.frame_id, bool(msg.is_extended_frame))
        if ident in seen:
            raise ContractError(f"CAN id {msg.frame_id:#x} is used by both {seen[ident]} and {msg.name}")
        seen[ident] = msg.name
        if fd:
            msg.is_fd = True


def _message_spec(kind: str, corner: int, msg: Any) -> MessageSpec:
    where = f"message {msg.name}"
    if _attr(msg, "E2E_Profile", where) != "AUTOSAR_P02":
        raise ContractError(f"{where}: E2E_Profile must be 'AUTOSAR_P02'")
    profile = Profile2(parse_data_id_list(str(_attr(msg, "E2E_DataIDList", where)), msg.name))
    _attach_autosar_e2e(msg, profile)
    signals = {s.name: _signal_spec(s, msg.name) for s in msg.signals}
    for name in REQUIRED_SIGNALS[kind]:
        if name not in signals:
            raise ContractError(f"{where}: {kind} needs a signal named {name!r}")
    crc, alive = signals["E2E_CRC"], signals["E2E_AliveCounter"]
    if (crc.start, crc.length, alive.start, alive.length) != (0, 8, 8, 4):
        raise ContractError(f"{where}: E2E profile 2 needs E2E_CRC at 0|8 and E2E_AliveCounter at 8|4")
    if msg.length != 8:
        raise ContractError(f"{where}: length {msg.length} bytes; the contract layouts are 8 bytes")
    cycle = msg.dbc.attributes.get("GenMsgCycleTime") if msg.dbc else None
    return MessageSpec(
        kind=kind,
        corner=corner,
        name=msg.name,
        frame_id=msg.frame_id,
        is_extended_id=bool(msg.is_extended_frame),
        length=msg.length,
        signals=signals,
        e2e=profile,
        cycle_time_ms=int(cycle.value) if cycle is not None else None,
    )


def _message_specs(raw: Mapping[tuple[str, int], Any], corners: int) -> dict[tuple[str, int], MessageSpec]:
    """Validated :class:`MessageSpec` per (kind, corner); every corner of a kind has one layout."""
    messages = {key: _message_spec(key[0], key[1], msg) for key, msg in raw.items()}
    for kind in KINDS:
        first = messages[(kind, 0)]
        for corner in range(1, corners):
            other = messages[(kind, corner)]
            if _layout_key(other) != _layout_key(first):
                raise ContractError(f"message {other.name}: layout differs from {first.name}")
    return messages


def _actuator_gains(raw: Mapping[tuple[str, int], Any], corners: int) -> dict[int, tuple[float, str]]:
    """``{channel: (gain, unit)}`` of DAMPER_CMD Current1/Current2, equal on every corner."""
    gains: dict[int, tuple[float, str]] = {}
    for channel in (1, 2):
        values = set()
        for corner in range(corners):
            msg = raw[("DAMPER_CMD", corner)]
            sig = msg.get_signal_by_name(f"Current{channel}")
            where = f"signal {msg.name}.Current{channel}"
            gain = float(_attr(sig, "ActuatorGain", where))
            unit = str(_attr(sig, "ActuatorGainUnit", where))
            if not gain > 0:
                raise ContractError(f"{where}: ActuatorGain must be > 0, got {gain!r}")
            values.add((gain, unit))
        if len(values) != 1:
            raise ContractError(f"ActuatorGain of Current{channel} differs between corners: {sorted(values)}")
        gains[channel] = values.pop()
    return gains


def load_contract(
    dbc_path: str | Path | None = None,
    id_overrides: Mapping[str, int] | None = None,
    fd: bool = False,
    *,
    dbc_text: str | None = None,
) -> Contract:
    """Load and validate the CAN contract.

    ``dbc_path``: a DBC file; default the packaged ``bridge/mrhil.dbc``.
    ``dbc_text``: the DBC source itself (e.g. the copy attached to a log), instead of ``dbc_path``.
    ``id_overrides``: ``{KIND: base_id}`` moves all corners of a kind to ``base_id + corner``;
    ``{MESSAGE_NAME: id}`` (e.g. ``"SENSOR_RL"``) moves one message. Name overrides win over kind
    overrides. Ids must be 11-bit and unique.
    ``fd``: mark every message for CAN FD framing (same 8-byte layouts, bit-rate switch on).

    The node states, damper modes and fault bits of :mod:`bridge.vocab` are checked against the
    DBC's value tables and the ``Faults`` comment (:func:`bridge.vocab.check_vocabulary`).

    Raises :class:`bridge.errors.ContractError` naming the file, message, signal, override or
    vocabulary entry at fault.
    """
    from bridge.secoc.layout import security_layout

    text, source = _read_dbc(dbc_path, dbc_text)
    db = _parse_dbc(text, source)
    db_attrs = db.dbc.attributes if db.dbc is not None else {}
    corners = int(db_attrs["CornerCount"].value) if "CornerCount" in db_attrs else 4
    raw = _messages_by_kind(db, corners, source)
    sec = _security_messages(db, corners)
    check_vocabulary(db)
    overrides = dict(id_overrides or {})
    _apply_overrides(raw, overrides, corners, source)
    _check_unique_ids({**raw, **sec}, fd)
    if overrides or fd:
        db.refresh()
    messages = _message_specs(raw, corners)
    gains = _actuator_gains(raw, corners)
    security = security_layout(sec, raw, corners, source)
    dbc_out = db.as_dbc_string() if (overrides or fd) else text
    return Contract(db, messages, corners, fd, dbc_out, source, gains, security)
