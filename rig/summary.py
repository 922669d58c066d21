"""The HIL run summary: motion class before/after control, RMS/peak figures, latency, faults.

Everything here is computed from the recorded series (the MCAP's ``/plant/state`` channel read back
by ``bridge.mcap_log.LogReader``), never from in-memory state of the run, so the summary is evidence
from the log. The motion class comes from ``plant_sim.analysis.classify.classify_series``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from collections.abc import Iterator

    from bridge.mcap_log import LogReader
    from plant_sim.model import SuspensionParams
    from rig.config import HilConfig, Segment

FloatArray = NDArray[np.float64]

__all__ = ["PlantSeries", "build_summary", "classify_segment", "format_summary", "jsonable",
           "read_plant_series", "segment_stats"]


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


def read_plant_series(mcap_path: str | Path, h: float) -> PlantSeries:
    """Read ``/plant/state`` back from a recorded MCAP; ``h`` is the plant's internal step (s).

    Raises whatever ``bridge.mcap_log.LogReader`` raises on an unreadable file.
    """
    from bridge.mcap_log import LogReader

    rows: list[tuple[float, ...]] = []
    with LogReader(mcap_path) as reader:
        for msg in _plant_messages(reader):
            rows.append((float(msg.step) * h, msg.y_m, msg.z_mps, msg.x_m, msg.u1, msg.u2,
                         float(msg.fail_safe)))
    if not rows:
        arr = np.zeros((0, 7))
    else:
        arr = np.asarray(rows, dtype=np.float64)
        arr = arr[np.argsort(arr[:, 0], kind="stable")]
    return PlantSeries(arr[:, 0].copy(), arr[:, 1].copy(), arr[:, 2].copy(), arr[:, 3].copy(),
                       arr[:, 4].copy(), arr[:, 5].copy(), arr[:, 6] > 0.5)


def read_sensor_y(mcap_path: str | Path) -> tuple[FloatArray, FloatArray]:
    """``(t_s, y_m)`` of the decoded SENSOR frames of a log (vehicle mode: no plant state recorded)."""
    from bridge.mcap_log import LogReader

    t: list[int] = []
    y: list[float] = []
    with LogReader(mcap_path) as reader:
        for item in reader.messages(topics=["/decoded/sensor"]):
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


def model_lyapunov(params: SuspensionParams, y0: float = 0.0, z0: float = 0.0) -> tuple[float | None, str]:
    """Largest Lyapunov exponent (1/s) of Eq. 12 with ``params`` (its K1, K2 as continuous feedback).

    Offline evidence for a segment's class: a recorded series is too short and too quantised for a
    trustworthy exponent of its own, and the 0-1 test alone misreads quasi-periodic motion on a few
    hundred section points. Uses the analysis defaults (h = 0.01 s, 600 s, 200 s transient).
    Returns (exponent or None, source description).
    """
    try:
        from plant_sim.analysis.lyapunov import largest_lyapunov

        res = largest_lyapunov(params, y0, z0, 0.01, 600.0, 200.0)
    except Exception as err:  # evidence is optional; the summary says why it is missing
        return None, f"model exponent unavailable: {type(err).__name__}: {err}"
    return (None if res.exponent is None else float(res.exponent)), (
        f"model (Eq. 12, K1={float(params.K1):g}, K2={float(params.K2):g} as continuous feedback, "
        f"h=0.01 s, 600 s, transient 200 s, {res.to_dict().get('method')})"
    )


def classify_segment(series: PlantSeries, omega: float, transient_s: float,
                     params: SuspensionParams | None = None) -> dict[str, Any]:
    """Motion class of a segment by ``plant_sim.analysis.classify.classify_series`` with its evidence.

    The segment's own start is its time origin for the transient. With ``params`` (sine road, the
    segment's gains) the model's largest Lyapunov exponent (:func:`model_lyapunov`) is supplied as the
    exponent evidence. Returns ``{"class": ..., "evidence": ...}``; ``class`` is None with an ``error``
    when the analysis is unavailable or the segment is too short.
    """
    try:
        from plant_sim.analysis.classify import classify_series
    except ImportError as err:
        return {"class": None, "error": f"classification unavailable: {err}"}
    if series.t_s.size < 4:
        return {"class": None, "error": f"segment too short ({series.t_s.size} samples)"}
    t = series.t_s - series.t_s[0]
    lam, source = (None, "none (non-sine road or no model)") if params is None else model_lyapunov(params)
    try:
        result = classify_series(t, series.y_m, series.z_mps, omega, transient_s, lyapunov=lam)
    except Exception as err:  # the summary must say why, not crash the rig
        return {"class": None, "error": f"{type(err).__name__}: {err}"}
    result.settings["lyapunov_source"] = source
    return _jsonable_classification(result)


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


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable summary printed by ``mrhil hil``."""
    lines = [f"mrhil hil: {s.get('mode')} on {s.get('bus')}, sensor {s.get('sensor_rate_hz'):g} Hz, "
             f"h = {s.get('h_s'):g} s, q1 = {s.get('q1'):g}, q2 = {s.get('q2'):g}, "
             f"omega = {s.get('omega'):g}"]
    for seg in s.get("segments", []):
        cls = seg.get("classification", {})
        cls_text = cls.get("class") or f"unclassified ({cls.get('error', 'no result')})"
        st = seg.get("stats", {})
        lines.append(
            f"  {seg['name']:<7} K1={seg['K1']:g} K2={seg['K2']:g} "
            f"t=({seg['t_start_s']:g}, {seg['t_stop_s']:g}] s: "
            f"{cls_text}"
        )
        ev = cls.get("evidence") or {}
        brief = {k: ev.get(k) for k in ("period", "zero_one_K", "n_section", "section_points", "lyapunov")
                 if k in ev}
        if brief:
            lines.append("          evidence: " + ", ".join(
                f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in brief.items()))
        for note in (ev.get("notes") or [])[:3]:
            lines.append(f"          note: {note}")
        lines.append(
            f"          x rms {_fmt_m(st.get('x_rms_m'))}  peak {_fmt_m(st.get('x_peak_m'))}   "
            f"y rms {_fmt_m(st.get('y_rms_m'))}  peak {_fmt_m(st.get('y_peak_m'))}"
            f"   (after the {s.get('transient_s', 0.0):g} s transient)"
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
    lines.append(
        f"  deadline misses: controller {s.get('controller_deadline_misses')}, "
        f"plant {s.get('plant_deadline_misses')}; faults: {s.get('faults') or 'none'}"
    )
    lines.append(f"  wall time {s.get('wall_time_s', 0.0):.1f} s for "
                 f"{s.get('sim_time_s', 0.0):g} s simulated")
    lines.append(f"  MCAP: {s.get('mcap')}")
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
    if not cfg.no_plant:
        series = read_plant_series(mcap, p.h)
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
        s["segments"].append(_vehicle_entry(cfg, mcap, ctrls))
    s["controller_final_state"] = [c.get("final_state") for c in ctrls]
    s["faults"] = _faults([seg.name for seg in segments] or ["vehicle"], result)
    s["rt"] = {"applied": list(last.get("rt_applied") or []),
               "warnings": list(last.get("rt_warnings") or [])}
    s["monitor"] = result.get("monitor") or {}
    s["recorder"] = result.get("recorder") or {}
    return jsonable(s)


def _segment_entries(cfg: HilConfig, segments: list[Segment], seg_times: list[dict[str, Any]],
                     ctrls: list[dict[str, Any]], series: PlantSeries, omega: float) -> list[dict[str, Any]]:
    """One summary entry per segment: gains, time span (s), steady-state stats, motion class."""
    p = cfg.plant
    params = p.params
    entries: list[dict[str, Any]] = []
    for i, seg in enumerate(segments):
        times = seg_times[i] if i < len(seg_times) else {"t_start_s": 0.0, "t_stop_s": 0.0}
        entry: dict[str, Any] = {"name": seg.name, "K1": float(seg.controller.K1),
                                 "K2": float(seg.controller.K2),
                                 "t_start_s": float(times["t_start_s"]), "t_stop_s": float(times["t_stop_s"])}
        part = series.window(entry["t_start_s"], entry["t_stop_s"])
        # steady-state figures: the segment's transient (the switch-on response) is left out
        steady = part.window(entry["t_start_s"] + cfg.transient_s, entry["t_stop_s"])
        entry["stats"] = segment_stats(steady if steady.t_s.size >= 4 else part)
        entry["stats_window_s"] = [float(steady.t_s[0]) if steady.t_s.size >= 4 else entry["t_start_s"],
                                   entry["t_stop_s"]]
        seg_params = None
        if params is not None and getattr(p, "road", None) is None:  # exponent needs the sine road
            # the offline model of Eq. 12 takes the segment's gains as its continuous feedback inputs
            seg_params = params.replace(K1=entry["K1"], K2=entry["K2"])
        entry["classification"] = classify_segment(part, omega, cfg.transient_s, seg_params)
        if i < len(ctrls):
            entry["controller"] = ctrls[i]
        entries.append(entry)
    return entries


def _vehicle_entry(cfg: HilConfig, mcap: Path, ctrls: list[dict[str, Any]]) -> dict[str, Any]:
    """The one entry of vehicle mode: y (m) RMS and peak from the recorded SENSOR frames."""
    t_y, y = read_sensor_y(mcap)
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
