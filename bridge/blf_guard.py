"""A pre-check of Vector BLF files for the objects python-can's ``BLFReader`` never gets past.

python-can's reader walks the objects of a BLF file (and those inside its log containers) by their
size field; an object whose size is smaller than its own 16-byte base header makes the walk stand
still: with an unknown header version it logs a warning forever, otherwise it yields the same frame
forever (python-can issues #1581 and #1584, open). A corrupt or hostile file therefore hangs an
import. :func:`blf_problem` walks the file the same way first (streaming, container by container,
the inner object stream continuing across containers as the reader does) and names the first such
object, so :func:`bridge.formats.import_frames` can refuse the file instead.

Layout (python-can ``can/io/blf.py``): file header ``<4sLBBBBBBBBQQLL8H8H`` (signature ``LOGG``,
its size at field 1), then objects with the base header ``<4sHHLL`` (signature ``LOBJ``, header
size, header version, object size, object type); type 10 is a log container whose payload (after
``<H6xL4x``: compression method, uncompressed size) holds more objects, zlib-deflated when the
method is 2; objects inside a container are padded, so each is looked for within 8 bytes.
"""

from __future__ import annotations

import os
import struct
import zlib

__all__ = ["blf_problem"]

_FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
_OBJ_HEADER = struct.Struct("<4sHHLL")
_CONTAINER = struct.Struct("<H6xL4x")
_LOG_CONTAINER = 10
_ZLIB = 2


def _inner_problem(data: bytes, base: int) -> tuple[str | None, int]:
    """Walk the objects in ``data``; return (problem, offset where an incomplete object starts)."""
    pos = 0
    while True:
        at = data.find(b"LOBJ", pos, pos + 8)
        if at < 0 or at + _OBJ_HEADER.size > len(data):
            return None, pos  # no object here (python-can raises), or its header is in the next container
        size = _OBJ_HEADER.unpack_from(data, at)[3]
        if size < _OBJ_HEADER.size:
            return (f"object at uncompressed offset {base + at} has size {size} (less than its "
                    f"{_OBJ_HEADER.size}-byte header)"), pos
        if at + size > len(data):
            return None, pos  # continues in the next container (the reader keeps data[pos:])
        pos = at + size


def blf_problem(path: str | os.PathLike[str]) -> str | None:
    """The first object of the BLF file ``path`` that would stall python-can's reader, or None.

    Raises OSError when the file cannot be read. Anything else python-can itself rejects (bad
    signatures, truncation, a bad zlib stream) is left to it: this returns None then.
    """
    with open(path, "rb") as fh:
        head = fh.read(_FILE_HEADER.size)
        if len(head) < _FILE_HEADER.size or head[:4] != b"LOGG":
            return None
        fh.seek(_FILE_HEADER.unpack(head)[1])
        tail, consumed = b"", 0
        while True:
            offset = fh.tell()
            raw = fh.read(_OBJ_HEADER.size)
            if len(raw) < _OBJ_HEADER.size:
                return None
            signature, _, _, size, kind = _OBJ_HEADER.unpack(raw)
            if signature != b"LOBJ":
                return None
            if size < _OBJ_HEADER.size:
                return (f"object at file offset {offset} has size {size} (less than its "
                        f"{_OBJ_HEADER.size}-byte header)")
            body = fh.read(size - _OBJ_HEADER.size)
            fh.read(size % 4)
            if kind != _LOG_CONTAINER or len(body) < _CONTAINER.size:
                continue
            method = _CONTAINER.unpack_from(body)[0]
            payload = body[_CONTAINER.size :]
            if method == _ZLIB:
                try:
                    payload = zlib.decompressobj().decompress(payload)
                except zlib.error:
                    return None
            elif method != 0:
                continue  # python-can skips unknown compression methods
            data = tail + payload
            problem, rest = _inner_problem(data, consumed - len(tail))
            if problem is not None:
                return f"{problem} in the container at file offset {offset}"
            consumed += len(payload)
            tail = data[rest:]
