"""Open any python-can bus from one string, and turn bus trouble into typed events.

Spec strings (:func:`parse_bus_spec`)::

    virtual:NAME                         python-can's in-process virtual bus
    socketcan:vcan0                      Linux SocketCAN (kernel receive filters)
    INTERFACE:CHANNEL[,key=value...]     any python-can interface, e.g. pcan:PCAN_USBBUS1,bitrate=500000

Option values are parsed to ``bool`` (true/false/yes/no/on/off), ``int`` (decimal or 0x/0o/0b),
``float``, else kept as ``str``. :func:`open_bus` sets the receive filters to the contract's ids for
the given kinds (in the kernel for SocketCAN; python-can filters in software for ``virtual``, and
error frames pass those software filters just as they pass SocketCAN's kernel id filters).

Bus errors come back as :class:`BusEvent` values, not tracebacks: :func:`send` turns a full transmit
queue (``ENOBUFS``), a timeout or a driver failure into an event, :func:`recv` returns error frames
as events, and :func:`classify_error_frame` decodes a SocketCAN error frame (``linux/can/error.h``:
class bits in the id, controller state in ``data[1]``, protocol error in ``data[2..3]``,
transceiver in ``data[4]``, error counters in ``data[6..7]``), including bus-off.
"""

from __future__ import annotations

import enum
import errno
import re
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import can

from bridge.bus_settings import BusSettings, check_options
from bridge.contract import Contract
from bridge.errors import BusInitializationError, BusSpecError
from bridge.reopen import GONE_ERRNOS, ReopeningSocketcanBus
from bridge.vocab import Fault

__all__ = [
    "BUS_EVENT_MEANING",
    "BusEvent",
    "BusEventKind",
    "BusSpec",
    "Severity",
    "classify_error_frame",
    "open_bus",
    "parse_bus_spec",
    "recv",
    "send",
    "settings_of",
]


class BusEventKind(enum.Enum):
    """What went wrong (or changed) on the bus."""

    TX_QUEUE_FULL = "tx_queue_full"  # ENOBUFS / transmit buffer full / virtual receiver queue full
    TX_TIMEOUT = "tx_timeout"  # send timed out, or CAN_ERR_TX_TIMEOUT
    SEND_FAILED = "send_failed"  # any other send failure (closed bus, driver error)
    RECEIVE_FAILED = "receive_failed"  # recv raised
    INTERFACE_DOWN = "interface_down"  # ENETDOWN: the network interface is down
    INTERFACE_GONE = "interface_gone"  # ENODEV / ENXIO: the interface is gone (adapter unplugged)
    BUS_OFF = "bus_off"  # CAN_ERR_BUSOFF
    ERROR_PASSIVE = "error_passive"  # CAN_ERR_CRTL_RX/TX_PASSIVE
    ERROR_WARNING = "error_warning"  # CAN_ERR_CRTL_RX/TX_WARNING
    CONTROLLER_OVERFLOW = "controller_overflow"  # CAN_ERR_CRTL_RX/TX_OVERFLOW
    RESTARTED = "restarted"  # CAN_ERR_RESTARTED: controller restarted after bus-off
    ERROR_ACTIVE = "error_active"  # CAN_ERR_CRTL_ACTIVE: back to error-active
    ACK_MISSING = "ack_missing"  # CAN_ERR_ACK: no node acknowledged
    PROTOCOL_VIOLATION = "protocol_violation"  # CAN_ERR_PROT
    TRANSCEIVER = "transceiver"  # CAN_ERR_TRX
    LOST_ARBITRATION = "lost_arbitration"  # CAN_ERR_LOSTARB
    BUS_ERROR = "bus_error"  # CAN_ERR_BUSERROR
    ERROR_FRAME = "error_frame"  # an error frame with no class this module knows


