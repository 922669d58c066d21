"""Read mrhil MCAP logs back as typed, decoded messages.

:class:`LogReader` uses the MCAP summary (index) when the file is complete and falls back to the
record-by-record scan of :mod:`bridge.mcap_log.recover` when it is not (no footer: the recorder
was killed) or when one of its chunks is damaged (checked once, at open: every indexed chunk must
decompress and pass its CRC), so a damaged log reads as far as it survived, damaged chunks skipped
and counted (``scan_stats.damaged_chunks``); :attr:`LogReader.complete` says which.

Untrusted input: a topic of mrhil's (``/can/rx``, ``/plant/state``, ...) carrying another schema (a
foreign MCAP), a log time beyond int64 nanoseconds (after 2262: no clock wrote it) and parser
failures raise :class:`LogOperationError` naming the file and the problem.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import can
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap_protobuf.decoder import DecoderFactory

from bridge.mcap_log import schemas as S
from bridge.mcap_log.errors import LogError, LogInitializationError, LogOperationError
from bridge.mcap_log.recorder import DBC_ATTACHMENT_NAME, METADATA_NAME
from bridge.mcap_log.recover import MAGIC, ScanStats, parse_record, scan
from bridge.vocab import ControllerEventKind

MAX_LOG_TIME_NS = 2**63 - 1
"""Largest log time read (int64 ns, 2262-04-11): MCAP allows uint64, but no clock wrote more."""
_RECORD_HEADER = struct.Struct("<BQ")


@dataclass(frozen=True)
class LogMessage:
    """One decoded message: ``message`` is the protobuf object (e.g. ``mrhil.CanFrame``)."""

    topic: str
    log_time_ns: int
    schema_name: str
    message: Any


@dataclass(frozen=True, slots=True)
class ControllerEventRecord:
    """One typed controller event read back (``mrhil.ControllerEvent`` on ``/controller/events``).

    ``t_ns``: ns since the Unix epoch; ``counter``: the sensor sample counter it is about.
    """

    t_ns: int
    kind: ControllerEventKind
    counter: int
    text: str


def to_can_message(frame: Any) -> can.Message:
    """Turn an ``mrhil.CanFrame`` back into a ``can.Message`` (timestamp in seconds)."""
    return can.Message(
        timestamp=frame.timestamp_ns / 1e9,
        arbitration_id=frame.id,
        is_extended_id=frame.is_extended,
        is_remote_frame=frame.is_remote,
        is_error_frame=frame.is_error,
        channel=frame.channel or None,
        dlc=frame.dlc,
        data=bytes(frame.data),
        is_fd=frame.is_fd,
        is_rx=frame.direction != S.Direction.Value("TX"),
        bitrate_switch=frame.bitrate_switch,
        error_state_indicator=frame.error_state_indicator,
        check=False,
    )


class LogReader:
    """Iterate the messages, metadata and attachments of an MCAP log.

    Raises
    ------
    LogInitializationError
        ``path`` cannot be opened or is not an MCAP file (the message names it).
    LogOperationError
        while iterating: the file is damaged (a corrupt record, chunk or message, an absurd length,
        a dangling schema/channel id) or a topic carries a schema other than mrhil's; the message
        names the file and the problem (the MCAP library's own exception is chained as the cause).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        try:
            self._fh = open(self.path, "rb")
        except OSError as err:
            raise LogInitializationError(f"cannot read MCAP log {self.path!r}: {err}") from err
        head = self._fh.read(len(MAGIC))
        if head != MAGIC:
            self._fh.close()
            raise LogInitializationError(f"{self.path!r} is not an MCAP file (bad or missing magic)")
        self._fh.seek(0)
        self._reader = make_reader(self._fh)
        self.complete = self._has_summary() and self._chunks_intact()
        self.scan_stats: ScanStats | None = None
        self._decoders: dict[int, Any] = {}
        self._factory = DecoderFactory()

    def _has_summary(self) -> bool:
        try:
            self._fh.seek(-len(MAGIC), os.SEEK_END)
            if self._fh.read(len(MAGIC)) != MAGIC:
                return False
            return self._reader.get_summary() is not None
        except Exception:
            return False

    def _chunks_intact(self) -> bool:
        """Every chunk the summary indexes is where it says, decompresses and passes its CRC (a
        damaged one makes the reader scan the file instead, skipping it)."""
        try:
            summary = self._reader.get_summary()
            for idx in summary.chunk_indexes if summary is not None else ():
                self._fh.seek(idx.chunk_start_offset)
                op, length = _RECORD_HEADER.unpack(self._fh.read(_RECORD_HEADER.size))
                if op != Opcode.CHUNK or length + _RECORD_HEADER.size != idx.chunk_length:
                    return False
                breakup_chunk(parse_record(op, self._fh.read(length)), validate_crc=True)
        except Exception:  # struct.error, zstd/lz4 errors, a CRC mismatch, an absurd length
            return False
        return True

    # ------------------------------------------------------------------ decoding
    def _damaged(self, err: Exception, what: str = "") -> LogOperationError:
        """The typed error for a failure of the MCAP/protobuf parsers on this (untrusted) file."""
        where = f" ({what})" if what else ""
        return LogOperationError(f"{self.path!r} is damaged{where}: {type(err).__name__}: {err}")

    def _decode(self, schema: Schema | None, data: bytes) -> Any:
        if schema is None:
            return bytes(data)
        try:
            dec = self._decoders.get(schema.id)
            if dec is None:
                cls = S.CLASSES_BY_NAME.get(schema.name)
                if cls is not None and schema.encoding == "protobuf":
                    dec = cls.FromString
                else:
                    factory_dec = self._factory.decoder_for("protobuf", schema)
                    dec = factory_dec if factory_dec is not None else bytes
                self._decoders[schema.id] = dec
            return dec(data)
        except Exception as err:  # DecodeError, McapError (a schema missing from its descriptor set)
            raise self._damaged(err, f"a {schema.name!r} message") from err

    def _typed(self, it: Iterator[Any]) -> Iterator[Any]:
        """``it`` with any parser failure turned into :class:`LogOperationError`."""
        try:
            yield from it
        except LogError:
            raise
        except Exception as err:  # EndOfFile, struct.error, zstd/lz4, KeyError, MemoryError, ...
            raise self._damaged(err) from err

    def _scan_records(self) -> Iterator[Any]:
        self.scan_stats = ScanStats()
        yield from scan(self.path, self.scan_stats)

    def _raw(
        self, topics: Iterable[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        wanted = None if topics is None else set(topics)
        if self.complete:
            yield from self._typed(self._reader.iter_messages(
                topics=None if wanted is None else list(wanted),
                start_time=start_ns,
                end_time=end_ns,
                log_time_order=True,
            ))
            return
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records = 0
        for rec in self._typed(self._scan_records()):
            records += 1
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or (wanted is not None and ch.topic not in wanted):
                    continue
                if start_ns is not None and rec.log_time < start_ns:
                    continue
                if end_ns is not None and rec.log_time >= end_ns:
                    continue
                yield schemas.get(ch.schema_id), ch, rec
        st = self.scan_stats
        garbage = 0 if st is None else st.skipped_bytes + st.truncated_tail_bytes
        if not records and garbage:
            raise LogOperationError(f"{self.path!r} holds no readable MCAP record: {garbage} bytes of "
                                    "garbage after its magic")

    # ------------------------------------------------------------------ public API
    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[LogMessage]:
        """Decoded messages in log-time order (file order for a damaged log); ``end_ns`` exclusive.

        Raises LogOperationError for a damaged or foreign file (see the module docstring)."""
        for schema, channel, msg in self._raw(topics, start_ns, end_ns):
            if msg.log_time > MAX_LOG_TIME_NS:
                raise LogOperationError(f"{self.path!r}: a message on {channel.topic} has the absurd log "
                                        f"time {msg.log_time} ns (beyond 2262, int64): not a usable log")
            decoded = self._decode(schema, msg.data)
            expected = S.TOPICS.get(channel.topic)
            if expected is not None and not isinstance(decoded, expected):
                name = "no schema" if schema is None else schema.name
                raise LogOperationError(f"{self.path!r}: {channel.topic} carries {name!r} messages, not "
                                        f"{expected.DESCRIPTOR.full_name}: a foreign MCAP, not an mrhil log")
            yield LogMessage(
                topic=channel.topic,
                log_time_ns=msg.log_time,
                schema_name="" if schema is None else schema.name,
                message=decoded,
            )

    __iter__ = messages

    def frames(
        self,
        directions: Iterable[str] = ("rx", "tx"),
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[str, can.Message]]:
        """Raw CAN frames as ``(direction, can.Message)`` in log-time order."""
        topics = [S.TOPIC_CAN_RX if d == "rx" else S.TOPIC_CAN_TX for d in directions]
        for m in self.messages(topics, start_ns, end_ns):
            if not isinstance(m.message, S.CanFrame):
                raise LogOperationError(f"{self.path!r}: {m.topic} carries {m.schema_name or 'no schema'!r} "
                                        "messages, not mrhil.CanFrame")
            yield ("tx" if m.topic == S.TOPIC_CAN_TX else "rx"), to_can_message(m.message)

    def controller_events(
        self, kinds: Iterable[ControllerEventKind] | None = None
    ) -> Iterator[ControllerEventRecord]:
        """Typed controller events in log-time order, optionally only those of ``kinds``.

        An event whose kind this version does not know (written by a newer one) is skipped.
        """
        wanted = None if kinds is None else {int(k) for k in kinds}
        known = {int(k) for k in ControllerEventKind}
        for m in self.messages([S.TOPIC_CONTROLLER_EVENTS]):
            ev = m.message
            if not isinstance(ev, S.ControllerEvent):
                raise LogOperationError(f"{self.path!r}: {m.topic} carries {m.schema_name or 'no schema'!r} "
                                        "messages, not mrhil.ControllerEvent")
            if ev.kind not in known or (wanted is not None and ev.kind not in wanted):
                continue
            yield ControllerEventRecord(
                int(ev.timestamp_ns), ControllerEventKind(ev.kind), int(ev.counter), ev.text
            )

    def _records(self, kind: type) -> Iterator[Any]:
        if self.complete:
            it = self._reader.iter_metadata() if kind is Metadata else self._reader.iter_attachments()
            yield from self._typed(it)
        else:
            for rec in self._typed(scan(self.path)):
                if isinstance(rec, kind):
                    yield rec

    def metadata(self) -> dict[str, dict[str, str]]:
        """``{record name: {key: value}}`` of every metadata record."""
        return {m.name: dict(m.metadata) for m in self._records(Metadata)}

    def run_metadata(self) -> dict[str, str]:
        """The ``mrhil`` metadata record written by :class:`~bridge.mcap_log.Recorder` (empty if none)."""
        return self.metadata().get(METADATA_NAME, {})

    def attachments(self) -> list[Attachment]:
        """Every attachment record (name, media_type, data, ...)."""
        return list(self._records(Attachment))

    def dbc_text(self) -> str | None:
        """The DBC stored with the log, or None."""
        for att in self._records(Attachment):
            if att.name == DBC_ATTACHMENT_NAME:
                return bytes(att.data).decode("utf-8", errors="replace")
        return None

    def topics(self) -> dict[str, int]:
        """``{topic: message count}`` (from the summary statistics, or by counting)."""
        if self.complete:
            summary = self._reader.get_summary()
            if summary is not None and summary.statistics is not None:
                counts = summary.statistics.channel_message_counts
                return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}
        out: dict[str, int] = {}
        for m in self._raw(None, None, None):
            out[m[1].topic] = out.get(m[1].topic, 0) + 1
        return out

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_log(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[LogMessage]:
    """Iterate the decoded messages of ``path`` (see :meth:`LogReader.messages`)."""
    with LogReader(path) as reader:
        yield from reader.messages(topics, start_ns, end_ns)
