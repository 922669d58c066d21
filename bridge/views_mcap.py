"""An mrhil MCAP log in Rerun: read it once, log every stream with :mod:`bridge.views`' loggers.

Each message goes on both timelines: ``sim_time`` from its ``sim_time_ns`` field (for a log written
before that field existed: ``step * h_s`` for plant states when ``h_s`` is in the metadata, else the log
time since the first message) and ``wall_time`` from its ``timestamp_ns`` field. An event
(``foxglove.Log``, whose timestamp is its log time) is placed by the log's ``time_base`` metadata: in a
log on simulated time at ``log_time - epoch``, with the wall time of the latest sample before it; in
a log on wall time at the simulated time of the latest sample before it.

The Poincaré section is strobed per segment of the run (metadata ``segments``: name and sensor
periods, with ``h_s`` and ``sensor_divisor``), so before and after control get their own colour.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bridge import views as V
from bridge.mcap_log.timebase import TimeBase

__all__ = ["LoadedLog", "ViewReport", "load_log", "log_loaded", "log_mcap", "mcap_to_rrd"]

_PROTO_COLS = {
    "/plant/state": ("y_m", "x_m", "z_mps", "road_m", "u1", "u2", "current1_a", "current2_a", "step"),
    "/controller/state": ("y_m", "z_mps", "u1", "u2", "current1_raw_a", "current2_raw_a", "current1_a",
                          "current2_a", "latency_ns"),
    "/decoded/sensor": ("displacement_m", "velocity_mps"),
    "/decoded/command": ("current1_a", "current2_a"),
}
_LEVEL_NAMES = {0: "TRACE", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}


@dataclass(frozen=True)
class ViewReport:
    """What :func:`log_mcap` / :func:`mcap_to_rrd` logged.

    rows: messages read per topic; poincare_points: section points over all corners and segments
    (``poincare_by_segment``: per segment name); sim_range_s: first and last simulated time (s);
    corners: the corners seen; segments: ``[(name, simulated start s)]``.
    """

    log_path: str
    out_path: str | None
    rows: dict[str, int]
    poincare_points: int
    poincare_period_s: float | None
    log_complete: bool
    poincare_by_segment: dict[str, int] = field(default_factory=dict)
    sim_range_s: tuple[float, float] | None = None
    corners: tuple[int, ...] = ()
    segments: tuple[tuple[str, float], ...] = ()


def _find_number(metadata: Mapping[str, Mapping[str, str]], keys: tuple[str, ...]) -> float | None:
    """The first positive number stored under one of ``keys`` in the metadata (JSON values searched)."""

    def walk(obj: Any) -> float | None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                if k in keys and isinstance(v, int | float) and v > 0:
                    return float(v)
                found = walk(v)
                if found is not None:
                    return found
        return None

    for record in metadata.values():
        for key, value in record.items():
            if key in keys:
                try:
                    if float(value) > 0:
                        return float(value)
                except ValueError:
                    pass
            try:
                found = walk(json.loads(value))
            except (ValueError, TypeError):
                continue
            if found is not None:
                return found
    return None


def _segments(run: Mapping[str, str], h_s: float | None) -> list[tuple[str, float]]:
    """``[(segment name, simulated start s)]`` from the run metadata (empty when it has none)."""
    try:
        items = json.loads(run.get("segments", "[]"))
        divisor = int(json.loads(run.get("sensor_divisor", "0")))
    except (ValueError, TypeError):
        return []
    if not isinstance(items, list) or not items or h_s is None or divisor < 1:
        return []
    out: list[tuple[str, float]] = []
    t = 0.0
    for i, seg in enumerate(items):
        if not isinstance(seg, dict) or "periods" not in seg:
            return []
        out.append((str(seg.get("name", i)), t))
        t += int(seg["periods"]) * divisor * h_s
    return out


@dataclass
class _Stream:
    """The rows of one topic and corner: simulated (ns, or None) and wall (ns) times and values."""

    sim: list[int | None] = field(default_factory=list)
    wall: list[int] = field(default_factory=list)
    log: list[int] = field(default_factory=list)
    values: list[tuple[float, ...]] = field(default_factory=list)


ProgressCallback = Callable[[int, int], None]
"""``progress(done, total)``: messages read so far and the log's count of them (0 when unknown)."""

