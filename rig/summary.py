"""The HIL run summary: motion class before/after control, RMS/peak figures, latency, faults.

Everything here is computed from the recorded series (the MCAP's ``/plant/state`` channel read back
by ``bridge.mcap_log.LogReader``), never from in-memory state of the run, so the summary is evidence
from the log. The motion class comes from ``plant_sim.analysis.classify.classify_series``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence

    from bridge.mcap_log import LogReader
    from plant_sim.model import SuspensionParams
    from rig.config import HilConfig, Segment

FloatArray = NDArray[np.float64]

__all__ = ["MIN_PERIODS", "MODEL_LAMBDA_LABEL", "PlantSeries", "build_summary", "classify_segment",
           "data_indicators", "forcing_periods", "format_summary", "jsonable", "read_plant_series",
           "segment_stats"]


@dataclass
class PlantSeries:
    """Plant state series at the sensor rate (simulated time ``t_s = step * h``)."""

    t_s: FloatArray
    y_m: FloatArray
    z_mps: FloatArray
    x_m: FloatArray
    u1: FloatArray
    u2: FloatArray
    fail_safe: NDArray[np.bool_]

    def window(self, t0_s: float, t1_s: float) -> PlantSeries:
        """The samples with ``t0_s < t <= t1_s`` (the states a segment's periods ended in)."""
        eps = 1e-9 * max(1.0, abs(t1_s))
        sel = (self.t_s > t0_s + eps) & (self.t_s <= t1_s + eps)
        return PlantSeries(self.t_s[sel], self.y_m[sel], self.z_mps[sel], self.x_m[sel], self.u1[sel],
                           self.u2[sel], self.fail_safe[sel])


def read_plant_series(mcap_path: str | Path | Sequence[str | Path], h: float,
                      corner: int | None = None) -> PlantSeries:
    """Read ``/plant/state`` back from a recorded MCAP (or the files of a rotated one, in order);
    ``h`` is the plant's internal step (s); ``corner``: that corner's states only (None: all).

    Raises whatever ``bridge.mcap_log.LogReader`` raises on an unreadable file.
    """
    from bridge.mcap_log import LogReader

    paths = [mcap_path] if isinstance(mcap_path, (str, Path)) else list(mcap_path)
    rows: list[tuple[float, ...]] = []
    for path in paths:
        with LogReader(path) as reader:
            for msg in _plant_messages(reader):
                if corner is None or int(msg.corner) == corner:
                    rows.append((float(msg.step) * h, msg.y_m, msg.z_mps, msg.x_m, msg.u1, msg.u2,
                                 float(msg.fail_safe)))
    if not rows:
        arr = np.zeros((0, 7))
    else:
        arr = np.asarray(rows, dtype=np.float64)
        arr = arr[np.argsort(arr[:, 0], kind="stable")]
    return PlantSeries(arr[:, 0].copy(), arr[:, 1].copy(), arr[:, 2].copy(), arr[:, 3].copy(),
                       arr[:, 4].copy(), arr[:, 5].copy(), arr[:, 6] > 0.5)


def read_sensor_y(mcap_path: str | Path | Sequence[str | Path],
                  corner: int | None = None) -> tuple[FloatArray, FloatArray]:
    """``(t_s, y_m)`` of the decoded SENSOR frames of a log (or of a rotated log's files; ``corner``:
    that corner's only) - vehicle mode, where no plant state is recorded."""
    from bridge.mcap_log import LogReader

    t: list[int] = []
    y: list[float] = []
    paths = [mcap_path] if isinstance(mcap_path, (str, Path)) else list(mcap_path)
    for path in paths:
        with LogReader(path) as reader:
            for item in reader.messages(topics=["/decoded/sensor"]):
                if corner is None or int(item.message.corner) == corner:
                    t.append(item.log_time_ns)
                    y.append(item.message.displacement_m)
    ta = (np.asarray(t, dtype=np.int64) - (t[0] if t else 0)) / 1e9
    return ta.astype(np.float64), np.asarray(y, dtype=np.float64)


def _plant_messages(reader: LogReader) -> Iterator[Any]:
    """Decoded ``PlantState`` protobuf messages from a LogReader (topic ``/plant/state``)."""
    for item in reader.messages(topics=["/plant/state"]):
        yield item.message


def segment_stats(series: PlantSeries) -> dict[str, float]:
    """RMS and peak of body displacement x and relative displacement y (metres) over the series."""
    if series.t_s.size == 0:
        return {"n": 0}
    return {
        "n": int(series.t_s.size),
        "t_start_s": float(series.t_s[0]),
        "t_stop_s": float(series.t_s[-1]),
        "x_rms_m": float(np.sqrt(np.mean(series.x_m**2))),
        "x_peak_m": float(np.max(np.abs(series.x_m))),
        "y_rms_m": float(np.sqrt(np.mean(series.y_m**2))),
        "y_peak_m": float(np.max(np.abs(series.y_m))),
        "u1_rms": float(np.sqrt(np.mean(series.u1**2))),
        "u2_rms": float(np.sqrt(np.mean(series.u2**2))),
        "fail_safe_fraction": float(np.mean(series.fail_safe)),
    }


# A class needs at least this many forcing periods after the transient: the 0-1 test needs 20 section
# points (plant_sim.analysis.indicators.zero_one_test) and period detection needs 3 repeats of an
# N-cycle (4N points), so 20 periods decide period-1 to period-5 and support a non-periodic verdict.
MIN_PERIODS = 20

MODEL_LAMBDA_LABEL = "model \u03bb (offline, not this run)"
DATA_LAMBDA_LABEL = "data \u03bb (this run, Rosenstein)"
ZERO_ONE_LABEL = "0-1 K (this run's section)"


def forcing_periods(span_s: float, omega: float, transient_s: float) -> int:
    """Whole forcing periods ``T = 2π/ω`` in a segment of ``span_s`` seconds after ``transient_s`` (>= 0)."""
    period = 2.0 * math.pi / omega
    return max(0, math.floor((span_s - transient_s) / period + 1e-9))


@functools.lru_cache(maxsize=32)
def model_lyapunov(params: SuspensionParams, y0: float = 0.0, z0: float = 0.0) -> tuple[float | None, str]:
    """Largest Lyapunov exponent (1/s) of Eq. 12 with ``params`` (its K1, K2 as continuous feedback).

    This is the OFFLINE MODEL's exponent, the same for every run with these parameters (lockstep,
    realtime, vcan): it says nothing of the recorded closed loop, and the summary labels it so
    (:data:`MODEL_LAMBDA_LABEL`). It stays the classifier's exponent evidence because a recorded series
    is short and quantised, and the 0-1 test alone misreads quasi-periodic motion on a few hundred
    section points; the data-driven indicators are reported beside it (:func:`data_indicators`).
    Uses the analysis defaults (h = 0.01 s, 600 s, 200 s transient); cached per parameter set (every
    corner of a run with the same gains shares it).
    Returns (exponent or None, source description).
    """
    try:
        from plant_sim.analysis.lyapunov import largest_lyapunov

        res = largest_lyapunov(params, y0, z0, 0.01, 600.0, 200.0)
    except Exception as err:  # evidence is optional; the summary says why it is missing
        return None, f"model exponent unavailable: {type(err).__name__}: {err}"
    return (None if res.exponent is None else float(res.exponent)), (
        f"offline model (Eq. 12, K1={float(params.K1):g}, K2={float(params.K2):g} as continuous feedback, "
        f"h=0.01 s, 600 s, transient 200 s, {res.to_dict().get('method')})"
    )


def data_indicators(series: PlantSeries, omega: float, transient_s: float,
                    zero_one_k: float | None, period: int | None) -> dict[str, Any]:
    """Indicators of this run computed from the recorded series alone.

    * ``data_lyapunov_per_s``: the largest exponent (1/s) by nearest-neighbour divergence in
      ``(y, z, cos ωt, sin ωt)`` (Rosenstein; ``plant_sim.analysis.data_lyapunov``), after the transient;
      On a section that repeats (``period`` not None) the value is kept with a ``data_lyapunov_note``:
      it is the estimator's floor on this record, not evidence of chaos;
    * ``zero_one_K``: the 0-1 test on the recorded section's y (K ≈ 0 regular, ≈ 1 chaotic), as the
      classifier computed it (it is not applied to a section that repeats).

    Each value is None with an ``*_na`` reason when it cannot be computed.
    """
    out: dict[str, Any] = {"data_lyapunov_label": DATA_LAMBDA_LABEL, "data_lyapunov_per_s": None,
                           "data_lyapunov_na": None, "zero_one_label": ZERO_ONE_LABEL,
                           "zero_one_K": zero_one_k, "zero_one_na": None}
    if zero_one_k is None:
        out["zero_one_na"] = (f"the section repeats with period {period}" if period is not None
                              else "fewer than 20 section points")
    try:
        from plant_sim.analysis.data_lyapunov import lyapunov_from_data

        est = lyapunov_from_data(series.t_s - series.t_s[0], series.y_m, series.z_mps, omega, transient_s)
    except Exception as err:  # an indicator is optional; say why it is missing
        out["data_lyapunov_na"] = f"{type(err).__name__}: {err}"
        return out
    lam = est.get("exponent_per_s")
    if lam is None or not math.isfinite(lam):
        out["data_lyapunov_na"] = f"too few points after the transient ({est.get('n_points')} resampled)"
    else:
        out["data_lyapunov_per_s"] = float(lam)
        out["data_lyapunov_settings"] = {k: est.get(k) for k in ("dt", "fit_s", "n_points")}
        if period is not None:  # a short quantised record of a periodic orbit reads a small positive λ
            out["data_lyapunov_note"] = (f"not evidence of chaos: the section repeats with period {period}, "
                                         "so this is the estimator's floor on this record (noise, "
                                         "quantisation, finite length)")
    return out


def _not_enough(n_periods: int, span_s: float, transient_s: float) -> dict[str, Any]:
    """The classification entry of a segment too short for a class."""
    text = f"not enough data ({n_periods} periods; need {MIN_PERIODS})"
    na = "not enough data"
    return {"class": None, "status": na, "periods": n_periods, "periods_needed": MIN_PERIODS,
            "error": text, "reason": f"the {span_s:g} s segment less the {transient_s:g} s transient holds "
                                     f"{n_periods} forcing periods; a class needs {MIN_PERIODS}",
            "decided_by": None,
            "indicators": {"model_lyapunov_label": MODEL_LAMBDA_LABEL, "model_lyapunov_per_s": None,
                           "model_lyapunov_na": f"no class to support: {na}",
                           "data_lyapunov_label": DATA_LAMBDA_LABEL, "data_lyapunov_per_s": None,
                           "data_lyapunov_na": na, "zero_one_label": ZERO_ONE_LABEL, "zero_one_K": None,
                           "zero_one_na": na}}


def _decided_by(result: dict[str, Any]) -> str:
    """Which indicator decided the class (see ``plant_sim.analysis.classify.verdict``)."""
    ev = result.get("evidence") or {}
    cls = result.get("class")
    if cls == "escape":
        return "escape (this run: non-finite or beyond the escape bound)"
    if ev.get("period") is not None:
        return "section period (this run)"
    if ev.get("lyapunov") is not None:
        return MODEL_LAMBDA_LABEL
    if ev.get("zero_one_K") is not None:
        return ZERO_ONE_LABEL
    return "no indicator (default verdict)"


def classify_segment(series: PlantSeries, omega: float, transient_s: float,
                     params: SuspensionParams | None = None, span_s: float | None = None) -> dict[str, Any]:
    """Motion class of a segment by ``plant_sim.analysis.classify.classify_series`` with its evidence.

    The segment's own start is its time origin for the transient; ``span_s`` (s) is the segment's
    length (default: the series' own). A segment with fewer than :data:`MIN_PERIODS` forcing periods
    after the transient gets no class (``status`` "not enough data", ``periods``, ``periods_needed``).
    With ``params`` (sine road, the segment's gains) the OFFLINE model's largest Lyapunov exponent
    (:func:`model_lyapunov`) is the classifier's exponent evidence, labelled as such in ``indicators``
    beside the data-driven ones (:func:`data_indicators`). Returns ``{"class", "status", "evidence",
    "indicators", "decided_by", ...}``; ``class`` is None with an ``error`` when the analysis is
    unavailable or the segment is too short.
    """
    try:
        from plant_sim.analysis.classify import classify_series
    except ImportError as err:
        return {"class": None, "status": "unavailable", "error": f"classification unavailable: {err}"}
    if span_s is None:
        span_s = float(series.t_s[-1] - series.t_s[0]) if series.t_s.size else 0.0
    n_periods = forcing_periods(span_s, omega, transient_s)
    if n_periods < MIN_PERIODS or series.t_s.size < 16:
        return _not_enough(n_periods, span_s, transient_s)
    t = series.t_s - series.t_s[0]
    lam, source = (None, "none (non-sine road or no model)") if params is None else model_lyapunov(params)
    try:
        result = classify_series(t, series.y_m, series.z_mps, omega, transient_s, lyapunov=lam)
    except Exception as err:  # the summary must say why, not crash the rig
        return {"class": None, "status": "unavailable", "error": f"{type(err).__name__}: {err}"}
    result.settings["lyapunov_source"] = source
    out = _jsonable_classification(result)
    out["status"] = "classified"
    out["periods"] = n_periods
    out["periods_needed"] = MIN_PERIODS
    ind = {"model_lyapunov_label": MODEL_LAMBDA_LABEL, "model_lyapunov_per_s": lam,
           "model_lyapunov_source": source,
           "model_lyapunov_na": None if lam is not None else source}
    ind.update(data_indicators(series, omega, transient_s, result.zero_one_K, result.period))
    out["indicators"] = jsonable(ind)
    out["decided_by"] = _decided_by(out)
    return out


def _jsonable_classification(result: Any) -> dict[str, Any]:
    if hasattr(result, "as_dict"):
        d = result.as_dict()
    elif hasattr(result, "to_dict"):
        d = result.to_dict()
    elif hasattr(result, "__dataclass_fields__"):
        from dataclasses import asdict

        d = asdict(result)
    elif isinstance(result, dict):
        d = dict(result)
    else:
        d = {"class": str(result)}
    cls = d.get("cls", d.get("label", d.get("class")))
    if hasattr(cls, "value"):
        cls = cls.value
    return {"class": None if cls is None else str(cls), "evidence": jsonable(d)}


def jsonable(v: Any) -> Any:
    """Make a value JSON-friendly (numpy scalars/arrays, enums, non-finite floats -> None)."""
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist()) if v.size <= 64 else f"array(shape={v.shape})"
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if hasattr(v, "value") and hasattr(v, "name"):
        return v.name
    return v


