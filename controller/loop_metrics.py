"""What a run of ``controller.loop.ControlLoop`` measured: :class:`LoopMetrics` and how it is filled
at the end of the run from the corners' counters (``controller.corners.CornerSlot``), the decoder's
rejections and the recorder's losses (off the per-frame path)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from controller.corners import CornerSlot, auth_totals, corner_totals

if TYPE_CHECKING:
    import can

    from bridge.codec import Decoder
    from bridge.mcap_log import RecordSink

__all__ = ["LoopMetrics", "fill_metrics", "latency_source"]


@dataclass
class LoopMetrics:
    """What a run of :class:`ControlLoop` measured (``as_dict`` gives a JSON-friendly dict).

    Counters are summed over the corners and the latency figures are over every corner's samples;
    ``final_state``, ``faults``, ``transitions``, ``time_in_state_s`` and ``bad_events`` are the first
    corner's (one corner: exactly that corner's). ``corners``: per corner name (``FL`` ...), its own
    figures (``controller.corners.CornerSlot.metrics``).
    """

    wall_s: float = 0.0
    frames_received: int = 0
    sensor_frames: int = 0
    commands: int = 0
    commands_sent: int = 0
    tx_failures: int = 0
    status_sent: int = 0
    timeouts: int = 0
    deadline_misses: int = 0
    latency_samples: int = 0
    latency_p50_us: float = math.nan
    latency_p99_us: float = math.nan
    latency_max_us: float = math.nan
    latency_mean_us: float = math.nan
    latency_source: str = ""
    latency_excluded: int = 0
    superseded: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    bad_events: dict[str, int] = field(default_factory=dict)
    bus_events: dict[str, int] = field(default_factory=dict)
    time_in_state_s: dict[str, float] = field(default_factory=dict)
    final_state: str = "INIT"
    faults: int = 0
    transitions: int = 0
    recorder_dropped: int = 0
    fail_safe_on_stop: bool = False  # the stopped loop sent the fail-safe command (PASSIVE) last, each corner
    auth_verified: int = 0
    auth_rejected: dict[str, int] = field(default_factory=dict)
    auth_sessions: int = 0
    gains_reloaded: int = 0
    rt_applied: list[str] = field(default_factory=list)
    rt_warnings: list[str] = field(default_factory=list)
    corners: dict[str, dict[str, Any]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def fill_metrics(m: LoopMetrics, slots: Sequence[CornerSlot], decoder: Decoder, bus: can.BusABC,
                 foreign_ts: int, recorder: RecordSink | None) -> None:
    """Fill ``m`` at the end of a run: sums and latency percentiles over every corner, the first
    corner's state figures, per-corner entries, decoder rejections, SecOC totals, recorder drops.
    ``foreign_ts``: frames whose timestamp was not on the wall clock (receive time used)."""
    for name, value in corner_totals(slots).items():  # sums and latency over every corner
        setattr(m, name, value)
    m.latency_source = latency_source(bus)
    if foreign_ts:
        m.latency_source += f" ({foreign_ts} frames off the wall clock: receive time used)"
    m.rejected = {k.name: int(v) for k, v in decoder.counts.items()
                  if getattr(k, "name", "") != "OK" and v}
    ctl = slots[0].controller
    m.bad_events = ctl.safety.counts_by_reason()
    for name, value in auth_totals(slots).items():
        setattr(m, name, value)
    m.time_in_state_s = ctl.safety.time_in_state_s()
    m.final_state = ctl.state.name
    m.faults = int(ctl.faults)
    m.transitions = ctl.safety.transitions
    m.corners = {s.name: s.metrics() for s in slots}
    if recorder is not None:
        m.recorder_dropped = int(recorder.dropped)


def latency_source(bus: can.BusABC) -> str:
    kind = type(bus).__name__.lower()
    if "virtual" in kind:
        return "virtual bus: sender's time.time() at send -> time.time() after our send returned"
    if "socketcan" in kind:
        return "socketcan kernel rx timestamp -> time.time() after our send returned"
    return f"{type(bus).__name__} msg.timestamp -> time.time() after our send returned"
