"""A batch of raw CAN frames in kernel layout, decoded and written in bulk (the recorder process).

Rows are ``struct canfd_frame``-sized (72 bytes) slots of one numpy buffer: a socket's
``recvmsg_into`` writes a datagram straight into its row, a frame handed over by the control
process (``(RAW, ...)`` items of :mod:`bridge.mcap_log.items`) is packed into one. :meth:`FrameBatch.process`
then, for the whole batch at once:

1. derives the ``mrhil.CanFrame`` columns with numpy (id and EFF/RTR/ERR flags from ``can_id``,
   length, FD from the datagram size, BRS/ESI, direction, kernel timestamps in ns);
2. decodes each frame with the contract's :class:`~bridge.codec.Decoder` (one reused
   ``can.Message``, no new object per frame but the decoded one) and notes the samples on the
   :class:`~bridge.mcap_log.timebase.SimClock` in frame order, as the in-process recorder does;
3. derives every raw frame's simulated time from the clock in one ``searchsorted``;
4. encodes the ``/can/rx``, ``/can/tx`` and ``/decoded/*`` messages with
   :func:`bridge.mcap_log.protobulk.encode_records` into the chunk in progress.
"""

from __future__ import annotations

import socket
import struct
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge.mcap_log import schemas as S
from bridge.mcap_log.bulkdecode import KIND_COMMAND, KIND_SENSOR, KIND_STATUS
from bridge.mcap_log.framesock import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, FD_FRAME_BYTES, SO_RXQ_OVFL
from bridge.mcap_log.mmsg import MmsgReader, mmsg_reader
from bridge.mcap_log.protobulk import ColumnSpec, encode_records, max_record_bytes, string_table

if TYPE_CHECKING:
    from bridge.mcap_log.bulkdecode import BulkDecoder
    from bridge.mcap_log.bulkwriter import BulkWriter
    from bridge.mcap_log.timebase import SimClock

__all__ = ["FRAME_DTYPE", "FrameBatch"]

FRAME_DTYPE = np.dtype([("can_id", "<u4"), ("len", "u1"), ("flags", "u1"), ("res0", "u1"), ("res1", "u1"),
                        ("data", "u1", (64,))])
assert FRAME_DTYPE.itemsize == FD_FRAME_BYTES

_SCM_TIMESTAMPNS = 35
_ANC_BYTES = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
_STAMP = struct.Struct("<qq")
_RX, _TX = S.Direction.Value("RX"), S.Direction.Value("TX")
_DONTROUTE = socket.MSG_DONTROUTE
_LOCAL = 3  # a SocketCAN frame sent by a socket of this host (MSG_DONTROUTE): tx or rx by its id
_ROW_HEAD = struct.Struct("<IBBBB")
_UDP_DATAGRAM_BYTES = 2048  # a python-can udp_multicast message (CAN FD: ~250 bytes)

_CAN = ColumnSpec.of(S.CanFrame.DESCRIPTOR)
_SENS = ColumnSpec.of(S.SensorSignals.DESCRIPTOR)
_CMD = ColumnSpec.of(S.DamperCommand.DESCRIPTOR)
_STAT = ColumnSpec.of(S.StatusSignals.DESCRIPTOR)
_NO_BLOB = np.zeros((1, 1), dtype=np.uint8)
_NO_LEN = np.zeros(1, dtype=np.int64)


def _ancillary(anc: list[tuple[int, int, bytes]], ovfl: int) -> tuple[int, int]:
    """The kernel receive stamp (ns, 0 if none) and the larger of ``ovfl`` and the ``SO_RXQ_OVFL``
    count in a datagram's ancillary data."""
    stamp = 0
    for _lvl, typ, d in anc:
        if typ == _SCM_TIMESTAMPNS:
            sec, nsec = _STAMP.unpack_from(d)
            stamp = sec * 1_000_000_000 + nsec
        elif typ == SO_RXQ_OVFL:
            ovfl = max(ovfl, int.from_bytes(d[:4], "little"))
    return stamp, ovfl


def _can_id_word(aid: int, ext: bool, rtr: bool, err: bool) -> int:
    """The kernel's ``can_id`` word: the id with the EFF/RTR/ERR flag bits."""
    word = int(aid) & (0x1FFFFFFF if ext else 0x7FF)
    return word | (CAN_EFF_FLAG if ext else 0) | (CAN_RTR_FLAG if rtr else 0) | (CAN_ERR_FLAG if err else 0)


