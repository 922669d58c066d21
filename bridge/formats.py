"""Import and export between the MCAP raw-frame channels and python-can's log formats.

Supported through python-can's own readers and writers (``can.LogReader`` / ``can.Logger``): candump
``.log``, Vector ``.asc`` and ``.blf`` (and whatever else those pick by suffix: ``.csv``, ``.trc``,
``.mf4`` where their dependencies are installed). Exports are written to a temporary file and renamed,
so a failure never leaves a half-written file.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can

from bridge.errors import BridgeInitializationError, BridgeOperationError
from bridge.files import publish_mode

if TYPE_CHECKING:
    from bridge.contract import Contract

__all__ = ["FORMAT_SUFFIXES", "FormatError", "ImportReport", "export_frames", "import_frames"]

FORMAT_SUFFIXES = (".log", ".asc", ".blf")
"""Suffixes this module is tested with."""


class FormatError(BridgeInitializationError):
    """A file format is unsupported or a file cannot be read/written; the message names it."""


@dataclass(frozen=True)
class ImportReport:
    """Result of :func:`import_frames`."""

    source: str
    out_path: str
    frames: int
    decoded: int  # frames that decoded against the contract (0 without one)
    rejected: dict[str, int]  # decoder rejections by kind
    dropped: int  # frames the recorder dropped (0 unless it failed)


def _suffix(path: str) -> str:
    name = path.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    return os.path.splitext(name)[1]


def export_frames(
    mcap_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    directions: Iterable[str] = ("rx", "tx"),
) -> int:
    """Write the raw CAN frames of an MCAP log to ``out_path`` in the format its suffix names.

    Returns the number of frames written. Directions are kept as python-can's ``is_rx`` (ASC and
    BLF store them; candump ``.log`` marks TX frames with ``T``).

    Raises
    ------
    FormatError
        Unsupported suffix, unreadable log, or unwritable output (the message names the file).
    """
    from bridge.mcap_log import LogError, LogReader

    src, dst = os.fspath(mcap_path), os.fspath(out_path)
    suffix = _suffix(dst)
    if suffix not in can.io.logger.MESSAGE_WRITERS:
        raise FormatError(f"cannot export to {dst!r}: unsupported suffix {suffix!r}")
    folder = os.path.dirname(os.path.abspath(dst))
    try:
        fd, tmp = tempfile.mkstemp(prefix=".export-", suffix=os.path.basename(dst), dir=folder)
        os.close(fd)
    except OSError as err:
        raise FormatError(f"cannot write {dst!r}: {err}") from err
    n = 0
    try:
        with LogReader(src) as reader, can.Logger(tmp) as logger:
            for _direction, msg in reader.frames(directions=directions):
                logger.on_message_received(msg)
                n += 1
        publish_mode(tmp)  # mkstemp made it 0600: the export gets the mode the umask allows
        os.replace(tmp, dst)
    except LogError as err:
        _unlink(tmp)
        raise FormatError(str(err)) from err
    except (OSError, ValueError) as err:
        _unlink(tmp)
        raise FormatError(f"cannot export {src!r} to {dst!r}: {err}") from err
    return n


def import_frames(
    in_path: str | os.PathLike[str],
    mcap_path: str | os.PathLike[str],
    contract: Contract | None = None,
    metadata: dict[str, Any] | None = None,
) -> ImportReport:
    """Read a candump ``.log`` / ``.asc`` / ``.blf`` (anything ``can.LogReader`` reads) into MCAP.

    Frames go to ``/can/rx`` or ``/can/tx`` by their ``is_rx`` flag. With a ``contract`` each frame
    is also decoded and its signals recorded on the decoded channels, and the DBC is attached.

    Raises
    ------
    FormatError
        Unsupported or unreadable input (names the file).
    bridge.mcap_log.LogInitializationError
        The MCAP file cannot be created.
    """
    from bridge.mcap_log import Recorder
    from bridge.mcap_log.decoded import record_decoded

    src = os.fspath(in_path)
    if not os.path.exists(src):
        raise FormatError(f"cannot import {src!r}: no such file")
    if _suffix(src) == ".blf":  # python-can's BLF reader never finishes on some corrupt objects
        from bridge.blf_guard import blf_problem

        try:
            problem = blf_problem(src)
        except OSError as err:
            raise FormatError(f"cannot import {src!r}: {err}") from err
        if problem is not None:
            raise FormatError(f"cannot import {src!r}: corrupt BLF: {problem}")
    try:
        reader = can.LogReader(src)
    except Exception as err:  # python-can's readers parse untrusted headers (struct.error, BLFParseError)
        raise FormatError(f"cannot import {src!r}: {type(err).__name__}: {err}") from err
    decoder = None
    if contract is not None:
        from bridge.codec import Decoder

        decoder = Decoder(contract)
    meta = {"imported_from": os.path.abspath(src), **(metadata or {})}
    n = decoded = 0
    rec = Recorder(mcap_path, contract, metadata=meta, blocking=True)
    try:
        for msg in reader:
            rec.frame(msg, "rx" if msg.is_rx else "tx")
            n += 1
            if decoder is not None:
                reject = record_decoded(rec, decoder, msg)
                decoded += reject.name == "OK"
    except Exception as err:
        rec.close()
        raise FormatError(f"cannot read {src!r} after {n} frames: {err}") from err
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    rec.close()
    if rec.error is not None:
        raise BridgeOperationError(str(rec.error)) from rec.error
    rejected = (
        {} if decoder is None else {k.name: v for k, v in decoder.counts.items() if v and k.name != "OK"}
    )
    return ImportReport(src, os.fspath(mcap_path), n, decoded, rejected, rec.dropped)


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
