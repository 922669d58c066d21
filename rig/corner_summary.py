"""The per-corner part of the HIL run summary: class, RMS, latency and faults of each corner.

``summary["corners"]`` maps each corner's name (``FL``, ``FR``, ``RL``, ``RR``) to::

    {"corner": 0, "name": "FL", "before": class, "after": class,
     "segments": [{"name", "K1", "K2", "t_start_s", "t_stop_s", "stats", "classification"}, ...],
     "latency": {"p50_us", "p99_us", "max_us", "mean_us", "samples"}   (the last segment's controller),
     "controller_deadline_misses": n (all segments), "final_state": "ACTIVE", "faults": bits,
     "transitions": n, "time_in_state_s": {...}, "bad_events": {...}   (the last segment's controller),
     "plant": {"commands_ok", "missing_commands", "deadline_misses", "fail_safe_periods",
               "faulted_sensor_frames", "actuator_timeouts", "rejected", "gated", "state"}}

computed, like the rest of the summary, from the recorded ``/plant/state`` of that corner (read back
from the MCAP) and the loop's and the plant node's per-corner metrics (``LoopMetrics.corners``,
``PlantMetrics.corners``). The first corner's segments are the summary's top-level ``segments``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rig.config import HilConfig

__all__ = ["corner_summaries", "format_corners"]

_NAMES = ("FL", "FR", "RL", "RR")  # bridge.doctor.CORNER_NAMES (the DBC's KIND_FL .. KIND_RR)


def _name(corner: int) -> str:
    return _NAMES[corner] if 0 <= corner < len(_NAMES) else str(corner)


def _latency(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k[len("latency_") :]: v for k, v in metrics.items() if k.startswith("latency_")}


def corner_summaries(
    cfg: HilConfig,
    result: dict[str, Any],
    first_entries: list[dict[str, Any]],
    entries_of: Callable[[int], list[dict[str, Any]]],
) -> dict[str, dict[str, Any]]:
    """``{name: entry}`` of every corner of the run (see the module docstring); ``first_entries``: the
    first corner's segment entries, ``entries_of(i)``: those of corner ``cfg.corners[i]``
    (``rig.summary``: from its recorded plant states)."""
    ctrls = result.get("controllers", [])
    plant = result.get("plant") or {}
    out: dict[str, dict[str, Any]] = {}
    for i, corner in enumerate(cfg.corners):
        name = _name(corner)
        entries = first_entries if i == 0 else [] if cfg.no_plant else entries_of(i)
        by_name = {e["name"]: e for e in entries}
        per_ctrl = [(c.get("corners") or {}).get(name) or (c if len(cfg.corners) == 1 else {}) for c in ctrls]
        last = per_ctrl[-1] if per_ctrl else {}
        entry: dict[str, Any] = {
            "corner": corner,
            "name": name,
            "before": (by_name.get("before", {}).get("classification") or {}).get("class"),
            "after": (by_name.get("after", {}).get("classification") or {}).get("class"),
            "segments": [{k: v for k, v in e.items() if k != "controller"} for e in entries],
            "latency": _latency(last) if last else {},
            "controller_deadline_misses": sum(int(c.get("deadline_misses", 0) or 0) for c in per_ctrl),
            "plant": (plant.get("corners") or {}).get(name, {}),
        }
        for key in ("final_state", "faults", "transitions", "time_in_state_s", "bad_events", "K1", "K2"):
            if key in last:
                entry[key] = last[key]
        out[name] = entry
    return out


def _fmt_us(v: Any) -> str:
    return "-" if v is None else f"{v:.1f} us"


def format_corners(s: dict[str, Any]) -> list[str]:
    """The per-corner lines of ``mrhil hil``'s summary (only when the run had several corners)."""
    corners = s.get("corners") or {}
    if len(corners) < 2:
        return []
    lines = ["  per corner:"]
    for name, c in corners.items():
        after: dict[str, Any] = next((e for e in c.get("segments", []) if e.get("name") == "after"), {})
        st = after.get("stats") or {}
        rms = st.get("x_rms_m")
        lat = c.get("latency") or {}
        pl = c.get("plant") or {}
        lines.append(
            f"    {name}: before {c.get('before') or '-'}, after {c.get('after') or '-'}; "
            f"x rms {'-' if rms is None else f'{rms * 1e3:.3f} mm'}; "
            f"latency p50 {_fmt_us(lat.get('p50_us'))} p99 {_fmt_us(lat.get('p99_us'))}; "
            f"misses {c.get('controller_deadline_misses')}; state {c.get('final_state')} "
            f"(faults {int(c.get('faults') or 0):#x}, transitions {c.get('transitions')}); "
            f"plant fail-safe periods {pl.get('fail_safe_periods', 0)}, faulted sensor frames "
            f"{pl.get('faulted_sensor_frames', 0)}"
        )
    return lines
