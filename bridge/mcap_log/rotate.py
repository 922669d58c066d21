"""MCAP rotation: a :class:`Recorder` that splits its log into numbered files by size or time.

``RotatingRecorder("out/run.mcap", contract, rotate_bytes=64 << 20, rotate_s=3600.0)`` writes
``out/run-000.mcap``, ``out/run-001.mcap``, ... (:func:`part_path`). The split happens in the
recorder's writer thread, between two messages of its one queue: the file in progress is finished
(summary and footer), fsynced and renamed from ``.part``, and the next one is opened with the same
schemas and channels, the same metadata record (plus ``rotation``: this file's index, the limits and
the first file's name) and the DBC attachment. So every file is a complete, valid MCAP log on its
own, and each message queued goes to exactly one file: none is lost or duplicated at a boundary.
The simulated-time clock (``bridge.mcap_log.timebase.SimClock``) carries over from file to file,
so the files' log times are those of one unsplit recording.

Limits: ``rotate_bytes`` is compared with the bytes written to the current file (compressed,
whole chunks: a file ends at most one chunk past the limit); ``rotate_s`` with the wall time
(``time.monotonic``) since the current file was opened. Either may be None (no limit of that kind);
both None is a plain Recorder writing ``part_path(path, 0)``.

Starting a series removes the parts of an earlier series of the same name (as a plain Recorder
replaces its file). :func:`recording_files` lists what a recording consists of: the path itself
when it exists, else its parts in order.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcap.writer import Writer

from bridge._version import __version__
from bridge.files import fsync_dir
from bridge.mcap_log.errors import LogInitializationError
from bridge.mcap_log.recorder import (
    _COMPRESSION,
    DBC_ATTACHMENT_NAME,
    DBC_MEDIA_TYPE,
    METADATA_NAME,
    PART_SUFFIX,
    Recorder,
    _metadata_strings,
    register_channels,
)

if TYPE_CHECKING:
    from bridge.contract import Contract
    from bridge.mcap_log.timebase import TimeBase

__all__ = ["RotatingRecorder", "check_rotation", "part_path", "recording_files", "remove_old_parts",
           "rotation_entry", "rotation_metadata"]

_CHECK_EVERY = 64  # messages between two size checks (a size check is a tell() on the stream)


def part_path(path: str | os.PathLike[str], index: int) -> Path:
    """The name of file ``index`` (0, 1, ...) of the series ``path``: ``run.mcap`` -> ``run-000.mcap``."""
    p = Path(path)
    return p.with_name(f"{p.stem}-{index:03d}{p.suffix or '.mcap'}")


def _part_pattern(path: Path) -> re.Pattern[str]:
    return re.compile(re.escape(path.stem) + r"-(\d{3,})" + re.escape(path.suffix or ".mcap") + r"$")


def recording_files(path: str | os.PathLike[str]) -> list[Path]:
    """The files of the recording ``path``: ``[path]`` when it exists, else its rotated parts in
    index order from 000 on (a gap ends the series); ``[]`` when there is neither."""
    p = Path(path)
    if p.exists():
        return [p]
    out: list[Path] = []
    index = 0
    while (q := part_path(p, index)).exists():
        out.append(q)
        index += 1
    return out


def check_rotation(rotate_bytes: int | None, rotate_s: float | None) -> None:
    """Raise LogInitializationError naming a bad limit (bytes: an integer >= 4096; seconds: finite > 0)."""
    if rotate_bytes is not None and (
        isinstance(rotate_bytes, bool) or not isinstance(rotate_bytes, int) or rotate_bytes < 4096
    ):
        raise LogInitializationError(f"rotate_bytes must be an integer >= 4096, got {rotate_bytes!r}")
    if rotate_s is not None and (
        isinstance(rotate_s, bool)
        or not isinstance(rotate_s, (int, float))
        or not 0.0 < rotate_s < float("inf")
    ):
        raise LogInitializationError(f"rotate_s must be a finite number of seconds > 0, got {rotate_s!r}")


def remove_old_parts(series: Path) -> None:
    """Remove the parts (and their ``.part`` files) of an earlier series ``series``.

    Raises LogInitializationError naming a part that cannot be removed."""
    pattern = _part_pattern(series)
    folder = series.parent if str(series.parent) else Path(".")
    if not folder.is_dir():
        return
    for entry in folder.iterdir():
        name = entry.name[: -len(PART_SUFFIX)] if entry.name.endswith(PART_SUFFIX) else entry.name
        if pattern.fullmatch(name):
            try:
                entry.unlink()
            except OSError as err:
                raise LogInitializationError(f"cannot remove the old part {str(entry)!r}: {err}") from err


def rotation_entry(series: Path, index: int, rotate_bytes: int | None,
                   rotate_s: float | None) -> dict[str, Any]:
    """The ``rotation`` value of file ``index``'s metadata record (read back by :func:`rotation_metadata`)."""
    return {"index": index, "series": series.name, "first": part_path(series, 0).name,
            "rotate_bytes": rotate_bytes, "rotate_s": rotate_s}