class Severity(enum.IntEnum):
    """How bad a :class:`BusEvent` is; the values are ``foxglove.Log.Level`` (a recorder takes them as is)."""

    INFO = 2
    """A recovery: the controller is back (restarted after bus-off, error-active again)."""
    WARNING = 3
    """The bus still works, degraded or busy (error counters rising, arbitration lost, queue full)."""
    ERROR = 4
    """A frame was lost or the bus misbehaved (send/receive failure, protocol or transceiver error)."""
    FATAL = 5
    """Nothing gets through until the bus or interface comes back (bus-off, interface down)."""


_I, _W, _E, _F = Severity.INFO, Severity.WARNING, Severity.ERROR, Severity.FATAL
_OK, _BERR, _BOFF = Fault(0), Fault.BUS_ERROR, Fault.BUS_OFF

BUS_EVENT_MEANING: Mapping[BusEventKind, tuple[Severity, Fault]] = {
    BusEventKind.TX_QUEUE_FULL: (_W, _BERR),
    BusEventKind.TX_TIMEOUT: (_E, _BERR),
    BusEventKind.SEND_FAILED: (_E, _BERR),
    BusEventKind.RECEIVE_FAILED: (_E, _BERR),
    BusEventKind.INTERFACE_DOWN: (_F, _BERR),
    BusEventKind.INTERFACE_GONE: (_F, _BERR),
    BusEventKind.BUS_OFF: (_F, _BOFF),
    BusEventKind.ERROR_PASSIVE: (_W, _BERR),
    BusEventKind.ERROR_WARNING: (_W, _BERR),
    BusEventKind.CONTROLLER_OVERFLOW: (_E, _BERR),
    BusEventKind.RESTARTED: (_I, _OK),
    BusEventKind.ERROR_ACTIVE: (_I, _OK),
    BusEventKind.ACK_MISSING: (_E, _BERR),
    BusEventKind.PROTOCOL_VIOLATION: (_E, _BERR),
    BusEventKind.TRANSCEIVER: (_E, _BERR),
    BusEventKind.LOST_ARBITRATION: (_W, _BERR),
    BusEventKind.BUS_ERROR: (_E, _BERR),
    BusEventKind.ERROR_FRAME: (_E, _BERR),
}
"""The one table of what a bus event means: ``kind -> (severity, fault bit of CTRL_STATUS.Faults)``.

``Fault.BUS_OFF`` for bus-off; ``Fault(0)`` (exactly the INFO events) for a recovery, which clears
the bus fault bits like a successful transmission; ``Fault.BUS_ERROR`` for everything else."""


@dataclass(frozen=True, slots=True)
class BusEvent:
    """A typed bus event. ``timestamp_ns``: integer nanoseconds (the frame's timestamp, else now).

    ``classes``: all SocketCAN error classes of an error frame (``kind`` is the most severe);
    ``controller``: controller status flags (``data[1]``); ``tx_errors``/``rx_errors``: error
    counters if the frame carried them; ``errno``: the OS error of a failed send, if any.
    """

    kind: BusEventKind
    timestamp_ns: int
    detail: str = ""
    channel: str | None = None
    classes: tuple[str, ...] = ()
    controller: tuple[str, ...] = ()
    tx_errors: int | None = None
    rx_errors: int | None = None
    errno: int | None = None

    @property
    def severity(self) -> Severity:
        """How bad the event is (:data:`BUS_EVENT_MEANING`)."""
        return BUS_EVENT_MEANING[self.kind][0]

    @property
    def fault(self) -> Fault:
        """The fault bit the event implies (:data:`BUS_EVENT_MEANING`); ``Fault(0)`` for a recovery."""
        return BUS_EVENT_MEANING[self.kind][1]


# ---- SocketCAN error frames (linux/can/error.h) ------------------------------------------------

