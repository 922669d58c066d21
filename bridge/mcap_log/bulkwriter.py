"""A chunked MCAP writer that takes whole batches of already-encoded Message records.

``mcap.writer.Writer.add_message`` builds a ``Message`` record object, updates the statistics and
the message index per call (~5 us of Python a message, measured); :class:`BulkWriter` keeps the chunk
in progress as one ``uint8`` buffer that :func:`bridge.mcap_log.protobulk.encode_records` writes into
directly (:meth:`BulkWriter.reserve` / :meth:`BulkWriter.commit`), keeps the index entries as arrays,
and builds the MessageIndex records of a chunk with numpy when it closes. Single messages (the
low-rate states and events) go through :meth:`BulkWriter.add_message`.

The file is the one ``mcap.writer.Writer`` writes: header, schemas, channels, metadata and the DBC
attachment in the data section, zstd (or lz4, or uncompressed) chunks each followed by one
MessageIndex per channel, then the summary (schemas, channels, statistics, chunk, attachment and
metadata indexes, summary offsets) and the footer; every mcap reader, ``LogReader`` and
``bridge.mcap_log.recover`` read it.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["MAGIC", "BulkWriter"]

MAGIC = b"\x89MCAP0\r\n"
_MSG_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, uncompressed crc


def _compressor(name: str) -> tuple[str, object]:
    if name == "zstd":
        import zstandard

        return "zstd", zstandard.ZstdCompressor(level=3)
    if name == "lz4":
        import lz4.frame

        return "lz4", lz4.frame
    if name == "none":
        return "", None
    raise ValueError(f"compression {name!r} is not one of ['lz4', 'none', 'zstd']")


class BulkWriter:
    """Write an MCAP file to ``stream`` (binary, seekless: offsets are counted here).

    chunk_size: uncompressed bytes of Message records after which a chunk is closed;
    compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``. Raises ValueError for another.
    I/O errors of ``stream`` propagate (``OSError``).
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = 32 * 1024, compression: str = "zstd") -> None:
        self._stream = stream
        self._offset = 0
        self._chunk_size = int(chunk_size)
        self._compression, self._codec = _compressor(compression)
        self._buf = np.zeros(max(4 * self._chunk_size, 1 << 16), dtype=np.uint8)
        self._pos = 0
        self._idx_ch: list[np.ndarray] = []
        self._idx_t: list[np.ndarray] = []
        self._idx_off: list[np.ndarray] = []
        self._single: list[tuple[int, int, int]] = []  # (channel, log time, offset) of single messages
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self._n_messages = 0
        self._t_start = 0
        self._t_end = 0
        self.bytes_written = 0

    # ----------------------------------------------------------------- plain records
    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._stream.write(data)
        self._offset += len(data)
        self.bytes_written = self._offset

    def _record(self, record: object) -> tuple[int, int]:
        """Write one mcap.records record; returns (offset, length)."""
        b = RecordBuilder()
        record.write(b)  # type: ignore[attr-defined]
        data = b.end()
        offset = self._offset
        self._write(data)
        return offset, len(data)

    def start(self, profile: str, library: str) -> None:
        """Magic and header."""
        self._write(MAGIC)
        self._record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema record (in the data section and the summary); returns its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """A channel record; returns its id (1, 2, ...)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._record(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (indexed in the summary); closes the chunk in progress first."""
        self._finalize_chunk()
        offset, length = self._record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        """An attachment record (indexed in the summary); closes the chunk in progress first."""
        self._finalize_chunk()
        offset, length = self._record(Attachment(create_time=create_time, log_time=log_time, name=name,
                                                 media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))

    # ----------------------------------------------------------------- messages
    def reserve(self, nbytes: int) -> tuple[np.ndarray, int]:
        """``(buffer, position)``: room for ``nbytes`` more bytes of Message records at ``position``.

        Write them (``protobulk.encode_records(buffer, position, ...)``) and :meth:`commit` them."""
        need = self._pos + int(nbytes)
        if need > len(self._buf):
            grown = np.zeros(max(need, 2 * len(self._buf)), dtype=np.uint8)
            grown[: self._pos] = self._buf[: self._pos]
            self._buf = grown
        return self._buf, self._pos

    def commit(self, end: int, offsets: np.ndarray, channel: np.ndarray, log_time: np.ndarray) -> None:
        """Take the records written up to ``end``: ``offsets`` (their starts in the buffer),
        ``channel`` and ``log_time`` (ns) per record. Closes the chunk when it is full."""
        n = len(offsets)
        if n == 0:
            return
        self._pos = int(end)
        self._idx_off.append(np.asarray(offsets, dtype=np.int64).copy())
        self._idx_ch.append(np.asarray(channel, dtype=np.int64).copy())
        self._idx_t.append(np.asarray(log_time, dtype=np.int64).copy())
        ch, counts = np.unique(channel, return_counts=True)
        for c, k in zip(ch.tolist(), counts.tolist(), strict=True):
            self._counts[c] += k
        lo, hi = int(np.min(log_time)), int(np.max(log_time))
        self._time_span(lo, hi, n)
        if self._pos >= self._chunk_size:
            self._finalize_chunk()

    def _time_span(self, lo: int, hi: int, n: int) -> None:
        if self._n_messages == 0:
            self._t_start, self._t_end = lo, hi
        else:
            self._t_start, self._t_end = min(self._t_start, lo), max(self._t_end, hi)
        self._n_messages += n

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        """One message (``log_time``, ``publish_time``: ns)."""
        size = _MSG_HEADER.size + len(data)
        buf, pos = self.reserve(size)
        _MSG_HEADER.pack_into(buf, pos, Opcode.MESSAGE, size - 9, channel_id, 0, log_time,  # type: ignore[arg-type]
                              publish_time)  # an ndarray is a writable buffer (numpy stubs lack __buffer__)
        buf[pos + _MSG_HEADER.size: pos + size] = np.frombuffer(data, dtype=np.uint8)
        self._pos = pos + size
        self._single.append((channel_id, log_time, pos))
        self._counts[channel_id] += 1
        self._time_span(log_time, log_time, 1)
        if self._pos >= self._chunk_size:
            self._finalize_chunk()

    # ----------------------------------------------------------------- chunks
    def _index_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        chs, ts, offs = list(self._idx_ch), list(self._idx_t), list(self._idx_off)
        if self._single:
            s = np.array(self._single, dtype=np.int64)
            chs.append(s[:, 0])
            ts.append(s[:, 1])
            offs.append(s[:, 2])
        return np.concatenate(chs), np.concatenate(ts), np.concatenate(offs)

    def _finalize_chunk(self) -> None:
        if self._pos == 0:
            return
        ch, t, off = self._index_arrays()
        records = self._buf[: self._pos].tobytes()
        if self._compression == "zstd":
            data = self._codec.compress(records)  # type: ignore[attr-defined]
        elif self._compression == "lz4":
            data = self._codec.compress(records)  # type: ignore[attr-defined]
        else:
            data = records
        t_lo, t_hi = int(t.min()), int(t.max())
        comp = self._compression.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(data)
        chunk_start = self._offset
        self._write(_CHUNK_HEAD.pack(Opcode.CHUNK, length, t_lo, t_hi, len(records), zlib.crc32(records))
                    + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(data)))
        self._write(data)
        chunk_length = self._offset - chunk_start
        index_start = self._offset
        order = np.lexsort((t, ch))  # by channel, then log time (stable)
        ch_s, pairs = ch[order], np.stack((t[order], off[order]), axis=1).astype("<u8")
        bounds = np.flatnonzero(np.diff(ch_s)) + 1
        starts = np.concatenate(([0], bounds))
        ends = np.concatenate((bounds, [len(ch_s)]))
        offsets: dict[int, int] = {}
        parts: list[bytes] = []
        pos = index_start
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            body = pairs[a:b].tobytes()
            head = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(body), int(ch_s[a]), len(body))
            rec = head + body
            offsets[int(ch_s[a])] = pos
            pos += len(rec)
            parts.append(rec)
        self._write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=t_lo, message_end_time=t_hi, chunk_start_offset=chunk_start,
            chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=self._offset - index_start, compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(records)))
        self._pos = 0
        self._idx_ch.clear()
        self._idx_t.clear()
        self._idx_off.clear()
        self._single.clear()

    def flush(self) -> None:
        """Close the chunk in progress (if any) and flush the stream (no fsync)."""
        self._finalize_chunk()
        self._stream.flush()

    # ----------------------------------------------------------------- the end
    def finish(self) -> None:
        """The last chunk, DataEnd, the summary and the footer; does not close the stream."""
        self._finalize_chunk()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self._offset
        b = RecordBuilder()
        groups: list[SummaryOffset] = []

        def group(opcode: int, records: list[object]) -> None:
            start = b.count
            for r in records:
                r.write(b)  # type: ignore[attr-defined]
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                        group_length=b.count - start))

        stats = Statistics(
            message_count=self._n_messages, schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes), metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes), message_start_time=self._t_start,
            message_end_time=self._t_end, channel_message_counts=dict(self._counts))
        group(Opcode.SCHEMA, list(self._schemas))
        group(Opcode.CHANNEL, list(self._channels))
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, list(self._chunk_indexes))
        group(Opcode.ATTACHMENT_INDEX, list(self._attachment_indexes))
        group(Opcode.METADATA_INDEX, list(self._metadata_indexes))
        summary_offset_start = summary_start + b.count
        for g in groups:
            g.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, crc)
        self._write(summary)
        self._record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                            summary_crc=crc))
        self._write(MAGIC)
        self._stream.flush()
