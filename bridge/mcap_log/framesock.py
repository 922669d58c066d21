"""Frame sockets of the recorder process: a SocketCAN ``CAN_RAW`` socket, a loopback frame tap, or
python-can's udp_multicast bus joined by the recorder itself.

The first two deliver one datagram per frame in the kernel's layout (``struct can_frame``, 16 bytes, or
``struct canfd_frame``, 72 bytes: ``u32 can_id`` with the EFF/RTR/ERR flag bits, ``u8 len``, ``u8
flags`` (FD: BRS 0x01, ESI 0x02), two reserved bytes, the data), stamped by the kernel at reception
(``SO_TIMESTAMPNS``) and counting what the kernel dropped for a full receive buffer
(``SO_RXQ_OVFL``), so the recorder process reads every frame of the bus on its own socket, without
``can.Message`` objects and without the control process.

* ``socketcan:IFACE``: a ``CAN_RAW`` socket on IFACE (FD frames and error frames enabled). A frame
  sent by another socket of this host arrives with ``MSG_DONTROUTE`` set (SocketCAN's local
  loopback): it is recorded as ``tx`` (sent from this host), every other frame as ``rx``.
* ``frametap:HOST:PORT``: a UDP socket bound to a loopback address (PORT 0: any free port) that
  takes the same datagrams from a sender of this host (:class:`FrameTapSender`; tests, benchmarks,
  or a bridge from a bus a second process cannot open). The first reserved byte carries the
  direction: 1 rx, 2 tx, 3 "local" (what SocketCAN's ``MSG_DONTROUTE`` says: sent from this host,
  recorded as tx or rx by the recorder's ``tx_kinds``).
* ``udp_multicast:GROUP,port=PORT``: python-can's ``udp_multicast`` bus (IPv4 group; PORT default
  43113, python-can's), joined with a socket of its own: every datagram is one ``msgpack``-packed
  message (python-can's ``pack_message``), stamped by the kernel at reception. A datagram does not
  say which host sent it: every frame is "local" (tx when its id is one of the node's kinds).

``can_filters`` (python-can's form: ``can_id``, ``can_mask``, optional ``extended``) keep only the
frames that match: on SocketCAN as the kernel's ``CAN_RAW_FILTER`` (error frames pass regardless),
on udp_multicast by the recorder as it reads.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can

__all__ = ["FRAME_BYTES", "FrameSocket", "FrameTapSender", "SourceSpec", "kernel_filters",
           "open_frame_socket", "pack_frame", "parse_source"]

FD_FRAME_BYTES = 72
CLASSIC_FRAME_BYTES = 16
FRAME_BYTES = FD_FRAME_BYTES
SO_TIMESTAMPNS = 35  # Linux <asm-generic/socket.h>; socket lacks the constant
SO_RXQ_OVFL = 40
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
_RCVBUF_BYTES = 8 << 20
_HEAD = struct.Struct("<IBBBB")
_TAP_DIRECTION = {"rx": 1, "tx": 2, "local": 3}
UDP_DEFAULT_PORT = 43113  # python-can's udp_multicast default
_MAX_FILTERS = 512  # linux/can/raw.h CAN_RAW_FILTER_MAX
CanFilter = Mapping[str, Any]


@dataclass(frozen=True)
class SourceSpec:
    """A parsed source: ``kind`` ``"socketcan"``, ``"frametap"`` or ``"udp_multicast"``; ``channel``
    the interface name, ``HOST:PORT`` or ``GROUP,port=PORT``; ``host``/``port`` for a tap or a group."""

    kind: str
    channel: str
    host: str = ""
    port: int = 0


def parse_source(spec: str) -> SourceSpec:
    """``"socketcan:vcan0"``, ``"frametap:127.0.0.1:0"`` or ``"udp_multicast:239.74.163.2,port=43113"``
    -> :class:`SourceSpec`.

    Raises ValueError naming the spec (a tap must be on a loopback address: it is never a network;
    a udp_multicast group must be an IPv4 multicast address)."""
    kind, _, rest = spec.partition(":")
    if kind == "socketcan" and rest:
        return SourceSpec("socketcan", rest)
    if kind == "udp_multicast":
        return _parse_udp(spec, rest)
    if kind == "frametap":
        host, _, port = rest.rpartition(":")
        try:
            port_n = int(port)
        except ValueError:
            raise ValueError(f"frame tap {spec!r}: the port {port!r} is not an integer") from None
        if host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("127."):
            raise ValueError(f"frame tap {spec!r}: {host!r} is not a loopback address")
        if not 0 <= port_n < 65536:
            raise ValueError(f"frame tap {spec!r}: port {port_n} is outside 0..65535")
        return SourceSpec("frametap", rest, host, port_n)
    raise ValueError(f"recorder source {spec!r} is not 'socketcan:IFACE', 'frametap:HOST:PORT' or "
                     "'udp_multicast:GROUP,port=PORT'")


def _parse_udp(spec: str, rest: str) -> SourceSpec:
    group, *opts = (part.strip() for part in rest.split(","))
    port = UDP_DEFAULT_PORT
    for opt in opts:
        key, sep, value = opt.partition("=")
        if key != "port" or not sep:
            raise ValueError(f"recorder source {spec!r}: option {opt!r} is not port=PORT")
        try:
            port = int(value)
        except ValueError:
            raise ValueError(f"recorder source {spec!r}: the port {value!r} is not an integer") from None
    try:
        addr = ipaddress.ip_address(group)
    except ValueError:
        raise ValueError(f"recorder source {spec!r}: {group!r} is not an IP address") from None
    if addr.version != 4 or not addr.is_multicast:
        raise ValueError(f"recorder source {spec!r}: {group!r} is not an IPv4 multicast group "
                         "(224.0.0.0/4; IPv6 groups are recorded in-process)")
    if not 0 < port < 65536:
        raise ValueError(f"recorder source {spec!r}: port {port} is outside 1..65535")
    return SourceSpec("udp_multicast", f"{group},port={port}", group, port)


def kernel_filters(can_filters: Sequence[CanFilter]) -> bytes:
    """python-can's filter dicts as the kernel's ``struct can_filter`` array (``CAN_RAW_FILTER``):
    an ``extended`` key adds the EFF flag to the mask (and to the id when True), as python-can's
    socketcan does. Raises ValueError naming a malformed filter or too many of them."""
    if len(can_filters) > _MAX_FILTERS:
        raise ValueError(f"{len(can_filters)} receive filters: the kernel takes at most {_MAX_FILTERS}")
    out = bytearray()
    for flt in can_filters:
        try:
            can_id, mask = int(flt["can_id"]), int(flt["can_mask"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"receive filter {flt!r} lacks an integer can_id and can_mask") from None
        if "extended" in flt:
            mask |= CAN_EFF_FLAG
            if flt["extended"]:
                can_id |= CAN_EFF_FLAG
        out += struct.pack("=II", can_id & 0xFFFFFFFF, mask & 0xFFFFFFFF)
    return bytes(out)


@dataclass
class FrameSocket:
    """An open, non-blocking frame socket; ``direction_in_frame``: the tap's reserved byte says rx/tx;
    ``msgpack``: each datagram is a python-can udp_multicast message, not a kernel frame."""

    sock: socket.socket
    channel: str
    direction_in_frame: bool
    address: str
    msgpack: bool = False


def _common_options(sock: socket.socket) -> None:
    for opt in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, _RCVBUF_BYTES)
            break
        except OSError:  # SO_RCVBUFFORCE needs CAP_NET_ADMIN; SO_RCVBUF is clamped to rmem_max
            continue
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    sock.setblocking(False)


def open_frame_socket(spec: SourceSpec, can_filters: Sequence[CanFilter] | None = None) -> FrameSocket:
    """Open and bind the socket of ``spec``; ``can_filters`` set on a SocketCAN socket (the other
    kinds filter as they read). Raises OSError (no such interface, port in use) and ValueError (a
    malformed filter)."""
    if spec.kind == "socketcan":
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            if can_filters is not None:
                sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, kernel_filters(can_filters))
            sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
            # linux/can/raw.h CAN_RAW_ERR_FILTER = 2; CPython 3.11 does not export it
            sock.setsockopt(socket.SOL_CAN_RAW, getattr(socket, "CAN_RAW_ERR_FILTER", 2), 0x1FFFFFFF)
            _common_options(sock)
            sock.bind((spec.channel,))
        except OSError:
            sock.close()
            raise
        return FrameSocket(sock, spec.channel, False, f"socketcan:{spec.channel}")
    if spec.kind == "udp_multicast":
        return _open_udp(spec)
    family = socket.AF_INET6 if ":" in spec.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        _common_options(sock)
        sock.bind((spec.host, spec.port))
    except OSError:
        sock.close()
        raise
    host, port = sock.getsockname()[:2]
    return FrameSocket(sock, "", True, f"frametap:{host}:{port}")


def _open_udp(spec: SourceSpec) -> FrameSocket:
    """A member of python-can's udp_multicast group ``spec.host`` on ``spec.port`` (as python-can's
    own socket: SO_REUSEADDR, bound to the port, joined on the default interface)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        _common_options(sock)
        sock.bind(("", spec.port))
        mreq = struct.pack("=4s4s", socket.inet_aton(spec.host), socket.inet_aton("0.0.0.0"))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    except OSError:
        sock.close()
        raise
    return FrameSocket(sock, "", False, f"udp_multicast:{spec.channel}", msgpack=True)