_ERR_CLASSES: tuple[tuple[int, str], ...] = (
    (0x001, "TX_TIMEOUT"),
    (0x002, "LOSTARB"),
    (0x004, "CRTL"),
    (0x008, "PROT"),
    (0x010, "TRX"),
    (0x020, "ACK"),
    (0x040, "BUSOFF"),
    (0x080, "BUSERROR"),
    (0x100, "RESTARTED"),
    (0x200, "CNT"),
)
_CRTL_FLAGS: tuple[tuple[int, str], ...] = (
    (0x01, "RX_OVERFLOW"),
    (0x02, "TX_OVERFLOW"),
    (0x04, "RX_WARNING"),
    (0x08, "TX_WARNING"),
    (0x10, "RX_PASSIVE"),
    (0x20, "TX_PASSIVE"),
    (0x40, "ACTIVE"),
)
_PROT_TYPES: tuple[tuple[int, str], ...] = (
    (0x01, "bit"),
    (0x02, "form"),
    (0x04, "stuff"),
    (0x08, "bit0"),
    (0x10, "bit1"),
    (0x20, "overload"),
    (0x40, "active"),
    (0x80, "tx"),
)
_CAN_ERR_CNT = 0x200


def _flags(value: int, table: tuple[tuple[int, str], ...]) -> tuple[str, ...]:
    return tuple(name for bit, name in table if value & bit)


def _now_ns() -> int:
    return time.time_ns()


def _ts_ns(msg: can.Message) -> int:
    ts = getattr(msg, "timestamp", 0.0) or 0.0
    return round(ts * 1e9) if ts > 0 else _now_ns()


def classify_error_frame(msg: can.Message) -> BusEvent | None:
    """Classify a received error frame (``msg.is_error_frame``) into a :class:`BusEvent`.

    Severity order for ``kind``: BUS_OFF, ERROR_PASSIVE, ERROR_WARNING, CONTROLLER_OVERFLOW,
    RESTARTED, ERROR_ACTIVE, TX_TIMEOUT, ACK_MISSING, PROTOCOL_VIOLATION, TRANSCEIVER,
    LOST_ARBITRATION, BUS_ERROR, else ERROR_FRAME. Returns ``None`` for a normal frame. Never raises
    on short or odd payloads (missing bytes read as 0).
    """
    if not getattr(msg, "is_error_frame", False):
        return None
    try:
        data = bytes(msg.data or b"")
        ident = int(msg.arbitration_id)
    except (TypeError, ValueError):
        data, ident = b"", 0
    d = data.ljust(8, b"\0")
    classes = _flags(ident, _ERR_CLASSES)
    crtl = _flags(d[1], _CRTL_FLAGS) if "CRTL" in classes else ()
    prot = _flags(d[2], _PROT_TYPES) if "PROT" in classes else ()
    present = set(classes)
    kind = BusEventKind.ERROR_FRAME
    for condition, candidate in (
        ("BUSOFF" in present, BusEventKind.BUS_OFF),
        (bool({"RX_PASSIVE", "TX_PASSIVE"} & set(crtl)), BusEventKind.ERROR_PASSIVE),
        (bool({"RX_WARNING", "TX_WARNING"} & set(crtl)), BusEventKind.ERROR_WARNING),
        (bool({"RX_OVERFLOW", "TX_OVERFLOW"} & set(crtl)), BusEventKind.CONTROLLER_OVERFLOW),
        ("RESTARTED" in present, BusEventKind.RESTARTED),
        ("ACTIVE" in crtl, BusEventKind.ERROR_ACTIVE),
        ("TX_TIMEOUT" in present, BusEventKind.TX_TIMEOUT),
        ("ACK" in present, BusEventKind.ACK_MISSING),
        ("PROT" in present, BusEventKind.PROTOCOL_VIOLATION),
        ("TRX" in present, BusEventKind.TRANSCEIVER),
        ("LOSTARB" in present, BusEventKind.LOST_ARBITRATION),
        ("BUSERROR" in present, BusEventKind.BUS_ERROR),
    ):
        if condition:
            kind = candidate
            break
    parts = [f"error class {ident:#x}" + (f" ({'|'.join(classes)})" if classes else "")]
    if crtl:
        parts.append("controller " + "|".join(crtl))
    if prot:
        parts.append(f"protocol {'|'.join(prot)} at location {d[3]:#04x}")
    if "LOSTARB" in present:
        parts.append(f"arbitration lost at bit {d[0]}")
    if "TRX" in present:
        parts.append(f"transceiver status {d[4]:#04x}")
    has_cnt = bool(ident & _CAN_ERR_CNT)
    if has_cnt:
        parts.append(f"tx errors {d[6]}, rx errors {d[7]}")
    return BusEvent(
        kind=kind,
        timestamp_ns=_ts_ns(msg),
        detail="; ".join(parts),
        channel=None if getattr(msg, "channel", None) is None else str(msg.channel),
        classes=classes,
        controller=crtl,
        tx_errors=d[6] if has_cnt else None,
        rx_errors=d[7] if has_cnt else None,
    )


