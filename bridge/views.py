"""Rerun views of a run: one blueprint, one ``log_<stream>()`` per source, batched logging.

Timelines: ``sim_time`` (the plant's simulated time, s since the run's t = 0, a Rerun duration; the
blueprint's timeline) and ``wall_time`` (the wall clock, a Rerun timestamp). See
:mod:`bridge.mcap_log.timebase` for where each message's simulated time comes from.

Entities, per corner ``c`` (``/corner{c}``; the corner is in every frame and state):

- ``/corner{c}/plant/{y,x,z,road,u1,u2,current1,current2}``: plant state (scalars);
  ``/corner{c}/plant/phase``: the phase-plane point of each sample (:class:`PhasePlane`);
- ``/corner{c}/poincare/{segment}``: the Poincaré section, the phase-plane point strobed on the
  simulated time at ``t = k * 2 pi / omega`` (linear interpolation), one entity (colour) per segment
  (``before`` / ``after`` control);
- ``/corner{c}/controller/{y,z,u1,u2,current1_raw,current2_raw,current1,current2,latency_us}``;
  ``/corner{c}/controller/latency_hist``: a histogram of the loop latency (static);
- ``/corner{c}/bus/sensor/{displacement,velocity}``, ``/corner{c}/bus/command/{current1,current2}``;
- ``/corner{c}/axes/{phase,poincare}``: the axis labels of the two 2-D views (static);
- ``/events``: a text log (events of every source, and one line per segment switch).

Styling (series names with units, colours) is logged once as static data; bulk data goes through
``RecordingStream.send_columns``. Every function takes the ``RecordingStream`` to use; nothing
touches Rerun's global recording. :class:`LiveView` buffers samples and sends them in batches from
its own thread, so a real-time loop only appends to a list. The MCAP -> Rerun conversion is
:mod:`bridge.views_mcap`.
"""

from __future__ import annotations

import math
import os
import queue
import shutil
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from bridge.mcap_log.timebase import TimeBase

__all__ = [
    "SIM_TIMELINE", "WALL_TIMELINE", "LiveView", "PhasePlane", "Stamps", "build_blueprint",
    "corner_root", "find_viewer", "has_display", "log_styling", "open_recording", "poincare_points",
    "segment_color",
]

SIM_TIMELINE = "sim_time"
WALL_TIMELINE = "wall_time"
APP_ID = "mrhil"
PHASE_PERIODS = 4  # forcing periods shown by the phase portrait (trailing, simulated time)
PHASE_WINDOW_S = 5.0  # its window when the forcing period is unknown

# (entity under the corner root, series name with unit, RGB colour)
_STYLES: tuple[tuple[str, str, tuple[int, int, int]], ...] = (
    ("plant/y", "plant y [m]", (31, 119, 180)),
    ("plant/x", "plant x [m]", (44, 160, 44)),
    ("plant/z", "plant z [m/s]", (255, 127, 14)),
    ("plant/road", "road f(t) [m]", (127, 127, 127)),
    ("plant/u1", "plant u1 [m/s]", (148, 103, 189)),
    ("plant/u2", "plant u2 [m/s²]", (140, 86, 75)),
    ("plant/current1", "plant I1 [A]", (227, 119, 194)),
    ("plant/current2", "plant I2 [A]", (188, 189, 34)),
    ("controller/y", "controller y [m]", (23, 190, 207)),
    ("controller/z", "controller z [m/s]", (214, 39, 40)),
    ("controller/u1", "controller u1 = K1 y [m/s]", (148, 103, 189)),
    ("controller/u2", "controller u2 = K2 z [m/s²]", (140, 86, 75)),
    ("controller/current1_raw", "I1 before saturation [A]", (255, 152, 150)),
    ("controller/current2_raw", "I2 before saturation [A]", (197, 176, 213)),
    ("controller/current1", "I1 commanded [A]", (214, 39, 40)),
    ("controller/current2", "I2 commanded [A]", (148, 103, 189)),
    ("controller/latency_us", "loop latency [µs]", (31, 119, 180)),
    ("bus/sensor/displacement", "SENSOR y [m]", (174, 199, 232)),
    ("bus/sensor/velocity", "SENSOR z [m/s]", (255, 187, 120)),
    ("bus/command/current1", "DAMPER_CMD I1 [A]", (152, 223, 138)),
    ("bus/command/current2", "DAMPER_CMD I2 [A]", (219, 219, 141)),
)
# Poincaré colours by segment: before control, after control, then any other segment names
_SEGMENT_COLORS = {"before": (31, 119, 180), "after": (255, 127, 14)}
_PALETTE = ((44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75))


