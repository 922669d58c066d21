"""The rig's Rerun output: a live view during the run, or a ``.rrd`` written from the MCAP afterwards.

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
    from bridge.views import LiveView

__all__ = ["close_live_view", "default_rrd", "open_live_view", "rerun_output"]


def default_rrd(mcap: Path) -> Path:
    """The ``.rrd`` written next to ``mcap`` when no target is given."""
    return mcap.with_suffix(".rrd")


def open_live_view(cfg: HilConfig, say: Callable[[str], None]) -> tuple[LiveView | None, str | None]:
    """``--rerun spawn|connect[...]``: a LiveView streaming during the run, and its summary note.

    Returns (None, None) for a file target or none, (None, why) when the viewer cannot be opened.
    The Poincaré strobe period is ``2 pi / omega`` s of the plant's road frequency (rad/s).
    """
    target = cfg.rerun
    if target is None or target.lower() == "none" or target.endswith(".rrd"):
        return None, None
    try:
        from bridge import views

        stream = views.open_recording(target)
        params = cfg.plant.params
        omega = float(getattr(params, "omega", 0.0) or 0.0) if params is not None else 0.0
        live = views.LiveView(stream, poincare_period_s=(2 * math.pi / omega) if omega > 0 else None)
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
        from bridge import views
    except ImportError as err:
        return f"not written: bridge.views unavailable ({err})"
    try:
        if target is None or target.endswith(".rrd"):
            rrd = default_rrd(mcap) if target is None else Path(target)
            rrd.parent.mkdir(parents=True, exist_ok=True)
            views.mcap_to_rrd(mcap, rrd)
            return os.fspath(rrd)
        return f"not written: unknown --rerun target {target!r}"
    except Exception as err:
        say(f"rerun: {type(err).__name__}: {err}")
        return f"not written: {type(err).__name__}: {err}"