PROGRESS_EVERY = 2048  # messages between progress calls (the callback costs nothing per message)


def _read(reader: Any, progress: ProgressCallback | None = None,
          ) -> tuple[dict[tuple[str, int], _Stream], _Stream, list[tuple[str, str]]]:
    """``({(topic, corner): rows}, event rows, [(level, text)])`` of a LogReader."""
    streams: dict[tuple[str, int], _Stream] = {}
    events = _Stream()
    texts: list[tuple[str, str]] = []
    topics = [*_PROTO_COLS, "/events"]
    total = 0
    if progress is not None:
        counts = reader.topics()
        total = sum(counts.get(t, 0) for t in topics)
    for done, m in enumerate(reader.messages(topics=topics), 1):
        if progress is not None and done % PROGRESS_EVERY == 0:
            progress(done, total)
        msg = m.message
        if m.topic == "/events":
            events.log.append(m.log_time_ns)
            texts.append((_LEVEL_NAMES.get(msg.level, "INFO"), f"[{msg.name}] {msg.message}"))
            continue
        s = streams.setdefault((m.topic, int(getattr(msg, "corner", 0))), _Stream())
        s.sim.append(msg.sim_time_ns if msg.HasField("sim_time_ns") else None)
        s.wall.append(int(msg.timestamp_ns))
        s.log.append(m.log_time_ns)
        s.values.append(tuple(getattr(msg, f) for f in _PROTO_COLS[m.topic]))
    if progress is not None:
        progress(total, total)
    return streams, events, texts


def _sim_seconds(s: _Stream, t0_log: int, step_h: Callable[[np.ndarray], np.ndarray | None]) -> np.ndarray:
    """Simulated seconds of a stream's rows: ``sim_time_ns``; else ``step * h``; else log time - t0."""
    if all(v is not None for v in s.sim):
        return np.asarray(s.sim, dtype=np.int64) / 1e9
    from_step = step_h(np.asarray(s.values))
    if from_step is not None:
        return from_step
    return (np.asarray(s.log, dtype=np.int64) - t0_log) / 1e9


def _place_events(events: _Stream, sim_base: TimeBase | None, pairs: tuple[np.ndarray, np.ndarray],
                  t0_log: int) -> V.Stamps:
    """Stamps of the events (see the module docstring); ``pairs``: (wall ns, sim s) of the samples."""
    log = np.asarray(events.log, dtype=np.int64)
    wall_s, sim_s = pairs
    if sim_base is not None and sim_base.simulated:
        sim = (log - sim_base.epoch_ns) / 1e9
        if len(sim_s) == 0:
            return V.Stamps(sim)
        idx = np.clip(np.searchsorted(sim_s, sim, side="right") - 1, 0, len(sim_s) - 1)
        return V.Stamps(sim, wall_s[idx])
    if len(wall_s) == 0:
        return V.Stamps((log - t0_log) / 1e9, log)
    idx = np.clip(np.searchsorted(wall_s, log, side="right") - 1, 0, len(wall_s) - 1)
    return V.Stamps(sim_s[idx], log)