# ---- send / recv ------------------------------------------------------------------------------

_QUEUE_FULL_ERRNOS = {errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK}
_QUEUE_FULL_TEXT = ("transmit buffer full", "could not send message to one or more recipients")


def _channel(bus: Any) -> str | None:
    info = getattr(bus, "channel_info", None)
    return None if info is None else str(info)


def _send_failure(bus: Any, err: BaseException, code: int | None) -> BusEvent:
    text = str(err)
    if code in _QUEUE_FULL_ERRNOS or any(t in text.lower() for t in _QUEUE_FULL_TEXT):
        kind = BusEventKind.TX_QUEUE_FULL
    elif code == errno.ENETDOWN:
        kind = BusEventKind.INTERFACE_DOWN
    elif code in GONE_ERRNOS:
        kind = BusEventKind.INTERFACE_GONE
    elif isinstance(err, (can.CanTimeoutError, TimeoutError)):
        kind = BusEventKind.TX_TIMEOUT
    else:
        kind = BusEventKind.SEND_FAILED
    return BusEvent(kind, _now_ns(), f"{type(err).__name__}: {text}", _channel(bus), errno=code)


def send(bus: can.BusABC, msg: can.Message, timeout: float | None = 0.0) -> BusEvent | None:
    """Send ``msg``; ``None`` on success, else a :class:`BusEvent` (never raises a bus error).

    ``timeout`` [s] defaults to 0: do not block (python-can's ``None`` blocks forever on ``virtual``).
    ENOBUFS/EAGAIN, SocketCAN's "Transmit buffer full" and a full ``virtual`` receiver queue give
    ``TX_QUEUE_FULL``; ENETDOWN ``INTERFACE_DOWN``; ENODEV/ENXIO (the interface is gone: an unplugged
    adapter, :mod:`bridge.reopen`) ``INTERFACE_GONE``; a timeout ``TX_TIMEOUT``; others ``SEND_FAILED``.
    """
    try:
        bus.send(msg, timeout=timeout)
    except can.CanError as err:
        return _send_failure(bus, err, getattr(err, "error_code", None))
    except OSError as err:
        return _send_failure(bus, err, err.errno)
    except ValueError as err:  # SocketCAN on a closed bus: select() on fd -1
        return _send_failure(bus, err, None)
    return None


_BUSABC_RECV = can.BusABC.recv
_POLL_LIMIT = 10_000  # frames the software filters drop in one look, then "none" (the caller looks again)


def _poll(bus: can.BusABC) -> can.Message | None:
    """The next queued frame that passes the bus's filters, or None when none is queued, without
    blocking. python-can's ``recv(0)`` gives up at the first queued frame its *software* filters drop
    (virtual, udp_multicast: hardbyte/python-can#1686, open), even with a matching frame behind it;
    this looks on. Only for buses with python-can's own ``recv`` (a bus class with its own, such as
    :class:`bridge.reopen.ReopeningSocketcanBus`, keeps it)."""
    for _ in range(_POLL_LIMIT):
        msg, filtered = bus._recv_internal(0.0)
        if msg is None:
            return None
        if filtered or bus._matches_filters(msg):
            return msg
    return None


