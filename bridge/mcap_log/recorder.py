"""The MCAP recorder: a thin context manager over ``mcap.writer.Writer`` and a ``can.Listener``.

Every logging call (:meth:`Recorder.frame`, :meth:`~Recorder.sensor`, ...) only appends a small
tuple to a bounded in-memory queue and returns; a writer thread turns the tuples into protobuf
messages and writes them. A call never blocks and never raises into the caller: when the queue is
full (the writer fell behind) the message is dropped and counted in :attr:`Recorder.dropped`.

Scheduling: the writer thread polls its queue every 2 ms, and a caller that knows when it is idle
(the real-time controller, right after it sent its command) calls :meth:`Recorder.wake` so the writer
does its protobuf work then, not while that caller waits for its next frame; once hinted, the
writer's own poll slows to ``_HINTED_POLL_S``.

Crash safety: the file is written as ``PATH.part`` and renamed to ``PATH`` by :meth:`close`.
Chunks are small (``chunk_size``, default 32 KiB) and the writer also closes the chunk in progress
every ``flush_interval_s`` (default 0.1 s), so a recorder killed with SIGKILL loses at most about
that much data; :func:`bridge.mcap_log.recover` reads what survived.

Time base (:mod:`bridge.mcap_log.timebase`): every message carries the wall time
(``timestamp_ns``) and, where it can be derived, the simulated time (``sim_time_ns``). With
``time_base=TimeBase.lockstep(T)`` (the rig's lockstep runs) the MCAP log time is the simulated
time on the fixed epoch 2000-01-01T00:00:00Z (:data:`~bridge.mcap_log.timebase.SIM_EPOCH_NS`) and the
publish time is the wall time, so every MCAP viewer plots the dynamics at their true rate; with the
default (``TimeBase()``, or ``TimeBase.realtime(T)``) log and publish time are the wall time. The
``t_ns`` arguments of the logging calls are always wall time. The ``foxglove.Log`` ``timestamp`` of an
event is its log time. The metadata key ``time_base`` says which base a log uses.

Errors: an unwritable path or a full disk at open time raises :class:`LogInitializationError`
naming the path. An I/O error during the run stops the recorder, sets :attr:`Recorder.error`
(``Recorder.failed`` becomes True), calls ``on_error`` and logs one error; the caller is not
interrupted and later calls are counted as dropped.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import can
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from bridge._version import __version__
from bridge.files import fsync_dir, recording_state
from bridge.mcap_log import schemas as S
from bridge.mcap_log.errors import LogInitializationError, LogOperationError
from bridge.mcap_log.items import COMMAND, CTRL, CTRL_EVENT, EVENT, PLANT, RAW, SENSOR, STATUS, convert
from bridge.mcap_log.timebase import SimClock, TimeBase

if TYPE_CHECKING:
    from bridge.contract import Contract
    from bridge.vocab import ControllerEventKind

_log = logging.getLogger(__name__)

PART_SUFFIX = ".part"


def register_channels(writer: Writer) -> dict[str, int]:
    """Register every protobuf schema once and one channel per topic of ``schemas.TOPICS`` on a
    started ``writer``; returns ``{topic: channel id}``."""
    channels: dict[str, int] = {}
    schema_ids: dict[str, int] = {}
    for topic, cls in S.TOPICS.items():
        name = cls.DESCRIPTOR.full_name
        if name not in schema_ids:
            fds = build_file_descriptor_set(cls)
            schema_ids[name] = writer.register_schema(name=name, encoding="protobuf",
                                                      data=fds.SerializeToString())
        channels[topic] = writer.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf,
                                                  schema_id=schema_ids[name])
    return channels


def _keep_leftover(part_path: str) -> str | None:
    """Move a non-empty ``PATH.part`` left by an earlier, killed run aside to ``PATH.part.N`` (the
    first free N) so a new recording never truncates it (``mrhil record --recover`` can still salvage
    it). Returns the new name, or None when there was nothing to keep."""
    try:
        if os.path.getsize(part_path) == 0:
            return None
    except OSError:
        return None
    n = 1
    while os.path.exists(f"{part_path}.{n}"):
        n += 1
    kept = f"{part_path}.{n}"
    try:
        os.rename(part_path, kept)
    except OSError as err:
        raise LogInitializationError(
            f"{part_path!r} is left from an earlier run and cannot be moved aside ({err}); recover or "
            "remove it first (mrhil record --recover)") from err
    _log.warning("%r was left by an earlier run: kept as %r (mrhil record --recover can salvage it)",
                 part_path, kept)
    return kept
METADATA_NAME = "mrhil"
DBC_ATTACHMENT_NAME = "mrhil.dbc"
DBC_MEDIA_TYPE = "text/x-dbc"

# queue item kinds (bridge.mcap_log.items)
_RAW, _SENSOR, _COMMAND, _STATUS, _PLANT, _CTRL, _EVENT, _CTRL_EVENT = (
    RAW, SENSOR, COMMAND, STATUS, PLANT, CTRL, EVENT, CTRL_EVENT)

_POLL_S = 0.002  # writer poll period with no wake() hints
_HINTED_POLL_S = 0.02  # fallback poll once a caller has called wake()

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _metadata_strings(metadata: Mapping[str, Any] | None, time_base: TimeBase) -> dict[str, str]:
    out = {"software": "mrhil", "software_version": __version__, "created_unix_ns": str(time.time_ns()),
           "time_base": json.dumps(time_base.as_metadata(), sort_keys=True)}
    for key, value in (metadata or {}).items():
        out[str(key)] = value if isinstance(value, str) else json.dumps(value, default=str, sort_keys=True)
    return out


class Recorder(can.Listener):
    """Record raw CAN frames, decoded signals, plant/controller state and events to an MCAP file.

    Parameters
    ----------
    path:
        Final file name. Data go to ``path + ".part"`` until :meth:`close` renames it.
    contract:
        A :class:`bridge.contract.Contract` (or ``None``); its DBC is stored as the attachment
        ``mrhil.dbc`` so the log explains itself.
    metadata:
        Stored as the MCAP metadata record ``mrhil`` (configuration, gains, q, ...); non-string
        values are stored as JSON. The software version is added.
    queue_size:
        Bound of the in-memory queue, in messages.
    chunk_size:
        MCAP chunk size in bytes (uncompressed) before a chunk is closed.
    flush_interval_s:
        The chunk in progress is closed and the file flushed at least this often.
    listener_direction:
        Direction recorded for frames that arrive through ``can.Listener.on_message_received``.
    on_error:
        Called once, from the writer thread, with the exception that stopped the recorder.
    dbc_text:
        DBC source to attach instead of the contract's.
    blocking:
        For offline conversion only: a full queue makes the call wait instead of dropping.
    time_base:
        Which clock the MCAP log time is on and how simulated time is derived (default
        ``TimeBase()``: wall time; see the module docstring).

    Raises
    ------
    LogInitializationError
        The file cannot be created or the header cannot be written (the message names the path).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        contract: Contract | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        queue_size: int = 262_144,
        chunk_size: int = 32 * 1024,
        flush_interval_s: float = 0.1,
        compression: str = "zstd",
        listener_direction: str = "rx",
        on_error: Callable[[BaseException], None] | None = None,
        dbc_text: str | None = None,
        blocking: bool = False,
        time_base: TimeBase | None = None,
    ) -> None:
        if compression not in _COMPRESSION:
            raise LogInitializationError(f"compression {compression!r} is not one of {sorted(_COMPRESSION)}")
        if queue_size < 1:
            raise LogInitializationError(f"queue_size must be >= 1, got {queue_size!r}")
        self.path = os.fspath(path)
        self.part_path = self.path + PART_SUFFIX
        if os.path.isdir(self.path):  # the rename at close could never succeed
            raise LogInitializationError(f"{self.path!r} is a directory, not a file to record to; name one "
                                         "(e.g. DIR/run.mcap)")
        self._queue: deque[tuple[Any, ...]] = deque()
        self._queue_size = int(queue_size)
        self._flush_interval_s = float(flush_interval_s)
        self._listener_direction = listener_direction
        self._on_error = on_error
        self._blocking = bool(blocking)
        self.time_base = time_base if time_base is not None else TimeBase()
        self._clock = SimClock(self.time_base)  # the writer thread's only
        self._dropped = 0
        self._written = 0
        self._rejected = 0
        self._max_queue = 0
        self._closing = False
        self._stopped = False
        self._closed = False
        self._completed = False  # set once the file was finalized and renamed to PATH
        self._wake = threading.Event()
        self._hinted = False
        self.error: BaseException | None = None
        self.writer_cpu_s = 0.0  # CPU time of the writer thread, set when it ends
        self.first_rejection: str | None = None
        self.kept_leftover = _keep_leftover(self.part_path)  # a crashed run's PATH.part is never truncated
        try:
            self._stream = open(self.part_path, "wb")
        except OSError as err:
            raise LogInitializationError(f"cannot create MCAP log {self.part_path!r}: {err}") from err
        try:
            self._writer = Writer(self._stream, chunk_size=chunk_size, compression=_COMPRESSION[compression])
            self._writer.start(profile="x-mrhil", library=f"mrhil/{__version__}")  # a custom profile: x-
            self._channels: dict[str, int] = register_channels(self._writer)
            self._writer.add_metadata(METADATA_NAME, _metadata_strings(metadata, self.time_base))
            text = dbc_text if dbc_text is not None else (None if contract is None else contract.dbc_text)
            if text is not None:
                now = time.time_ns()
                log_time = self._clock.stamp(now, 0)[0]  # the run's start on the log's clock
                self._writer.add_attachment(now, log_time, DBC_ATTACHMENT_NAME, DBC_MEDIA_TYPE, text.encode())
            self._stream.flush()
            os.fsync(self._stream.fileno())
        except OSError as err:
            try:
                self._stream.close()
            except OSError:
                pass
            try:
                os.unlink(self.part_path)  # nothing worth keeping: no message was written yet
            except OSError:
                pass
            raise LogInitializationError(f"cannot write MCAP log {self.part_path!r}: {err}") from err
        self._thread = threading.Thread(target=self._run, name=f"mcap-recorder:{self.path}", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------- caller side (non-blocking)
    def _put(self, item: tuple[Any, ...]) -> None:
        q = self._queue
        if self._blocking:
            while len(q) >= self._queue_size and not self._stopped:
                time.sleep(0.001)
        if self._stopped or len(q) >= self._queue_size:
            self._dropped += 1
            return
        q.append(item)

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        """Queue a raw CAN frame; ``msg.timestamp`` (seconds) is the kernel timestamp recorded.

        A frame never stamped (``timestamp == 0``, python-can's default for a frame built to send)
        is stamped with ``time.time()`` now.
        """
        try:
            self._put(
                (
                    _RAW,
                    direction,
                    msg.timestamp or time.time(),
                    msg.arbitration_id,
                    msg.is_extended_id,
                    msg.dlc,
                    bytes(msg.data),
                    msg.is_fd,
                    msg.is_error_frame,
                    msg.is_remote_frame,
                    msg.bitrate_switch,
                    msg.error_state_indicator,
                    msg.channel,
                )
            )
        except Exception:
            self._dropped += 1

    def wake(self) -> None:
        """Hint that the caller is idle now: the writer thread writes what is queued straight away.

        Non-blocking and never raises; without hints the writer polls every 2 ms.
        """
        self._hinted = True
        self._wake.set()

    def sensor(self, t_ns: int, frame: Any) -> None:
        """Queue a decoded :class:`bridge.codec.SensorFrame` stamped ``t_ns``."""
        self._put((_SENSOR, t_ns, frame))

    def command(self, t_ns: int, frame: Any) -> None:
        """Queue a decoded :class:`bridge.codec.DamperCommandFrame` stamped ``t_ns``."""
        self._put((_COMMAND, t_ns, frame))

    def status(self, t_ns: int, frame: Any) -> None:
        """Queue a decoded :class:`bridge.codec.StatusFrame` stamped ``t_ns``."""
        self._put((_STATUS, t_ns, frame))

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        """Queue a plant state (fields of ``mrhil.PlantState``: step, y_m, z_mps, x_m, road_m, ...)."""
        self._put((_PLANT, t_ns, fields))

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        """Queue a controller state (fields of ``mrhil.ControllerState``: counter, y_m, z_mps, ...)."""
        self._put((_CTRL, t_ns, fields))

    def event(self, t_ns: int, level: Any, source: str, text: str) -> None:
        """Queue an event (``foxglove.Log``); ``level`` is a name (``"info"``) or a logging level."""
        self._put((_EVENT, t_ns, level, source, text))

    def controller_event(self, t_ns: int, kind: ControllerEventKind, counter: int, text: str) -> None:
        """Queue a typed controller event (``mrhil.ControllerEvent`` on ``/controller/events``).

        ``kind``: a :class:`bridge.vocab.ControllerEventKind`; ``counter``: the sensor sample counter
        it is about (e.g. the echo of a superseded output); ``t_ns``: ns since the Unix epoch.
        """
        self._put((_CTRL_EVENT, t_ns, kind, counter, text))

    # can.Listener
    def on_message_received(self, msg: can.Message) -> None:
        self.frame(msg, self._listener_direction)

    def on_error(self, exc: Exception) -> None:
        self.event(time.time_ns(), "error", "can.Notifier", f"{type(exc).__name__}: {exc}")

    def stop(self) -> None:
        self.close()

    # ----------------------------------------------------------------- status
    @property
    def dropped(self) -> int:
        """Messages dropped because the queue was full or the recorder had stopped."""
        return self._dropped

    @property
    def written(self) -> int:
        """Messages handed to the MCAP writer so far."""
        return self._written

    @property
    def rejected(self) -> int:
        """Messages the writer could not convert (bad field names or values); see ``first_rejection``."""
        return self._rejected

    @property
    def failed(self) -> bool:
        """True once an I/O error stopped the recorder (see :attr:`error`)."""
        return self.error is not None

    @property
    def queue_high_water(self) -> int:
        """Largest queue length the writer thread observed."""
        return self._max_queue

    # ----------------------------------------------------------------- writer thread
    def _convert(self, item: tuple[Any, ...]) -> tuple[str, int, int | None, Any]:
        """A queue item -> ``(topic, wall ns, simulated ns or None, protobuf)``
        (:func:`bridge.mcap_log.items.convert` on the writer thread's clock)."""
        return convert(item, self._clock)

    def _write_item(self, item: tuple[Any, ...]) -> None:
        try:
            topic, t_ns, sim, proto = self._convert(item)
            data = proto.SerializeToString()
        except Exception as err:  # a malformed call: count it, keep recording
            self._rejected += 1
            if self.first_rejection is None:
                self.first_rejection = f"{type(err).__name__}: {err}"
            return
        log_time, publish_time = self._clock.stamp(int(t_ns), sim)
        self._writer.add_message(self._channels[topic], log_time, data, publish_time)
        self._written += 1

    def _run(self) -> None:
        q = self._queue
        popleft = q.popleft
        wake = self._wake
        last_flush = time.monotonic()
        dirty = False
        try:
            while True:
                n = len(q)
                if n > self._max_queue:
                    self._max_queue = n
                while q:
                    self._write_item(popleft())
                    dirty = True
                now = time.monotonic()
                if dirty and now - last_flush >= self._flush_interval_s:
                    self._writer.flush()
                    last_flush = now
                    dirty = False
                if self._closing and not q:
                    break
                wake.wait(_HINTED_POLL_S if self._hinted else _POLL_S)
                wake.clear()
        except Exception as err:
            self._fail(err)
        finally:
            self.writer_cpu_s = time.thread_time()

    def _fail(self, err: BaseException) -> None:
        self._stopped = True
        self.error = LogOperationError(
            f"recording to {self.part_path!r} stopped: {type(err).__name__}: {err}; {self.disk_state()}")
        self.error.__cause__ = err
        self._queue.clear()
        try:  # best effort: the reason, in the log itself
            self._write_item((_EVENT, time.time_ns(), "error", "recorder", str(self.error)))
            self._writer.flush()
        except Exception:
            pass
        _log.error("recording to %r stopped: %s: %s", self.part_path, type(err).__name__, err)  # no claims
        if self._on_error is not None:
            try:
                self._on_error(self.error)
            except Exception:
                pass

    # ----------------------------------------------------------------- closing
    def close(self, timeout_s: float = 30.0) -> None:
        """Drain the queue, write the summary and footer, and rename ``PATH.part`` to ``PATH``.

        Never raises for a failure during the run: check :attr:`error`. If the writer thread does
        not drain within ``timeout_s`` the file is left as ``PATH.part`` and :attr:`error` is set.
        """
        if self._closed:
            return
        self._closed = True
        self._closing = True
        self._wake.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self._stopped = True
            self.error = LogOperationError(
                f"writer of {self.part_path!r} did not drain within {timeout_s} s; {self.disk_state()}")
            return
        if self.error is None:
            try:
                self._writer.finish()
                self._stream.flush()
                os.fsync(self._stream.fileno())
                self._stream.close()
                os.replace(self.part_path, self.path)
                self._completed = True
                fsync_dir(os.path.dirname(os.path.abspath(self.path)))  # the new name survives a power cut
            except OSError as err:
                self._fail(err)
        if self.error is not None:
            try:
                self._stream.close()
            except OSError:
                pass
        self._stopped = True

    def abort(self, timeout_s: float = 30.0) -> None:
        """Stop without finalizing: the queue is discarded, ``PATH.part`` removed, an earlier ``PATH``
        left as it was (a failed conversion, whose source is still there)."""
        if self._closed:
            return
        self._closed = True
        self._stopped = True
        self._queue.clear()
        self._closing = True
        self._wake.set()
        self._thread.join(timeout_s)
        try:
            self._stream.close()
        except OSError:
            pass
        try:
            os.unlink(self.part_path)
        except OSError:
            pass

    @property
    def completed(self) -> bool:
        """True once :meth:`close` finalized the file and renamed it to ``PATH`` (no error)."""
        return self._completed

    def disk_state(self) -> str:
        """What this recording left on disk, read from the file system now
        (:func:`bridge.files.recording_state`)."""
        return recording_state(self.path, self.part_path, self.completed)

    def outcome(self) -> str:
        """The last line a command prints about this recording, true at the moment it is called:
        ``"wrote PATH (N bytes)"``, else why it stopped (the cause) and :meth:`disk_state`."""
        if self.completed:
            return self.disk_state()
        cause = self.error.__cause__ if self.error is not None else None
        why = (f"{type(cause).__name__}: {cause}" if cause is not None
               else str(self.error) if self.error is not None else "not closed yet")
        return f"recording to {self.part_path!r} did not complete ({why}); {self.disk_state()}"

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> dict[str, Any]:
        """Counters: written, dropped, rejected, queue high-water mark, failed."""
        return {
            "written": self._written,
            "dropped": self._dropped,
            "rejected": self._rejected,
            "queue_high_water": self._max_queue,
            "writer_cpu_s": self.writer_cpu_s,
            "failed": self.failed,
            "error": None if self.error is None else str(self.error),
        }
