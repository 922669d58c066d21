"""A progress bar of a HIL run in simulated seconds (``mrhil hil``; tqdm, to stderr).

:class:`ProgressSink` stands between the loops and the recorder: every call goes to the recorder,
and each plant state (``step`` internal steps of ``h`` seconds: simulated time ``t = step * h``)
moves the bar. The bar is updated at most every ``min_step_s`` simulated seconds, so the plant's
hot path pays one comparison per sample.
"""

from __future__ import annotations

import sys
from typing import IO, TYPE_CHECKING, Any

from rig.sinks import ForwardingSink

if TYPE_CHECKING:
    from tqdm import tqdm

    from bridge.mcap_log import RecordSink

__all__ = ["ProgressSink", "progress_enabled", "sim_progress_bar"]


def progress_enabled(requested: bool, stream: IO[str] | None = None) -> bool:
    """True when a bar is requested and ``stream`` (default stderr) is a terminal."""
    out = sys.stderr if stream is None else stream
    isatty = getattr(out, "isatty", None)
    return bool(requested and isatty is not None and isatty())


def sim_progress_bar(total_s: float, stream: IO[str] | None = None) -> tqdm:
    """A tqdm bar over ``total_s`` simulated seconds on ``stream`` (default stderr)."""
    import shutil

    from tqdm import tqdm

    # the terminal's width (80 where it reports none: a pty of size 0 x 0 would give an empty bar)
    width = shutil.get_terminal_size((80, 24)).columns
    return tqdm(total=round(float(total_s), 2), unit="sim s", unit_scale=False, ncols=width,
                file=sys.stderr if stream is None else stream, desc="mrhil hil", leave=False,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} sim s "
                           "[{elapsed}<{remaining}, {rate_fmt}]")


class ProgressSink(ForwardingSink):
    """The recorder, plus a progress bar moved by the plant's simulated time (``step * h_s``, s)."""

    def __init__(self, recorder: RecordSink, bar: tqdm, h_s: float, min_step_s: float = 0.1) -> None:
        super().__init__(recorder)
        self.bar = bar
        self.h_s = float(h_s)
        self.min_step_s = float(min_step_s)
        self._shown_s = 0.0

    def _advance(self, t_s: float) -> None:
        if t_s - self._shown_s >= self.min_step_s:
            self.bar.update(round(t_s - self._shown_s, 6))
            self._shown_s = t_s

    def close(self) -> None:
        """Close the bar (the recorder is the caller's to close)."""
        self.bar.close()

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self.recorder.plant_state(t_ns, **fields)
        step = fields.get("step")
        if step is not None:
            self._advance(int(step) * self.h_s)
