"""One node's SecOC state for one corner: session handshake, signing, verification (docs/security.md).

Freshness comes from a session handshake authenticated by the shared key ``K`` (the layout is in
:mod:`bridge.secoc.layout`, the cryptography in :mod:`bridge.secoc.mac`)::

    controller -> plant   AUTH_HELLO   Nc (64 random bits, new per handshake)
    plant -> controller   AUTH_REPLY   Np (48 random bits), CMAC(K, Nc, Np)[:16 bits]
    controller -> plant   AUTH_CONFIRM CMAC(Ks, Nc, Np)[:64 bits]      Ks = KDF(K, corner, Nc, Np)

Each side contributes its own fresh nonce, so a frame recorded in another session does not verify
under this one's ``Ks`` - nothing is persisted, and a restart (or a power loss) of either side
simply runs the handshake again. Within a session every authenticated frame carries a freshness
value, a per-direction message counter 1, 2, 3, ...; a receiver accepts only a counter above the
last one it accepted (on classical CAN it reconstructs the counter from its low 16 bits).

Roles: :attr:`Role.CONTROLLER` starts the handshake (:meth:`SecureEndpoint.poll`), signs DAMPER_CMD
and verifies SENSOR; :attr:`Role.PLANT` answers it, signs SENSOR and verifies DAMPER_CMD; the plant
switches sessions only on a verifying AUTH_CONFIRM, so a replayed or forged HELLO changes nothing.
:attr:`Role.OBSERVER` (a monitor or a replay with the key) follows the handshake on the bus and
verifies both directions without sending.

A receiver calls :meth:`~SecureEndpoint.handle` for every frame in :attr:`~SecureEndpoint.rx_ids`
(handshake frames, classical authenticators) and sends what it returns, and
:meth:`~SecureEndpoint.verify` for a data frame before decoding it: it returns the authentic
8-byte frame, or None (counted in :attr:`~SecureEndpoint.counts` by :class:`AuthResult`). A
sender sends the frames :meth:`~SecureEndpoint.protect` returns, in order. Before a session exists
data frames go out unauthenticated (a receiver counts them ``NO_SESSION`` and drops them).
"""

from __future__ import annotations

import enum
import hmac
import math
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can

from bridge.codec import CodecMessage
from bridge.errors import BridgeError
from bridge.secoc.keyfile import load_key
from bridge.secoc.layout import AuthSpec, HandshakeSpec
from bridge.secoc.mac import (
    NONCE_CTRL_BYTES,
    NONCE_PLANT_BYTES,
    Mac,
    confirm_tag,
    data_input,
    reply_tag,
    session_key,
)

if TYPE_CHECKING:
    from bridge.contract import Contract

__all__ = ["AuthResult", "Role", "SecOCError", "SecureEndpoint", "open_endpoint"]

HELLO_PERIOD_S = 0.05
"""A controller without a working session repeats AUTH_HELLO (or AUTH_CONFIRM) this often."""
REKEY_AFTER_S = 1.0
"""Data frames arriving for this long (at least :data:`REKEY_MIN_FAILURES`) with none verifying: the
controller starts a new handshake (the plant restarted, or the confirm was lost)."""
REKEY_MIN_FAILURES = 5
MAX_PENDING = 4
"""Unconfirmed sessions a plant keeps (a flood of HELLOs evicts the oldest)."""
AUTH_DEPTH = 4
"""Authenticators kept per data id (classical CAN): the genuine one survives three forged in between."""
_REPLY_TAG_BYTES = 2
_CONFIRM_TAG_BYTES = 8


class SecOCError(BridgeError):
    """Authentication cannot be set up (a contract without security messages, a bad role or corner)."""


class Role(enum.Enum):
    CONTROLLER = "controller"
    PLANT = "plant"
    OBSERVER = "observer"


class AuthResult(enum.Enum):
    """Outcome of verifying one frame (``SecureEndpoint.counts``)."""

    OK = "ok"
    NO_SESSION = "no_session"
    """No session key yet (handshake not done): the frame cannot be verified and is dropped."""
    MISSING = "missing"
    """No authenticator for this data frame, e.g. sent by a node without the key."""
    BAD_MAC = "bad_mac"
    """The MAC does not verify: forged, altered, another key or another session."""
    REPLAY = "replay"
    """Authentic in this session, but its freshness value is not above the last one accepted."""
    WRONG_LENGTH = "wrong_length"
    """An authenticator or secured CAN FD frame of the wrong length."""
    BAD_HANDSHAKE = "bad_handshake"
    """An AUTH_REPLY or AUTH_CONFIRM whose tag does not verify."""


