"""The control process's side of the recorder process: :class:`RecorderProcess`, a :class:`RecordSink`.

``RecorderProcess(path, contract, metadata, source="socketcan:can0")`` starts
``python -m bridge.mcap_log.recproc``, which opens its own socket on the bus and records every
frame, raw and decoded, with no help from this process. What only this process knows (controller
and plant states, events, typed controller events) is handed over through a pipe
(:mod:`bridge.mcap_log.handover`): each call packs one small record (``marshal``, ~1-2 us) into a
buffer, and the buffer goes out in one non-blocking ``write`` of at most ``PIPE_BUF`` bytes when the
caller hints it is idle (:meth:`RecorderProcess.wake`, which the control loop calls right after its
command went out), when it is full, or every ``handover_s``. No MCAP, protobuf or compression work
happens in this process, and a call never blocks: when the pipe is full (the recorder is stalled,
e.g. SIGSTOP) or gone (killed) the records are dropped and counted in :attr:`dropped`; once the
pipe takes data again the running count goes over as a LOSS record and the recorder writes it
into the file as an ``/events`` warning (and into the ``mrhil_recorder`` metadata at the end).

With ``source=None`` the process sees no bus: :meth:`frame` then hands raw frames over through the
pipe as well (decoded there), so a bus a second process cannot open still records out of process;
``frames="ignore"`` records states and events only. The decoded-signal calls (:meth:`sensor`,
:meth:`command`, :meth:`status`) are always ignored: the recorder decodes the frames itself.

Files: the parent creates ``PATH.part`` (so every open-time error is a
:class:`LogInitializationError` here, as with :class:`~bridge.mcap_log.Recorder`) and renames it to
``PATH`` once the recorder process reported the file finished and fsynced. Should this process
die without closing (killed, crashed), the recorder sees the pipe's end of file without the FINAL
record, writes an ``/events`` error saying so, finishes the file and renames it itself.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import can

from bridge.files import fsync_dir, recording_state
from bridge.mcap_log import handover as H
from bridge.mcap_log import items as I
from bridge.mcap_log.errors import LogInitializationError, LogOperationError
from bridge.mcap_log.recorder import _COMPRESSION, PART_SUFFIX, _keep_leftover, _metadata_strings
from bridge.mcap_log.rotate import check_rotation, part_path, remove_old_parts
from bridge.mcap_log.timebase import TimeBase

if TYPE_CHECKING:
    from bridge.codec import DamperCommandFrame, SensorFrame, StatusFrame
    from bridge.contract import Contract
    from bridge.mcap_log.recorder import Recorder
    from bridge.vocab import ControllerEventKind

__all__ = ["RecorderProcess", "open_recorder", "out_of_process_source", "recorder_cpus"]

_F_SETPIPE_SZ = 1031
_PIPE_BYTES = 1 << 20  # the default pipe-max-size: ~3,000 controller states of slack
_FLUSH_AT = H.PIPE_BUF - 512
_UDP_DEFAULT_GROUP = "239.74.163.2"  # python-can's udp_multicast DEFAULT_GROUP_IPv4


def _ids_of(contract: Contract | None, kinds: tuple[str, ...] | None) -> list[int] | None:
    """The frame ids of ``kinds`` (every corner) in ``contract``; None without kinds.

    Raises LogInitializationError for kinds without a contract or a kind the contract lacks."""
    if kinds is None:
        return None
    if contract is None:
        raise LogInitializationError(f"tx_kinds={kinds!r} needs a contract")
    ids = [m.frame_id for m in contract.by_frame_id.values() if m.kind in kinds]
    missing = set(kinds) - {m.kind for m in contract.by_frame_id.values()}
    if missing:
        raise LogInitializationError(f"tx_kinds: the contract has no {sorted(missing)} messages")
    return sorted(ids)


class RecorderProcess:
    """Record to ``path`` from a separate process (see the module docstring); a :class:`RecordSink`.

    source: ``"socketcan:IFACE"``, ``"frametap:127.0.0.1:PORT"`` (PORT 0: any; the real one is
    :attr:`source_address`), ``"udp_multicast:GROUP,port=PORT"`` (python-can's udp_multicast bus,
    joined by the recorder process; a sequence of them for several groups/ports) or None;
    can_filters: record only the frames these python-can filters match (error frames always);
    frames: ``"bus"`` (the default with a source: :meth:`frame` is
    ignored), ``"forward"`` (the default without one) or ``"ignore"``; decode: write the decoded
    signals too; handover_s: the longest a record waits in this process's buffer;
    start_timeout_s: how long to wait for the process to open its socket; pipe_bytes: the hand-over
    pipe's capacity (the kernel rounds it up to pages; default 1 MiB, the usual ``pipe-max-size``);
    tx_kinds: the message kinds this node sends (e.g. ``("DAMPER_CMD", "CTRL_STATUS")`` for a
    controller): a frame sent from this host is recorded as tx when it is one of them, else rx
    (None: every frame sent from this host is tx);
    rotate_bytes/rotate_s: split the log into ``STEM-000.mcap``, ``STEM-001.mcap``, ... as
    :class:`~bridge.mcap_log.rotate.RotatingRecorder` does (done in the recorder process; after
    :meth:`close`, :attr:`files` lists them and :attr:`path` is the last);
    cpu_affinity: the CPUs the recorder process may run on (:func:`recorder_cpus`: those the control
    loop is not pinned to), None: the parent's; sched: the process's scheduling policy, ``"idle"``
    (``SCHED_IDLE``, the default: any other task's wake-up preempts a recorder round at once) or
    ``"batch"`` (``SCHED_BATCH`` nice 10, the former default: a wake-up may wait up to a tick behind
    a round). What the process applied (policy, nice, CPUs) is :attr:`policy`.

    Raises
    ------
    LogInitializationError
        The file cannot be created, the source cannot be opened, or the process did not start
        (the message names the path or source and the cause).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        contract: Contract | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        source: str | Sequence[str] | None = None,
        frames: str | None = None,
        decode: bool = True,
        chunk_size: int = 32 * 1024,
        flush_interval_s: float = 0.1,
        compression: str = "zstd",
        time_base: TimeBase | None = None,
        handover_s: float = 0.01,
        start_timeout_s: float = 60.0,
        dbc_text: str | None = None,
        pipe_bytes: int = _PIPE_BYTES,
        rotate_bytes: int | None = None,
        rotate_s: float | None = None,
        tx_kinds: tuple[str, ...] | None = None,
        can_filters: Sequence[Mapping[str, Any]] | None = None,
        cpu_affinity: Sequence[int] | None = None,
        sched: str = H.RECORDER_SCHED[0],
    ) -> None:
        if sched not in H.RECORDER_SCHED:
            raise LogInitializationError(f"recorder process sched {sched!r} is not one of "
                                         f"{', '.join(H.RECORDER_SCHED)}")
        if compression not in _COMPRESSION:
            raise LogInitializationError(f"compression {compression!r} is not one of {sorted(_COMPRESSION)}")
        frames = frames or ("bus" if source else "forward")
        if frames not in ("bus", "forward", "ignore") or (frames == "bus" and not source):
            raise LogInitializationError(
                f"frames={frames!r} is not 'bus' (needs a source), 'forward' or 'ignore'")
        self.path = os.fspath(path)
        if os.path.isdir(self.path):
            raise LogInitializationError(f"{self.path!r} is a directory, not a file to record to; name one "
                                         "(e.g. DIR/run.mcap)")
        self.files: list[Path] = []
        rotation: dict[str, Any] = {}
        if rotate_bytes is not None or rotate_s is not None:  # a series of files (bridge.mcap_log.rotate)
            check_rotation(rotate_bytes, rotate_s)
            series = Path(self.path)
            remove_old_parts(series)
            self.path = os.fspath(part_path(series, 0))
            rotation = {"series": os.fspath(series), "rotate_bytes": rotate_bytes,
                        "rotate_s": None if rotate_s is None else float(rotate_s)}
        self.part_path = self.path + PART_SUFFIX
        self.time_base = time_base if time_base is not None else TimeBase()
        self._forward = frames == "forward"
        self._handover_s = float(handover_s)
        self._lock = threading.Lock()
        self._buf = bytearray()
        self._buf_n = 0
        self._last_flush = time.monotonic()
        self._dropped = 0
        self._sent = 0
        self._loss_reported = 0
        self._broken = False
        self._closed = False
        self._completed = False
        self.error: BaseException | None = None
        self.child_stats: dict[str, Any] = {}
        self._outbuf = b""
        self._keysets: dict[tuple[str, ...], int] = {}
        self.kept_leftover = _keep_leftover(self.part_path)
        text = dbc_text if dbc_text is not None else (None if contract is None else contract.dbc_text)
        cfg = {"dbc_text": text, "fd": bool(contract.fd) if contract is not None else False,
               "metadata": _metadata_strings(metadata, self.time_base),
               "time_base": self.time_base.as_metadata(), "source": source, "decode": bool(decode),
               "chunk_size": int(chunk_size), "flush_interval_s": float(flush_interval_s),
               "compression": compression, "part_path": self.part_path, **rotation,
               "tx_ids": _ids_of(contract, tx_kinds),
               "can_filters": None if can_filters is None else [dict(f) for f in can_filters],
               "cpu_affinity": None if cpu_affinity is None else sorted(int(c) for c in cpu_affinity),
               "sched": sched}
        self._pipe_bytes = int(pipe_bytes)
        self._proc, self._wfd, self._out = self._spawn(cfg)
        ready = self._read_line(float(start_timeout_s))
        if not ready.get("ready"):
            with contextlib.suppress(OSError):
                os.close(self._wfd)
            self._reap()
            self._unlink_part()
            why = ready.get("error", "it exited before it was ready")
            raise LogInitializationError(f"recorder process for {self.path!r} (source {source!r}) did not "
                                         f"start: {why}")
        self.source_address: str | None = ready.get("source")
        self.policy: str = str(ready.get("policy", ""))

    # ----------------------------------------------------------------- start
    def _spawn(self, cfg: dict[str, Any]) -> tuple[subprocess.Popen[bytes], int, IO[bytes]]:
        try:
            part_fd = os.open(self.part_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as err:
            raise LogInitializationError(f"cannot create MCAP log {self.part_path!r}: {err}") from err
        rfd, wfd = os.pipe()
        with contextlib.suppress(OSError):  # a bigger pipe: more slack before records are dropped
            fcntl.fcntl(wfd, _F_SETPIPE_SZ, self._pipe_bytes)
        os.set_blocking(wfd, False)
        cfg = {**cfg, "part_fd": part_fd, "state_fd": rfd}
        try:
            proc = subprocess.Popen([sys.executable, "-m", "bridge.mcap_log.recproc"], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, pass_fds=(part_fd, rfd), close_fds=True)
        except OSError as err:
            os.close(wfd)
            raise LogInitializationError(
                f"cannot start the recorder process for {self.path!r}: {err}") from err
        finally:
            os.close(part_fd)
            os.close(rfd)
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(json.dumps(cfg).encode() + b"\n")
        proc.stdin.close()
        return proc, wfd, proc.stdout

    def _read_line(self, timeout_s: float) -> dict[str, Any]:
        """The next JSON line of the process's stdout ({} on end of file or timeout)."""
        fd = self._out.fileno()
        deadline = time.monotonic() + timeout_s
        while True:
            line, sep, rest = self._outbuf.partition(b"\n")
            if sep:
                self._outbuf = rest
                try:
                    out = json.loads(line)
                except ValueError:
                    continue
                if isinstance(out, dict):
                    return out
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return {}
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                data = os.read(fd, 1 << 16)
                if not data:
                    return {}
                self._outbuf += data

    # ----------------------------------------------------------------- hand-over (never blocks)
    def _put(self, item: tuple[Any, ...]) -> None:
        try:
            rec = H.encode_record(item)
        except Exception:
            self._dropped += 1
            return
        with self._lock:
            if len(self._buf) + len(rec) > H.PIPE_BUF:
                self._write_locked()
            self._buf += rec
            self._buf_n += 1
            if len(self._buf) >= _FLUSH_AT or time.monotonic() - self._last_flush >= self._handover_s:
                self._write_locked()

    def _write_locked(self) -> None:
        self._last_flush = time.monotonic()
        if not self._buf:
            return
        if self._broken:
            self._dropped += self._buf_n
            self._keysets.clear()
        else:
            if self._dropped > self._loss_reported:  # the loss, in the file, once the pipe takes data
                loss = H.encode_record((H.LOSS, self._dropped))
                if len(loss) + len(self._buf) <= H.PIPE_BUF:
                    self._buf[:0] = loss
            try:
                os.write(self._wfd, self._buf)
                self._sent += self._buf_n
                self._loss_reported = max(self._loss_reported, self._dropped)
            except BlockingIOError:  # full: the recorder is behind or stopped
                self._dropped += self._buf_n
                self._keysets.clear()  # the names defined in this write are lost with it
            except OSError:  # EPIPE: the recorder is gone
                self._broken = True
                self._dropped += self._buf_n
        self._buf.clear()
        self._buf_n = 0

    def wake(self) -> None:
        """The caller is idle now: hand the buffered records over (one non-blocking write)."""
        if self._buf:
            with self._lock:
                self._write_locked()

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        """Forward a raw frame (``frames="forward"``); ignored when the recorder reads the bus itself."""
        if not self._forward:
            return
        try:
            self._put((I.RAW, direction, msg.timestamp or time.time(), msg.arbitration_id, msg.is_extended_id,
                       msg.dlc, bytes(msg.data), msg.is_fd, msg.is_error_frame, msg.is_remote_frame,
                       msg.bitrate_switch, msg.error_state_indicator,
                       None if msg.channel is None else str(msg.channel)))
        except Exception:
            self._dropped += 1

    def sensor(self, t_ns: int, frame: SensorFrame) -> None:
        """Ignored: the recorder process decodes the frames it records."""

    def command(self, t_ns: int, frame: DamperCommandFrame) -> None:
        """Ignored: the recorder process decodes the frames it records."""

    def status(self, t_ns: int, frame: StatusFrame) -> None:
        """Ignored: the recorder process decodes the frames it records."""

    def _put_fields(self, kind: int, t_ns: int, fields: dict[str, Any]) -> None:
        """A state as ``(kind, t_ns, keyset id, values)``: the field names go over once per set of
        names (a :data:`~bridge.mcap_log.handover.KEYS` record in the same write as its first use),
        which halves the packing of a controller state."""
        keys = tuple(fields)
        with self._lock:
            kid = self._keysets.get(keys)
            head = b""
            if kid is None:
                kid = self._keysets[keys] = len(self._keysets)
                head = H.encode_record((H.KEYS, kid, keys))
            try:
                rec = head + H.encode_record((kind, t_ns, kid, tuple(fields.values())))
            except Exception:
                self._dropped += 1
                self._keysets.pop(keys, None)
                return
            if len(self._buf) + len(rec) > H.PIPE_BUF:
                self._write_locked()
                if head == b"" and kid not in self._keysets.values():  # that write failed: define it again
                    kid = self._keysets[keys] = len(self._keysets)
                    rec = H.encode_record((H.KEYS, kid, keys)) + H.encode_record(
                        (kind, t_ns, kid, tuple(fields.values())))
            self._buf += rec
            self._buf_n += 1
            if len(self._buf) >= _FLUSH_AT or time.monotonic() - self._last_flush >= self._handover_s:
                self._write_locked()

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        """Hand over a plant state (fields of ``mrhil.PlantState``, SI)."""
        self._put_fields(I.PLANT, t_ns, fields)

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        """Hand over a controller state (fields of ``mrhil.ControllerState``, SI)."""
        self._put_fields(I.CTRL, t_ns, fields)

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        """Hand over a log event (``foxglove.Log``)."""
        self._put((I.EVENT, t_ns, level if isinstance(level, (str, int)) else str(level), source, str(text)))

    def controller_event(self, t_ns: int, kind: ControllerEventKind, counter: int, text: str) -> None:
        """Hand over a typed controller event (``mrhil.ControllerEvent``)."""
        self._put((I.CTRL_EVENT, t_ns, int(kind), int(counter), str(text)))

    # can.Listener-like
    def on_message_received(self, msg: can.Message) -> None:
        self.frame(msg, "rx")

    # ----------------------------------------------------------------- status
    @property
    def dropped(self) -> int:
        """Records this process could not hand over (pipe full or recorder gone)."""
        return self._dropped

    @property
    def written(self) -> int:
        """Records handed over to the recorder process."""
        return self._sent

    @property
    def failed(self) -> bool:
        return self.error is not None

    @property
    def completed(self) -> bool:
        """True once :meth:`close` renamed the finished file to ``PATH``."""
        return self._completed

    def alive(self) -> bool:
        """True while the recorder process runs (a stopped one included)."""
        return self._proc.poll() is None

    def stats(self) -> dict[str, Any]:
        """This side's counters and, after :meth:`close`, the recorder process's (``process``):
        frames seen and written, frames the kernel dropped (``socket_drops``), hand-over loss, CPU s."""
        return {"written": self._sent, "dropped": self._dropped, "failed": self.failed,
                "error": None if self.error is None else str(self.error), "process": dict(self.child_stats),
                "frames_lost": int(self.child_stats.get("socket_drops", 0)),
                "pid": self._proc.pid, "policy": self.policy}

    @property
    def pid(self) -> int:
        return self._proc.pid

    # ----------------------------------------------------------------- closing
    def _final_write(self, deadline: float) -> None:
        """The buffered records and the FINAL record, waiting for room until ``deadline`` (close only)."""
        with self._lock:
            self._write_locked()
            if self._broken:
                return
            final = H.encode_record((H.FINAL, {"dropped": self._dropped, "written": self._sent}))
            while time.monotonic() < deadline:
                _, ready, _ = select.select([], [self._wfd], [], max(0.0, deadline - time.monotonic()))
                if not ready:
                    break
                try:
                    os.write(self._wfd, final)
                    return
                except BlockingIOError:
                    continue
                except OSError:
                    return

    def close(self, timeout_s: float = 30.0) -> None:
        """Hand over the rest, let the recorder process finish the file, and rename it to ``PATH``.

        Never raises for a failure of the recording: check :attr:`error` (and :meth:`outcome`). A
        process still running after ``timeout_s`` (stopped, or hung) is killed and ``PATH.part``
        left for ``mrhil record --recover``."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + timeout_s
        self._final_write(deadline)
        os.close(self._wfd)  # end of file: the recorder finishes
        done = self._read_line(max(0.0, deadline - time.monotonic()))
        self._reap(max(0.1, deadline - time.monotonic()))
        if done.get("done"):
            self.child_stats = dict(done.get("stats") or {})
            self.files = [Path(f) for f in self.child_stats.get("files", [])]
            current = self.child_stats.get("current_part")
            if current and current != self.part_path:  # a rotated log: its last file
                self.part_path = str(current)
                self.path = self.part_path[: -len(PART_SUFFIX)]
            try:
                os.replace(self.part_path, self.path)
                self.files.append(Path(self.path))
                self._completed = True
                fsync_dir(os.path.dirname(os.path.abspath(self.path)))
            except OSError as err:
                self._set_error(f"cannot rename {self.part_path!r}: {err}", err)
        else:
            why = done.get("error") or f"the recorder process ended with {self._proc.returncode}"
            self._set_error(f"recording to {self.part_path!r} did not complete: {why}", None)

    def _set_error(self, text: str, cause: BaseException | None) -> None:
        self.error = LogOperationError(f"{text}; {self.disk_state()}")
        self.error.__cause__ = cause

    def _reap(self, timeout_s: float = 5.0) -> None:
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        with contextlib.suppress(OSError):
            self._out.close()

    def _unlink_part(self) -> None:
        with contextlib.suppress(OSError):
            os.unlink(self.part_path)

    def abort(self, timeout_s: float = 5.0) -> None:
        """Stop without a file: the process is killed and ``PATH.part`` removed."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            os.close(self._wfd)
        self._proc.kill()
        self._reap(timeout_s)
        self._unlink_part()

    def disk_state(self) -> str:
        """What this recording left on disk, read from the file system now."""
        return recording_state(self.path, self.part_path, self.completed)

    def outcome(self) -> str:
        """``"wrote PATH (N bytes)"``, else why it did not complete and what is on disk."""
        if self.completed:
            return self.disk_state()
        why = str(self.error) if self.error is not None else "not closed yet"
        return f"recording to {self.part_path!r} did not complete ({why})"

    def __enter__(self) -> RecorderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def out_of_process_source(interface: str, channel: str | None,
                          options: Mapping[str, Any] | None = None) -> str | None:
    """The recorder-process source that sees the bus ``interface``/``channel`` on its own socket
    (``"socketcan:CH"``; ``"udp_multicast:GROUP,port=P"`` for an IPv4 group, python-can's defaults
    where unset), or None where another process cannot (``virtual`` lives in one interpreter;
    vendor drivers such as pcan open a device once; IPv6 groups are recorded in-process)."""
    if interface == "socketcan" and channel:
        return f"socketcan:{channel}"
    if interface == "udp_multicast":
        from bridge.mcap_log.framesock import UDP_DEFAULT_PORT, parse_source

        port = (options or {}).get("port", UDP_DEFAULT_PORT)
        spec = f"udp_multicast:{channel or _UDP_DEFAULT_GROUP},port={port}"
        try:
            parse_source(spec)
        except ValueError:
            return None
        return spec
    return None


def recorder_cpus(loop_cpus: Sequence[int] | None, allowed: set[int] | None = None) -> tuple[int, ...] | None:
    """The CPUs for a recorder process beside a control loop pinned to ``loop_cpus``: the process's
    other CPUs (``allowed``, default ``os.sched_getaffinity(0)``), so that the recorder's rounds
    never run on the loop's CPU. None (the parent's CPUs) where the loop is not pinned or pinned to
    every allowed CPU (a one-CPU machine: nowhere else to go)."""
    if not loop_cpus:
        return None
    if allowed is None:
        try:
            allowed = os.sched_getaffinity(0)
        except (AttributeError, OSError):
            return None
    rest = sorted(set(allowed) - set(loop_cpus))
    return tuple(rest) or None


def open_recorder(
    path: str | os.PathLike[str],
    contract: Contract | None,
    metadata: Mapping[str, Any] | None = None,
    *,
    interface: str = "virtual",
    channel: str | None = None,
    options: Mapping[str, Any] | None = None,
    out_of_process: bool | None = None,
    time_base: TimeBase | None = None,
    rotate_bytes: int | None = None,
    rotate_s: float | None = None,
    tx_kinds: tuple[str, ...] | None = None,
    cpu_affinity: Sequence[int] | None = None,
) -> RecorderProcess | Recorder:
    """The recorder a control process should use for a bus: a :class:`RecorderProcess` reading the
    bus on its own socket where another process can see it (``out_of_process=None``: SocketCAN,
    udp_multicast; ``options`` the bus's, for a udp port),
    else the in-process :class:`~bridge.mcap_log.Recorder` (a ``virtual`` bus, lockstep runs).
    ``out_of_process=True`` forces the process (frames forwarded through the pipe where it cannot
    see the bus); ``False`` forces the in-process recorder. ``rotate_bytes``/``rotate_s`` split the
    log into a series (:mod:`bridge.mcap_log.rotate`) in either; ``tx_kinds`` as for
    :class:`RecorderProcess` (the in-process recorder is told the direction per frame);
    ``cpu_affinity`` the recorder process's CPUs (the in-process recorder shares the loop's).
    Raises :class:`LogInitializationError`."""
    from bridge.mcap_log.recorder import Recorder
    from bridge.mcap_log.rotate import RotatingRecorder

    source = out_of_process_source(interface, channel, options)
    if out_of_process is None:
        out_of_process = source is not None
    if out_of_process:
        return RecorderProcess(path, contract, metadata, source=source, time_base=time_base,
                               rotate_bytes=rotate_bytes, rotate_s=rotate_s, tx_kinds=tx_kinds,
                               cpu_affinity=cpu_affinity)
    if rotate_bytes is not None or rotate_s is not None:
        return RotatingRecorder(path, contract, metadata, rotate_bytes=rotate_bytes, rotate_s=rotate_s,
                                time_base=time_base)
    return Recorder(path, contract, metadata, time_base=time_base)