def recv(bus: can.BusABC, timeout: float | None = 0.0) -> tuple[can.Message | None, BusEvent | None]:
    """Receive one frame: ``(msg, None)``, ``(None, event)`` for an error frame or a failure,
    or ``(None, None)`` on timeout. Never raises a bus error. A failure with ENETDOWN (the interface
    went down; SocketCAN reports it once per socket) is ``INTERFACE_DOWN``, ENODEV/ENXIO (the interface
    is gone; :mod:`bridge.reopen` reopens it when it is back) ``INTERFACE_GONE``, others
    ``RECEIVE_FAILED``. ``timeout=0`` returns a matching frame whenever one is queued, also behind
    frames the bus's software filters drop (:func:`_poll`)."""
    try:
        msg = _poll(bus) if timeout == 0.0 and type(bus).recv is _BUSABC_RECV else bus.recv(timeout=timeout)
    except (can.CanError, OSError, ValueError) as err:  # ValueError: SocketCAN closed (select on fd -1)
        code = err.errno if isinstance(err, OSError) else getattr(err, "error_code", None)
        kind = (BusEventKind.INTERFACE_DOWN if code == errno.ENETDOWN else
                BusEventKind.INTERFACE_GONE if code in GONE_ERRNOS else BusEventKind.RECEIVE_FAILED)
        event = BusEvent(kind, _now_ns(), f"{type(err).__name__}: {err}", _channel(bus), errno=code)
        return None, event
    if msg is None:
        return None, None
    if msg.is_error_frame:
        return None, classify_error_frame(msg)
    return msg, None


# ---- bus specs ---------------------------------------------------------------------------------

_SEND_ONLY_FILTER: tuple[dict[str, Any], ...] = ({"can_id": 0, "can_mask": 0x1FFFFFFF, "extended": True},)
"""Filter for ``kinds=()``: only extended id 0, which the contract (11-bit ids) never sends."""

_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TRUE = {"true", "yes", "on"}
_FALSE = {"false", "no", "off"}
_FD_AWARE = {"socketcan", "virtual"}