_FAILURES = (AuthResult.NO_SESSION, AuthResult.MISSING, AuthResult.BAD_MAC)


def _frame(frame_id: int, data: bytes, fd: bool, timestamp: float = 0.0) -> can.Message:
    """A standard-id frame as the codec builds them (``CodecMessage``: cheap to deep-copy)."""
    msg = object.__new__(CodecMessage)
    msg.timestamp = timestamp
    msg.arbitration_id = frame_id
    msg.is_extended_id = False
    msg.is_remote_frame = False
    msg.is_error_frame = False
    msg.channel = None
    msg.dlc = len(data)
    msg.data = bytearray(data)
    msg.is_fd = fd
    msg.is_rx = True
    msg.bitrate_switch = fd
    msg.error_state_indicator = False
    return msg


class _Session:
    """One session: its key, nonces, the expected confirm tag and the freshness counters."""

    __slots__ = ("confirm", "mac", "nc", "np", "rx_fv", "tx_fv")

    def __init__(self, k: Mac, corner: int, confirm_id: int, nc: bytes, np_: bytes) -> None:
        self.mac = Mac(session_key(k, corner, nc, np_))
        self.nc = nc
        self.np = np_
        self.confirm = confirm_tag(self.mac, confirm_id, nc, np_)[:_CONFIRM_TAG_BYTES]
        self.tx_fv = 0
        self.rx_fv: dict[int, int] = {}