def _fmt_m(v: Any) -> str:
    return "-" if v is None else f"{v * 1e3:8.3f} mm"


def _fmt_ns(d: dict[str, Any] | None, key: str) -> str:
    if not d or d.get(key) is None:
        return "-"
    if key.endswith("_us"):
        return f"{d[key]:.1f} us"
    return f"{d[key] / 1e3:.1f} us"


def _fmt_value(v: Any, unit: str = "") -> str:
    if v is None:
        return "n/a"
    return (f"{v:.4g}" if isinstance(v, float) else str(v)) + unit


def _indicator_lines(cls: dict[str, Any]) -> list[str]:
    """The evidence lines of a classified segment: this run's indicators, then the offline model's."""
    ev = cls.get("evidence") or {}
    ind = cls.get("indicators") or {}
    lines: list[str] = []
    if not ind:
        return lines
    brief = {k: ev.get(k) for k in ("period", "n_section", "section_points") if k in ev}
    if "periods" in cls:
        brief = {"periods": cls.get("periods"), **brief}
    k_text = (_fmt_value(ind.get("zero_one_K")) if ind.get("zero_one_K") is not None
              else f"n/a ({ind.get('zero_one_na')})")
    d_text = (_fmt_value(ind.get("data_lyapunov_per_s"), " /s") if ind.get("data_lyapunov_per_s") is not None
              else f"n/a ({ind.get('data_lyapunov_na')})")
    if ind.get("data_lyapunov_note"):
        d_text += f" ({ind['data_lyapunov_note']})"
    lines.append("          this run: " + "".join(f"{k}={_fmt_value(v)}, " for k, v in brief.items())
                 + f"{ind.get('zero_one_label')} = {k_text}; {ind.get('data_lyapunov_label')} = {d_text}")
    m = ind.get("model_lyapunov_per_s")
    m_text = _fmt_value(m, " /s") if m is not None else f"n/a ({ind.get('model_lyapunov_na')})"
    lines.append(f"          {ind.get('model_lyapunov_label')} = {m_text}"
                 + (f"  [{ind.get('model_lyapunov_source')}]" if m is not None else ""))
    if cls.get("decided_by"):
        lines.append(f"          class decided by: {cls.get('decided_by')}")
    elif cls.get("reason"):
        lines.append(f"          {cls.get('reason')}")
    return lines


