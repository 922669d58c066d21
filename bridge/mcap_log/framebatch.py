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

import can
import numpy as np

from bridge.mcap_log import schemas as S
from bridge.mcap_log.framesock import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, FD_FRAME_BYTES, SO_RXQ_OVFL
from bridge.mcap_log.protobulk import ColumnSpec, encode_records, max_record_bytes, string_table

if TYPE_CHECKING:
    from bridge.codec import Decoder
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
_ROW_HEAD = struct.Struct("<IBBBB")

_CAN = ColumnSpec.of(S.CanFrame.DESCRIPTOR)
_SENS = ColumnSpec.of(S.SensorSignals.DESCRIPTOR)
_CMD = ColumnSpec.of(S.DamperCommand.DESCRIPTOR)
_STAT = ColumnSpec.of(S.StatusSignals.DESCRIPTOR)
_NO_BLOB = np.zeros((1, 1), dtype=np.uint8)
_NO_LEN = np.zeros(1, dtype=np.int64)


def _f64(values: np.ndarray) -> np.ndarray:
    """float64 values as their int64 bit patterns (the protobuf kernel's double columns)."""
    return np.ascontiguousarray(values, dtype=np.float64).view(np.int64)


class FrameBatch:
    """Frames waiting to be written (see the module docstring). ``capacity``: rows per batch."""

    def __init__(self, writer: BulkWriter, channels: dict[str, int], clock: SimClock,
                 decoder: Decoder | None, channel_name: str, capacity: int = 4096) -> None:
        self._writer = writer
        self._clock = clock
        self._decoder = decoder
        self._cap = int(capacity)
        self._rows = np.zeros(self._cap, dtype=FRAME_DTYPE)
        mv = memoryview(self._rows).cast("B")
        self._mv = mv
        self._slots = [[mv[i * FD_FRAME_BYTES:(i + 1) * FD_FRAME_BYTES]] for i in range(self._cap)]
        self._n = 0
        self._sizes: list[int] = []
        self._stamps = bytearray()
        self._dirs: list[int] = []
        self._chans: list[int] = []
        self._chan_names: dict[str, int] = {channel_name: 0}
        self._str = string_table([channel_name])
        self._ch_rx, self._ch_tx = channels[S.TOPIC_CAN_RX], channels[S.TOPIC_CAN_TX]
        self._ch_sens, self._ch_cmd = channels[S.TOPIC_SENSOR], channels[S.TOPIC_COMMAND]
        self._ch_stat = channels[S.TOPIC_STATUS]
        msg = object.__new__(can.Message)  # one reused frame for the decoder: the fields it reads
        msg.timestamp, msg.channel, msg.dlc, msg.is_fd, msg.is_rx = 0.0, None, 8, False, True
        msg.bitrate_switch = msg.error_state_indicator = False
        self._msg = msg
        from bridge.vocab import DamperMode

        self._modes = {m: i for i, m in enumerate(DamperMode)}
        self._mode_str = string_table([m.name for m in DamperMode])
        self._kind_str = string_table(["CTRL_STATUS", "PLANT_STATUS"])
        self.frames_seen = 0
        self.raw_written = 0
        self.decoded_written = 0
        self.decode_rejected = 0

    @property
    def full(self) -> bool:
        return self._n >= self._cap

    # ----------------------------------------------------------------- filling
    def drain(self, sock: socket.socket, direction_in_frame: bool) -> int:
        """Read frames from the non-blocking ``sock`` until it is empty or the batch is full
        (process and call again). Returns the largest ``SO_RXQ_OVFL`` count seen (0 if none)."""
        recv = sock.recvmsg_into
        slots, sizes, stamps, dirs, chans = self._slots, self._sizes, self._stamps, self._dirs, self._chans
        n, cap, ovfl = self._n, self._cap, 0
        while True:
            while n < cap:
                try:
                    nbytes, anc, flags, _ = recv(slots[n], _ANC_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                stamped = False
                for _lvl, typ, d in anc:
                    if typ == _SCM_TIMESTAMPNS:
                        stamps += d[:16]
                        stamped = True
                    elif typ == SO_RXQ_OVFL:
                        ovfl = max(ovfl, int.from_bytes(d[:4], "little"))
                if not stamped:
                    stamps += _STAMP.pack(0, time.time_ns())
                sizes.append(nbytes)
                dirs.append(0 if direction_in_frame else (_TX if flags & _DONTROUTE else _RX))
                chans.append(0)
                n += 1
            self._n = n
            if n < cap:
                return ovfl
            self.process()
            n = 0

    def add_forwarded(self, item: tuple[Any, ...]) -> None:
        """A raw frame handed over by the control process: ``(RAW, direction, ts_s, id, ext, dlc, data,
        fd, err, rtr, brs, esi, channel)``."""
        if self._n >= self._cap:
            self.process()
        _, direction, ts, aid, ext, dlc, data, fd, err, rtr, brs, esi, chan = item
        can_id = int(aid) & (0x1FFFFFFF if ext else 0x7FF)
        can_id |= (CAN_EFF_FLAG if ext else 0) | (CAN_RTR_FLAG if rtr else 0) | (CAN_ERR_FLAG if err else 0)
        data = bytes(data)[:64]
        off = self._n * FD_FRAME_BYTES
        mv = self._mv
        mv[off:off + FD_FRAME_BYTES] = bytes(FD_FRAME_BYTES)
        _ROW_HEAD.pack_into(mv, off, can_id, len(data) if data else int(dlc) & 0xFF,
                            (1 if brs else 0) | (2 if esi else 0), 0, 0)
        mv[off + 8:off + 8 + len(data)] = data
        self._stamps += _STAMP.pack(0, round(float(ts) * 1e9) if ts else time.time_ns())
        self._sizes.append(FD_FRAME_BYTES if fd else 16)
        self._dirs.append(_TX if direction == "tx" else _RX)
        name = "" if chan is None else str(chan)
        idx = self._chan_names.get(name)
        if idx is None:
            idx = self._chan_names[name] = len(self._chan_names)
            self._str = string_table(list(self._chan_names))
        self._chans.append(idx)
        self._n += 1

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
        st = np.frombuffer(bytes(self._stamps), dtype="<i8").reshape(n, 2)
        t_ns = st[:, 0] * 1_000_000_000 + st[:, 1]
        can_id = rows["can_id"].astype(np.int64)
        eff = (can_id & CAN_EFF_FLAG) != 0
        rtr = (can_id & CAN_RTR_FLAG) != 0
        err = (can_id & CAN_ERR_FLAG) != 0
        ids = np.where(eff | err, can_id & 0x1FFFFFFF, can_id & 0x7FF)
        is_fd = np.array(self._sizes, dtype=np.int64) >= FD_FRAME_BYTES
        length = np.minimum(rows["len"].astype(np.int64), np.where(is_fd, 64, 8))
        dirs = np.array(self._dirs, dtype=np.int64)
        if (dirs == 0).any():  # frame tap: the direction is in the row
            dirs = np.where(dirs == 0, np.where(rows["res0"] == 2, _TX, _RX), dirs)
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
        values[:, col["channel"]] = np.array(self._chans, dtype=np.int64)
        values[:, col["sim_time_ns"]] = sim
        present[:, col["sim_time_ns"]] = known
        channel = np.where(dirs == _TX, self._ch_tx, self._ch_rx).astype(np.int64)
        self._encode(_CAN, channel, log, pub, values, present, rows["data"], length, self._str)
        self.raw_written += n
        self.frames_seen += n
        self._n = 0
        self._sizes.clear()
        self._stamps.clear()
        self._dirs.clear()
        self._chans.clear()

    def _decode(self, n: int, t_ns: np.ndarray, ids: np.ndarray, eff: np.ndarray, rtr: np.ndarray,
                err: np.ndarray, length: np.ndarray) -> None:
        """Decode each frame (the contract's Decoder) and write the decoded signals in bulk."""
        from bridge.codec import DamperCommandFrame, SensorFrame

        dec = self._decoder
        assert dec is not None
        clock = self._clock
        msg = self._msg
        raw = self._rows[:n].tobytes()
        idl, effl, rtrl, errl, lenl, tl = (ids.tolist(), eff.tolist(), rtr.tolist(), err.tolist(),
                                           length.tolist(), t_ns.tolist())
        sens: list[tuple[Any, ...]] = []
        cmds: list[tuple[Any, ...]] = []
        stats: list[tuple[Any, ...]] = []
        nan = float("nan")
        for i in range(n):
            msg.arbitration_id = idl[i]
            msg.is_extended_id = effl[i]
            msg.is_remote_frame = rtrl[i]
            msg.is_error_frame = errl[i]
            o = i * FD_FRAME_BYTES + 8
            msg.data = raw[o:o + lenl[i]]
            frame = dec.decode(msg)[1]
            if frame is None:
                self.decode_rejected += 1
                continue
            t = tl[i]
            if type(frame) is SensorFrame:
                s = clock.sample(frame.corner, frame.counter, t)
                v = frame.velocity_mps
                sens.append((t, frame.corner, frame.counter, frame.alive, frame.velocity_valid,
                             -1 if s is None else s, s is not None, frame.displacement_m,
                             nan if v is None else v))
            elif type(frame) is DamperCommandFrame:
                s = clock.sample(frame.corner, frame.counter_echo, t, note=False)
                cmds.append((t, frame.corner, frame.counter_echo, frame.alive, self._modes[frame.mode],
                             -1 if s is None else s, s is not None, frame.current1_a, frame.current2_a))
            else:
                s = clock.at_wall(t)
                stats.append((t, frame.corner, frame.state, frame.faults, frame.overruns, frame.alive,
                              0 if frame.kind == "CTRL_STATUS" else 1, -1 if s is None else s, s is not None))
        self._write_sensors(sens)
        self._write_commands(cmds)
        self._write_status(stats)

    def _columns(self, spec: ColumnSpec, ints: np.ndarray, int_names: tuple[str, ...],
                 floats: np.ndarray | None = None, float_names: tuple[str, ...] = ()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fill ``spec``'s value matrix from named int and float columns; the last two int columns
        are (sim_time_ns, known). Returns (values, present, log, pub)."""
        n = len(ints)
        values, present = spec.empty(n)
        col = spec.index
        for j, name in enumerate(int_names):
            values[:, col[name]] = ints[:, j]
        for j, name in enumerate(float_names):
            assert floats is not None
            values[:, col[name]] = _f64(floats[:, j])
        sim, known = ints[:, -2], ints[:, -1].astype(bool)
        values[:, col["sim_time_ns"]] = sim
        present[:, col["sim_time_ns"]] = known
        log, pub = self._stamp(ints[:, 0], sim, known)
        return values, present, log, pub

    def _write_sensors(self, rows: list[tuple[Any, ...]]) -> None:
        if not rows:
            return
        ints = np.array([r[:7] for r in rows], dtype=np.int64)
        floats = np.array([r[7:] for r in rows], dtype=np.float64)
        values, present, log, pub = self._columns(
            _SENS, ints, ("timestamp_ns", "corner", "counter", "alive", "velocity_valid"),
            floats, ("displacement_m", "velocity_mps"))
        ch = np.full(len(rows), self._ch_sens, dtype=np.int64)
        self._encode(_SENS, ch, log, pub, values, present, _NO_BLOB, _NO_LEN, self._str)
        self.decoded_written += len(rows)

    def _write_commands(self, rows: list[tuple[Any, ...]]) -> None:
        if not rows:
            return
        ints = np.array([r[:7] for r in rows], dtype=np.int64)
        floats = np.array([r[7:] for r in rows], dtype=np.float64)
        values, present, log, pub = self._columns(
            _CMD, ints, ("timestamp_ns", "corner", "counter_echo", "alive", "mode"),
            floats, ("current1_a", "current2_a"))
        ch = np.full(len(rows), self._ch_cmd, dtype=np.int64)
        self._encode(_CMD, ch, log, pub, values, present, _NO_BLOB, _NO_LEN, self._mode_str)
        self.decoded_written += len(rows)

    def _write_status(self, rows: list[tuple[Any, ...]]) -> None:
        if not rows:
            return
        ints = np.array(rows, dtype=np.int64)
        values, present, log, pub = self._columns(
            _STAT, ints, ("timestamp_ns", "corner", "state", "faults", "overruns", "alive", "kind"))
        ch = np.full(len(rows), self._ch_stat, dtype=np.int64)
        self._encode(_STAT, ch, log, pub, values, present, _NO_BLOB, _NO_LEN, self._kind_str)
        self.decoded_written += len(rows)