@dataclass
class LoadedLog:
    """An MCAP log read into memory for the views (:func:`load_log`)."""

    path: str
    complete: bool
    run: dict[str, str]
    period_s: float | None
    h_s: float | None
    segments: list[tuple[str, float]]
    streams: dict[tuple[str, int], _Stream]
    events: _Stream
    texts: list[tuple[str, str]]

    @property
    def corners(self) -> list[int]:
        return sorted({c for _, c in self.streams}) or [0]

    @property
    def plane(self) -> V.PhasePlane:
        """The phase plane of the views: z scaled by 1/omega, bounds from the plant states."""
        return V.PhasePlane.for_omega(None if self.period_s is None else 2 * math.pi / self.period_s,
                                      _extent(self.streams))

    def blueprint(self) -> Any:
        """The blueprint for what the log holds: its corners, segments, forcing period and extent."""
        return V.build_blueprint(self.corners, [n for n, _ in self.segments] or ["all"], self.period_s,
                                 plane=self.plane)


def load_log(log_path: str | os.PathLike[str], poincare_period_s: float | None = None,
             progress: ProgressCallback | None = None) -> LoadedLog:
    """Read a log for the views. ``poincare_period_s`` defaults to ``2 pi / omega`` from the metadata;
    ``progress(done, total)`` is called every :data:`PROGRESS_EVERY` messages read and at the end.

    Raises :class:`bridge.mcap_log.LogInitializationError` for an unreadable log.
    """
    from bridge.mcap_log import LogReader

    with LogReader(log_path) as reader:
        metadata = reader.metadata()
        run = reader.run_metadata()
        streams, events, texts = _read(reader, progress)
        complete = reader.complete
    period = poincare_period_s
    if period is None:
        omega = _find_number(metadata, ("omega",))
        period = 2 * math.pi / omega if omega else None
    h_s = _find_number(metadata, ("h_s", "h"))
    return LoadedLog(os.fspath(log_path), complete, dict(run), period, h_s, _segments(run, h_s), streams,
                     events, texts)


def log_mcap(rec: Any, log_path: str | os.PathLike[str],
             poincare_period_s: float | None = None) -> ViewReport:
    """Log an mrhil MCAP log into ``rec`` (see :func:`log_loaded`; the blueprint is not sent)."""
    return log_loaded(rec, load_log(log_path, poincare_period_s))


def log_loaded(rec: Any, log: LoadedLog) -> ViewReport:
    """Log a loaded log into ``rec`` with the views of :mod:`bridge.views`, styling included."""
    seg = V._Segmenter(log.segments)
    period, h_s, streams = log.period_s, log.h_s, log.streams
    logs = [s.log[0] for s in streams.values() if s.log] + log.events.log[:1]
    t0_log = min(logs) if logs else 0

    def step_h(values: np.ndarray) -> np.ndarray | None:
        return None if h_s is None or values.shape[1] != 9 else values[:, 8] * h_s

    plane = log.plane
    V.log_styling(rec, log.corners, seg.names, plane)
    rows: dict[str, int] = {t: 0 for t in (*_PROTO_COLS, "/events")}
    by_seg: dict[str, int] = {}
    pairs_w: list[np.ndarray] = []
    pairs_s: list[np.ndarray] = []
    sim_lo, sim_hi = math.inf, -math.inf
    for (topic, corner), s in sorted(streams.items()):
        rows[topic] += len(s.log)
        wall = np.asarray(s.wall, dtype=np.int64)
        st = V.Stamps(_sim_seconds(s, t0_log, step_h), wall)
        arr = np.asarray(s.values, dtype=float)
        cols = {name: arr[:, i] for i, name in enumerate(_PROTO_COLS[topic])}
        sim_lo, sim_hi = min(sim_lo, float(st.sim_s.min())), max(sim_hi, float(st.sim_s.max()))
        if topic in ("/plant/state", "/controller/state"):
            pairs_w.append(wall)
            pairs_s.append(st.sim_s)
        if topic == "/plant/state":
            V.log_plant(rec, corner, st, cols, plane)
            for name, mask in seg.split(st.sim_s):
                if period is None:
                    break
                n = V.log_poincare(rec, corner, name, st.take(mask), cols["y_m"][mask], cols["z_mps"][mask],
                                   period, plane=plane)
                by_seg[name] = by_seg.get(name, 0) + n
        elif topic == "/controller/state":
            V.log_controller(rec, corner, st, cols)
            V.log_latency_histogram(rec, corner, cols["latency_ns"])
        elif topic == "/decoded/sensor":
            V.log_sensor(rec, corner, st, cols)
        else:
            V.log_command(rec, corner, st, cols)
    rows["/events"] = len(log.events.log)
    _log_event_rows(rec, log, pairs_w, pairs_s, t0_log)
    sim_range = (sim_lo, sim_hi) if sim_lo <= sim_hi else None
    return ViewReport(log.path, None, rows, sum(by_seg.values()), period, log.complete, by_seg,
                      sim_range, tuple(log.corners), tuple(log.segments))