def _stats_note(seg: dict[str, Any], transient_s: float) -> str:
    """What the RMS/peak figures of a segment were computed over (the transient actually left out)."""
    used = seg.get("transient_used_s")
    win = seg.get("stats_window_s") or [seg.get("t_start_s"), seg.get("t_stop_s")]
    span = f"t=({win[0]:g}, {win[1]:g}] s"
    if used is None or used <= 0.0 < transient_s:
        return f"(over the whole segment {span}: shorter than the {transient_s:g} s transient)"
    return f"(over {span}, after the {used:g} s transient)"


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable summary printed by ``mrhil hil``."""
    lines = [f"mrhil hil: {s.get('mode')} on {s.get('bus')}, sensor {s.get('sensor_rate_hz'):g} Hz, "
             f"h = {s.get('h_s'):g} s, q1 = {s.get('q1'):g}, q2 = {s.get('q2'):g}, "
             f"omega = {s.get('omega'):g}"]
    for seg in s.get("segments", []):
        cls = seg.get("classification", {})
        if cls.get("class"):
            cls_text = cls["class"]
        elif cls.get("status") == "not enough data":
            cls_text = cls.get("error", "not enough data")
        else:
            cls_text = f"unclassified ({cls.get('error', 'no result')})"
        st = seg.get("stats", {})
        lines.append(
            f"  {seg['name']:<7} K1={seg['K1']:g} K2={seg['K2']:g} "
            f"t=({seg['t_start_s']:g}, {seg['t_stop_s']:g}] s: "
            f"{cls_text}"
        )
        lines.extend(_indicator_lines(cls))
        ev = cls.get("evidence") or {}
        for note in (ev.get("notes") or [])[:3]:
            lines.append(f"          note: {note}")
        lines.append(
            f"          x rms {_fmt_m(st.get('x_rms_m'))}  peak {_fmt_m(st.get('x_peak_m'))}   "
            f"y rms {_fmt_m(st.get('y_rms_m'))}  peak {_fmt_m(st.get('y_peak_m'))}"
            f"   {_stats_note(seg, float(s.get('transient_s') or 0.0))}"
        )
    lat = s.get("latency") or {}
    lines.append(
        f"  latency (sensor rx -> command tx, controller, last segment): p50 {_fmt_ns(lat, 'p50_us')}  "
        f"p99 {_fmt_ns(lat, 'p99_us')}  max {_fmt_ns(lat, 'max_us')}"
    )
    rt = s.get("round_trip_ns") or {}
    if rt:
        lines.append(
            f"  round trip (plant sensor tx -> command rx): p50 {_fmt_ns(rt, 'p50_ns')}  "
            f"p99 {_fmt_ns(rt, 'p99_ns')}  max {_fmt_ns(rt, 'max_ns')}"
        )
    rts = s.get("rt") or {}
    if rts.get("applied") or rts.get("warnings"):
        lines.append(f"  real-time settings (controller): {', '.join(rts.get('applied') or []) or 'none'}")
        for w in rts.get("warnings") or []:
            lines.append(f"          not applied: {w}")
    lockstep_note = (" (lockstep: commands slower than one period of wall time; the plant waits for each, "
                     "so the simulation is unaffected)"
                     if s.get("mode") == "lockstep" and s.get("controller_deadline_misses") else "")
    lines.append(
        f"  deadline misses: controller {s.get('controller_deadline_misses')}{lockstep_note}, "
        f"plant {s.get('plant_deadline_misses')}; faults: {s.get('faults') or 'none'}"
    )
    from rig.corner_summary import format_corners

    lines.extend(format_corners(s))
    lines.append(f"  wall time {s.get('wall_time_s', 0.0):.1f} s for "
                 f"{s.get('sim_time_s', 0.0):g} s simulated")
    files = s.get("mcap_files")
    rotated = f" (rotated: {len(files)} files, {files[0]} ...)" if files else ""
    lines.append(f"  MCAP: {s.get('mcap')}{rotated}")
    lines.append(f"  Rerun: {s.get('rerun')}")
    return "\n".join(lines)


def _find_latency(metrics: dict[str, Any]) -> dict[str, Any]:
    """The controller's sensor-rx -> command-tx latency figures (``controller.loop.LoopMetrics``)."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        if k.startswith("latency_"):
            out[k[len("latency_"):]] = v
    return out


