"""Rerun views of a run: one blueprint, one ``_log_<stream>()`` per source, batched logging.

Entities (timeline ``time``: seconds since the first message, as a Rerun duration):

- ``/plant/{y,x,z,road,u1,u2,current1,current2}``: plant state (scalars); ``/plant/phase``: the
  point (y, z) at each step; ``/plant/poincare``: the Poincaré section, (y, z) strobed once per
  forcing period ``T = 2 pi / omega`` (linear interpolation between steps).
- ``/controller/{y,z,u1,u2,current1_raw,current2_raw,current1,current2,latency_us}`` and
  ``/controller/phase``; ``/controller/latency_hist``: a histogram of the loop latency.
- ``/bus/sensor/{displacement,velocity}``, ``/bus/command/{current1,current2}``: decoded frames.
- ``/events``: a text log.

Styling (series names, colours) is logged once as static data; bulk data goes through
``RecordingStream.send_columns``. Every function takes the ``RecordingStream`` to use; nothing
touches Rerun's global recording. :class:`LiveView` buffers samples and sends them in batches
from its own thread, so a real-time loop only appends to a list.
"""

from __future__ import annotations

import json
import math
import os
import queue
import tempfile
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "LiveView",
    "ViewReport",
    "build_blueprint",
    "log_mcap",
    "log_styling",
    "mcap_to_rrd",
    "open_recording",
    "poincare_points",
]

TIMELINE = "time"
APP_ID = "mrhil"

# (entity, series name, RGB colour)
_STYLES: tuple[tuple[str, str, tuple[int, int, int]], ...] = (
    ("/plant/y", "plant y [m]", (31, 119, 180)),
    ("/plant/x", "plant x [m]", (44, 160, 44)),
    ("/plant/z", "plant z [m/s]", (255, 127, 14)),
    ("/plant/road", "road [m]", (127, 127, 127)),
    ("/plant/u1", "plant u1", (148, 103, 189)),
    ("/plant/u2", "plant u2", (140, 86, 75)),
    ("/plant/current1", "plant I1 [A]", (227, 119, 194)),
    ("/plant/current2", "plant I2 [A]", (188, 189, 34)),
    ("/controller/y", "controller y [m]", (23, 190, 207)),
    ("/controller/z", "controller z [m/s]", (214, 39, 40)),
    ("/controller/u1", "controller u1 = K1 y", (148, 103, 189)),
    ("/controller/u2", "controller u2 = K2 z", (140, 86, 75)),
    ("/controller/current1_raw", "I1 before saturation [A]", (255, 152, 150)),
    ("/controller/current2_raw", "I2 before saturation [A]", (197, 176, 213)),
    ("/controller/current1", "I1 commanded [A]", (214, 39, 40)),
    ("/controller/current2", "I2 commanded [A]", (148, 103, 189)),
    ("/controller/latency_us", "loop latency [us]", (31, 119, 180)),
    ("/bus/sensor/displacement", "sensor y [m]", (174, 199, 232)),
    ("/bus/sensor/velocity", "sensor z [m/s]", (255, 187, 120)),
    ("/bus/command/current1", "frame I1 [A]", (152, 223, 138)),
    ("/bus/command/current2", "frame I2 [A]", (219, 219, 141)),
)