class SecureEndpoint:
    """SecOC for ``role`` at ``corner`` with the 16-byte ``key`` (see the module docstring).

    hello_period_s / rekey_after_s: see :data:`HELLO_PERIOD_S`, :data:`REKEY_AFTER_S`;
    random: the nonce source (``os.urandom``); passive (CONTROLLER only): a controller replayed from
    a recording - it sends nothing and takes its nonce from its own recorded AUTH_HELLO frames (give
    them to :meth:`handle`), so it verifies exactly the frames the live controller verified.
    Raises :class:`SecOCError` if the contract has no
    security messages or ``corner`` is out of range.
    """

    def __init__(self, key: bytes, contract: Contract, role: Role, corner: int = 0, *,
                 hello_period_s: float = HELLO_PERIOD_S, rekey_after_s: float = REKEY_AFTER_S,
                 random: Callable[[int], bytes] = os.urandom, passive: bool = False) -> None:
        layout = contract.security
        if layout is None:
            raise SecOCError(f"the DBC {contract.source!r} has no SecOC messages: authentication needs "
                             "the AUTH_* and *_AUTH messages of bridge/mrhil.dbc")
        if (("AUTH_HELLO", corner)) not in layout.handshake:
            raise SecOCError(f"corner {corner!r} out of range 0..{contract.corners - 1}")
        if passive and role is not Role.CONTROLLER:
            raise SecOCError(f"passive is for the CONTROLLER role (a replay), not {role.name}")
        self.role = role
        self.passive = passive
        self.corner = corner
        self.hello_period_s = hello_period_s
        self.rekey_after_s = rekey_after_s
        self._fd = contract.fd
        self._k = Mac(key)
        self._random = random
        hs = layout.handshake
        self._hello: HandshakeSpec = hs[("AUTH_HELLO", corner)]
        self._reply: HandshakeSpec = hs[("AUTH_REPLY", corner)]
        self._confirm: HandshakeSpec = hs[("AUTH_CONFIRM", corner)]
        sensor, command = layout.auth[("SENSOR", corner)], layout.auth[("DAMPER_CMD", corner)]
        tx: AuthSpec | None
        if role is Role.CONTROLLER:
            tx, rx, hs_rx = command, (sensor,), (self._reply, self._hello) if passive else (self._reply,)
        elif role is Role.PLANT:
            tx, rx, hs_rx = sensor, (command,), (self._hello, self._confirm)
        else:
            tx, rx, hs_rx = None, (sensor, command), (self._hello, self._reply, self._confirm)
        self._tx = tx
        self._rx_by_data = {a.data_frame_id: a for a in rx}
        self._rx_by_auth = {a.frame_id: a for a in rx}
        self._hs_by_id = {h.frame_id: h for h in hs_rx}
        self.data_ids: frozenset[int] = frozenset(self._rx_by_data)
        """Data frame ids this endpoint verifies (pass them through :meth:`verify`)."""
        self.rx_ids: frozenset[int] = frozenset(self._hs_by_id) | (
            frozenset() if self._fd else frozenset(self._rx_by_auth))
        """Security frame ids this endpoint must receive (pass them to :meth:`handle`)."""
        self.counts: dict[AuthResult, int] = dict.fromkeys(AuthResult, 0)
        self.sessions = 0
        """Sessions established so far (a plant resends its current SENSOR frame when this grows)."""
        self._session: _Session | None = None
        self._auth_pending: dict[int, list[tuple[int, bytes]]] = {}  # newest last, AUTH_DEPTH deep
        # controller: its nonce, whether a frame verified in the session, the hello/rekey clocks
        self._nc: bytes | None = None
        self._verified = False
        self._next_s = -math.inf
        self._quiet_since = 0.0
        self._ok_seen = 0
        self._bad_seen = 0
        self._confirm_msg: can.Message | None = None
        # plant: unconfirmed sessions by controller nonce, with their reply; observer: candidates
        self._pending: dict[bytes, tuple[_Session, can.Message]] = {}
        self._hellos: list[bytes] = []
        self._candidates: list[_Session] = []

    # ---- introspection -----------------------------------------------------------------------
    @property
    def established(self) -> bool:
        """True once a session key is in use."""
        return self._session is not None

    def rejected(self) -> dict[str, int]:
        """Frames rejected so far by :class:`AuthResult` name (OK left out; zeros left out)."""
        return {k.name: v for k, v in self.counts.items() if k is not AuthResult.OK and v}

    def receive_filters(self) -> list[dict[str, Any]]:
        """python-can filters for :attr:`rx_ids` (the data ids come from the contract's kinds)."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self.rx_ids)]

    def extend_filters(self, bus: can.BusABC) -> None:
        """Add :meth:`receive_filters` to ``bus``'s receive filters (a bus without filters is left)."""
        current = bus.filters
        if not current:
            return
        have = {(f.get("can_id"), f.get("extended", False)) for f in current}
        extra = [f for f in self.receive_filters() if (f["can_id"], False) not in have]
        if extra:
            bus.set_filters([*current, *extra])

    # ---- sending -----------------------------------------------------------------------------
    def protect(self, msg: can.Message) -> tuple[can.Message, ...]:
        """The frames to send for data frame ``msg``, in order: classical CAN ``(authenticator, msg)``,
        CAN FD ``(msg + freshness + MAC,)``; ``(msg,)`` unchanged before a session (or for another id)."""
        s = self._session
        spec = self._tx
        if s is None or spec is None or msg.arbitration_id != spec.data_frame_id:
            return (msg,)
        s.tx_fv += 1
        fv = s.tx_fv
        payload = msg.data
        tag = s.mac.tag(data_input(spec.data_frame_id, fv, payload))
        if self._fd:
            bits = spec.fd_freshness_bits
            data = (bytes(payload) + (fv & ((1 << bits) - 1)).to_bytes(bits // 8, "little")
                    + tag[: spec.fd_mac_bits // 8])
            return (_frame(spec.data_frame_id, data, True, msg.timestamp),)
        mac_f = spec.mac
        word = spec.freshness.put(fv) | mac_f.put(int.from_bytes(tag[: mac_f.length // 8], "little"))
        return (_frame(spec.frame_id, word.to_bytes(8, "little"), False), msg)

    # ---- receiving data ----------------------------------------------------------------------
    def verify(self, msg: can.Message) -> can.Message | None:
        """The authentic frame of data frame ``msg`` (itself on classical CAN, its first 8 bytes on
        CAN FD), or None when it does not verify (counted). Never raises."""
        fid = msg.arbitration_id
        spec = self._rx_by_data.get(fid)
        if spec is None:
            return msg
        try:
            data = bytes(msg.data)
        except Exception:
            return self._count(AuthResult.WRONG_LENGTH)
        s = self._session
        if self._fd:
            if len(data) != spec.fd_length:
                return self._count(AuthResult.MISSING if len(data) == 8 else AuthResult.WRONG_LENGTH)
            if s is None:
                return self._count(AuthResult.NO_SESSION)
            fvb = spec.fd_freshness_bits // 8
            trunc = int.from_bytes(data[8: 8 + fvb], "little")
            result = self._check(s, fid, data[:8], trunc, spec.fd_freshness_bits, data[8 + fvb:])
            if result is not AuthResult.OK:
                return self._count(result)
            self.counts[AuthResult.OK] += 1
            return _frame(fid, data[:8], True, msg.timestamp)
        if s is None:
            return self._count(AuthResult.NO_SESSION)
        pending = self._auth_pending.get(fid)
        if not pending:
            return self._count(AuthResult.MISSING)
        result = AuthResult.BAD_MAC
        for trunc, mac in reversed(pending):  # newest first: one forged in between hides nothing
            r = self._check(s, fid, data, trunc, spec.freshness.length, mac)
            if r is AuthResult.OK:
                del self._auth_pending[fid]
                self.counts[AuthResult.OK] += 1
                return msg
            if r is AuthResult.REPLAY:
                result = r
        return self._count(result)  # the authenticators stay: the genuine frame may follow

    def _count(self, result: AuthResult) -> None:
        self.counts[result] += 1
        return None

    @staticmethod
    def _check(s: _Session, fid: int, payload: bytes, trunc: int, bits: int, mac: bytes) -> AuthResult:
        """OK (and the counter advanced) if ``mac`` verifies for the freshness value that ``trunc``
        (its low ``bits`` bits) names above the last accepted one; REPLAY if it verifies for one at
        or below it; BAD_MAC otherwise."""
        last = s.rx_fv.get(fid, 0)
        n = len(mac)
        if bits >= 64:
            fv = trunc
        else:
            window = 1 << bits
            fv = (last & ~(window - 1)) | trunc
            if fv <= last:
                fv += window
        if fv > last and hmac.compare_digest(s.mac.tag(data_input(fid, fv, payload))[:n], mac):
            s.rx_fv[fid] = fv
            return AuthResult.OK
        old = fv if bits >= 64 else fv - (1 << bits)
        if 0 < old <= last and hmac.compare_digest(s.mac.tag(data_input(fid, old, payload))[:n], mac):
            return AuthResult.REPLAY
        return AuthResult.BAD_MAC

    # ---- receiving security frames -----------------------------------------------------------
    def handle(self, msg: can.Message) -> tuple[can.Message, ...]:
        """Take a security frame (an id in :attr:`rx_ids`): store an authenticator or run the
        handshake. Returns the frames to send in answer (often none). Never raises."""
        fid = msg.arbitration_id
        try:
            data = bytes(msg.data)
        except Exception:
            data = b""
        auth = self._rx_by_auth.get(fid)
        if auth is not None and not self._fd:
            if len(data) != 8:
                self.counts[AuthResult.WRONG_LENGTH] += 1
                return ()
            word = int.from_bytes(data, "little")
            mac_f = auth.mac
            entry = (auth.freshness.get(word), mac_f.get(word).to_bytes(mac_f.length // 8, "little"))
            pending = self._auth_pending.setdefault(auth.data_frame_id, [])
            pending.append(entry)
            if len(pending) > AUTH_DEPTH:
                del pending[0]
            return ()
        spec = self._hs_by_id.get(fid)
        if spec is None:
            return ()
        if len(data) != 8:
            self.counts[AuthResult.WRONG_LENGTH] += 1
            return ()
        word = int.from_bytes(data, "little")
        if spec.kind == "AUTH_HELLO":
            return self._on_hello(spec.fields["NonceCtrl"].get(word).to_bytes(NONCE_CTRL_BYTES, "little"))
        if spec.kind == "AUTH_REPLY":
            np_ = spec.fields["NoncePlant"].get(word).to_bytes(NONCE_PLANT_BYTES, "little")
            return self._on_reply(np_, spec.fields["ReplyTag"].get(word).to_bytes(_REPLY_TAG_BYTES, "little"))
        return self._on_confirm(spec.fields["ConfirmTag"].get(word).to_bytes(_CONFIRM_TAG_BYTES, "little"))

    def _reply_tag(self, nc: bytes, np_: bytes) -> bytes:
        return reply_tag(self._k, self._reply.frame_id, nc, np_)[:_REPLY_TAG_BYTES]

    def _new_session(self, nc: bytes, np_: bytes) -> _Session:
        return _Session(self._k, self.corner, self._confirm.frame_id, nc, np_)

    def _on_hello(self, nc: bytes) -> tuple[can.Message, ...]:
        if self.role is Role.CONTROLLER:  # passive: the live controller's own HELLO, from the log
            if nc != self._nc:
                self._nc, self._session, self._confirm_msg = nc, None, None
                self._auth_pending.clear()
            return ()
        if self.role is Role.OBSERVER:
            self._hellos = [*self._hellos[-(MAX_PENDING - 1):], nc]
            return ()
        if self._session is not None and self._session.nc == nc:
            return ()  # the current session's HELLO again (a replay, or a late repeat)
        if nc in self._pending:
            return (self._pending[nc][1],)
        np_ = self._random(NONCE_PLANT_BYTES)
        f = self._reply.fields
        word = f["NoncePlant"].put(int.from_bytes(np_, "little")) | f["ReplyTag"].put(
            int.from_bytes(self._reply_tag(nc, np_), "little"))
        reply = _frame(self._reply.frame_id, word.to_bytes(8, "little"), self._fd)
        self._pending[nc] = (self._new_session(nc, np_), reply)
        while len(self._pending) > MAX_PENDING:
            del self._pending[next(iter(self._pending))]
        return (reply,)

    def _on_reply(self, np_: bytes, tag: bytes) -> tuple[can.Message, ...]:
        if self.role is Role.OBSERVER:
            for nc in self._hellos:
                if hmac.compare_digest(self._reply_tag(nc, np_), tag):
                    self._candidates = [*self._candidates[-(MAX_PENDING - 1):], self._new_session(nc, np_)]
                    return ()
            self.counts[AuthResult.BAD_HANDSHAKE] += 1
            return ()
        nc = self._nc
        if nc is None or self._session is not None:
            return ()  # not waiting for a reply: a repeat or a replay, ignored
        if not hmac.compare_digest(self._reply_tag(nc, np_), tag):
            self.counts[AuthResult.BAD_HANDSHAKE] += 1
            return ()
        s = self._new_session(nc, np_)
        self._session = s
        self.sessions += 1
        self._verified = False
        self._confirm_msg = _frame(self._confirm.frame_id, s.confirm, self._fd)
        return (self._confirm_msg,)

    def _on_confirm(self, tag: bytes) -> tuple[can.Message, ...]:
        pool = self._candidates if self.role is Role.OBSERVER else [s for s, _ in self._pending.values()]
        for s in pool:
            if hmac.compare_digest(s.confirm, tag):
                self._session = s
                self.sessions += 1
                self._pending.clear()
                self._candidates = []
                self._auth_pending.clear()
                return ()
        cur = self._session
        if cur is None or not hmac.compare_digest(cur.confirm, tag):
            self.counts[AuthResult.BAD_HANDSHAKE] += 1
        return ()

    # ---- the controller's clock --------------------------------------------------------------
    def poll(self, now_s: float) -> tuple[can.Message, ...]:
        """Controller: the handshake frames due at ``now_s`` (s, any monotonic clock): the first
        HELLO, its repeats every ``hello_period_s`` until a reply, CONFIRM repeats until a frame
        verifies, and a new handshake after ``rekey_after_s`` of frames that do not verify."""
        if self.role is not Role.CONTROLLER or self.passive:
            return ()
        if self._nc is None:
            return self._start(now_s)
        ok = self.counts[AuthResult.OK]
        bad = sum(self.counts[r] for r in _FAILURES)
        if ok != self._ok_seen:
            self._ok_seen, self._bad_seen, self._quiet_since = ok, bad, now_s
            self._verified = True
            return ()
        if self._verified and bad == self._bad_seen:
            self._quiet_since = now_s  # nothing arrives (a quiet bus): no reason to start over
            return ()
        if bad - self._bad_seen >= REKEY_MIN_FAILURES and now_s - self._quiet_since >= self.rekey_after_s:
            return self._start(now_s)
        if now_s < self._next_s or self._verified:
            return ()
        self._next_s = now_s + self.hello_period_s
        if self._session is None:
            return (self._hello_msg(),)
        return () if self._confirm_msg is None else (self._confirm_msg,)

    def _start(self, now_s: float) -> tuple[can.Message, ...]:
        """A new handshake: a fresh nonce, no session until its reply."""
        self._nc = self._random(NONCE_CTRL_BYTES)
        self._session = None
        self._confirm_msg = None
        self._verified = False
        self._auth_pending.clear()
        self._quiet_since = now_s
        self._bad_seen = sum(self.counts[r] for r in _FAILURES)
        self._ok_seen = self.counts[AuthResult.OK]
        self._next_s = now_s + self.hello_period_s
        return (self._hello_msg(),)

    def _hello_msg(self) -> can.Message:
        assert self._nc is not None
        word = self._hello.fields["NonceCtrl"].put(int.from_bytes(self._nc, "little"))
        return _frame(self._hello.frame_id, word.to_bytes(8, "little"), self._fd)


def open_endpoint(key_file: str | os.PathLike[str], contract: Contract, role: Role, corner: int = 0,
                  **kw: Any) -> SecureEndpoint:
    """:class:`SecureEndpoint` with the key of ``key_file`` (:func:`bridge.secoc.keyfile.load_key`).

    Raises :class:`bridge.secoc.keyfile.KeyFileError` for the key file, :class:`SecOCError` otherwise.
    """
    return SecureEndpoint(load_key(key_file), contract, role, corner, **kw)
