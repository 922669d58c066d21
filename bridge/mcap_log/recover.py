"""Read a truncated or damaged MCAP file record by record, and write a repaired copy.

A recorder killed with SIGKILL (or a full disk, or a power cut) leaves an MCAP file without its
summary and footer, possibly ending inside a record. :func:`scan` walks the data section from the
start: every complete record is parsed, every chunk is decompressed and its CRC checked. A damaged
chunk is skipped (its header still says which time span it covered); garbage between records is
skipped by searching for the next chunk whose CRC checks. :func:`recover` writes what survived to a
new, complete MCAP file (temp file + rename) and returns a :class:`RecoveryReport` saying how much
was lost: bytes, an estimate of the messages (bytes lost / mean bytes per message) and of the time
span (from the chunk headers where readable, else bytes lost / mean byte rate).

What the writer still held in memory when it died never reached the file; it cannot be counted
from the file. The recorder bounds it by its ``flush_interval_s`` (0.1 s by default).

:func:`diagnose` tells the three cases apart before anything is written (``mrhil record --recover``
exits with a distinct code for each):

* **intact**: a complete file (data section whole, every chunk's CRC checks, summary and footer
  readable, the summary's message count that of the data): nothing to recover;
* **recoverable**: messages survived but something is missing or damaged (no footer: the writer
  died; a truncated tail; damaged chunks; an unreadable summary): :func:`recover` writes a copy;
* **unrecoverable**: not an MCAP file (no magic), or not one message survived.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum
from io import BytesIO
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, breakup_chunk
from mcap.writer import CompressionType, Writer

from bridge._version import __version__
from bridge.files import OutputExistsError, atomic_output, check_not_exists
from bridge.mcap_log.errors import LogInitializationError, LogOperationError

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
_HEADER = struct.Struct("<BQ")
_CHUNK_TIMES = struct.Struct("<QQ")
_MAX_OPCODE = 0x0F
_FOOTER_BYTES = 9 + 20 + MAGIC_SIZE  # footer record (opcode, length, 8 + 8 + 4 bytes) and closing magic


@dataclass
class ScanStats:
    """What :func:`scan` found, filled in as it goes."""

    file_bytes: int = 0
    good_bytes: int = 0  # bytes of records parsed successfully (magic included)
    truncated_tail_bytes: int = 0  # incomplete record at the end
    skipped_bytes: int = 0  # garbage and damaged chunks
    damaged_chunks: int = 0
    had_footer: bool = False
    had_summary: bool = False
    lost_spans_ns: list[tuple[int, int]] = field(default_factory=list)  # from chunk headers
    chunk_bytes: int = 0  # bytes of good chunk and message-index records
    chunk_messages: int = 0  # messages inside good chunks
    first_ns: int | None = None
    last_ns: int | None = None

    def note_message(self, t_ns: int) -> None:
        if self.first_ns is None or t_ns < self.first_ns:
            self.first_ns = t_ns
        if self.last_ns is None or t_ns > self.last_ns:
            self.last_ns = t_ns


def parse_record(opcode: int, body: bytes | memoryview) -> Any:
    """One MCAP record of ``opcode`` from its ``body`` bytes, None for other opcodes (raises the MCAP
    library's errors for a malformed body)."""
    stream = ReadDataStream(BytesIO(body))  # type: ignore[arg-type]
    if opcode == Opcode.CHUNK:
        return Chunk.read(stream)
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    if opcode == Opcode.ATTACHMENT:
        return Attachment.read(stream)
    return None


def _resync(buf: Any, start: int, end: int) -> int | None:
    """Offset of the next chunk record at or after ``start`` whose CRC checks, or None."""
    pos = start
    while True:
        pos = buf.find(b"\x06", pos, end)
        if pos < 0 or pos + 9 > end:
            return None
        _, length = _HEADER.unpack_from(buf, pos)
        if 9 + length <= end - pos and length >= 36:
            try:
                chunk = parse_record(Opcode.CHUNK, buf[pos + 9 : pos + 9 + length])
                breakup_chunk(chunk, validate_crc=True)
                return pos
            except Exception:
                pass
        pos += 1


def scan(path: str | os.PathLike[str], stats: ScanStats | None = None) -> Iterator[Any]:
    """Yield the Schema, Channel, Message, Metadata and Attachment records that survived in ``path``.

    ``stats`` (a :class:`ScanStats`) is filled in while iterating. Records after the data section
    (the summary) are not yielded.

    Raises
    ------
    LogInitializationError
        ``path`` cannot be read or does not start with the MCAP magic.
    """
    st = stats if stats is not None else ScanStats()
    try:
        fh = open(path, "rb")
    except OSError as err:
        raise LogInitializationError(f"cannot read MCAP log {os.fspath(path)!r}: {err}") from err
    with fh:
        size = os.fstat(fh.fileno()).st_size
        st.file_bytes = size
        if size < MAGIC_SIZE or fh.read(MAGIC_SIZE) != MAGIC:
            raise LogInitializationError(f"{os.fspath(path)!r} is not an MCAP file (bad or missing magic)")
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield from _scan_buffer(buf, size, st)
        finally:
            buf.close()


def _scan_buffer(buf: Any, size: int, st: ScanStats) -> Iterator[Any]:
    pos = MAGIC_SIZE
    st.good_bytes = MAGIC_SIZE
    while pos < size:
        if size - pos < 9:
            st.truncated_tail_bytes = size - pos
            return
        opcode, length = _HEADER.unpack_from(buf, pos)
        if opcode == 0 or opcode > _MAX_OPCODE or length > size:
            nxt = _resync(buf, pos + 1, size)
            if nxt is None:
                st.truncated_tail_bytes = size - pos
                return
            st.skipped_bytes += nxt - pos
            pos = nxt
            continue
        end = pos + 9 + length
        if end > size:  # the record was cut off: the crash point
            st.truncated_tail_bytes = size - pos
            if opcode == Opcode.CHUNK and size - pos >= 9 + 16:
                st.lost_spans_ns.append(_CHUNK_TIMES.unpack_from(buf, pos + 9))
            return
        if opcode == Opcode.FOOTER:
            st.had_footer = True
            st.good_bytes += end - pos
            return
        if opcode == Opcode.DATA_END:
            st.had_summary = True
            st.good_bytes += end - pos
            return
        body = buf[pos + 9 : end]
        try:
            record = parse_record(opcode, body)
            inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else None
        except Exception:
            if opcode == Opcode.CHUNK:
                st.damaged_chunks += 1
                if length >= 16:
                    st.lost_spans_ns.append(_CHUNK_TIMES.unpack_from(buf, pos + 9))
            st.skipped_bytes += end - pos
            pos = end
            continue
        st.good_bytes += end - pos
        if opcode == Opcode.MESSAGE_INDEX:
            st.chunk_bytes += end - pos  # part of what each message costs in the data section
        pos = end
        if inner is not None:
            n = 0
            for rec in inner:
                if isinstance(rec, Message):
                    n += 1
                    st.note_message(rec.log_time)
                yield rec
            st.chunk_bytes += 9 + length
            st.chunk_messages += n
        elif record is not None:
            if isinstance(record, Message):
                st.note_message(record.log_time)
            yield record


class Condition(str, Enum):
    """What :func:`diagnose` found (see the module docstring)."""

    INTACT = "intact"
    RECOVERABLE = "recoverable"
    UNRECOVERABLE = "unrecoverable"


@dataclass(frozen=True)
class Diagnosis:
    """The condition of an MCAP file, why, and what the scan counted."""

    path: str
    condition: Condition
    reason: str
    messages: int
    stats: ScanStats

    def summary(self) -> str:
        """One line: ``intact: nothing to recover (...)``, ``recoverable: ...`` or ``unrecoverable: ...``."""
        if self.condition is Condition.INTACT:
            return f"{self.path}: intact: nothing to recover ({self.reason})"
        return f"{self.path}: {self.condition.value}: {self.reason}"


def _closing_footer(path: str, size: int) -> bool:
    """True if the file ends in a footer record and the closing magic."""
    if size < MAGIC_SIZE + _FOOTER_BYTES:
        return False
    with open(path, "rb") as fh:
        fh.seek(size - _FOOTER_BYTES)
        tail = fh.read(_FOOTER_BYTES)
    opcode, length = _HEADER.unpack_from(tail, 0)
    return opcode == Opcode.FOOTER and length == 20 and tail[-MAGIC_SIZE:] == MAGIC


def _summary_count(path: str) -> int | None:
    """The message count of the file's summary, or None if its summary cannot be read."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # any damage in the summary section: not intact
        return None
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)


def _damage(st: ScanStats) -> list[str]:
    """What the scan found wrong, in words (empty for an intact data section)."""
    found = []
    if not (st.had_summary or st.had_footer):
        found.append("no footer: the writer died before closing the file")
    if st.truncated_tail_bytes:
        found.append(f"a truncated tail of {st.truncated_tail_bytes} bytes")
    if st.damaged_chunks:
        found.append(f"{st.damaged_chunks} damaged chunk(s)")
    if st.skipped_bytes:
        found.append(f"{st.skipped_bytes} unreadable bytes skipped")
    return found


def diagnose(path: str | os.PathLike[str]) -> Diagnosis:
    """Tell an intact, a recoverable and an unrecoverable MCAP file apart (reads, never writes).

    Raises LogInitializationError only if ``path`` cannot be opened (a missing file, no permission).
    """
    src = os.fspath(path)
    st = ScanStats()
    messages = 0
    try:
        for rec in scan(src, st):
            if isinstance(rec, Message):
                messages += 1
    except LogInitializationError as err:
        if not os.path.isfile(src) or not os.access(src, os.R_OK):
            raise
        reason = str(err).replace(f"{src!r} is ", "")
        return Diagnosis(src, Condition.UNRECOVERABLE, reason, 0, st)
    damage = _damage(st)
    if not damage:
        count = _summary_count(src)
        if not _closing_footer(src, st.file_bytes):
            damage.append("the summary section is cut off (no closing footer)")
        elif count is None:
            damage.append("the summary cannot be read")
        elif count != messages:
            damage.append(f"the summary counts {count} messages, the data section holds {messages}")
        else:
            return Diagnosis(src, Condition.INTACT,
                             f"complete: summary and footer present, {messages} messages, every chunk's "
                             f"CRC checks", messages, st)
    if messages == 0:
        return Diagnosis(src, Condition.UNRECOVERABLE,
                         f"no message survived ({st.file_bytes} bytes; {'; '.join(damage)})", 0, st)
    return Diagnosis(src, Condition.RECOVERABLE, f"{messages} messages survive; {'; '.join(damage)}",
                     messages, st)


@dataclass(frozen=True)
class RecoveryReport:
    """How much of a damaged MCAP file survived. Times are integer nanoseconds."""

    path: str
    out_path: str | None
    file_bytes: int
    recovered_bytes: int
    lost_bytes: int
    truncated_tail_bytes: int
    damaged_chunks: int
    had_footer: bool
    messages_recovered: int
    messages_by_topic: dict[str, int]
    messages_orphaned: int  # messages whose channel record was lost
    estimated_lost_messages: int
    estimated_lost_span_s: float
    first_ns: int | None
    last_ns: int | None
    metadata_records: int
    attachments: int
    had_summary: bool = False  # the data section ended in DATA_END (the summary was being written)

    @property
    def recovered_span_s(self) -> float:
        if self.first_ns is None or self.last_ns is None:
            return 0.0
        return (self.last_ns - self.first_ns) / 1e9

    def summary(self) -> str:
        """A human-readable account of what was recovered and lost."""
        lines = [
            f"read {self.path}: {self.file_bytes} bytes"
            + ("" if not (self.had_footer or self.had_summary) else " (the data section was closed)"),
            f"recovered {self.messages_recovered} messages over {self.recovered_span_s:.3f} s "
            f"({self.recovered_bytes} bytes), {self.metadata_records} metadata record(s), "
            f"{self.attachments} attachment(s)",
            f"lost {self.lost_bytes} bytes: {self.truncated_tail_bytes} in a truncated tail, "
            f"{self.damaged_chunks} damaged chunk(s); about {self.estimated_lost_messages} messages, "
            f"about {self.estimated_lost_span_s:.3f} s",
        ]
        if not (self.had_footer or self.had_summary):
            lines.append(
                "no footer: the writer died; what it had not flushed yet never reached the file "
                "(at most the recorder's flush interval, 0.1 s by default)"
            )
        if self.messages_orphaned:
            lines.append(f"{self.messages_orphaned} messages lost their channel record and were dropped")
        if self.messages_by_topic:
            lines.append(
                "by topic: " + ", ".join(f"{t}={n}" for t, n in sorted(self.messages_by_topic.items()))
            )
        if self.out_path:
            lines.append(f"wrote repaired copy {self.out_path}")
        return "\n".join(lines)


def source_profile(path: str) -> str:
    """The MCAP profile in ``path``'s header record (the one after the magic), "" if unreadable."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(MAGIC_SIZE + 9 + 4096)
    except OSError:
        return ""
    if len(head) < MAGIC_SIZE + 9 or head[:MAGIC_SIZE] != MAGIC:
        return ""
    opcode, length = _HEADER.unpack_from(head, MAGIC_SIZE)
    body = head[MAGIC_SIZE + 9 : MAGIC_SIZE + 9 + length]
    if opcode != Opcode.HEADER or len(body) < length:
        return ""
    try:
        return str(Header.read(ReadDataStream(BytesIO(body))).profile)  # type: ignore[arg-type]
    except Exception:  # a damaged header: the copy gets no profile
        return ""


def default_recovered_path(path: str) -> str:
    """``run.mcap.part`` -> ``run.mcap``; ``run.mcap`` -> ``run.recovered.mcap``."""
    if path.endswith(".part"):
        return path[: -len(".part")]
    root, ext = os.path.splitext(path)
    return f"{root}.recovered{ext or '.mcap'}"


def recover(path: str | os.PathLike[str], out_path: str | os.PathLike[str] | None = None, *,
            force: bool = True) -> RecoveryReport:
    """Read what survived in ``path`` and write it as a complete MCAP file to ``out_path``.

    ``out_path=None`` uses :func:`default_recovered_path`. The copy is written to a temporary file
    in the same folder, fsync-ed and renamed into place, so a failure never leaves a half-written
    copy. ``force=False`` (``mrhil record --recover`` without ``--force``): an existing ``out_path``
    (e.g. the complete ``run.mcap`` beside ``run.mcap.part``) is never replaced.

    Raises
    ------
    LogInitializationError
        ``path`` is unreadable or not an MCAP file, ``out_path`` is ``path`` itself, or ``out_path``
        exists and ``force`` is False (nothing is written).
    LogOperationError
        Writing the repaired copy failed (the message names the file).
    """
    src = os.fspath(path)
    dst = os.fspath(out_path) if out_path is not None else default_recovered_path(src)
    if os.path.abspath(dst) == os.path.abspath(src):
        raise LogInitializationError(f"--out {dst!r} must differ from the damaged file {src!r}")
    try:
        check_not_exists(dst, force, "the repaired copy's destination")
    except OutputExistsError as err:
        raise LogInitializationError(str(err)) from err
    st = ScanStats()
    by_topic: Counter[str] = Counter()
    orphaned = 0
    metadata_records = 0
    attachments = 0
    try:
        with atomic_output(dst, force=force, prefix=".recover-") as tmp, open(tmp, "wb") as out:
            writer = Writer(out, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
            writer.start(profile=source_profile(src), library=f"mrhil/{__version__} recover")
            schema_map: dict[int, int] = {}
            channel_map: dict[int, tuple[int, str]] = {}
            for rec in scan(src, st):
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schema_map[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_map:
                        sid = schema_map.get(rec.schema_id, 0)
                        cid = writer.register_channel(rec.topic, rec.message_encoding, sid, rec.metadata)
                        channel_map[rec.id] = (cid, rec.topic)
                elif isinstance(rec, Message):
                    target = channel_map.get(rec.channel_id)
                    if target is None:
                        orphaned += 1
                        continue
                    writer.add_message(target[0], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    by_topic[target[1]] += 1
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, rec.metadata)
                    metadata_records += 1
                elif isinstance(rec, Attachment):
                    writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                    attachments += 1
            writer.finish()
            out.flush()  # atomic_output fsyncs it, gives it the umask's mode and renames it
    except OutputExistsError as err:
        raise LogInitializationError(str(err)) from err
    except OSError as err:
        raise LogOperationError(f"cannot write repaired copy {dst!r}: {err}; nothing was written") from err

    lost = st.truncated_tail_bytes + st.skipped_bytes
    per_msg = st.chunk_bytes / st.chunk_messages if st.chunk_messages else 0.0
    est_msgs = round(lost / per_msg) if per_msg > 0 else 0
    span_from_headers = sum(max(0, b - a) for a, b in st.lost_spans_ns) / 1e9
    if span_from_headers > 0:
        est_span = span_from_headers
    elif st.first_ns is not None and st.last_ns is not None and st.chunk_bytes > 0:
        est_span = lost * ((st.last_ns - st.first_ns) / st.chunk_bytes) / 1e9
    else:
        est_span = 0.0
    return RecoveryReport(
        path=src,
        out_path=dst,
        file_bytes=st.file_bytes,
        recovered_bytes=st.good_bytes,
        lost_bytes=lost,
        truncated_tail_bytes=st.truncated_tail_bytes,
        damaged_chunks=st.damaged_chunks,
        had_footer=st.had_footer,
        messages_recovered=sum(by_topic.values()),
        messages_by_topic=dict(by_topic),
        messages_orphaned=orphaned,
        estimated_lost_messages=est_msgs,
        estimated_lost_span_s=est_span,
        first_ns=st.first_ns,
        last_ns=st.last_ns,
        metadata_records=metadata_records,
        attachments=attachments,
        had_summary=st.had_summary,
    )