class RotatingRecorder(Recorder):
    """A :class:`Recorder` whose log is split into numbered files (see the module docstring).

    path: the series' name (files ``part_path(path, i)``); rotate_bytes: bytes per file (>= 4096) or
    None; rotate_s: seconds per file (> 0) or None; every other argument as :class:`Recorder`.
    :attr:`files` lists the files finished so far (all of them after :meth:`close`).

    Raises LogInitializationError for a bad limit or when the first file cannot be written (the
    message names the value or the path); a failure opening a later file stops the recorder like
    any I/O error during the run (``error`` is set; the files finished before it are complete).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        contract: Contract | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        rotate_bytes: int | None = None,
        rotate_s: float | None = None,
        queue_size: int = 262_144,
        chunk_size: int = 32 * 1024,
        flush_interval_s: float = 0.1,
        compression: str = "zstd",
        dbc_text: str | None = None,
        time_base: TimeBase | None = None,
        blocking: bool = False,
    ) -> None:
        check_rotation(rotate_bytes, rotate_s)
        if compression not in _COMPRESSION:
            raise LogInitializationError(f"compression {compression!r} is not one of {sorted(_COMPRESSION)}")
        self.series = Path(path)
        self.rotate_bytes = rotate_bytes
        self.rotate_s = None if rotate_s is None else float(rotate_s)
        self.files: list[Path] = []
        self._index = 0
        self._since_check = 0
        self._opened_at = time.monotonic()
        self._chunk_size = int(chunk_size)
        self._compression = compression
        self._dbc_text = (
            dbc_text if dbc_text is not None else (None if contract is None else contract.dbc_text)
        )
        self._user_meta = dict(metadata or {})
        self._remove_old_parts()
        super().__init__(
            part_path(self.series, 0),
            contract,
            self._file_metadata(0),
            queue_size=queue_size,
            chunk_size=chunk_size,
            flush_interval_s=flush_interval_s,
            compression=compression,
            dbc_text=dbc_text,
            blocking=blocking,
            time_base=time_base,
        )
        self._opened_at = time.monotonic()

    def _remove_old_parts(self) -> None:
        """Remove the parts of an earlier series of this name (a plain Recorder replaces its file)."""
        remove_old_parts(self.series)

    def _file_metadata(self, index: int) -> dict[str, Any]:
        meta = dict(self._user_meta)
        meta["rotation"] = rotation_entry(self.series, index, self.rotate_bytes, self.rotate_s)
        return meta

    # ------------------------------------------------------------------ writer thread
    def _write_item(self, item: tuple[Any, ...]) -> None:
        super()._write_item(item)
        if self._stopped or (self._closing and not self._queue):
            return  # the last file is finished by close()
        self._since_check += 1
        due = self.rotate_s is not None and time.monotonic() - self._opened_at >= self.rotate_s
        if not due and self.rotate_bytes is not None and self._since_check >= _CHECK_EVERY:
            self._since_check = 0
            due = self._stream.tell() >= self.rotate_bytes
        if due:
            self._rotate()

    def _rotate(self) -> None:
        """Finish the file in progress (footer, fsync, rename) and open the next one (writer thread).

        Raises OSError (the writer thread then stops the recorder, see ``Recorder._fail``)."""
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        os.replace(self.part_path, self.path)
        fsync_dir(os.path.dirname(os.path.abspath(self.path)))  # the new name survives a power cut
        self.files.append(Path(self.path))
        self._index += 1
        self.path = os.fspath(part_path(self.series, self._index))
        self.part_path = self.path + PART_SUFFIX
        self._open_file(self._file_metadata(self._index))

    def _open_file(self, metadata: Mapping[str, Any]) -> None:
        """Open ``part_path`` and write the header, schemas, channels, metadata and DBC attachment."""
        self._stream = open(self.part_path, "wb")
        self._writer = Writer(
            self._stream, chunk_size=self._chunk_size, compression=_COMPRESSION[self._compression]
        )
        self._writer.start(profile="x-mrhil", library=f"mrhil/{__version__}")
        self._channels = register_channels(self._writer)
        self._writer.add_metadata(METADATA_NAME, _metadata_strings(metadata, self.time_base))
        if self._dbc_text is not None:
            now = time.time_ns()
            log_time = self._clock.stamp(now, self._clock.at_wall(now))[0]
            self._writer.add_attachment(
                now, log_time, DBC_ATTACHMENT_NAME, DBC_MEDIA_TYPE, self._dbc_text.encode()
            )
        self._stream.flush()
        self._opened_at = time.monotonic()
        self._since_check = 0

    # ------------------------------------------------------------------ closing
    def close(self, timeout_s: float = 30.0) -> None:
        """Finish the last file (see :meth:`Recorder.close`); :attr:`files` then lists every file."""
        if self._closed:
            return
        super().close(timeout_s)
        if self.error is None and Path(self.path).exists():
            self.files.append(Path(self.path))

    def stats(self) -> dict[str, Any]:
        """The Recorder's counters plus ``files`` (the names of the files finished so far)."""
        out = super().stats()
        out["files"] = [os.fspath(f) for f in self.files]
        return out


def rotation_metadata(reader_metadata: Mapping[str, str]) -> dict[str, Any] | None:
    """The ``rotation`` entry of a file's ``mrhil`` metadata record (None when not rotated)."""
    text = reader_metadata.get("rotation")
    return None if text is None else dict(json.loads(text))
