"""The SecOC key file: one 128-bit AES key, hex text, mode 0600.

Format (``mrhil key new FILE`` writes it)::

    # mrhil SecOC key (AES-128). Secret: keep it mode 0600, never commit it.
    3f1c...(32 hex digits)

Lines starting with ``#`` and blank lines are ignored; exactly one line of 32 hex digits must
remain. :func:`load_key` refuses a file that the group or others can read or write (the message
names the file and its mode) - the key is what makes a frame trustworthy.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from bridge.errors import BridgeError

__all__ = ["KEY_BYTES", "KeyFileError", "load_key", "new_key_file"]

KEY_BYTES = 16
"""AES-128: 16 bytes."""
_HEADER = "# mrhil SecOC key (AES-128). Secret: keep it mode 0600, never commit it.\n"


class KeyFileError(BridgeError):
    """A key file that is missing, unreadable, malformed, too open, or that must not be overwritten."""


def _mode_text(mode: int) -> str:
    return f"{stat.S_IMODE(mode):04o}"


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 16-byte key in ``path``.

    Raises :class:`KeyFileError` naming the file: not a regular file, readable or writable by the
    group or others (its mode is named; ``chmod 600`` fixes it), unreadable, or not exactly one
    line of 32 hex digits.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as err:
        raise KeyFileError(f"key file {str(p)!r}: cannot open: {err.strerror or err}") from err
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"key file {str(p)!r} is not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(
                f"key file {str(p)!r} has mode {_mode_text(st.st_mode)}: it is open to the group or others; "
                f"run 'chmod 600 {p}' (a key others can read authenticates nothing)")
        raw = os.read(fd, 4096)
    finally:
        os.close(fd)
    try:
        lines = [ln.strip() for ln in raw.decode("ascii").splitlines()]
    except UnicodeDecodeError:
        raise KeyFileError(f"key file {str(p)!r} is not ASCII text (written by 'mrhil key new'?)") from None
    keys = [ln for ln in lines if ln and not ln.startswith("#")]
    if len(keys) != 1 or len(keys[0]) != 2 * KEY_BYTES:
        raise KeyFileError(f"key file {str(p)!r} must hold exactly one line of {2 * KEY_BYTES} hex digits")
    try:
        return bytes.fromhex(keys[0])
    except ValueError:
        raise KeyFileError(f"key file {str(p)!r}: {keys[0][:6]}... is not hexadecimal") from None


def new_key_file(path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Write a fresh random key (``os.urandom``) to ``path``, mode 0600, atomically; return the path.

    The key goes to a temporary file (mode 0600 from its creation) in the same directory, is
    fsynced, then linked to ``path`` - which fails if ``path`` exists, unless ``force`` (then it is
    renamed over it). A crash leaves either the old file or the new one, never a partial key.
    Raises :class:`KeyFileError` naming the path if it exists (without ``force``) or cannot be written.
    """
    p = Path(path)
    if p.exists() and not force:
        raise KeyFileError(f"{str(p)!r} exists: not overwriting a key (use --force to replace it)")
    directory = p.parent if str(p.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=directory)  # mode 0600
    except OSError as err:
        raise KeyFileError(f"cannot write a key in {str(directory)!r}: {err.strerror or err}") from err
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(_HEADER + os.urandom(KEY_BYTES).hex() + "\n")
            f.flush()
            os.fsync(f.fileno())
        if force:
            os.replace(tmp, p)
        else:
            os.link(tmp, p)  # atomic, and refuses to replace a file created meanwhile
            os.unlink(tmp)
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except FileExistsError:
        os.unlink(tmp)
        raise KeyFileError(f"{str(p)!r} exists: not overwriting a key (use --force to replace it)") from None
    except OSError as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise KeyFileError(f"cannot write key file {str(p)!r}: {err.strerror or err}") from err
    return p
