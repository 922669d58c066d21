"""The rig's outputs beside the run: its log's time base, and its Rerun view (live or ``.rrd``).

:func:`record_time_base`: a lockstep run's MCAP log time is the simulated time (on the 2000-01-01
epoch, wall time as publish time); a realtime or vehicle run's is the wall time, with the simulated
time in the messages' ``sim_time_ns`` fields (``bridge.mcap_log.timebase``).

The Rerun output: a live view during the run, or a ``.rrd`` written from the MCAP afterwards.

``HilConfig.rerun``: None (a ``.rrd`` next to the MCAP), ``"none"``, a ``.rrd`` path, or a live
target (``"spawn"``, ``"connect"`` / ``"connect:ADDR"``, a ``rerun+http://`` URL). A viewer that cannot
be reached, or a conversion that fails, is reported in the summary, never fatal to the run: the
MCAP is what matters.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from rig.config import HilConfig

if TYPE_CHECKING:
    from bridge.contract import Contract
    from bridge.mcap_log.timebase import TimeBase
    from bridge.views import LiveView

__all__ = ["close_live_view", "default_rrd", "open_live_view", "record_time_base", "rerun_output"]


def record_time_base(cfg: HilConfig, contract: Contract) -> TimeBase:
    """The time base of the run's MCAP: simulated log time in lockstep with a plant, else wall time.

    The sensor period is ``T = sensor_divisor * round(h * 1e9)`` ns (the plant's own integer
    clock, ``PlantCore.record``); the counter range is the DBC's SENSOR SampleCounter's.
    """
    from bridge.mcap_log.timebase import TimeBase

    p = cfg.plant
    period_ns = int(p.sensor_divisor) * round(p.h * 1e9)
    modulo = contract.counter_modulo("SENSOR")
    if cfg.mode == "lockstep" and not cfg.no_plant:
        return TimeBase.lockstep(period_ns, modulo)
    return TimeBase.realtime(period_ns, modulo)


def _segment_starts(cfg: HilConfig) -> list[tuple[str, float]]:
    """``[(segment name, simulated start time in s)]`` of the run (none in vehicle mode)."""
    if cfg.no_plant:
        return []
    from rig.config import plan_segments

    out: list[tuple[str, float]] = []
    t = 0.0
    for seg in plan_segments(cfg):
        out.append((seg.name, t))
        t += seg.periods * cfg.plant.period_s
    return out


def default_rrd(mcap: Path) -> Path:
    """The ``.rrd`` written next to ``mcap`` when no target is given."""
    return mcap.with_suffix(".rrd")


def open_live_view(cfg: HilConfig, say: Callable[[str], None],
                   time_base: TimeBase | None = None) -> tuple[LiveView | None, str | None]:
    """``--rerun spawn|connect[...]``: a LiveView streaming during the run, and its summary note.

    Returns (None, None) for a file target or none, (None, why) when the viewer cannot be opened.
    The Poincaré strobe period is ``2 pi / omega`` s of the plant's road frequency (rad/s);
    ``time_base`` gives the view the controller states' simulated time (from their counters).
    """
    target = cfg.rerun
    if target is None or target.lower() == "none" or target.endswith(".rrd"):
        return None, None
    try:
        from bridge import views
        from bridge.contract import load_contract

        params = cfg.plant.params
        omega = float(getattr(params, "omega", 0.0) or 0.0) if params is not None else 0.0
        forcing = (2 * math.pi / omega) if omega > 0 else None
        segments = _segment_starts(cfg)
        stream = views.open_recording(target, blueprint=views.build_blueprint(
            corners=cfg.corners, segments=[name for name, _ in segments] or ["all"],
            forcing_period_s=forcing))
        base = time_base if time_base is not None else record_time_base(
            cfg, cfg.contract if cfg.contract is not None else load_contract())
        live = views.LiveView(stream, poincare_period_s=forcing, time_base=base, segments=segments)
    except Exception as err:
        say(f"rerun: cannot open {target!r}: {type(err).__name__}: {err}")
        return None, f"not streamed: {target!r}: {type(err).__name__}: {err}"
    return live, f"{target} (live, batched)"


def close_live_view(live: LiveView, say: Callable[[str], None]) -> None:
    """Send what the view still holds and flush its stream; a viewer gone away is only reported."""
    live.close()
    try:
        live.rec.flush()
    except Exception as err:  # the viewer went away: the MCAP is what matters
        say(f"rerun: flush failed: {type(err).__name__}: {err}")


def rerun_output(cfg: HilConfig, mcap: Path, say: Callable[[str], None]) -> str | None:
    """Write the Rerun recording of the MCAP after the run; returns where it went (or why not)."""
    target = cfg.rerun
    if target is not None and target.lower() == "none":
        return None
    try:
        from bridge import views_mcap
    except ImportError as err:
        return f"not written: bridge.views_mcap unavailable ({err})"
    try:
        if target is None or target.endswith(".rrd"):
            rrd = default_rrd(mcap) if target is None else Path(target)
            rrd.parent.mkdir(parents=True, exist_ok=True)
            views_mcap.mcap_to_rrd(mcap, rrd)
            return os.fspath(rrd)
        return f"not written: unknown --rerun target {target!r}"
    except Exception as err:
        say(f"rerun: {type(err).__name__}: {err}")
        return f"not written: {type(err).__name__}: {err}"