@dataclass(frozen=True)
class PhasePlane:
    """How the y-z phase plane is drawn in Rerun's 2-D views (which put +y downwards, 1:1 aspect).

    A sample ``(y [m], z [m/s])`` is drawn at ``(y, -z * z_scale)``: ``z_scale = 1 / omega`` (s) makes
    both axes metres (a harmonic orbit at the forcing frequency is a circle, so the panel is filled),
    and the minus sign puts +z upwards on screen. Hover values are these drawn coordinates.
    ``extent``: ``(|y|max, |z|max * z_scale)`` of the data (the views' bounds), None if unknown.
    """

    z_scale: float = 1.0
    extent: tuple[float, float] | None = None

    @classmethod
    def for_omega(cls, omega: float | None, extent_m: tuple[float, float] | None = None) -> PhasePlane:
        """``z_scale = 1 / omega`` (rad/s) when known; ``extent_m``: ``(|y|max [m], |z|max [m/s])``."""
        scale = 1.0 / omega if omega else 1.0
        ext = None if extent_m is None else (extent_m[0], extent_m[1] * scale)
        return cls(scale, ext)

    @property
    def z_label(self) -> str:
        return "z [m/s]" if self.z_scale == 1.0 else f"z/ω [m] (ω = {1.0 / self.z_scale:.4g} rad/s)"

    def xy(self, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Drawn positions ``(K, 2)`` of samples ``y`` (m), ``z`` (m/s)."""
        return np.column_stack([np.asarray(y, float), -self.z_scale * np.asarray(z, float)])


def corner_root(corner: int) -> str:
    """The entity root of corner ``corner``: ``/corner{corner}``."""
    return f"/corner{int(corner)}"


def segment_color(name: str, index: int) -> tuple[int, int, int]:
    """The Poincaré colour of segment ``name`` (the ``index``-th of the run)."""
    return _SEGMENT_COLORS.get(name, _PALETTE[index % len(_PALETTE)])


# ---------------------------------------------------------------------------------------- blueprint
def _trailing(window_s: float) -> Any:
    import rerun as rr

    return rr.VisibleTimeRange(SIM_TIMELINE, start=rr.TimeRangeBoundary.cursor_relative(seconds=-window_s),
                               end=rr.TimeRangeBoundary.cursor_relative())


def _everything() -> Any:
    import rerun as rr

    return rr.VisibleTimeRange(SIM_TIMELINE, start=rr.TimeRangeBoundary.infinite(),
                               end=rr.TimeRangeBoundary.infinite())


def _corner_views(corner: int, segments: Sequence[str], phase_window_s: float, label: str,
                  phase_periods: int | None, plane: PhasePlane) -> Any:
    """The panels of one corner: time series left; phase portrait, Poincaré section, latency right."""
    import rerun as rr
    import rerun.blueprint as rrb

    r = corner_root(corner)
    everything = _everything()
    whole = rrb.TimeAxis(view_range=rr.TimeRange(start=rr.TimeRangeBoundary.infinite(),
                                                 end=rr.TimeRangeBoundary.infinite()))
    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop)
    bounds = None
    if plane.extent is not None:
        ay, az = plane.extent
        bounds = rrb.VisualBounds2D(x_range=(-1.25 * ay, 1.25 * ay), y_range=(-1.25 * az, 1.25 * az))
    zl = plane.z_label
    window = (f"last {phase_periods} forcing periods ({phase_window_s:.3g} s)" if phase_periods
              else f"last {phase_window_s:.3g} s")
    def series(name: str, *paths: str) -> Any:  # over the whole run, on sim_time
        return rrb.TimeSeriesView(name=name + label, contents=[f"{r}/{p}" for p in paths],
                                  time_ranges=everything, axis_x=whole, plot_legend=legend)

    left = rrb.Vertical(
        series("Displacement y, x, road [m] vs sim time [s]", "plant/y", "plant/x", "plant/road",
               "controller/y", "bus/sensor/displacement"),
        series("Velocity z [m/s] vs sim time [s]", "plant/z", "controller/z", "bus/sensor/velocity"),
        series("Feedback u1 = K1 y [m/s], u2 = K2 z [m/s²]", "plant/u1", "plant/u2", "controller/u1",
               "controller/u2"),
        series("Coil currents I1, I2 [A]", "controller/current1_raw", "controller/current2_raw",
               "controller/current1", "controller/current2", "plant/current1", "plant/current2",
               "bus/command/**"),
    )
    names = ", ".join(f"{s}" for s in segments)
    right = rrb.Vertical(
        rrb.Spatial2DView(name=f"Phase portrait y [m] →, {zl} ↑: {window}{label}",
                          contents=[f"{r}/plant/phase", f"{r}/axes/phase/**"],
                          time_ranges=_trailing(phase_window_s), visual_bounds=bounds),
        rrb.Spatial2DView(name=f"Poincaré section y [m] →, {zl} ↑: whole run ({names}){label}",
                          contents=[f"{r}/poincare/**", f"{r}/axes/poincare/**"], time_ranges=everything,
                          visual_bounds=bounds),
        rrb.Horizontal(
            series("Loop latency [µs] vs sim time [s]", "controller/latency_us"),
            rrb.BarChartView(name=f"Latency histogram: samples vs latency [µs] (last bin: ≥ p99.5){label}",
                             origin=f"{r}/controller/latency_hist"),
        ),
        row_shares=[3, 3, 2],
    )
    return rrb.Horizontal(left, right, column_shares=[3, 2])


def build_blueprint(corners: Sequence[int] = (0,), segments: Sequence[str] = ("before", "after"),
                    forcing_period_s: float | None = None, phase_periods: int = PHASE_PERIODS,
                    plane: PhasePlane | None = None) -> Any:
    """The mrhil blueprint on the ``sim_time`` timeline (see the module docstring for the entities).

    Per corner (one tab each when there are several): y/x/road, z, the feedback terms and the currents
    over the whole run; the y-z phase portrait over the last ``phase_periods`` forcing periods
    (``forcing_period_s = 2 pi / omega`` s; 5 s when unknown) before the time cursor; the Poincaré
    section of the whole run, one colour per segment; the loop latency and its histogram. Below: the
    event log. The time panel follows the end of the recording; the blueprint and selection panels
    start collapsed. ``plane``: how the phase plane is drawn (default: ``z_scale = 1/omega`` from the
    forcing period, bounds from the data when given). Raises ValueError for a non-positive period.
    """
    import rerun.blueprint as rrb

    if forcing_period_s is not None and not forcing_period_s > 0:
        raise ValueError(f"forcing_period_s must be > 0, got {forcing_period_s!r}")
    window = PHASE_WINDOW_S if forcing_period_s is None else phase_periods * forcing_period_s
    periods = None if forcing_period_s is None else phase_periods
    if plane is None:
        plane = PhasePlane.for_omega(None if forcing_period_s is None else 2 * math.pi / forcing_period_s)
    corners = list(corners) or [0]
    if len(corners) == 1:
        top = _corner_views(corners[0], segments, window, "", periods, plane)
    else:
        top = rrb.Tabs(*[_corner_views(c, segments, window, f" - corner {c}", periods, plane)
                         for c in corners])
    events = rrb.TextLogView(name="Events (all sources; segment switches)", origin="/events")
    return rrb.Blueprint(rrb.Vertical(top, events, row_shares=[6, 1]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline=SIM_TIMELINE, play_state="following", state="collapsed"),
                         collapse_panels=False)


def log_styling(rec: Any, corners: Sequence[int] = (0,), segments: Sequence[str] = ("before", "after"),
                plane: PhasePlane | None = None) -> None:
    """Log series names and colours once, as static data, and the 2-D views' axes with their labels
    (at the ends of the axes, ``plane.extent``; 0.1 m each way when unknown)."""
    import rerun as rr

    plane = plane if plane is not None else PhasePlane()
    ay, az = plane.extent if plane.extent is not None else (0.1, 0.1)
    for c in corners:
        r = corner_root(c)
        for entity, name, color in _STYLES:
            rec.log(f"{r}/{entity}", rr.SeriesLines(names=name, colors=[color], widths=1.5), static=True)
        rec.log(f"{r}/plant/phase", rr.Points2D.from_fields(radii=-1.5, colors=[(31, 119, 180)]), static=True)
        for i, seg in enumerate(segments):
            rec.log(f"{r}/poincare/{seg}",
                    rr.Points2D.from_fields(radii=-3.0, colors=[segment_color(seg, i)]), static=True)
        for view in ("phase", "poincare"):  # drawn +z is up: the z label at drawn y = -az
            rec.log(f"{r}/axes/{view}", rr.LineStrips2D(
                [[(-ay, 0.0), (ay, 0.0)], [(0.0, az), (0.0, -az)]], colors=[(150, 150, 150)], radii=-0.75),
                static=True)
            rec.log(f"{r}/axes/{view}/labels", rr.Points2D(
                [(ay, 0.0), (0.0, -az)], radii=-2.0, colors=[(150, 150, 150)],
                labels=["y [m]", plane.z_label], show_labels=True), static=True)


# ---------------------------------------------------------------------------------------- loggers
@dataclass(frozen=True)
class Stamps:
    """The two clocks of a batch of rows: ``sim_s`` (simulated, s) and ``wall_ns`` (ns since the Unix
    epoch, or None where unknown)."""

    sim_s: np.ndarray
    wall_ns: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.sim_s)

    def take(self, keep: np.ndarray) -> Stamps:
        return Stamps(self.sim_s[keep], None if self.wall_ns is None else self.wall_ns[keep])

    def indexes(self) -> list[Any]:
        import rerun as rr

        sim_ns = np.round(np.asarray(self.sim_s, dtype=np.float64) * 1e9).astype(np.int64)
        out = [rr.TimeColumn(SIM_TIMELINE, duration=sim_ns.astype("timedelta64[ns]"))]
        if self.wall_ns is not None:
            wall = np.asarray(self.wall_ns, dtype="datetime64[ns]")
            out.append(rr.TimeColumn(WALL_TIMELINE, timestamp=wall))
        return out


def _scalars(rec: Any, entity: str, st: Stamps, values: np.ndarray) -> None:
    import rerun as rr

    if len(st) == 0:
        return
    rec.send_columns(entity, indexes=st.indexes(),
                     columns=rr.Scalars.columns(scalars=np.asarray(values, float)))


def _points(rec: Any, entity: str, st: Stamps, xy: np.ndarray) -> None:
    import rerun as rr

    if len(st) == 0:
        return
    rec.send_columns(entity, indexes=st.indexes(),
                     columns=rr.Points2D.columns(positions=np.asarray(xy, float)))


_PLANT_FIELDS = {"y_m": "y", "x_m": "x", "z_mps": "z", "road_m": "road", "u1": "u1", "u2": "u2",
                 "current1_a": "current1", "current2_a": "current2"}
_CTRL_FIELDS = {"y_m": "y", "z_mps": "z", "u1": "u1", "u2": "u2", "current1_raw_a": "current1_raw",
                "current2_raw_a": "current2_raw", "current1_a": "current1", "current2_a": "current2"}


def log_plant(rec: Any, corner: int, st: Stamps, cols: Mapping[str, np.ndarray],
              plane: PhasePlane | None = None) -> None:
    """Plant state columns (``y_m``, ``x_m``, ``z_mps``, ...) -> ``plant/*`` and ``plant/phase``."""
    r = corner_root(corner)
    for name, entity in _PLANT_FIELDS.items():
        if name in cols:
            _scalars(rec, f"{r}/plant/{entity}", st, cols[name])
    if "y_m" in cols and "z_mps" in cols:
        _points(rec, f"{r}/plant/phase", st, (plane or PhasePlane()).xy(cols["y_m"], cols["z_mps"]))


def log_controller(rec: Any, corner: int, st: Stamps, cols: Mapping[str, np.ndarray]) -> None:
    """Controller state columns -> ``controller/*`` (latency in µs; -1 ns rows are not samples)."""
    r = corner_root(corner)
    for name, entity in _CTRL_FIELDS.items():
        if name in cols:
            _scalars(rec, f"{r}/controller/{entity}", st, cols[name])
    if "latency_ns" in cols:
        lat = np.asarray(cols["latency_ns"], float)
        keep = lat >= 0
        _scalars(rec, f"{r}/controller/latency_us", st.take(keep), lat[keep] / 1e3)


def log_sensor(rec: Any, corner: int, st: Stamps, cols: Mapping[str, np.ndarray]) -> None:
    """Decoded SENSOR frames -> ``bus/sensor/*`` (invalid velocities are NaN: gaps in the plot)."""
    r = corner_root(corner)
    _scalars(rec, f"{r}/bus/sensor/displacement", st, cols["displacement_m"])
    _scalars(rec, f"{r}/bus/sensor/velocity", st, cols["velocity_mps"])


def log_command(rec: Any, corner: int, st: Stamps, cols: Mapping[str, np.ndarray]) -> None:
    """Decoded DAMPER_CMD frames -> ``bus/command/*``."""
    r = corner_root(corner)
    _scalars(rec, f"{r}/bus/command/current1", st, cols["current1_a"])
    _scalars(rec, f"{r}/bus/command/current2", st, cols["current2_a"])


def log_events(rec: Any, st: Stamps, levels: Sequence[str], texts: Sequence[str]) -> None:
    """Events -> ``/events`` (a Rerun TextLog)."""
    import rerun as rr

    if len(st) == 0:
        return
    rec.send_columns("/events", indexes=st.indexes(), columns=rr.TextLog.columns(text=texts, level=levels))


def log_poincare(rec: Any, corner: int, segment: str, st: Stamps, y: np.ndarray, z: np.ndarray,
                 period_s: float, *, open_start: bool = False, plane: PhasePlane | None = None) -> int:
    """Poincaré points of one segment's samples -> ``poincare/{segment}``; returns how many.

    The strobe runs on ``st.sim_s``; the wall time of each point is interpolated. ``open_start``:
    leave out a point at the first sample's time (it belongs to the previous batch).
    """
    if len(st) < 2:
        return 0
    tk, pts = poincare_points(st.sim_s, y, z, period_s)
    if open_start:
        keep = tk > st.sim_s[0]
        tk, pts = tk[keep], pts[keep]
    if len(tk) == 0:
        return 0
    wall = None if st.wall_ns is None else np.round(np.interp(tk, st.sim_s, st.wall_ns)).astype(np.int64)
    _points(rec, f"{corner_root(corner)}/poincare/{segment}", Stamps(tk, wall),
            (plane or PhasePlane()).xy(pts[:, 0], pts[:, 1]))
    return len(tk)


def log_latency_histogram(rec: Any, corner: int, latency_ns: np.ndarray, bins: int = 50) -> None:
    """A histogram of the loop latency (static) -> ``controller/latency_hist`` (bins in µs).

    The bins span 0 .. the 99.5th percentile; slower samples are counted in the last bin.
    """
    import rerun as rr

    lat = np.asarray(latency_ns, float) / 1e3
    lat = lat[np.isfinite(lat) & (lat >= 0)]
    if lat.size == 0:
        return
    top = max(float(np.percentile(lat, 99.5)), 1.0)
    counts, edges = np.histogram(np.minimum(lat, top), bins=bins, range=(0.0, top))
    chart = rr.BarChart(counts, abscissa=0.5 * (edges[:-1] + edges[1:]), widths=np.diff(edges))
    rec.log(f"{corner_root(corner)}/controller/latency_hist", chart, static=True)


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
def find_viewer() -> str | None:
    """The ``rerun`` viewer executable: the one beside this Python (the venv's ``bin``) first, then PATH.

    ``mrhil`` called by its full path (systemd, CI) has no venv on PATH; the viewer installed with
    rerun-sdk sits next to ``sys.executable``. Returns None if there is none.
    """
    here = os.path.dirname(os.path.abspath(sys.executable))
    path = os.pathsep.join(p for p in (here, os.environ.get("PATH", "")) if p)
    return shutil.which("rerun", path=path)


def has_display() -> bool:
    """True when a native viewer window can open (``DISPLAY`` or ``WAYLAND_DISPLAY`` set; macOS and
    Windows always)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_recording(target: str, app_id: str = APP_ID, blueprint: Any = None) -> Any:
    """Open a ``RecordingStream`` for ``--rerun spawn|connect[=URL]|FILE.rrd`` (or a ``rerun+http://`` URL).

    The blueprint (default :func:`build_blueprint`) is sent as the default; styling is not logged
    (the caller knows the corners and segments: :func:`log_styling`). ``spawn`` uses
    :func:`find_viewer`. Raises ``ValueError`` naming ``target`` when it is none of these, and
    ``RuntimeError`` for ``spawn`` with no viewer installed or no display.
    """
    import rerun as rr

    bp = blueprint if blueprint is not None else build_blueprint()
    rec = rr.RecordingStream(app_id)
    if target == "spawn":
        exe = find_viewer()
        if exe is None:
            raise RuntimeError("no `rerun` viewer beside this Python or on PATH (pip install rerun-sdk)")
        if not has_display():
            raise RuntimeError("no display (DISPLAY / WAYLAND_DISPLAY unset): cannot spawn a viewer window")
        rr.spawn(executable_path=exe, recording=rec, default_blueprint=bp)
    elif target == "connect" or target.startswith("connect=") or target.startswith("connect:"):
        url = target.partition("=")[2] or target.partition(":")[2] or None
        rec.connect_grpc(url, default_blueprint=bp)
    elif target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        rec.connect_grpc(target, default_blueprint=bp)
    elif target.endswith(".rrd"):
        rec.save(target, default_blueprint=bp)
    else:
        raise ValueError(f"--rerun target {target!r} must be 'spawn', 'connect[=URL]' or a FILE.rrd")
    return rec


@dataclass
class _Segmenter:
    """Segment of a simulated time: ``starts`` = ``[(name, start s)]`` in order (empty: ``"all"``)."""

    starts: Sequence[tuple[str, float]]
    names: list[str] = field(init=False)

    def __post_init__(self) -> None:
        self.names = [n for n, _ in self.starts] or ["all"]

    def split(self, t: np.ndarray) -> list[tuple[str, np.ndarray]]:
        """``[(segment name, boolean mask of t)]`` for the segments that hold samples of ``t``."""
        if not self.starts:
            return [("all", np.ones(len(t), dtype=bool))]
        edges = [s for _, s in self.starts[1:]]
        idx = np.searchsorted(np.asarray(edges, float), t, side="right")
        return [(name, idx == i) for i, (name, _) in enumerate(self.starts) if np.any(idx == i)]


class LiveView:
    """Batched Rerun logging for a live run: ``plant()``/``controller()``/``event()`` only append.

    Every ``batch`` samples of a stream the buffer is handed to a background thread that sends it
    with ``send_columns``. ``close()`` sends what is left (and the latency histograms).
    ``poincare_period_s``: strobe period of the Poincaré section (None: none); ``time_base``: gives
    the controller states' simulated time from their counters (None: plant ``sim_time_ns`` only, and
    the wall time since the first sample elsewhere); ``segments``: ``[(name, simulated start s)]``,
    for the section's colours. Styling for corner 0 is logged at once, for other corners when seen.
    """

    def __init__(self, rec: Any, batch: int = 500, poincare_period_s: float | None = None,
                 time_base: TimeBase | None = None, segments: Sequence[tuple[str, float]] = ()) -> None:
        from bridge.mcap_log.timebase import SimClock, TimeBase

        self.rec = rec
        self.batch = int(batch)
        self.period_s = poincare_period_s
        self._clock = SimClock(time_base if time_base is not None else TimeBase())
        self._segments = _Segmenter(list(segments))
        period = poincare_period_s
        self._plane = PhasePlane.for_omega(None if period is None else 2 * math.pi / period)
        self._t0_ns: int | None = None
        self._bufs: dict[str, list[tuple[Any, ...]]] = {"plant": [], "controller": [], "event": []}
        self._latency: dict[int, list[float]] = {}
        self._last_plant: dict[int, tuple[float, int, float, float]] = {}
        self._styled: set[int] = set()
        self._q: queue.SimpleQueue[tuple[str, list[tuple[Any, ...]]] | None] = queue.SimpleQueue()
        self.errors = 0
        self._style(0)
        self._thread = threading.Thread(target=self._run, name="rerun-liveview", daemon=True)
        self._thread.start()

    def _style(self, corner: int) -> None:
        if corner not in self._styled:
            self._styled.add(corner)
            log_styling(self.rec, [corner], self._segments.names, self._plane)

    def _sim_s(self, t_ns: int, sim_ns: int | None) -> float:
        if sim_ns is not None:
            return sim_ns / 1e9
        if self._t0_ns is None:
            self._t0_ns = t_ns
        return (t_ns - self._t0_ns) / 1e9

    def _append(self, stream: str, row: tuple[Any, ...]) -> None:
        buf = self._bufs[stream]
        buf.append(row)
        if len(buf) >= self.batch:
            self._bufs[stream] = []
            self._q.put((stream, buf))

    def plant(self, t_ns: int, **fields: Any) -> None:
        """Queue one plant sample (the fields of ``Recorder.plant_state``; ``t_ns`` wall)."""
        sim = fields.get("sim_time_ns")
        if sim is not None:
            self._clock.plant(int(fields.get("corner") or 0), t_ns, int(sim))
        self._append("plant", (self._sim_s(t_ns, sim), t_ns, fields))

    def controller(self, t_ns: int, **fields: Any) -> None:
        """Queue one controller sample (the fields of ``Recorder.controller_state``; ``t_ns`` wall)."""
        counter = fields.get("counter")
        corner = int(fields.get("corner") or 0)
        sim = None if counter is None else self._clock.sample(corner, int(counter), t_ns)
        self._append("controller", (self._sim_s(t_ns, sim), t_ns, fields))

    def event(self, t_ns: int, level: str, source: str, text: str) -> None:
        """Queue one event (``t_ns`` wall; placed at the simulated time of the latest sample)."""
        self._append("event", (self._sim_s(t_ns, self._clock.at_wall(t_ns)), t_ns, str(level).upper(),
                               f"[{source}] {text}"))

    def flush(self) -> None:
        """Hand every partial buffer to the sender thread."""
        for stream, buf in list(self._bufs.items()):
            if buf:
                self._bufs[stream] = []
                self._q.put((stream, buf))

    def close(self) -> None:
        """Send what is buffered, the latency histograms, and stop the sender thread."""
        self.flush()
        self._q.put(None)
        self._thread.join(30)
        for corner, lat in self._latency.items():
            log_latency_histogram(self.rec, corner, np.asarray(lat))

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
        st = Stamps(np.fromiter((r[0] for r in rows), float, len(rows)),
                    np.fromiter((r[1] for r in rows), np.int64, len(rows)))
        if stream == "event":
            log_events(self.rec, st, [r[2] for r in rows], [r[3] for r in rows])
            return
        corners = np.fromiter((int(r[2].get("corner") or 0) for r in rows), np.int64, len(rows))
        for corner in np.unique(corners).tolist():
            keep = corners == corner
            part = [r for r, k in zip(rows, keep, strict=True) if k]
            self._send_corner(stream, int(corner), st.take(keep), part)

    def _send_corner(self, stream: str, corner: int, st: Stamps, rows: list[tuple[Any, ...]]) -> None:
        self._style(corner)
        keys = set().union(*(r[2].keys() for r in rows))
        cols = {k: np.array([r[2].get(k, np.nan) for r in rows], dtype=float)
                for k in keys if not isinstance(rows[0][2].get(k), str)}
        if stream == "controller":
            log_controller(self.rec, corner, st, cols)
            if "latency_ns" in cols:
                self._latency.setdefault(corner, []).extend(cols["latency_ns"].tolist())
            return
        log_plant(self.rec, corner, st, cols, self._plane)
        if self.period_s is None or "y_m" not in cols or "z_mps" not in cols:
            return
        t, w, y, z = st.sim_s, st.wall_ns, cols["y_m"], cols["z_mps"]
        last = self._last_plant.get(corner)
        if last is not None:  # bridge the gap to the previous batch
            t, y, z = np.r_[last[0], t], np.r_[last[2], y], np.r_[last[3], z]
            w = None if w is None else np.r_[last[1], w]
        self._last_plant[corner] = (float(t[-1]), 0 if w is None else int(w[-1]), float(y[-1]), float(z[-1]))
        both = Stamps(t, w)
        for name, mask in self._segments.split(t):
            log_poincare(self.rec, corner, name, both.take(mask), y[mask], z[mask], self.period_s,
                         open_start=last is not None, plane=self._plane)