def _parse_value(text: str) -> bool | int | float | str:
    low = text.strip().lower()
    if low in _TRUE:
        return True
    if low in _FALSE:
        return False
    try:
        return int(text, 0)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec: python-can ``interface``, ``channel`` (``None`` if empty) and options."""

    interface: str
    channel: str | None
    options: Mapping[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        opts = "".join(f",{k}={v}" for k, v in self.options.items())
        return f"{self.interface}:{self.channel or ''}{opts}"


def parse_bus_spec(spec: str) -> BusSpec:
    """Parse ``INTERFACE:CHANNEL[,key=value...]``; raises :class:`BusSpecError` naming it."""
    if not isinstance(spec, str) or ":" not in spec:
        raise BusSpecError(
            f"bus spec {spec!r} must look like INTERFACE:CHANNEL[,key=value...], e.g. 'virtual:hil'"
        )
    interface, rest = spec.split(":", 1)
    interface = interface.strip()
    if interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise BusSpecError(f"bus spec {spec!r}: unknown interface {interface!r}; known: {known}")
    channel, *items = rest.split(",")
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not _KEY_RE.match(key):
            raise BusSpecError(f"bus spec {spec!r}: option {item!r} is not key=value")
        if key in options:
            raise BusSpecError(f"bus spec {spec!r}: option {key!r} given twice")
        if key in ("interface", "channel", "bustype"):
            raise BusSpecError(f"bus spec {spec!r}: option {key!r} belongs before the ':'")
        options[key] = _parse_value(value)
    channel = channel.strip()
    return BusSpec(interface, channel or None, options)


def settings_of(spec: str | BusSettings) -> BusSettings:
    """The :class:`bridge.bus_settings.BusSettings` of a spec string (or the settings themselves):
    what :func:`open_bus` passes to python-can. Raises :class:`BusSpecError` (exit 2) for a malformed
    spec or an option the interface does not take."""
    if isinstance(spec, BusSettings):
        return spec
    parsed = parse_bus_spec(spec)
    return BusSettings.from_parts(parsed.interface, parsed.channel, parsed.options, spec)


def open_bus(
    spec: str | BusSettings,
    contract: Contract | None = None,
    kinds: Iterable[str] | str | None = None,
    *,
    reopen: bool = True,
    **kw: Any,
) -> can.BusABC:
    """Open the python-can bus named by ``spec``: a spec string (see :func:`parse_bus_spec`) or the
    :class:`bridge.bus_settings.BusSettings` of a configuration's ``[bus]`` table.

    With ``contract``, receive filters are set to its ids for ``kinds`` (default: every kind), all
    corners; ``kinds=()`` makes a send-only bus (it receives only extended id 0, which the
    contract never uses, plus error frames); an explicit ``can_filters=`` in ``kw`` replaces them.
    ``kw`` adds to or overrides the spec's options. A contract with ``fd=True`` passes ``fd=True``
    to socketcan/virtual buses unless given. ``receive_own_messages`` defaults to False.

    Nothing hidden: python-can gets exactly these options (``ignore_config=True``): its
    ``~/.canrc`` / ``can.ini`` files and ``CAN_*`` environment variables are read only when the
    settings say ``use_rc_files`` (then with their ``config_context``). An option the interface
    does not take (``frobnicate=3``) is an error, not silently dropped.

    ``socketcan:NAME`` gives a :class:`bridge.reopen.ReopeningSocketcanBus` (unless ``reopen=False``):
    when the interface disappears (an unplugged adapter: ENODEV) it closes the dead socket, reports the
    failure once, and opens a new socket with the same options when an interface of that name is back.

    Raises :class:`BusSpecError` (exit 2) for a malformed spec or an unknown option, and
    :class:`BusInitializationError` naming the spec for ``kinds`` without a contract, an unknown
    kind, or any failure of python-can to open the bus (``from`` the cause).
    """
    settings = settings_of(spec)
    text = settings.spec()
    options: dict[str, Any] = {**settings.kwargs(), **kw}
    check_options(settings.interface, {k: v for k, v in kw.items() if k != "can_filters"})
    if contract is None and kinds is not None:
        raise BusInitializationError(f"open_bus({text!r}): kinds={kinds!r} needs a contract for the ids")
    if contract is not None and "can_filters" not in options:
        try:
            filters = contract.receive_filters(kinds)
        except ValueError as err:
            raise BusInitializationError(f"open_bus({text!r}): {err}") from err
        # kinds=() is a send-only bus: python-can reads [] as "no filter", so match one id the
        # contract never uses instead, and nothing piles up in the receive queue.
        options["can_filters"] = filters or list(_SEND_ONLY_FILTER)
        if contract.fd and settings.interface in _FD_AWARE:
            options.setdefault("fd", True)

    def opener() -> can.BusABC:
        bus = can.Bus(channel=settings.channel, interface=settings.interface,
                      ignore_config=not settings.use_rc_files, config_context=settings.config_context,
                      **options)
        _pass_error_frames(bus)
        return bus

    try:
        bus = opener()
    except Exception as err:  # python-can raises CanError, OSError, ValueError, TypeError, ImportError
        raise BusInitializationError(
            f"cannot open bus {text!r} (interface {settings.interface!r}, channel {settings.channel!r}): "
            f"{type(err).__name__}: {err}"
        ) from err
    if reopen and settings.interface == "socketcan" and settings.channel:
        return ReopeningSocketcanBus(bus, opener, str(settings.channel))
    return bus


def _pass_error_frames(bus: can.BusABC) -> None:
    """Let error frames through python-can's *software* id filters, as the SocketCAN kernel does
    (there, error frames are governed by CAN_RAW_ERR_FILTER, not by the id filters). Buses that
    filter in the kernel never call ``_matches_filters``, so this changes nothing for them."""
    id_match = bus._matches_filters

    def matches(msg: can.Message) -> bool:
        return bool(msg.is_error_frame) or id_match(msg)

    bus._matches_filters = matches  # type: ignore[method-assign]