def build_blueprint(phase_window_s: float = 5.0) -> Any:
    """The mrhil blueprint: time series (y, x, z, feedback terms, currents), the y-z phase portrait
    over a trailing ``phase_window_s`` window, the Poincaré section, loop latency (series and
    histogram) and the event log."""
    import rerun as rr
    import rerun.blueprint as rrb

    trailing = rr.VisibleTimeRange(
        TIMELINE,
        start=rr.TimeRangeBoundary.cursor_relative(seconds=-float(phase_window_s)),
        end=rr.TimeRangeBoundary.cursor_relative(),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(
                    name="Displacement y, x",
                    origin="/",
                    contents=[
                        "/plant/y",
                        "/plant/x",
                        "/plant/road",
                        "/controller/y",
                        "/bus/sensor/displacement",
                    ],
                ),
                rrb.TimeSeriesView(
                    name="Velocity z",
                    origin="/",
                    contents=["/plant/z", "/controller/z", "/bus/sensor/velocity"],
                ),
                rrb.TimeSeriesView(
                    name="Feedback terms u1 = K1 y, u2 = K2 z",
                    origin="/",
                    contents=["/plant/u1", "/plant/u2", "/controller/u1", "/controller/u2"],
                ),
                rrb.TimeSeriesView(
                    name="Coil currents",
                    origin="/",
                    contents=[
                        "/controller/current1_raw",
                        "/controller/current2_raw",
                        "/controller/current1",
                        "/controller/current2",
                        "/plant/current1",
                        "/plant/current2",
                        "/bus/command/**",
                    ],
                ),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(
                    name=f"Phase portrait y-z (trailing {phase_window_s:g} s)",
                    origin="/",
                    contents=["/plant/phase", "/controller/phase"],
                    time_ranges=trailing,
                ),
                rrb.Spatial2DView(name="Poincaré section (y, z)", origin="/", contents=["/plant/poincare"]),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="Loop latency", origin="/", contents=["/controller/latency_us"]),
                    rrb.BarChartView(name="Latency histogram", origin="/controller/latency_hist"),
                ),
                rrb.TextLogView(name="Events", origin="/events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def log_styling(rec: Any) -> None:
    """Log series names and colours once, as static data."""
    import rerun as rr

    for entity, name, color in _STYLES:
        rec.log(entity, rr.SeriesLines(names=name, colors=[color], widths=1.5), static=True)
    rec.log("/plant/phase", rr.Points2D.from_fields(radii=0.002, colors=[(31, 119, 180)]), static=True)
    rec.log("/controller/phase", rr.Points2D.from_fields(radii=0.002, colors=[(214, 39, 40)]), static=True)
    rec.log("/plant/poincare", rr.Points2D.from_fields(radii=0.003, colors=[(44, 160, 44)]), static=True)


# ---------------------------------------------------------------------------------------- loggers
def _time(t_s: np.ndarray) -> Any:
    import rerun as rr

    return rr.TimeColumn(TIMELINE, duration=np.asarray(t_s, dtype=np.float64))


def _scalars(rec: Any, entity: str, t_s: np.ndarray, values: np.ndarray) -> None:
    import rerun as rr

    if len(t_s) == 0:
        return
    rec.send_columns(
        entity, indexes=[_time(t_s)], columns=rr.Scalars.columns(scalars=np.asarray(values, float))
    )


def _points(rec: Any, entity: str, t_s: np.ndarray, xy: np.ndarray) -> None:
    import rerun as rr

    if len(t_s) == 0:
        return
    rec.send_columns(
        entity, indexes=[_time(t_s)], columns=rr.Points2D.columns(positions=np.asarray(xy, float))
    )


_PLANT_FIELDS = {
    "y_m": "y",
    "x_m": "x",
    "z_mps": "z",
    "road_m": "road",
    "u1": "u1",
    "u2": "u2",
    "current1_a": "current1",
    "current2_a": "current2",
}
_CTRL_FIELDS = {
    "y_m": "y",
    "z_mps": "z",
    "u1": "u1",
    "u2": "u2",
    "current1_raw_a": "current1_raw",
    "current2_raw_a": "current2_raw",
    "current1_a": "current1",
    "current2_a": "current2",
}


def _log_plant(rec: Any, t_s: np.ndarray, cols: Mapping[str, np.ndarray]) -> None:
    """Plant state columns (``y_m``, ``x_m``, ``z_mps``, ...) -> ``/plant/*`` and ``/plant/phase``."""
    for field, name in _PLANT_FIELDS.items():
        if field in cols:
            _scalars(rec, f"/plant/{name}", t_s, cols[field])
    if "y_m" in cols and "z_mps" in cols:
        _points(rec, "/plant/phase", t_s, np.column_stack([cols["y_m"], cols["z_mps"]]))


def _log_controller(rec: Any, t_s: np.ndarray, cols: Mapping[str, np.ndarray]) -> None:
    """Controller state columns -> ``/controller/*`` (latency in microseconds)."""
    for field, name in _CTRL_FIELDS.items():
        if field in cols:
            _scalars(rec, f"/controller/{name}", t_s, cols[field])
    if "latency_ns" in cols:
        _scalars(rec, "/controller/latency_us", t_s, np.asarray(cols["latency_ns"], float) / 1e3)
    if "y_m" in cols and "z_mps" in cols:
        _points(rec, "/controller/phase", t_s, np.column_stack([cols["y_m"], cols["z_mps"]]))


def _log_sensor(rec: Any, t_s: np.ndarray, cols: Mapping[str, np.ndarray]) -> None:
    """Decoded sensor frames -> ``/bus/sensor/*`` (invalid velocities are NaN: gaps in the plot)."""
    _scalars(rec, "/bus/sensor/displacement", t_s, cols["displacement_m"])
    _scalars(rec, "/bus/sensor/velocity", t_s, cols["velocity_mps"])


def _log_command(rec: Any, t_s: np.ndarray, cols: Mapping[str, np.ndarray]) -> None:
    """Decoded damper commands -> ``/bus/command/*``."""
    _scalars(rec, "/bus/command/current1", t_s, cols["current1_a"])
    _scalars(rec, "/bus/command/current2", t_s, cols["current2_a"])


def _log_events(rec: Any, t_s: np.ndarray, levels: Sequence[str], texts: Sequence[str]) -> None:
    """Events -> ``/events`` (a Rerun TextLog)."""
    import rerun as rr

    if len(t_s) == 0:
        return
    rec.send_columns("/events", indexes=[_time(t_s)], columns=rr.TextLog.columns(text=texts, level=levels))


def _log_poincare(rec: Any, t_s: np.ndarray, y: np.ndarray, z: np.ndarray, period_s: float | None) -> int:
    """Poincaré section points -> ``/plant/poincare``; returns how many."""
    if period_s is None or len(t_s) < 2:
        return 0
    ts, pts = poincare_points(t_s, y, z, period_s)
    _points(rec, "/plant/poincare", ts, pts)
    return len(ts)


def _log_latency_histogram(rec: Any, latency_ns: np.ndarray, bins: int = 50) -> None:
    """A histogram of the loop latency (static) -> ``/controller/latency_hist``."""
    import rerun as rr

    lat = np.asarray(latency_ns, float) / 1e3
    lat = lat[np.isfinite(lat)]
    if lat.size == 0:
        return
    counts, edges = np.histogram(lat, bins=bins)
    centres = 0.5 * (edges[:-1] + edges[1:])
    rec.log("/controller/latency_hist", rr.BarChart(counts, abscissa=centres), static=True)


def poincare_points(
    t_s: np.ndarray, y: np.ndarray, z: np.ndarray, period_s: float, phase_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Strobe (y, z) at ``t = phase_s + k * period_s`` inside ``[t_s[0], t_s[-1]]`` (linear interpolation).

    Returns ``(t_k, points)`` with ``points`` of shape ``(K, 2)``. Raises ``ValueError`` for a
    non-positive period.
    """
    if not period_s > 0:
        raise ValueError(f"period_s must be > 0, got {period_s!r}")
    t = np.asarray(t_s, float)
    k0 = math.ceil((t[0] - phase_s) / period_s)
    k1 = math.floor((t[-1] - phase_s) / period_s)
    tk = phase_s + period_s * np.arange(k0, k1 + 1)
    return tk, np.column_stack([np.interp(tk, t, y), np.interp(tk, t, z)])


# ---------------------------------------------------------------------------------------- sinks
def open_recording(target: str, app_id: str = APP_ID, blueprint: Any = None) -> Any:
    """Open a ``RecordingStream`` for ``--rerun spawn|connect[=URL]|FILE.rrd`` (or a ``rerun+http://`` URL).

    The blueprint (default :func:`build_blueprint`) is sent as the default and styling is logged.
    Raises ``ValueError`` naming ``target`` when it is none of these.
    """
    import rerun as rr

    bp = blueprint if blueprint is not None else build_blueprint()
    rec = rr.RecordingStream(app_id)
    if target == "spawn":
        rec.spawn(default_blueprint=bp)
    elif target == "connect" or target.startswith("connect=") or target.startswith("connect:"):
        url = target.partition("=")[2] or target.partition(":")[2] or None
        rec.connect_grpc(url, default_blueprint=bp)
    elif target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        rec.connect_grpc(target, default_blueprint=bp)
    elif target.endswith(".rrd"):
        rec.save(target, default_blueprint=bp)
    else:
        raise ValueError(f"--rerun target {target!r} must be 'spawn', 'connect[=URL]' or a FILE.rrd")
    log_styling(rec)
    return rec


class LiveView:
    """Batched Rerun logging for a live run: ``plant()``/``controller()``/``event()`` only append.

    Every ``batch`` samples of a stream the buffer is handed to a background thread that sends it
    with ``send_columns``. ``close()`` sends what is left (and the latency histogram). ``t0_ns``:
    the time origin (default: the first sample). ``poincare_period_s``: strobe period for the
    Poincaré section (None: none).
    """

    def __init__(
        self,
        rec: Any,
        batch: int = 500,
        t0_ns: int | None = None,
        poincare_period_s: float | None = None,
    ) -> None:
        self.rec = rec
        self.batch = int(batch)
        self.t0_ns = t0_ns
        self.period_s = poincare_period_s
        self._bufs: dict[str, list[tuple[Any, ...]]] = {"plant": [], "controller": [], "event": []}
        self._latency: list[float] = []
        self._last_plant: tuple[float, float, float] | None = None
        self._q: queue.SimpleQueue[tuple[str, list[tuple[Any, ...]]] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="rerun-liveview", daemon=True)
        self._thread.start()
        self.errors = 0

    def _t(self, t_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = t_ns
        return (t_ns - self.t0_ns) / 1e9

    def _append(self, stream: str, row: tuple[Any, ...]) -> None:
        buf = self._bufs[stream]
        buf.append(row)
        if len(buf) >= self.batch:
            self._bufs[stream] = []
            self._q.put((stream, buf))

    def plant(self, t_ns: int, **fields: float) -> None:
        """Queue one plant sample (the fields of ``Recorder.plant_state``)."""
        self._append("plant", (self._t(t_ns), fields))

    def controller(self, t_ns: int, **fields: Any) -> None:
        """Queue one controller sample (the fields of ``Recorder.controller_state``)."""
        self._append("controller", (self._t(t_ns), fields))

    def event(self, t_ns: int, level: str, source: str, text: str) -> None:
        """Queue one event."""
        self._append("event", (self._t(t_ns), str(level).upper(), f"[{source}] {text}"))

    def flush(self) -> None:
        """Hand every partial buffer to the sender thread."""
        for stream, buf in list(self._bufs.items()):
            if buf:
                self._bufs[stream] = []
                self._q.put((stream, buf))

    def close(self) -> None:
        """Send what is buffered, the latency histogram, and stop the sender thread."""
        self.flush()
        self._q.put(None)
        self._thread.join(30)
        if self._latency:
            _log_latency_histogram(self.rec, np.asarray(self._latency))

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            try:
                self._send(*item)
            except Exception:
                self.errors += 1

    def _send(self, stream: str, rows: list[tuple[Any, ...]]) -> None:
        t = np.fromiter((r[0] for r in rows), float, len(rows))
        if stream == "event":
            _log_events(self.rec, t, [r[1] for r in rows], [r[2] for r in rows])
            return
        keys = set().union(*(r[1].keys() for r in rows))
        cols = {
            k: np.array([r[1].get(k, np.nan) for r in rows], dtype=float)
            for k in keys
            if not isinstance(rows[0][1].get(k), str)
        }
        if stream == "plant":
            _log_plant(self.rec, t, cols)
            if self.period_s is not None and "y_m" in cols and "z_mps" in cols:
                tt, yy, zz = t, cols["y_m"], cols["z_mps"]
                if self._last_plant is not None:  # bridge the gap to the previous batch
                    tt = np.concatenate([[self._last_plant[0]], tt])
                    yy = np.concatenate([[self._last_plant[1]], yy])
                    zz = np.concatenate([[self._last_plant[2]], zz])
                _log_poincare_open(self.rec, tt, yy, zz, self.period_s)
                self._last_plant = (float(tt[-1]), float(yy[-1]), float(zz[-1]))
        else:
            _log_controller(self.rec, t, cols)
            if "latency_ns" in cols:
                self._latency.extend(cols["latency_ns"].tolist())


def _log_poincare_sim(
    rec: Any, t_s: np.ndarray, cols: Mapping[str, np.ndarray], period_s: float | None, h_s: float | None
) -> int:
    """Poincaré section of a recorded plant. With the step size ``h_s`` known the strobe runs on the
    simulated time ``step * h_s`` (exact for lockstep or slowed runs) and the points are placed on
    the log timeline by interpolation; otherwise it runs on the log time."""
    if period_s is None or len(t_s) < 2:
        return 0
    steps = cols.get("step")
    if h_s is None or steps is None or not np.all(np.diff(steps) > 0):
        return _log_poincare(rec, t_s, cols["y_m"], cols["z_mps"], period_s)
    t_sim = steps * h_s
    tk, pts = poincare_points(t_sim, cols["y_m"], cols["z_mps"], period_s)
    _points(rec, "/plant/poincare", np.interp(tk, t_sim, t_s), pts)
    return len(tk)


def _log_poincare_open(rec: Any, t: np.ndarray, y: np.ndarray, z: np.ndarray, period_s: float) -> None:
    """Section points in the half-open interval ``(t[0], t[-1]]`` so consecutive batches do not repeat."""
    if len(t) < 2:
        return
    tk, pts = poincare_points(t, y, z, period_s)
    keep = tk > t[0]
    if keep.any():
        _points(rec, "/plant/poincare", tk[keep], pts[keep])


# ---------------------------------------------------------------------------------------- MCAP
@dataclass(frozen=True)
class ViewReport:
    """What :func:`log_mcap` / :func:`mcap_to_rrd` logged."""

    log_path: str
    out_path: str | None
    rows: dict[str, int]
    poincare_points: int
    poincare_period_s: float | None
    log_complete: bool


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


_PROTO_COLS = {
    "/plant/state": ("y_m", "x_m", "z_mps", "road_m", "u1", "u2", "current1_a", "current2_a", "step"),
    "/controller/state": (
        "y_m",
        "z_mps",
        "u1",
        "u2",
        "current1_raw_a",
        "current2_raw_a",
        "current1_a",
        "current2_a",
        "latency_ns",
    ),
    "/decoded/sensor": ("displacement_m", "velocity_mps"),
    "/decoded/command": ("current1_a", "current2_a"),
}


def log_mcap(
    rec: Any, log_path: str | os.PathLike[str], poincare_period_s: float | None = None
) -> ViewReport:
    """Log an mrhil MCAP log into ``rec`` with the views above (one ``send_columns`` per entity).

    ``poincare_period_s`` defaults to ``2 pi / omega`` with ``omega`` found in the log's metadata.
    Raises :class:`bridge.mcap_log.LogInitializationError` for an unreadable log.
    """
    from bridge.mcap_log import LogReader

    with LogReader(log_path) as reader:
        metadata = reader.metadata()
        period = poincare_period_s
        if period is None:
            omega = _find_number(metadata, ("omega",))
            period = 2 * math.pi / omega if omega else None
        h_s = _find_number(metadata, ("h_s", "h"))
        t_by: dict[str, list[int]] = {topic: [] for topic in (*_PROTO_COLS, "/events")}
        v_by: dict[str, list[tuple[float, ...]]] = {topic: [] for topic in _PROTO_COLS}
        levels: list[str] = []
        texts: list[str] = []
        for m in reader.messages(topics=[*t_by]):
            t_by[m.topic].append(m.log_time_ns)
            if m.topic == "/events":
                levels.append(_LEVEL_NAMES.get(m.message.level, "INFO"))
                texts.append(f"[{m.message.name}] {m.message.message}")
            else:
                msg = m.message
                v_by[m.topic].append(tuple(getattr(msg, f) for f in _PROTO_COLS[m.topic]))
        complete = reader.complete
    starts = [ts[0] for ts in t_by.values() if ts]
    t0 = min(starts) if starts else 0
    rows = {topic: len(ts) for topic, ts in t_by.items()}
    n_poincare = 0
    for topic, names in _PROTO_COLS.items():
        if not t_by[topic]:
            continue
        t_s = (np.asarray(t_by[topic], dtype=np.int64) - t0) / 1e9
        arr = np.asarray(v_by[topic], dtype=float)
        cols = {name: arr[:, i] for i, name in enumerate(names)}
        if topic == "/plant/state":
            _log_plant(rec, t_s, cols)
            n_poincare = _log_poincare_sim(rec, t_s, cols, period, h_s)
        elif topic == "/controller/state":
            _log_controller(rec, t_s, cols)
            _log_latency_histogram(rec, cols["latency_ns"])
        elif topic == "/decoded/sensor":
            _log_sensor(rec, t_s, cols)
        else:
            _log_command(rec, t_s, cols)
    if t_by["/events"]:
        _log_events(rec, (np.asarray(t_by["/events"], dtype=np.int64) - t0) / 1e9, levels, texts)
    return ViewReport(os.fspath(log_path), None, rows, n_poincare, period, complete)


_LEVEL_NAMES = {0: "TRACE", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}


def mcap_to_rrd(
    log_path: str | os.PathLike[str],
    out_rrd: str | os.PathLike[str],
    app_id: str = APP_ID,
    poincare_period_s: float | None = None,
) -> ViewReport:
    """Write the views of an MCAP log to ``out_rrd`` (temp file + rename), blueprint included.

    Raises :class:`bridge.mcap_log.LogInitializationError` for an unreadable log and ``OSError``
    naming ``out_rrd`` when it cannot be written.
    """
    dst = os.fspath(out_rrd)
    folder = os.path.dirname(os.path.abspath(dst))
    fd, tmp = tempfile.mkstemp(prefix=".view-", suffix=".rrd", dir=folder)
    os.close(fd)
    try:
        rec = open_recording(tmp, app_id=app_id)
        report = log_mcap(rec, log_path, poincare_period_s)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, dst)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return ViewReport(report.log_path, dst, report.rows, report.poincare_points, report.poincare_period_s,
                      report.log_complete)  # fmt: skip