def build_summary(cfg: HilConfig, segments: list[Segment], result: dict[str, Any], mcap: Path,
                  wall_s: float) -> dict[str, Any]:
    """The run summary (JSON-friendly): classification and figures per segment from the MCAP.

    ``result`` is what the topology returned (``controllers``, ``segments``, ``plant``, ``monitor``,
    ``recorder``); ``wall_s`` the run's wall-clock time in seconds.
    """
    p = cfg.plant
    params = p.params
    omega = float(getattr(params, "omega", 8.0)) if params is not None else 8.0
    s: dict[str, Any] = {
        "mode": cfg.mode, "bus": cfg.bus, "topology": ("vehicle" if cfg.no_plant else
                                                      "processes" if cfg.use_processes else "embedded"),
        "sensor_rate_hz": p.sensor_rate_hz, "h_s": p.h,
        "q1": float(getattr(params, "q1", 1.0)) if params is not None else 1.0,
        "q2": float(getattr(params, "q2", 1.0)) if params is not None else 1.0,
        "omega": omega, "transient_s": cfg.transient_s, "mcap": str(mcap), "wall_time_s": wall_s,
        "before_source": "uncontrolled segment (K1 = K2 = 0 through the bus) run first on the same plant",
        "segments": [],
    }
    ctrls = result.get("controllers", [])
    from bridge.mcap_log.rotate import recording_files

    files = recording_files(mcap) or [mcap]  # a rotated recording: its files in order
    if len(files) > 1 or files[0] != mcap:
        s["mcap_files"] = [str(f) for f in files]
    multi = len(cfg.corners) > 1
    if not cfg.no_plant:
        series = read_plant_series(files, p.h, corner=cfg.corners[0] if multi else None)
        s["sim_time_s"] = float(series.t_s[-1]) if series.t_s.size else 0.0
        s["segments"].extend(_segment_entries(cfg, segments, result.get("segments", []), ctrls, series,
                                              omega))
    by_name = {e["name"]: e for e in s["segments"]}
    s["before"] = (by_name.get("before", {}).get("classification") or {}).get("class")
    s["after"] = (by_name.get("after", {}).get("classification") or {}).get("class")
    last = ctrls[-1] if ctrls else {}
    s["latency"] = _find_latency(last) if last else {}  # p50_us, p99_us, max_us, mean_us, samples
    s["controller_deadline_misses"] = sum(int(c.get("deadline_misses", 0) or 0) for c in ctrls)
    plant = result.get("plant") or {}
    s["plant"] = plant
    s["round_trip_ns"] = plant.get("round_trip_ns", {})
    s["plant_deadline_misses"] = plant.get("deadline_misses")
    if cfg.no_plant:  # vehicle mode: the controller alone, y from the vehicle's sensor frames
        s["segments"].append(_vehicle_entry(cfg, files, ctrls))
    s["controller_final_state"] = [c.get("final_state") for c in ctrls]
    s["faults"] = _faults([seg.name for seg in segments] or ["vehicle"], result)
    s["rt"] = {"applied": list(last.get("rt_applied") or []),
               "warnings": list(last.get("rt_warnings") or [])}
    s["monitor"] = result.get("monitor") or {}
    s["recorder"] = result.get("recorder") or {}
    from rig.corner_summary import corner_summaries

    def entries_of(i: int) -> list[dict[str, Any]]:
        series = read_plant_series(files, p.h, corner=cfg.corners[i])
        return _segment_entries(cfg, segments, result.get("segments", []), [], series, omega, i)

    s["corners"] = corner_summaries(cfg, result, s["segments"], entries_of)
    return jsonable(s)


