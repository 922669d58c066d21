"""AES-128-CMAC (RFC 4493, from ``cryptography.hazmat.primitives.cmac``) and what is built on it.

Inputs (``|`` is concatenation, ids are 4 bytes big-endian, counters 8 bytes big-endian):

* session key (NIST SP 800-108 counter-mode KDF with CMAC as the PRF, one 128-bit block):
  ``Ks = CMAC(K, 0x01 | "mrhil-secoc-session" | 0x00 | corner (1 byte) | Nc (8) | Np (6) | 0x0080)``;
* reply tag: ``CMAC(K, "R" | AUTH_REPLY id | Nc | Np)``;
* confirm tag: ``CMAC(Ks, "C" | AUTH_CONFIRM id | Nc | Np)``;
* data MAC: ``CMAC(Ks, frame id | freshness value | payload (8 bytes))``.

The inputs are domain-separated by their first byte (0x01, "R", "C"; a data MAC starts with the
high byte of a frame id, at most 0x1F).
"""

from __future__ import annotations

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

__all__ = [
    "KDF_LABEL",
    "NONCE_CTRL_BYTES",
    "NONCE_PLANT_BYTES",
    "Mac",
    "confirm_tag",
    "data_input",
    "reply_tag",
    "session_key",
]

KDF_LABEL = b"mrhil-secoc-session"
NONCE_CTRL_BYTES = 8
NONCE_PLANT_BYTES = 6


class Mac:
    """AES-128-CMAC keyed once with ``key`` (16 bytes); :meth:`tag` copies the keyed state (~1 us)."""

    __slots__ = ("_base",)

    def __init__(self, key: bytes) -> None:
        if len(key) != 16:
            raise ValueError(f"AES-128-CMAC needs a 16-byte key, got {len(key)} bytes")
        self._base = cmac.CMAC(algorithms.AES(key))

    def tag(self, data: bytes) -> bytes:
        """The 16-byte CMAC of ``data``."""
        c = self._base.copy()
        c.update(data)
        return c.finalize()


def session_key(k: Mac, corner: int, nc: bytes, np_: bytes) -> bytes:
    """``Ks`` of the session (controller nonce ``nc``, 8 bytes; plant nonce ``np_``, 6 bytes)."""
    return k.tag(b"\x01" + KDF_LABEL + b"\x00" + bytes((corner,)) + nc + np_ + b"\x00\x80")


def reply_tag(k: Mac, reply_id: int, nc: bytes, np_: bytes) -> bytes:
    return k.tag(b"R" + reply_id.to_bytes(4, "big") + nc + np_)


def confirm_tag(ks: Mac, confirm_id: int, nc: bytes, np_: bytes) -> bytes:
    return ks.tag(b"C" + confirm_id.to_bytes(4, "big") + nc + np_)


def data_input(frame_id: int, fv: int, payload: bytes | bytearray) -> bytes:
    """The authenticated data of a frame: id (4 bytes BE) | freshness value (8 bytes BE) | payload."""
    return frame_id.to_bytes(4, "big") + fv.to_bytes(8, "big") + bytes(payload)
