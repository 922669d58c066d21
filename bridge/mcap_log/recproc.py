"""The recorder process: ``python -m bridge.mcap_log.recproc`` (started by
:class:`bridge.mcap_log.procsink.RecorderProcess`, never by hand).

It reads the bus on its own socket (:mod:`bridge.mcap_log.framesock`: SocketCAN, or a loopback
frame tap), decodes the frames itself with the contract's :class:`~bridge.codec.Decoder`, and takes
the control process's states and events from a pipe (:mod:`bridge.mcap_log.handover`); it writes the
MCAP file the in-process :class:`~bridge.mcap_log.Recorder` writes (same topics, schemas, metadata
and DBC attachment), with :class:`~bridge.mcap_log.bulkwriter.BulkWriter` and the numba kernel of
:mod:`bridge.mcap_log.protobulk` for the frames.

Protocol with the parent: one JSON line of configuration on stdin; the file to write is an open
descriptor (``part_fd``, the parent created ``PATH.part``) and the hand-over pipe another
(``state_fd``); the process answers one JSON line ``{"ready": ..., "source": ADDRESS}`` on stdout
once its socket is open, and ``{"done": true, "stats": {...}}`` after the file is finished. It ends
when the pipe reaches end of file (the parent closed it, or died: then it renames the finished file
itself), or 2 s after a SIGTERM; SIGINT
is ignored (a terminal's Ctrl-C reaches the whole process group: the parent decides when to stop).

Loop: every ``_ROUND_S`` (50 ms at most) it drains the socket (``recvmmsg`` into the rows of a numpy
buffer, :mod:`bridge.mcap_log.mmsg`; no ``can.Message``), drains the pipe, decodes
(:mod:`bridge.mcap_log.bulkdecode`) and encodes the batch in bulk and appends it to the chunk in
progress; the chunk is closed every ``flush_interval_s`` or ``chunk_size`` bytes. Rounds, not a
wake-up per frame: the per-round cost is paid once for a few hundred frames.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import resource
import signal
import socket
import struct
import sys
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from bridge.mcap_log import handover as H
from bridge.mcap_log import items as I
from bridge.mcap_log.framebatch import FrameBatch
from bridge.mcap_log.timebase import SimClock, TimeBase

if TYPE_CHECKING:
    from bridge.mcap_log.bulkwriter import BulkWriter
    from bridge.mcap_log.framesock import FrameSocket

_ROUND_S = 0.05  # one drain/encode round every 50 ms at most (shorter when the socket buffer is small)
_MIN_ROUND_S = 0.002
_TERM_GRACE_S = 2.0
_ORPHAN_WAIT_S = 2.0  # after the pipe's end of file without a FINAL record: is the parent gone?
_LINK_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO})
_REOPEN_POLL_S = 0.1  # how often a gone interface is looked for
_FRAME_TRUESIZE = 1024  # bytes of receive buffer one frame takes in the kernel (skb overhead), about


def _sys_cpu() -> float:
    """CPU seconds this process spent in the kernel (system calls: recvmmsg, write)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_stime