def _segment_entries(cfg: HilConfig, segments: list[Segment], seg_times: list[dict[str, Any]],
                     ctrls: list[dict[str, Any]], series: PlantSeries, omega: float,
                     corner_index: int = 0) -> list[dict[str, Any]]:
    """One summary entry per segment: gains, time span (s), steady-state stats, motion class (of the
    corner ``cfg.corners[corner_index]``, whose states ``series`` holds)."""
    p = cfg.plant
    params = p.params
    entries: list[dict[str, Any]] = []
    for i, seg in enumerate(segments):
        times = seg_times[i] if i < len(seg_times) else {"t_start_s": 0.0, "t_stop_s": 0.0}
        ccfg = seg.corners[corner_index] if corner_index < len(seg.corners) else seg.controller
        entry: dict[str, Any] = {"name": seg.name, "K1": float(ccfg.K1), "K2": float(ccfg.K2),
                                 "t_start_s": float(times["t_start_s"]), "t_stop_s": float(times["t_stop_s"])}
        part = series.window(entry["t_start_s"], entry["t_stop_s"])
        # steady-state figures: the segment's transient (the switch-on response) is left out, unless
        # the segment is shorter than it (then the whole segment, and the summary says so)
        steady = part.window(entry["t_start_s"] + cfg.transient_s, entry["t_stop_s"])
        use_steady = steady.t_s.size >= 4
        entry["stats"] = segment_stats(steady if use_steady else part)
        entry["stats_window_s"] = [entry["t_start_s"] + cfg.transient_s if use_steady else entry["t_start_s"],
                                   entry["t_stop_s"]]
        entry["transient_used_s"] = cfg.transient_s if use_steady else 0.0
        seg_params = None
        if params is not None and getattr(p, "road", None) is None:  # exponent needs the sine road
            # the offline model of Eq. 12 takes the segment's gains as its continuous feedback inputs
            seg_params = params.replace(K1=entry["K1"], K2=entry["K2"])
        entry["classification"] = classify_segment(part, omega, cfg.transient_s, seg_params,
                                                   span_s=entry["t_stop_s"] - entry["t_start_s"])
        if i < len(ctrls):
            entry["controller"] = ctrls[i]
        entries.append(entry)
    return entries