def pack_frame(msg: can.Message, direction: str = "rx") -> bytes:
    """``msg`` as a ``struct can_frame`` (or ``canfd_frame`` when FD) datagram; ``direction``
    ``"rx"``, ``"tx"`` or ``"local"`` in the first reserved byte (the frame tap's convention)."""
    can_id = msg.arbitration_id & (0x1FFFFFFF if msg.is_extended_id else 0x7FF)
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    data = bytes(msg.data)
    flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
    size = FD_FRAME_BYTES if msg.is_fd else CLASSIC_FRAME_BYTES
    head = _HEAD.pack(can_id, len(data) if data else msg.dlc, flags if msg.is_fd else 0,
                      _TAP_DIRECTION.get(direction, 1), 0)
    return (head + data).ljust(size, b"\0")


class FrameTapSender:
    """Send frames to a frame tap (``frametap:HOST:PORT`` address of a recorder process).

    ``send(msg, direction)`` never blocks: a full socket drops the datagram (counted in ``dropped``)."""

    def __init__(self, address: str) -> None:
        spec = parse_source(address)
        family = socket.AF_INET6 if ":" in spec.host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._sock.connect((spec.host, spec.port))
        self.dropped = 0

    def send(self, msg: can.Message, direction: str = "rx") -> None:
        try:
            self._sock.send(pack_frame(msg, direction))
        except OSError:  # BlockingIOError, ConnectionRefusedError: the recorder is not reading
            self.dropped += 1

    def send_raw(self, datagram: bytes) -> None:
        """A datagram already packed with :func:`pack_frame`."""
        try:
            self._sock.send(datagram)
        except OSError:
            self.dropped += 1

    def close(self) -> None:
        self._sock.close()