class RecorderCore:
    """The writer side of the recorder process (see the module docstring).

    cfg: the parent's configuration (path, dbc_text, fd, metadata strings, time_base, source,
    decode, chunk_size, flush_interval_s, compression, state_fd, part_fd).
    Raises OSError (socket, file) and ValueError (a bad source) while opening.
    """

    def __init__(self, cfg: dict[str, Any]) -> None:
        from bridge._version import __version__
        from bridge.mcap_log.bulkwriter import BulkWriter
        from bridge.mcap_log.recorder import (
            DBC_ATTACHMENT_NAME,
            DBC_MEDIA_TYPE,
            METADATA_NAME,
            register_channels,
        )

        self.cfg = cfg
        self._version = __version__
        self._register = register_channels
        self._dbc_names = (DBC_ATTACHMENT_NAME, DBC_MEDIA_TYPE, METADATA_NAME)
        self._bulk_writer = BulkWriter
        base = TimeBase.from_metadata(cfg.get("time_base")) or TimeBase()
        self.clock = SimClock(base)
        text = cfg.get("dbc_text")
        series = cfg.get("series")
        self.series = None if series is None else Path(series)
        self.rotate_bytes: int | None = cfg.get("rotate_bytes")
        self.rotate_s: float | None = cfg.get("rotate_s")
        self.index = 0
        self.files: list[str] = []
        self.part = str(cfg.get("part_path", ""))
        self.stream, self.writer, self.channels = self._open_file(
            os.fdopen(int(cfg["part_fd"]), "wb", buffering=1 << 16), 0)
        decoder = None
        if cfg.get("decode", True) and text is not None:
            from bridge.contract import load_contract
            from bridge.mcap_log.bulkdecode import BulkDecoder

            decoder = BulkDecoder(load_contract(dbc_text=text, fd=bool(cfg.get("fd", False))))
        self.sources = _open_sources(cfg.get("source"), cfg.get("can_filters"))
        self.source = self.sources[0] if self.sources else None  # socketcan, frametap: the only one
        self._udp_filters = _udp_filters(cfg.get("can_filters"))
        self._udp_ovfl = [0] * len(self.sources)
        self.bad_datagrams = 0
        self.link_losses = 0  # outages of the link (one per loss, however long)
        channel = self.source.channel if self.source is not None else ""
        self.buffer_frames = 0  # frames the smallest receive buffer holds, about
        if self.sources:
            rcvbuf = min(s.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) for s in self.sources)
            self.buffer_frames = rcvbuf // _FRAME_TRUESIZE
        tx_ids = cfg.get("tx_ids")
        self.batch = FrameBatch(self.writer, self.channels, self.clock, decoder, channel,
                                tx_ids=None if tx_ids is None else [int(i) for i in tx_ids])
        self.batch.warm_up()
        self.state_fd = int(cfg["state_fd"])
        os.set_blocking(self.state_fd, False)
        self.pending = bytearray()
        self.states_written = 0
        self.rejected = 0
        self.bad_records = 0
        self.client_lost = 0
        self.client_final: dict[str, Any] = {}
        self.keysets: dict[int, tuple[str, ...]] = {}
        self.socket_drops = 0
        self.eof = False
        self.term_at: float | None = None
        self._ovfl_seen = 0
        self._link_lost = False  # a link error was recorded and no frame arrived since
        self._gone_since: float | None = None  # the interface was unregistered: the socket is closed
        self._last_look = 0.0
        self.t_start = time.monotonic()
        self.cpu_ready = time.process_time()  # CPU time spent starting (imports, numba cache, DBC)
        self.sys_ready = _sys_cpu()

    @property
    def address(self) -> str | None:
        """The source's address (a tap's real port once bound), None without a source."""
        return None if self.source is None else self.source.address

    # ----------------------------------------------------------------- one round
    def _drain_socket(self) -> None:
        src = self.source
        if src is None:
            return
        if src.msgpack:
            self._drain_udp()
            return
        if self._gone_since is not None and not self._reopen():
            return
        src = self.source
        assert src is not None
        before = self.batch.frames_seen + self.batch.pending
        try:
            ovfl = self.batch.drain(src.sock, src.direction_in_frame)
        except OSError as err:
            self._link_error(err)
            return
        if self._link_lost and self.batch.frames_seen + self.batch.pending > before:
            self._link_lost = False
            self._event("info", f"recorder: link back on {src.channel} (frames arrive again)")
        if ovfl > self._ovfl_seen:  # SO_RXQ_OVFL: the kernel's running count of frames it dropped
            lost = ovfl - self._ovfl_seen
            self._ovfl_seen = ovfl
            self.socket_drops += lost
            self._event("warning", f"recorder: the kernel dropped {lost} frames of {src.address} "
                                   f"(receive buffer full; {self.socket_drops} in all)")

    def _drain_udp(self) -> None:
        """Every udp_multicast socket (python-can datagrams): frames, kernel drops, bad datagrams."""
        for i, src in enumerate(self.sources):
            ovfl, bad = self.batch.drain_udp(src.sock, self._udp_filters)
            self.bad_datagrams += bad
            if ovfl > self._udp_ovfl[i]:
                lost = ovfl - self._udp_ovfl[i]
                self._udp_ovfl[i] = ovfl
                self.socket_drops += lost
                self._event("warning", f"recorder: the kernel dropped {lost} datagrams of {src.address} "
                                       f"(receive buffer full; {self.socket_drops} in all)")

    def _link_error(self, err: OSError) -> None:
        """A receive error of the frame socket: the link down (ENETDOWN: the socket stays and hears
        again once the interface is up) or the interface gone (ENODEV/ENXIO: a new socket once an
        interface of that name exists again); recorded once per outage. Anything else is raised."""
        from bridge.reopen import GONE_ERRNOS

        if err.errno not in _LINK_ERRNOS:
            raise err
        src = self.source
        assert src is not None
        if not self._link_lost:
            self._link_lost = True
            self.link_losses += 1
            self._event("warning", f"recorder: link lost on {src.channel}: {err}")
        if err.errno in GONE_ERRNOS:
            src.sock.close()
            self._gone_since = time.monotonic()

    def _reopen(self) -> bool:
        """Look for the gone interface (every ``_REOPEN_POLL_S``) and open a new socket on it."""
        from bridge.mcap_log.framesock import open_frame_socket, parse_source
        from bridge.reopen import interface_exists

        now = time.monotonic()
        if now - self._last_look < _REOPEN_POLL_S:
            return False
        self._last_look = now
        src = self.source
        assert src is not None
        if not interface_exists(src.channel):
            return False
        try:
            self.source = open_frame_socket(parse_source(str(self.cfg["source"])),
                                            self.cfg.get("can_filters"))
            self.sources = [self.source]
        except OSError:
            return False  # there, but not up yet: the next look
        self.batch.forget_socket()
        self._gone_since = None
        self._event("info", f"recorder: interface {src.channel} is back: a new socket")
        return True

    def _drain_pipe(self) -> None:
        while True:
            try:
                data = os.read(self.state_fd, 1 << 16)
            except BlockingIOError:
                return
            if not data:
                self.eof = True
                return
            self.pending += data
            items, used, bad = H.decode_records(self.pending)
            del self.pending[:used]
            self.bad_records += bad
            for item in items:
                self._item(item)

    def _item(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == I.RAW:
            self.batch.add_forwarded(item)
            return
        if kind == H.LOSS:
            total = int(item[1])
            if total > self.client_lost:
                self._event("warning", f"recorder: {total - self.client_lost} records of the control "
                                       f"process were lost (hand-over channel full: recorder stalled; "
                                       f"{total} in all)")
                self.client_lost = total
            return
        if kind == H.FINAL:
            self.client_final = dict(item[1])
            self.client_lost = max(self.client_lost, int(self.client_final.get("dropped", 0)))
            return
        if kind == H.KEYS:
            self.keysets[int(item[1])] = tuple(item[2])
            return
        if kind in (I.SENSOR, I.COMMAND, I.STATUS):
            return  # decoded from the bus here, never handed over
        if kind in (I.CTRL, I.PLANT) and len(item) == 4:  # (kind, t_ns, keyset id, values)
            keys = self.keysets.get(item[2])
            if keys is None or len(keys) != len(item[3]):
                self.bad_records += 1
                return
            item = (kind, item[1], dict(zip(keys, item[3], strict=True)))
        self.batch.process()  # what came before this state is written first (the sim-time map)
        self._write_item(item)

    def _write_item(self, item: tuple[Any, ...]) -> None:
        try:
            topic, t_ns, sim, proto = I.convert(item, self.clock)
            data = proto.SerializeToString()
        except Exception:  # a malformed call: counted, recording goes on
            self.rejected += 1
            return
        log_time, publish_time = self.clock.stamp(int(t_ns), sim)
        self.writer.add_message(self.channels[topic], log_time, data, publish_time)
        self.states_written += 1

    def _event(self, level: str, text: str) -> None:
        self._write_item((I.EVENT, time.time_ns(), level, "recorder", text))

    def _round_s(self, frames: int, elapsed_s: float) -> float:
        """The wait before the next round: ``_ROUND_S``, shorter when the socket's receive buffer
        would be more than a quarter full by then at the rate just seen (a SocketCAN socket
        without CAP_NET_ADMIN gets ``rmem_max``, ~200 KiB: a few hundred frames)."""
        if frames <= 0 or elapsed_s <= 0 or self.buffer_frames <= 0:
            return _ROUND_S
        rate = frames / elapsed_s
        return max(_MIN_ROUND_S, min(_ROUND_S, 0.25 * self.buffer_frames / rate))

    def run(self) -> None:
        """Rounds until the pipe's end of file (or the SIGTERM grace ends)."""
        flush_s = float(self.cfg["flush_interval_s"])
        last_flush = last_round = time.monotonic()
        while True:
            t0 = time.monotonic()
            seen = self.batch.frames_seen + self.batch.pending
            self._drain_socket()
            self._drain_pipe()
            frames = self.batch.frames_seen + self.batch.pending - seen
            self.batch.process()
            if t0 - last_flush >= flush_s:
                self.writer.flush()
                last_flush = t0
            if not self.eof and self._rotation_due():
                self._rotate()
            if self.eof or (self.term_at is not None and t0 >= self.term_at):
                self._drain_socket()
                self.batch.process()
                return
            wait = self._round_s(frames, t0 - last_round)
            last_round = t0
            rest = wait - (time.monotonic() - t0)
            if rest > 0:
                time.sleep(rest)

    def stats(self) -> dict[str, Any]:
        """Counters of the run: frames seen/written, decoded, lost (kernel, hand-over), CPU."""
        b = self.batch
        return {
            "frames_seen": b.frames_seen, "raw_written": b.raw_written, "decoded_written": b.decoded_written,
            "decode_rejected": b.decode_rejected,
            "decode_rejects": {} if b.decoder is None else b.decoder.reject_counts(),
            "states_written": self.states_written,
            "rejected": self.rejected, "bad_records": self.bad_records, "socket_drops": self.socket_drops,
            "bad_datagrams": self.bad_datagrams, "link_losses": self.link_losses,
            "handover_lost": self.client_lost, "client": self.client_final,
            "socket_buffer_frames": self.buffer_frames,
            "cpu_s": time.process_time(), "cpu_run_s": time.process_time() - self.cpu_ready,
            "cpu_sys_run_s": _sys_cpu() - self.sys_ready,
            "bytes": self.writer.bytes_written, "files": list(self.files), "current_part": self.part,
        }

    def _open_file(self, stream: IO[bytes], index: int) -> tuple[IO[bytes], BulkWriter, dict[str, int]]:
        """Header, schemas, channels, the metadata record (with ``rotation`` when the log is split)
        and the DBC attachment of file ``index``."""
        attachment, media, meta_name = self._dbc_names
        writer = self._bulk_writer(stream, chunk_size=int(self.cfg["chunk_size"]),
                                   compression=self.cfg["compression"])
        writer.start(profile="x-mrhil", library=f"mrhil/{self._version}")
        channels: dict[str, int] = self._register(writer)  # type: ignore[arg-type]
        meta = dict(self.cfg["metadata"])
        if self.series is not None:
            from bridge.mcap_log.rotate import rotation_entry

            entry = rotation_entry(self.series, index, self.rotate_bytes, self.rotate_s)
            meta["rotation"] = json.dumps(entry, default=str, sort_keys=True)
        writer.add_metadata(meta_name, meta)
        text = self.cfg.get("dbc_text")
        if text is not None:
            now = time.time_ns()
            writer.add_attachment(now, self.clock.stamp(now, self.clock.at_wall(now))[0], attachment, media,
                                  text.encode())
        stream.flush()
        self.opened_at = time.monotonic()
        return stream, writer, channels

    def _rotation_due(self) -> bool:
        if self.series is None:
            return False
        if self.rotate_s is not None and time.monotonic() - self.opened_at >= self.rotate_s:
            return True
        return self.rotate_bytes is not None and self.writer.bytes_written >= self.rotate_bytes

    def _rotate(self) -> None:
        """Finish the file in progress, rename it from ``.part`` and open the next one of the series."""
        from bridge.mcap_log.recorder import PART_SUFFIX
        from bridge.mcap_log.rotate import part_path

        assert self.series is not None
        self.finish()
        self.rename_finished()
        self.index += 1
        self.part = os.fspath(part_path(self.series, self.index)) + PART_SUFFIX
        self.stream, self.writer, channels = self._open_file(open(self.part, "wb", buffering=1 << 16),
                                                             self.index)
        assert channels == self.channels
        self.batch.use_writer(self.writer)

    def orphaned(self, parent: int) -> None:
        """The control process (``parent``) ended without closing the log (killed, crashed): say so
        in the file, which this process then finishes and renames itself."""
        self._event("error", f"recorder: the control process (pid {parent}) ended without closing the log "
                             "(killed or crashed); the recorder finished the file itself")

    def rename_finished(self) -> None:
        """``PATH.part`` -> ``PATH`` (what the parent's ``close`` does; the parent is gone)."""
        from bridge.files import fsync_dir
        from bridge.mcap_log.recorder import PART_SUFFIX

        if not self.part.endswith(PART_SUFFIX):
            return
        final = self.part[: -len(PART_SUFFIX)]
        os.replace(self.part, final)
        fsync_dir(os.path.dirname(os.path.abspath(final)))
        self.files.append(final)

    def finish(self) -> None:
        """Write the run's counters (metadata ``mrhil_recorder``), the summary and the footer; fsync."""
        stats = self.stats()
        self.writer.add_metadata("mrhil_recorder",
                                 {k: json.dumps(v, sort_keys=True) for k, v in stats.items()})
        self.writer.finish()
        self.stream.flush()
        os.fsync(self.stream.fileno())
        self.stream.close()


def _open_sources(source: str | list[str] | None,
                  can_filters: list[dict[str, Any]] | None) -> list[FrameSocket]:
    """The frame sockets of ``source``: one spec, or several udp_multicast groups/ports (a bus whose
    directions use ports of their own). Raises ValueError (a bad spec, several of another kind)
    and OSError (the socket)."""
    from bridge.mcap_log.framesock import open_frame_socket, parse_source

    specs = [] if not source else [source] if isinstance(source, str) else list(source)
    parsed = [parse_source(str(s)) for s in specs]
    if len(parsed) > 1 and any(p.kind != "udp_multicast" for p in parsed):
        raise ValueError(f"sources {specs!r}: several sources must all be udp_multicast groups")
    opened: list[FrameSocket] = []
    try:
        for spec in parsed:
            opened.append(open_frame_socket(spec, can_filters))
    except (OSError, ValueError):
        for sock in opened:
            sock.sock.close()
        raise
    return opened


def _udp_filters(can_filters: list[dict[str, Any]] | None) -> list[tuple[int, int]] | None:
    """``can_filters`` as (id word, mask) pairs, the kernel's form (None: keep every frame)."""
    if can_filters is None:
        return None
    from bridge.mcap_log.framesock import kernel_filters

    raw = kernel_filters(can_filters)
    return [struct.unpack_from("=II", raw, 8 * i) for i in range(len(raw) // 8)]


RECORDER_NICE = 10  # the recorder's CPU weight under SCHED_BATCH: ~1/9 of a nice-0 control loop's


def _background_policy(cpu_affinity: list[int] | None = None, sched: str = "idle") -> str:
    """Run in the background whatever the parent was, at ``sched`` (``"idle"``: ``SCHED_IDLE``;
    ``"batch"``: ``SCHED_BATCH``), at nice ``RECORDER_NICE``, and on ``cpu_affinity`` where given
    (the CPUs the control loop is not pinned to); what was applied, as one line
    ("SCHED_IDLE nice 10 cpus [0]").

    A SCHED_FIFO policy inherited from a real-time controller would let the recorder compete with
    the control loop. A lower weight is not enough either: a recorder round is a few ms of decoding
    and encoding, and EEVDF protects a running task's slice (``sched_base_slice``, 1.4 ms on two
    CPUs) from a nice-0 wake-up until the next tick (4 ms at HZ 250). Traced on this project's VM
    (``perf sched``): the control loop waited 5 ms behind a SCHED_BATCH nice 10 round while the
    other CPU idled. A SCHED_IDLE task is preempted at once by any other task's wake-up, and the
    scheduler places a wake-up on a CPU that runs only SCHED_IDLE work as on an idle one. The
    socket (8 MiB) and pipe (1 MiB) buffers cover the seconds a starved recorder may wait; what
    they cannot hold is counted and reported. Off the loop's CPU it also leaves the loop's caches
    and wake-ups alone. None of these needs a privilege (a process may always lower its own
    priority and narrow its CPUs)."""
    if sched not in H.RECORDER_SCHED:
        raise ValueError(f"recorder sched {sched!r}: expected one of {', '.join(H.RECORDER_SCHED)}")
    applied = []
    policy, name = (os.SCHED_IDLE, "SCHED_IDLE") if sched == "idle" else (os.SCHED_BATCH, "SCHED_BATCH")
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setscheduler(0, policy, os.sched_param(0))
        applied.append(name)
    except (AttributeError, OSError):
        applied.append("SCHED_OTHER")
    try:
        now = os.getpriority(os.PRIO_PROCESS, 0)
        if now < RECORDER_NICE:
            os.setpriority(os.PRIO_PROCESS, 0, RECORDER_NICE)
        applied.append(f"nice {os.getpriority(os.PRIO_PROCESS, 0)}")
    except (AttributeError, OSError):
        pass
    if cpu_affinity:
        try:
            os.sched_setaffinity(0, set(cpu_affinity))
        except (AttributeError, OSError) as err:
            applied.append(f"cpus {sorted(cpu_affinity)} refused ({err})")
    with contextlib.suppress(AttributeError, OSError):
        applied.append(f"cpus {sorted(os.sched_getaffinity(0))}")
    return " ".join(applied)


def main() -> int:
    """Entry point of the recorder process (see the module docstring); exit 0 once the file is finished."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cfg = json.loads(sys.stdin.readline())
    policy = _background_policy(cfg.get("cpu_affinity"), cfg.get("sched", "idle"))
    cfg["metadata"] = {**cfg.get("metadata", {}), "recorder_process": policy}  # what it runs at, in the file
    try:
        core = RecorderCore(cfg)
    except Exception as err:  # reported to the parent, which raises LogInitializationError
        print(json.dumps({"ready": False, "error": f"{type(err).__name__}: {err}"}), flush=True)
        return 1

    def on_term(signum: int, frame: object) -> None:
        core.term_at = time.monotonic() + _TERM_GRACE_S

    signal.signal(signal.SIGTERM, on_term)
    parent = os.getppid()
    print(json.dumps({"ready": True, "source": core.address, "policy": policy}), flush=True)
    orphaned = False
    try:
        core.run()
        orphaned = not core.client_final and _parent_gone(parent)
        if orphaned:
            core.orphaned(parent)
        core.finish()
        if orphaned:
            core.rename_finished()
    except Exception as err:
        _answer({"done": False, "error": f"{type(err).__name__}: {err}"})
        return 1
    stats = core.stats()
    stats["wall_s"] = time.monotonic() - core.t_start
    _answer({"done": True, "stats": stats})
    return 0


def _parent_gone(parent: int, wait_s: float = _ORPHAN_WAIT_S) -> bool:
    """True once this process was re-parented (the control process that started it exited); the
    pipe's end of file comes a moment before the re-parenting, so wait up to ``wait_s`` for it."""
    deadline = time.monotonic() + wait_s
    while os.getppid() == parent:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def _answer(reply: dict[str, Any]) -> None:
    """The last line to the parent (gone already when it died: nothing to tell)."""
    try:
        print(json.dumps(reply), flush=True)
    except OSError:
        pass


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
