"""Read many datagrams with one ``recvmmsg(2)`` call (Linux, through ctypes) straight into numpy rows.

Python's socket module has ``recvmsg_into`` (one frame, one system call and a list of ancillary
tuples per frame: ~2.5 us of the recorder's per-frame budget, measured); ``recvmmsg`` fills up to
``capacity`` rows of a caller's buffer per call, with each datagram's length, ``msg_flags`` and
control messages (kernel time stamp ``SCM_TIMESTAMPNS``, drop count ``SO_RXQ_OVFL``) in
preallocated arrays that numpy reads as columns. No Python object is made per frame.

:func:`mmsg_reader` returns None where ``recvmmsg`` is unavailable (not Linux, no libc); the caller
falls back to ``recvmsg_into``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import socket
import sys

import numpy as np

__all__ = ["MmsgReader", "mmsg_reader"]

_MSG_DONTWAIT = 0x40
_SOL_SOCKET = 1
_SCM_TIMESTAMPNS = 35
_SO_RXQ_OVFL = 40
_TS_SPACE = socket.CMSG_SPACE(16)  # cmsghdr (16 bytes) + timespec
_CTRL_BYTES = _TS_SPACE + socket.CMSG_SPACE(4)


class _Iovec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.c_void_p),
                ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                ("flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("hdr", _Msghdr), ("len", ctypes.c_uint)]


_HDR_DTYPE = np.dtype({"names": ["controllen", "flags", "len"],
                       "formats": ["<u8", "<i4", "<u4"],
                       "offsets": [_Msghdr.controllen.offset, _Msghdr.flags.offset, _Mmsghdr.len.offset],
                       "itemsize": ctypes.sizeof(_Mmsghdr)})


class MmsgReader:
    """``recvmmsg`` on ``sock`` into ``rows`` (a C-contiguous ``uint8``-compatible array of
    ``capacity`` rows of ``row_bytes``). Built by :func:`mmsg_reader`."""

    def __init__(self, libc: ctypes.CDLL, sock: socket.socket, rows: np.ndarray, row_bytes: int) -> None:
        self._fn = libc.recvmmsg
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
        self._sock = sock
        self._fd = sock.fileno()
        self.capacity = len(rows)
        self._rows = rows
        self._row_bytes = row_bytes
        n = self.capacity
        self._iov = (_Iovec * n)()
        self._ctrl = np.zeros((n, _CTRL_BYTES), dtype=np.uint8)
        self._hdrs = (_Mmsghdr * n)()
        base = rows.ctypes.data
        cbase = self._ctrl.ctypes.data
        for i in range(n):
            self._iov[i].base = base + i * row_bytes
            self._iov[i].len = row_bytes
            h = self._hdrs[i].hdr
            h.iov = ctypes.addressof(self._iov[i])
            h.iovlen = 1
            h.control = cbase + i * _CTRL_BYTES
            h.controllen = _CTRL_BYTES
        self._view = np.frombuffer(memoryview(self._hdrs).cast("B"), dtype=_HDR_DTYPE)
        self._errno = ctypes.get_errno

    def read(self, start: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, int]:
        """Datagrams into rows ``start..capacity-1``: ``(count, lengths, flags, stamps_ns, ovfl)``.

        ``stamps_ns`` (int64) is 0 where a datagram carried no time stamp; ``ovfl`` the largest
        ``SO_RXQ_OVFL`` count seen (0 if none). Raises OSError for an error other than "nothing
        to read"."""
        room = self.capacity - start
        empty = np.zeros(0, dtype=np.int64)
        if room <= 0:
            return 0, empty, empty, empty, 0
        view = self._view[start:]
        view["controllen"] = _CTRL_BYTES
        got = self._fn(self._fd, ctypes.addressof(self._hdrs[start]), room, _MSG_DONTWAIT, None)
        if got < 0:
            err = self._errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                return 0, empty, empty, empty, 0
            raise OSError(err, f"recvmmsg: {os.strerror(err)} ({errno.errorcode.get(err, err)})")
        v = view[:got]
        ctrl = self._ctrl[start:start + got]
        head = ctrl[:, :16].copy().view("<u8").reshape(got, 2)  # cmsg_len, (level | type << 32)
        level_type = head[:, 1]
        is_ts = (v["controllen"] >= _TS_SPACE) & (level_type == (_SOL_SOCKET | (_SCM_TIMESTAMPNS << 32)))
        ts = ctrl[:, 16:32].copy().view("<i8").reshape(got, 2)
        stamps = np.where(is_ts, ts[:, 0] * 1_000_000_000 + ts[:, 1], 0)
        ovfl = 0
        has_ovfl = v["controllen"] > _TS_SPACE
        if has_ovfl.any():
            tail = ctrl[has_ovfl]
            lt = tail[:, _TS_SPACE + 8:_TS_SPACE + 16].copy().view("<u8").ravel()
            cnt = tail[:, _TS_SPACE + 16:_TS_SPACE + 20].copy().view("<u4").ravel()
            hits = cnt[lt == (_SOL_SOCKET | (_SO_RXQ_OVFL << 32))]
            ovfl = int(hits.max()) if len(hits) else 0
        return got, v["len"].astype(np.int64), v["flags"].astype(np.int64), stamps.astype(np.int64), ovfl


def mmsg_reader(sock: socket.socket, rows: np.ndarray, row_bytes: int) -> MmsgReader | None:
    """A :class:`MmsgReader` for ``sock``, or None where ``recvmmsg`` is not available."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.recvmmsg  # noqa: B018 - the lookup is the check
    except (OSError, AttributeError):
        return None
    return MmsgReader(libc, sock, rows, row_bytes)