def _log_event_rows(rec: Any, log: LoadedLog, pairs_w: list[np.ndarray], pairs_s: list[np.ndarray],
                    t0_log: int) -> None:
    """The events, placed on both timelines, and one line per segment switch."""
    events, texts, run, segments = log.events, log.texts, log.run, log.segments
    if pairs_w:
        w, s = np.concatenate(pairs_w), np.concatenate(pairs_s)
        order = np.argsort(w, kind="stable")
        pairs = (w[order], np.maximum.accumulate(s[order]))
    else:
        pairs = (np.zeros(0, np.int64), np.zeros(0))
    base = TimeBase.from_metadata(run.get("time_base"))
    st = _place_events(events, base, pairs, t0_log) if events.log else V.Stamps(np.zeros(0))
    levels = [lv for lv, _ in texts]
    lines = [tx for _, tx in texts]
    sim = list(st.sim_s)
    wall = None if st.wall_ns is None else list(st.wall_ns)
    for name, t in segments:
        sim.append(t)
        levels.append("INFO")
        lines.append(f"[view] segment {name!r} starts at sim t = {t:.6g} s")
        if wall is not None:
            idx = int(np.clip(np.searchsorted(pairs[1], t, side="left"), 0, max(len(pairs[0]) - 1, 0)))
            wall.append(int(pairs[0][idx]) if len(pairs[0]) else 0)
    V.log_events(rec, V.Stamps(np.asarray(sim, float), None if wall is None else np.asarray(wall, np.int64)),
                 levels, lines)


def _extent(streams: Mapping[tuple[str, int], _Stream]) -> tuple[float, float] | None:
    """``(|y|max, |z|max)`` of the plant states (for the axis labels), None without any."""
    ys: list[float] = []
    zs: list[float] = []
    for (topic, _), s in streams.items():
        if topic == "/plant/state" and s.values:
            arr = np.asarray(s.values, dtype=float)
            ys.append(float(np.nanmax(np.abs(arr[:, 0]))))
            zs.append(float(np.nanmax(np.abs(arr[:, 2]))))
    if not ys or not (max(ys) > 0 and max(zs) > 0):
        return None
    return max(ys), max(zs)


def mcap_to_rrd(log_path: str | os.PathLike[str], out_rrd: str | os.PathLike[str], app_id: str = V.APP_ID,
                poincare_period_s: float | None = None,
                progress: ProgressCallback | None = None) -> ViewReport:
    """Write the views of an MCAP log to ``out_rrd`` (temp file + rename), blueprint included.

    The file is created with the process umask (0644 typically). Raises
    :class:`bridge.mcap_log.LogInitializationError` for an unreadable log and ``OSError`` naming
    ``out_rrd`` when it cannot be written.
    """
    log = load_log(log_path, poincare_period_s, progress)
    dst = os.fspath(out_rrd)
    folder = os.path.dirname(os.path.abspath(dst))
    fd, tmp = tempfile.mkstemp(prefix=".view-", suffix=".rrd", dir=folder)
    os.close(fd)
    try:
        rec = V.open_recording(tmp, app_id=app_id, blueprint=log.blueprint())
        report = log_loaded(rec, log)
        rec.flush()
        rec.disconnect()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600
        os.replace(tmp, dst)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return replace(report, out_path=dst)
