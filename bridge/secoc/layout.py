"""The SecOC layout of the contract, read from the DBC (``bridge/mrhil.dbc`` is its single source).

Security message kinds (one message per kind and corner, like the data kinds of
:mod:`bridge.contract`):

===============  ==========  =======  ====================================================
kind             default id  sender   signals
===============  ==========  =======  ====================================================
AUTH_HELLO       0x0E0 + c   CTRL     NonceCtrl (64 bits)
AUTH_REPLY       0x0E4 + c   PLANT    NoncePlant (48), ReplyTag (16)
AUTH_CONFIRM     0x0E8 + c   CTRL     ConfirmTag (64)
DAMPER_CMD_AUTH  0x0FC + c   CTRL     AuthFreshness (16), AuthMac (48)  -> DAMPER_CMD_<c>
SENSOR_AUTH      0x10C + c   PLANT    AuthFreshness (16), AuthMac (48)  -> SENSOR_<c>
===============  ==========  =======  ====================================================

An authenticator message names the data message it protects in the attribute
``SecOC_DataMessage``; ``SecOC_FdFreshnessBits`` / ``SecOC_FdMacBits`` give the CAN FD layout, where
the data frame itself carries ``payload (8 bytes) | freshness | MAC`` and no authenticator frame is
sent. This module imports nothing of ``bridge.contract`` (which calls :func:`security_layout`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from bridge.errors import ContractError

__all__ = [
    "AUTH_KINDS",
    "HANDSHAKE_KINDS",
    "SECURITY_KINDS",
    "AuthSpec",
    "Field",
    "HandshakeSpec",
    "SecurityLayout",
    "security_layout",
]

AUTH_KINDS: dict[str, str] = {"SENSOR_AUTH": "SENSOR", "DAMPER_CMD_AUTH": "DAMPER_CMD"}
"""Authenticator kind -> the data kind whose frames it authenticates."""
HANDSHAKE_KINDS: dict[str, tuple[str, ...]] = {
    "AUTH_HELLO": ("NonceCtrl",),
    "AUTH_REPLY": ("NoncePlant", "ReplyTag"),
    "AUTH_CONFIRM": ("ConfirmTag",),
}
"""Handshake kind -> the signals it must define."""
SECURITY_KINDS: tuple[str, ...] = (*HANDSHAKE_KINDS, *AUTH_KINDS)
_AUTH_SIGNALS = ("AuthFreshness", "AuthMac")
_FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)  # CAN FD payload sizes above 8 bytes


@dataclass(frozen=True, slots=True)
class Field:
    """An unsigned little-endian bit field of an 8-byte payload: ``(word >> start) & mask``."""

    start: int
    length: int

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    def get(self, word: int) -> int:
        return (word >> self.start) & self.mask

    def put(self, value: int) -> int:
        return (value & self.mask) << self.start


@dataclass(frozen=True, slots=True)
class HandshakeSpec:
    """One handshake message (kind, corner): its id and its signals as :class:`Field`."""

    kind: str
    corner: int
    name: str
    frame_id: int
    fields: Mapping[str, Field]


@dataclass(frozen=True, slots=True)
class AuthSpec:
    """The authenticator of one data message.

    Classical CAN: the frame ``frame_id`` (8 bytes) carries ``freshness`` (the low bits of the
    freshness value) and ``mac`` (the first ``mac.length`` bits of the CMAC). CAN FD: the data frame
    is ``8 + fd_freshness_bits/8 + fd_mac_bits/8`` bytes (``fd_length``), freshness little-endian.
    """

    kind: str
    corner: int
    name: str
    frame_id: int
    data_kind: str
    data_name: str
    data_frame_id: int
    freshness: Field
    mac: Field
    fd_freshness_bits: int
    fd_mac_bits: int

    @property
    def fd_length(self) -> int:
        return 8 + self.fd_freshness_bits // 8 + self.fd_mac_bits // 8


@dataclass(frozen=True)
class SecurityLayout:
    """Every security message: ``handshake[(kind, corner)]`` and ``auth[(data_kind, corner)]``."""

    handshake: Mapping[tuple[str, int], HandshakeSpec]
    auth: Mapping[tuple[str, int], AuthSpec]

    def frame_ids(self) -> list[int]:
        return [s.frame_id for s in self.handshake.values()] + [s.frame_id for s in self.auth.values()]


def _fields(msg: Any, names: tuple[str, ...], where: str) -> dict[str, Field]:
    out: dict[str, Field] = {}
    for name in names:
        try:
            sig = msg.get_signal_by_name(name)
        except KeyError:
            raise ContractError(f"{where}: needs a signal named {name!r}") from None
        if sig.byte_order != "little_endian" or sig.is_signed or sig.scale != 1 or sig.offset != 0:
            raise ContractError(f"{where}: signal {name} must be unsigned little-endian raw bits (1,0)")
        if sig.start + sig.length > 64:
            raise ContractError(f"{where}: signal {name} does not fit the 8-byte payload")
        out[name] = Field(sig.start, sig.length)
    if msg.length != 8:
        raise ContractError(f"{where}: length {msg.length} bytes; security messages are 8 bytes")
    return out


def _attr(msg: Any, name: str, where: str) -> Any:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    if name not in attrs:
        raise ContractError(f"{where}: missing DBC attribute {name!r}")
    return attrs[name].value


def _auth_spec(kind: str, corner: int, msg: Any, data: Mapping[tuple[str, int], Any]) -> AuthSpec:
    where = f"message {msg.name}"
    fields = _fields(msg, _AUTH_SIGNALS, where)
    data_kind = AUTH_KINDS[kind]
    data_msg = data[(data_kind, corner)]
    named = str(_attr(msg, "SecOC_DataMessage", where))
    if named != data_msg.name:
        raise ContractError(f"{where}: SecOC_DataMessage {named!r} is not the {data_kind} of corner "
                            f"{corner} ({data_msg.name})")
    fv, mac = fields["AuthFreshness"], fields["AuthMac"]
    if fv.length < 8 or mac.length < 32 or mac.length % 8:
        raise ContractError(f"{where}: AuthFreshness needs >= 8 bits and AuthMac >= 32 whole bytes "
                            f"(got {fv.length} and {mac.length} bits)")
    fd_fv, fd_mac = int(_attr(msg, "SecOC_FdFreshnessBits", where)), int(_attr(msg, "SecOC_FdMacBits", where))
    if fd_fv % 8 or fd_mac % 8 or not 32 <= fd_fv <= 64 or not 64 <= fd_mac <= 128:
        raise ContractError(f"{where}: SecOC_FdFreshnessBits {fd_fv} (32..64) and SecOC_FdMacBits "
                            f"{fd_mac} (64..128) must be whole bytes")
    spec = AuthSpec(kind, corner, msg.name, msg.frame_id, data_kind, data_msg.name, data_msg.frame_id,
                    fv, mac, fd_fv, fd_mac)
    if spec.fd_length not in _FD_LENGTHS:
        raise ContractError(f"{where}: the CAN FD secured frame would be {spec.fd_length} bytes, "
                            f"not a CAN FD length {_FD_LENGTHS}")
    return spec


def security_layout(sec: Mapping[tuple[str, int], Any], data: Mapping[tuple[str, int], Any],
                    corners: int, source: str) -> SecurityLayout | None:
    """The :class:`SecurityLayout` of the security messages ``sec`` (``{(kind, corner): cantools
    message}``) linked to the data messages ``data``; None when the DBC has none (an older contract).

    Raises :class:`bridge.errors.ContractError` naming the message: a kind or corner missing, a
    signal missing or malformed, ``SecOC_DataMessage`` not the data message of its corner.
    """
    if not sec:
        return None
    for kind in SECURITY_KINDS:
        for corner in range(corners):
            if (kind, corner) not in sec:
                raise ContractError(f"DBC {source!r} lacks a {kind} message for corner {corner}")
    handshake = {
        (kind, c): HandshakeSpec(kind, c, msg.name, msg.frame_id,
                                 _fields(msg, HANDSHAKE_KINDS[kind], f"message {msg.name}"))
        for (kind, c), msg in sec.items() if kind in HANDSHAKE_KINDS
    }
    auth = {(AUTH_KINDS[kind], c): _auth_spec(kind, c, msg, data)
            for (kind, c), msg in sec.items() if kind in AUTH_KINDS}
    return SecurityLayout(handshake, auth)