def _vehicle_entry(cfg: HilConfig, files: list[Path], ctrls: list[dict[str, Any]]) -> dict[str, Any]:
    """The one entry of vehicle mode: y (m) RMS and peak from the recorded SENSOR frames (the first
    corner's)."""
    t_y, y = read_sensor_y(files, cfg.corners[0] if len(cfg.corners) > 1 else None)
    veh: dict[str, Any] = {"name": "vehicle", "K1": float(cfg.controller.K1),
                           "K2": float(cfg.controller.K2), "t_start_s": 0.0,
                           "t_stop_s": float(t_y[-1]) if t_y.size else 0.0,
                           "stats": ({"n": int(y.size), "y_rms_m": float(np.sqrt(np.mean(y**2))),
                                      "y_peak_m": float(np.max(np.abs(y)))} if y.size else {"n": 0}),
                           "classification": {"class": None,
                                              "error": "vehicle mode: no plant state (road unknown)"}}
    if ctrls:
        veh["controller"] = ctrls[0]
    return veh


def _faults(names: list[str], result: dict[str, Any]) -> dict[str, Any]:
    """Every non-zero fault counter of the controllers (per segment), the plant, the tap and the recorder."""
    faults: dict[str, Any] = {}
    for name, c in zip(names, result.get("controllers", []), strict=False):
        for k in ("faults", "rejected", "bad_events", "bus_events", "timeouts", "tx_failures", "superseded"):
            if c.get(k):
                faults[f"controller_{name}_{k}"] = c[k]
    plant = result.get("plant") or {}
    if plant.get("rejected"):
        faults["plant_rejected_commands"] = plant["rejected"]
    if plant.get("actuator_timeouts"):
        faults["plant_actuator_timeouts"] = plant["actuator_timeouts"]
    if plant.get("missing_commands"):
        faults["plant_missing_commands"] = plant["missing_commands"]
    mon = result.get("monitor") or {}
    if mon.get("rejected"):
        faults["monitor_rejected_frames"] = mon["rejected"]
    rec = result.get("recorder") or {}
    if rec.get("dropped"):
        faults["recorder_dropped"] = rec["dropped"]
    return faults
