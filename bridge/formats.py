"""Import and export between the MCAP raw-frame channels and python-can's log formats.

Supported through python-can's own readers and writers (``can.LogReader`` / ``can.Logger``): candump
``.log``, Vector ``.asc`` and ``.blf`` (and whatever else those pick by suffix: ``.csv``, ``.trc``,
``.mf4`` where their dependencies are installed). Exports are written to a temporary file and renamed,
so a failure never leaves a half-written file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TextIO

import can
import can.io.generic
import can.io.player

from bridge.errors import BridgeInitializationError

if TYPE_CHECKING:
    from bridge.contract import Contract

__all__ = ["FORMAT_SUFFIXES", "ExportReport", "FormatError", "ImportReport", "export_frames", "export_log",
           "import_frames"]

FORMAT_SUFFIXES = (".log", ".asc", ".blf")
"""Suffixes this module is tested with."""


class FormatError(BridgeInitializationError):
    """A file format is unsupported or a file cannot be read/written; the message names it."""


MAX_BAD_EXAMPLES = 5
"""How many bad lines an :class:`ImportReport` quotes (with their line numbers); all are counted."""

_MAX_TIME_S = (2**63 - 1) / 1e9  # MCAP log times are ns; beyond int64 (year 2262) no reader copes
_MAX_ID = {False: 0x7FF, True: 0x1FFFFFFF}


@dataclass(frozen=True)
class ImportReport:
    """Result of :func:`import_frames`: ``frames`` is the number of raw frames written to the MCAP
    (``/can/rx`` + ``/can/tx``), read back equal."""

    source: str
    out_path: str
    frames: int
    decoded: int  # frames that decoded against the contract (0 without one)
    rejected: dict[str, int]  # decoder rejections by kind
    dropped: int  # frames the recorder dropped (0 unless it failed)
    bad_lines: int = 0  # lines (text formats) or frames that could not be read: skipped
    bad_examples: tuple[str, ...] = ()  # the first MAX_BAD_EXAMPLES: "line 4: ValueError: ..."
    truncated: str | None = None  # the input ends early: at which byte offset, and what was lost

    def warnings(self) -> list[str]:
        """One line per thing the import skipped or could not read (empty when it read everything)."""
        out: list[str] = []
        if self.bad_lines:
            rest = self.bad_lines - len(self.bad_examples)
            more = f", and {rest} more" if rest > 0 else ""
            out.append(f"{self.source}: skipped {self.bad_lines} unreadable line(s)/frame(s): "
                       f"{'; '.join(self.bad_examples)}{more}")
        if self.truncated is not None:
            out.append(f"{self.source}: {self.truncated}")
        return out


class _ReadLog:
    """What :func:`_read` skipped: bad lines (counted, the first few quoted) and a truncation."""

    def __init__(self) -> None:
        self.bad = 0
        self.examples: list[str] = []
        self.truncated: str | None = None

    def skip(self, where: str, why: str) -> None:
        self.bad += 1
        if len(self.examples) < MAX_BAD_EXAMPLES:  # printable and short: the line may be binary garbage
            text = why.encode("ascii", "backslashreplace").decode("ascii")
            self.examples.append(f"{where}: {text if len(text) <= 100 else text[:97] + '...'}")


class _Lines:
    """A text file's lines, counted (``number``: the line last handed out, 1-based); python-can's
    text readers take it for the file (they ``close()`` it at the end: the caller's ``with`` does)."""

    def __init__(self, fh: TextIO) -> None:
        self._fh = fh
        self.number = 0

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        line = next(self._fh)
        self.number += 1
        return line

    def read(self, size: int = -1) -> str:  # python-can checks for a file-like object
        return self._fh.read(size)

    def close(self) -> None:
        """Left to the caller's ``with`` (a resumed reader keeps reading the same file)."""


def _frame_problem(msg: can.Message) -> str | None:
    """Why ``msg`` cannot be stored as an ``mrhil.CanFrame`` (absurd timestamp, id, length), or None."""
    ts = msg.timestamp
    if not (math.isfinite(ts) and 0.0 <= ts <= _MAX_TIME_S):
        return f"absurd timestamp {ts!r} s (need 0 .. {_MAX_TIME_S:.4g})"
    if not msg.is_error_frame and not 0 <= msg.arbitration_id <= _MAX_ID[bool(msg.is_extended_id)]:
        return f"arbitration id {msg.arbitration_id:#x} out of range"
    if not 0 <= msg.dlc <= 64 or len(msg.data) > 64:
        return f"length {msg.dlc} / {len(msg.data)} bytes out of range"
    return None


def _text_frames(src: str, cls: type[Any], log: _ReadLog) -> Iterator[tuple[str, can.Message]]:
    """A text log's frames with where each came from (``"line N"``): python-can's reader ``cls``
    over the file, resumed after each line it cannot parse (a fresh reader on the rest of the file,
    carrying the first one's header state: base, start time)."""
    with open(src, encoding="utf-8", errors="replace") as fh:
        lines = _Lines(fh)
        reader = cls(lines)
        failed_at = -1
        while True:
            try:
                for msg in reader:
                    yield f"line {lines.number}", msg
                break
            except Exception as err:  # a malformed line: count it, go on after it
                if lines.number == failed_at:  # the reader failed without reading on: give up here
                    log.truncated = f"cannot read past line {lines.number}: {type(err).__name__}: {err}"
                    break
                failed_at = lines.number
                log.skip(f"line {lines.number}", f"{type(err).__name__}: {err}")
                state = {k: v for k, v in vars(reader).items() if k != "file"}
                reader = cls(lines)
                vars(reader).update(state)
                if hasattr(reader, "_extract_header"):  # ASC: the header was read by the first reader
                    reader._extract_header = lambda: None
    size = os.path.getsize(src)
    if size and log.truncated is None:
        with open(src, "rb") as fb:
            fb.seek(size - 1)
            if fb.read(1) not in (b"\n", b"\r"):
                log.truncated = (f"warning: the file ends inside line {lines.number} at byte {size} "
                                 "(no newline): it may be cut short")


def _binary_frames(src: str, log: _ReadLog) -> Iterator[tuple[str, can.Message]]:
    """A binary log's frames (``"frame N"``) through ``can.LogReader``; where the file ends early or
    stops parsing, a truncation warning with the byte offset (a BLF header states its file size)."""
    try:
        reader = can.LogReader(src)
    except Exception as err:  # python-can's readers parse untrusted headers (struct.error, BLFParseError)
        raise FormatError(f"cannot import {src!r}: {type(err).__name__}: {err}") from err
    n = 0
    size = os.path.getsize(src)
    try:
        for msg in reader:
            n += 1
            yield f"frame {n}", msg
    except Exception as err:
        fh = getattr(reader, "file", None)
        at = fh.tell() if fh is not None and not fh.closed else size
        log.truncated = (f"warning: cannot read past byte {at} of {size} ({type(err).__name__}: {err}); "
                         f"imported the {n} frames before it")
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    stated = getattr(reader, "file_size", None)
    if log.truncated is None and isinstance(stated, int) and 0 < size < stated:
        log.truncated = (f"warning: truncated at byte {size} (its header says {stated} bytes); imported "
                         f"the {n} frames before the cut")


def _read(src: str, log: _ReadLog) -> Iterator[tuple[str, can.Message]]:
    """Every frame python-can can read from ``src``, bad lines skipped into ``log``."""
    cls = can.io.player.MESSAGE_READERS.get(_suffix(src)) if not src.lower().endswith(".gz") else None
    if cls is not None and issubclass(cls, can.io.generic.TextIOMessageReader):
        return _text_frames(src, cls, log)
    return _binary_frames(src, log)


def _suffix(path: str) -> str:
    name = path.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    return os.path.splitext(name)[1]


@dataclass(frozen=True)
class ExportReport:
    """Result of :func:`export_log`: ``frames`` written; whether the log was read whole."""

    source: str
    out_path: str
    frames: int
    log_complete: bool  # False: damaged or no footer, read as far as it survived
    damaged_chunks: int = 0
    lost_bytes: int = 0  # bytes of the log that could not be read

    def warnings(self) -> list[str]:
        """One line when the log was not read whole (empty otherwise)."""
        if self.log_complete:
            return []
        return [f"{self.source} is damaged or has no footer: exported what survived ({self.damaged_chunks} "
                f"damaged chunk(s) skipped, {self.lost_bytes} bytes unreadable; `mrhil record --recover` "
                "says more)"]


def export_frames(
    mcap_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    directions: Iterable[str] = ("rx", "tx"),
) -> int:
    """Write the raw CAN frames of an MCAP log to ``out_path``; returns how many (see :func:`export_log`)."""
    return export_log(mcap_path, out_path, directions).frames


def export_log(
    mcap_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    directions: Iterable[str] = ("rx", "tx"),
) -> ExportReport:
    """Write the raw CAN frames of an MCAP log to ``out_path`` in the format its suffix names.

    Directions are kept as python-can's ``is_rx`` (ASC and BLF store them; candump ``.log`` marks TX
    frames with ``T``). A damaged log is exported as far as it survived (damaged chunks skipped and
    counted in the report). The output is written to a temporary file, fsync-ed and renamed only
    when complete, so a failure leaves an existing ``out_path`` as it was.

    Raises
    ------
    FormatError
        Unsupported suffix, unreadable or foreign log, or unwritable output (the message names the file).
    """
    from bridge.files import atomic_output
    from bridge.mcap_log import LogError, LogReader

    src, dst = os.fspath(mcap_path), os.fspath(out_path)
    suffix = _suffix(dst)
    if suffix not in can.io.logger.MESSAGE_WRITERS:
        raise FormatError(f"cannot export to {dst!r}: unsupported suffix {suffix!r}")
    n = 0
    try:
        with (atomic_output(dst, prefix=".export-") as tmp, LogReader(src) as reader,
              can.Logger(tmp) as logger):
            for _direction, msg in reader.frames(directions=directions):
                logger.on_message_received(msg)
                n += 1
            stats = reader.scan_stats
            complete = bool(reader.complete)
    except LogError as err:
        raise FormatError(f"{err}; nothing was written") from err
    except (OSError, ValueError) as err:
        raise FormatError(f"cannot export {src!r} to {dst!r}: {err}; nothing was written") from err
    lost = 0 if stats is None else stats.skipped_bytes + stats.truncated_tail_bytes
    return ExportReport(src, dst, n, complete, 0 if stats is None else stats.damaged_chunks, lost)


def import_frames(
    in_path: str | os.PathLike[str],
    mcap_path: str | os.PathLike[str],
    contract: Contract | None = None,
    metadata: dict[str, Any] | None = None,
    *,
    force: bool = True,
) -> ImportReport:
    """Read a candump ``.log`` / ``.asc`` / ``.blf`` (anything ``can.LogReader`` reads) into MCAP.

    Frames go to ``/can/rx`` or ``/can/tx`` by their ``is_rx`` flag. With a ``contract`` each frame
    is also decoded and its signals recorded on the decoded channels, and the DBC is attached. A line
    that does not parse, or a frame with an absurd timestamp/id/length, is skipped and counted
    (:attr:`ImportReport.bad_lines`, the first few quoted with their line numbers); every good frame
    is imported. A file that ends early is a warning with the byte offset (:attr:`~ImportReport.truncated`).

    The MCAP is written as ``mcap_path.part`` and renamed only when complete; on any failure it is
    removed and an existing ``mcap_path`` is left as it was. ``force=False``: an existing
    ``mcap_path`` is not replaced (FormatError, before anything is read).

    Raises
    ------
    FormatError
        Unsupported or unreadable input, no frame in it, or an existing output (names the file).
    bridge.mcap_log.LogError
        The MCAP file cannot be created or written (names it; nothing is left of it).
    """
    from bridge.files import OutputExistsError, atomic_output, check_not_exists

    src, dst = os.fspath(in_path), os.fspath(mcap_path)
    if not os.path.isfile(src):
        raise FormatError(f"cannot import {src!r}: no such file")
    try:
        check_not_exists(dst, force)
    except OutputExistsError as err:
        raise FormatError(str(err)) from err
    _check_blf(src)
    log = _ReadLog()
    frames = _read(src, log)  # lazy: an unreadable header raises FormatError in _write_import
    meta = {"imported_from": os.path.abspath(src), **(metadata or {})}
    try:
        with atomic_output(dst, force=force, prefix=".import-") as tmp:
            n, decoded, rejected, dropped = _write_import(src, frames, tmp, contract, meta, log)
    except OutputExistsError as err:
        raise FormatError(str(err)) from err
    except OSError as err:
        raise FormatError(f"cannot write {dst!r}: {err}; nothing was written") from err
    return ImportReport(src, dst, n, decoded, rejected, dropped, log.bad, tuple(log.examples), log.truncated)


def _write_import(src: str, frames: Iterator[tuple[str, can.Message]], out: str, contract: Contract | None,
                  meta: dict[str, Any], log: _ReadLog) -> tuple[int, int, dict[str, int], int]:
    """Record ``frames`` into a complete MCAP at ``out``; returns (frames, decoded, decoder rejections,
    dropped). Raises FormatError / LogError with nothing left of ``out`` (its ``.part`` removed)."""
    from bridge.mcap_log import LogOperationError, Recorder
    from bridge.mcap_log.decoded import record_decoded

    decoder = None
    if contract is not None:
        from bridge.codec import Decoder

        decoder = Decoder(contract)
    n = decoded = 0
    rec = Recorder(out, contract, metadata=meta, blocking=True)
    try:
        for where, msg in frames:
            problem = _frame_problem(msg)
            if problem is not None:
                log.skip(where, problem)
                continue
            rec.frame(msg, "rx" if msg.is_rx else "tx")
            n += 1
            if decoder is not None:
                decoded += record_decoded(rec, decoder, msg).name == "OK"
    except FormatError:
        rec.abort()
        raise
    except Exception as err:  # not a bad line: the reader itself failed
        rec.abort()
        raise FormatError(f"cannot read {src!r} after {n} frames: {type(err).__name__}: {err}; "
                          "nothing was written") from err
    if n == 0:
        rec.abort()
        why = f"{log.bad} unreadable line(s)/frame(s): {'; '.join(log.examples)}" if log.bad else "empty"
        raise FormatError(f"no CAN frame could be read from {src!r} ({why}); nothing was written")
    rec.close()
    if rec.error is not None or rec.rejected or rec.dropped:
        rec.abort()
        _unlink(out + ".part")
        cause = None if rec.error is None else (rec.error.__cause__ or rec.error)  # its "left": removed
        why = (f"{type(cause).__name__}: {cause}" if cause is not None
               else f"{rec.rejected + rec.dropped} message(s) not stored ({rec.first_rejection})")
        raise LogOperationError(f"importing {src!r} failed: {why}; nothing was written")
    counts = {} if decoder is None else decoder.counts
    rejected = {k.name: v for k, v in counts.items() if v and k.name != "OK"}
    return n, decoded, rejected, rec.dropped


def _check_blf(src: str) -> None:
    """Refuse a BLF whose objects would stall python-can's reader (:mod:`bridge.blf_guard`)."""
    if _suffix(src) != ".blf":
        return
    from bridge.blf_guard import blf_problem

    try:
        problem = blf_problem(src)
    except OSError as err:
        raise FormatError(f"cannot import {src!r}: {err}") from err
    if problem is not None:
        raise FormatError(f"cannot import {src!r}: corrupt BLF: {problem}")


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