def _f64(values: np.ndarray) -> np.ndarray:
    """float64 values as their int64 bit patterns (the protobuf kernel's double columns)."""
    return np.ascontiguousarray(values, dtype=np.float64).view(np.int64)


class FrameBatch:
    """Frames waiting to be written (see the module docstring). ``capacity``: rows per batch;
    ``tx_ids``: the ids the recording node sends: a SocketCAN frame sent from this host is ``tx``
    when its id is one of them (None: every frame sent from this host), else ``rx`` (a plant
    process on the same host sends too)."""

    def __init__(self, writer: BulkWriter, channels: dict[str, int], clock: SimClock,
                 decoder: BulkDecoder | None, channel_name: str, capacity: int = 4096,
                 tx_ids: list[int] | None = None) -> None:
        self._writer = writer
        self._tx_ids = None if tx_ids is None else np.array(sorted(tx_ids), dtype=np.int64)
        self._clock = clock
        self._decoder = decoder
        self._cap = int(capacity)
        self._rows = np.zeros(self._cap, dtype=FRAME_DTYPE)
        mv = memoryview(self._rows).cast("B")  # type: ignore[arg-type]  # numpy's stubs lack __buffer__
        self._mv = mv
        self._slots = [[mv[i * FD_FRAME_BYTES:(i + 1) * FD_FRAME_BYTES]] for i in range(self._cap)]
        self._n = 0
        self._sizes = np.zeros(self._cap, dtype=np.int64)  # datagram bytes (16 classic, 72 FD)
        self._stamps = np.zeros(self._cap, dtype=np.int64)  # kernel receive time, ns
        self._dirs = np.zeros(self._cap, dtype=np.int64)  # Direction; 0: in the row (frame tap)
        self._chans = np.zeros(self._cap, dtype=np.int64)  # index into the channel-name table
        self._mmsg: MmsgReader | None = None
        self._mmsg_fd = -1
        self._chan_names: dict[str, int] = {channel_name: 0}
        self._str = string_table([channel_name])
        self._ch_rx, self._ch_tx = channels[S.TOPIC_CAN_RX], channels[S.TOPIC_CAN_TX]
        self._ch_sens, self._ch_cmd = channels[S.TOPIC_SENSOR], channels[S.TOPIC_COMMAND]
        self._ch_stat = channels[S.TOPIC_STATUS]
        from bridge.vocab import DamperMode

        self._mode_str = string_table([m.name for m in DamperMode])
        self._kind_str = string_table(["CTRL_STATUS", "PLANT_STATUS"])
        self.frames_seen = 0
        self.raw_written = 0
        self.decoded_written = 0
        self.decode_rejected = 0

    def warm_up(self) -> None:
        """Load (or compile) the kernel for the array layouts :meth:`process` passes, before frames
        arrive (numba compiles per layout: the strided rows and the contiguous blobs)."""
        for spec, blob, strings in ((_CAN, self._rows["data"][:1], self._str),
                                    (_SENS, _NO_BLOB, self._str), (_CMD, _NO_BLOB, self._mode_str),
                                    (_STAT, _NO_BLOB, self._kind_str)):
            values, present = spec.empty(1)
            one = np.zeros(1, dtype=np.int64)
            table, lens = strings
            out = np.zeros(max_record_bytes(spec, blob.shape[1], table.shape[1]), dtype=np.uint8)
            encode_records(out, 0, one, one, one, spec.numbers, spec.kinds, values, present, blob,
                           np.zeros(1, dtype=np.int64), table, lens, np.empty(1, dtype=np.int64))
        if self._decoder is not None:
            z = np.zeros(1, dtype=np.int64)
            self._decoder.decode(z, z.astype(bool), z.astype(bool), z.astype(bool), z, self._rows["data"][:1])
            self._decoder.counts[:] = 0

    @property
    def decoder(self) -> BulkDecoder | None:
        return self._decoder

    def use_writer(self, writer: BulkWriter) -> None:
        """Write to ``writer`` from now on (the next file of a rotated log; same channel ids)."""
        self.process()
        self._writer = writer

    @property
    def pending(self) -> int:
        """Frames in the batch, not written yet."""
        return self._n

    @property
    def full(self) -> bool:
        return self._n >= self._cap

    # ----------------------------------------------------------------- filling
    def forget_socket(self) -> None:
        """The socket was replaced (a reopened interface): the next :meth:`drain` sets up its reader."""
        self._mmsg_fd = -1
        self._mmsg = None

    def drain(self, sock: socket.socket, direction_in_frame: bool) -> int:
        """Read every frame waiting on the non-blocking ``sock`` (processing full batches on the way).
        Returns the largest ``SO_RXQ_OVFL`` count seen (0 if none)."""
        if self._mmsg_fd != sock.fileno():
            self._mmsg = mmsg_reader(sock, self._rows, FD_FRAME_BYTES)
            self._mmsg_fd = sock.fileno()
        reader = self._mmsg
        if reader is None:
            return self._drain_slow(sock, direction_in_frame)
        ovfl = 0
        while True:
            n = self._n
            got, lens, flags, stamps, ov = reader.read(n)
            ovfl = max(ovfl, ov)
            if got:
                end = n + got
                self._sizes[n:end] = lens
                self._stamps[n:end] = np.where(stamps != 0, stamps, time.time_ns())
                self._dirs[n:end] = 0 if direction_in_frame else np.where(flags & _DONTROUTE, _LOCAL, _RX)
                self._chans[n:end] = 0
                self._n = end
            if self._n < self._cap:
                return ovfl
            self.process()

    def _drain_slow(self, sock: socket.socket, direction_in_frame: bool) -> int:
        """:meth:`drain` with one ``recvmsg_into`` per frame (no ``recvmmsg``)."""
        recv = sock.recvmsg_into
        slots, sizes, stamps, dirs, chans = self._slots, self._sizes, self._stamps, self._dirs, self._chans
        n, cap, ovfl = self._n, self._cap, 0
        while True:
            while n < cap:
                try:
                    nbytes, anc, flags, _ = recv(slots[n], _ANC_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                stamp, ovfl = _ancillary(anc, ovfl)
                stamps[n] = stamp or time.time_ns()
                sizes[n] = nbytes
                dirs[n] = 0 if direction_in_frame else (_LOCAL if flags & _DONTROUTE else _RX)
                chans[n] = 0
                n += 1
            self._n = n
            if n < cap:
                return ovfl
            self.process()
            n = 0

    def add_forwarded(self, item: tuple[Any, ...]) -> None:
        """A raw frame handed over by the control process: ``(RAW, direction, ts_s, id, ext, dlc, data,
        fd, err, rtr, brs, esi, channel)``."""
        _, direction, ts, aid, ext, dlc, data, fd, err, rtr, brs, esi, chan = item
        self._add(_can_id_word(aid, ext, rtr, err), dlc, data, fd, brs, esi,
                  round(float(ts) * 1e9) if ts else time.time_ns(), _TX if direction == "tx" else _RX, chan)

    def _add(self, can_id: int, dlc: int, data: Any, fd: bool, brs: bool, esi: bool, t_ns: int,
             direction: int, chan: str | None) -> None:
        """One frame into the next row (``can_id``: the kernel's id word with its flag bits)."""
        if self._n >= self._cap:
            self.process()
        data = bytes(data)[:64]
        off = self._n * FD_FRAME_BYTES
        mv = self._mv
        mv[off:off + FD_FRAME_BYTES] = bytes(FD_FRAME_BYTES)
        _ROW_HEAD.pack_into(mv, off, can_id, len(data) if data else int(dlc) & 0xFF,
                            (1 if brs else 0) | (2 if esi else 0), 0, 0)
        mv[off + 8:off + 8 + len(data)] = data
        n = self._n
        self._stamps[n] = t_ns
        self._sizes[n] = FD_FRAME_BYTES if fd else 16
        self._dirs[n] = direction
        name = "" if chan is None else str(chan)
        idx = self._chan_names.get(name)
        if idx is None:
            idx = self._chan_names[name] = len(self._chan_names)
            self._str = string_table(list(self._chan_names))
        self._chans[n] = idx
        self._n = n + 1

    def drain_udp(self, sock: socket.socket, filters: list[tuple[int, int]] | None) -> tuple[int, int]:
        """Read every datagram waiting on the non-blocking udp_multicast ``sock`` (python-can's
        ``msgpack`` messages, kernel-stamped), keeping the frames that match ``filters`` (the
        kernel's ``(id & mask) == (fid & mask)`` on the id word; error frames always) as "local".
        Returns (largest ``SO_RXQ_OVFL`` count seen, datagrams that were not a python-can message)."""
        import msgpack

        recv = sock.recvmsg
        unpack = msgpack.unpackb
        ovfl = bad = 0
        while True:
            try:
                data, anc, _flags, _addr = recv(_UDP_DATAGRAM_BYTES, _ANC_BYTES)
            except (BlockingIOError, InterruptedError):
                return ovfl, bad
            stamp, ovfl = _ancillary(anc, ovfl)
            try:
                m = unpack(data, raw=False)
                word = _can_id_word(m["arbitration_id"], m["is_extended_id"], m["is_remote_frame"],
                                    m["is_error_frame"])
                if filters is not None and not word & CAN_ERR_FLAG and not any(
                        (word & mask) == (fid & mask) for fid, mask in filters):
                    continue
                self._add(word, m["dlc"], m["data"], m["is_fd"], m["bitrate_switch"],
                          m["error_state_indicator"], stamp or time.time_ns(), _LOCAL, m.get("channel"))
            except Exception:  # not python-can's message: counted, never fatal
                bad += 1

    # ----------------------------------------------------------------- writing
    def _encode(self, spec: ColumnSpec, channel: np.ndarray, log: np.ndarray, pub: np.ndarray,
                values: np.ndarray, present: np.ndarray, blob: np.ndarray, blob_len: np.ndarray,
                strings: tuple[np.ndarray, np.ndarray]) -> None:
        n = len(values)
        if n == 0:
            return
        table, lens = strings
        buf, pos = self._writer.reserve(n * max_record_bytes(spec, blob.shape[1], table.shape[1]))
        offsets = np.empty(n, dtype=np.int64)
        end = encode_records(buf, pos, channel, log, pub, spec.numbers, spec.kinds, values, present, blob,
                             blob_len, table, lens, offsets)
        self._writer.commit(end, offsets, channel, log)

    def _stamp(self, wall: np.ndarray, sim: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`SimClock.stamp`: ``(log_time, publish_time)`` ns."""
        base = self._clock.base
        if not base.simulated:
            return wall, wall
        latest = self._clock.latest_ns or 0
        return base.epoch_ns + np.where(known, sim, latest), wall

    def process(self) -> None:
        """Write the batch (see the module docstring) and empty it."""
        n = self._n
        if n == 0:
            return
        rows = self._rows[:n]
        t_ns = self._stamps[:n].copy()
        can_id = rows["can_id"].astype(np.int64)
        eff = (can_id & CAN_EFF_FLAG) != 0
        rtr = (can_id & CAN_RTR_FLAG) != 0
        err = (can_id & CAN_ERR_FLAG) != 0
        ids = np.where(eff | err, can_id & 0x1FFFFFFF, can_id & 0x7FF)
        is_fd = self._sizes[:n] >= FD_FRAME_BYTES
        length = np.minimum(rows["len"].astype(np.int64), np.where(is_fd, 64, 8))
        dirs = self._dirs[:n].copy()
        if (dirs == 0).any():  # frame tap: the direction is in the row
            res0 = rows["res0"]
            dirs = np.where(dirs == 0, np.where(res0 == 2, _TX, np.where(res0 == 3, _LOCAL, _RX)), dirs)
        local = dirs == _LOCAL
        if local.any():  # sent from this host: tx when the recording node sends that id (or any id)
            mine = local if self._tx_ids is None else local & np.isin(ids, self._tx_ids)
            dirs = np.where(mine, _TX, np.where(local, _RX, dirs))
        if self._decoder is not None:
            self._decode(n, t_ns, ids, eff, rtr, err, length)
        sim, known = self._clock.at_wall_many(t_ns)
        log, pub = self._stamp(t_ns, sim, known)
        flags = rows["flags"].astype(np.int64)
        values, present = _CAN.empty(n)
        col = _CAN.index
        values[:, col["timestamp_ns"]] = t_ns
        values[:, col["id"]] = ids
        values[:, col["is_extended"]] = eff
        values[:, col["dlc"]] = length
        values[:, col["is_fd"]] = is_fd
        values[:, col["is_error"]] = err
        values[:, col["is_remote"]] = rtr
        values[:, col["bitrate_switch"]] = is_fd & ((flags & 1) != 0)
        values[:, col["error_state_indicator"]] = is_fd & ((flags & 2) != 0)
        values[:, col["direction"]] = dirs
        values[:, col["channel"]] = self._chans[:n]
        values[:, col["sim_time_ns"]] = sim
        present[:, col["sim_time_ns"]] = known
        channel = np.where(dirs == _TX, self._ch_tx, self._ch_rx).astype(np.int64)
        self._encode(_CAN, channel, log, pub, values, present, rows["data"], length, self._str)
        self.raw_written += n
        self.frames_seen += n
        self._n = 0

    def _decode(self, n: int, t_ns: np.ndarray, ids: np.ndarray, eff: np.ndarray, rtr: np.ndarray,
                err: np.ndarray, length: np.ndarray) -> None:
        """Decode the batch (:class:`~bridge.mcap_log.bulkdecode.BulkDecoder`) and write the signals.

        Simulated times: with a sensor period the clock notes each sample in frame order (a Python
        call per decoded frame, as the in-process recorder); without one it has nothing to derive."""
        dec = self._decoder
        assert dec is not None
        reject, ints, floats = dec.decode(ids, eff, rtr, err, length, self._rows["data"][:n])
        ok = reject == 0
        self.decode_rejected += int(n - ok.sum())
        kind = np.where(ok, dec.kind_of(ids), -1)
        sim = np.zeros(n, dtype=np.int64)
        known = np.zeros(n, dtype=bool)
        clock = self._clock
        if clock.base.sensor_period_ns is not None or clock.has_samples():
            for i in np.flatnonzero(ok).tolist():
                k, t = int(kind[i]), int(t_ns[i])
                corner, a = int(ints[i, 0]), int(ints[i, 1])
                if k == KIND_SENSOR:
                    v = clock.sample(corner, a, t)
                elif k == KIND_COMMAND:
                    v = clock.sample(corner, a, t, note=False)
                else:
                    v = clock.at_wall(t)
                if v is not None:
                    sim[i], known[i] = v, True
        for code, write in ((KIND_SENSOR, self._write_sensors), (KIND_COMMAND, self._write_commands),
                            (KIND_STATUS, self._write_status)):
            sel = np.flatnonzero(kind == code)
            if len(sel):
                write(t_ns[sel], ints[sel], floats[sel], sim[sel], known[sel])
                self.decoded_written += len(sel)

    def _columns(self, spec: ColumnSpec, t_ns: np.ndarray, sim: np.ndarray, known: np.ndarray,
                 named: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``spec``'s (values, present) matrices from ``named`` columns (floats as float64 arrays),
        with timestamp_ns and sim_time_ns; and the (log, publish) times."""
        values, present = spec.empty(len(t_ns))
        col = spec.index
        values[:, col["timestamp_ns"]] = t_ns
        for name, column in named.items():
            values[:, col[name]] = _f64(column) if column.dtype == np.float64 else column
        values[:, col["sim_time_ns"]] = sim
        present[:, col["sim_time_ns"]] = known
        log, pub = self._stamp(t_ns, sim, known)
        return values, present, log, pub

    def _write_sensors(self, t_ns: np.ndarray, ints: np.ndarray, floats: np.ndarray, sim: np.ndarray,
                       known: np.ndarray) -> None:
        values, present, log, pub = self._columns(_SENS, t_ns, sim, known, {
            "corner": ints[:, 0], "counter": ints[:, 1], "velocity_valid": ints[:, 2], "alive": ints[:, 5],
            "displacement_m": floats[:, 0], "velocity_mps": floats[:, 1]})
        ch = np.full(len(t_ns), self._ch_sens, dtype=np.int64)
        self._encode(_SENS, ch, log, pub, values, present, _NO_BLOB, _NO_LEN, self._str)

    def _write_commands(self, t_ns: np.ndarray, ints: np.ndarray, floats: np.ndarray, sim: np.ndarray,
                        known: np.ndarray) -> None:
        values, present, log, pub = self._columns(_CMD, t_ns, sim, known, {
            "corner": ints[:, 0], "counter_echo": ints[:, 1], "mode": ints[:, 2], "alive": ints[:, 5],
            "current1_a": floats[:, 0], "current2_a": floats[:, 1]})
        ch = np.full(len(t_ns), self._ch_cmd, dtype=np.int64)
        self._encode(_CMD, ch, log, pub, values, present, _NO_BLOB, _NO_LEN, self._mode_str)

    def _write_status(self, t_ns: np.ndarray, ints: np.ndarray, floats: np.ndarray, sim: np.ndarray,
                      known: np.ndarray) -> None:
        values, present, log, pub = self._columns(_STAT, t_ns, sim, known, {
            "corner": ints[:, 0], "state": ints[:, 1], "faults": ints[:, 2], "overruns": ints[:, 3],
            "kind": ints[:, 4], "alive": ints[:, 5]})
        ch = np.full(len(t_ns), self._ch_stat, dtype=np.int64)
        self._encode(_STAT, ch, log, pub, values, present, _NO_BLOB, _NO_LEN, self._kind_str)
