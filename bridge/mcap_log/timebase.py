"""The recorder's time base: which clock an MCAP message's log time is on, and its simulated time.

Two clocks (both integer nanoseconds):

* **wall**: ns since the Unix epoch (``time.time_ns()``, ``can.Message.timestamp``, kernel stamps);
* **simulated**: ns since the run's ``t = 0``. Sensor sample ``k`` is taken at ``t_k = k * T``
  (``T`` the sensor period); a plant state after ``n`` internal steps is at ``n * h``.

Where each message's log and publish time come from (:meth:`TimeBase.stamp`):

* ``TimeBase.lockstep(T)`` (``log_time="sim"``): ``log_time = SIM_EPOCH_NS + sim_time_ns``, that is
  the simulated time on the fixed epoch 2000-01-01T00:00:00Z, and ``publish_time`` = the wall time. A
  viewer then shows the run starting at 2000-01-01 00:00:00 and plots the dynamics at their true
  rate, however fast the lockstep loop ran; two runs of the same configuration get the same log times.
* ``TimeBase.realtime(T)`` and the default ``TimeBase()`` (``log_time="wall"``): log and publish time
  are the wall time; the simulated time is still carried beside it in the ``sim_time_ns`` fields.

Every mrhil message carries both clocks: ``timestamp_ns`` (wall) and ``sim_time_ns`` (simulated,
absent where it cannot be derived). :class:`SimClock` derives the simulated time of each message
(the recorder's writer thread holds one; it is not thread-safe):

* ``/plant/state``: given by the plant (``step * h``, exact);
* SENSOR frames, DAMPER_CMD frames (their counter echo), controller states and controller events
  (their sample counter): ``k * T`` with the counter (``Contract.counter_modulo("SENSOR")``, 16 bit)
  unwrapped to the ``k`` nearest to the latest sample known for that corner;
* status frames, ``foxglove.Log`` events and raw CAN frames: the simulated time of the latest
  sample (sensor frame, controller state or plant state) whose wall time is at or before the
  message's wall time. The bus tap records a frame's decoded signals before the raw frame, so a raw
  SENSOR or DAMPER_CMD frame gets its own sample's time.

A message whose simulated time is unknown (no sample seen yet, or ``T`` not given) is stamped with the
latest simulated time known (0 at the start) in ``log_time="sim"``, and has no ``sim_time_ns``.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    import numpy as np

__all__ = ["SIM_EPOCH_NS", "SimClock", "TimeBase", "unwrap_counter"]

#: 2000-01-01T00:00:00Z in ns since the Unix epoch: the simulated clock's zero in lockstep logs.
SIM_EPOCH_NS = 946_684_800 * 1_000_000_000

DEFAULT_COUNTER_MODULO = 1 << 16  # the SENSOR SampleCounter of the packaged DBC

_MAP_CAP = 1 << 16  # wall -> sim pairs kept (at 1 kHz: the last minute of wall time)


def unwrap_counter(counter: int, modulo: int, reference: int | None) -> int:
    """The integer ``k`` with ``k = counter (mod modulo)`` nearest to ``reference`` (``counter`` if None).

    Ties (exactly half a wrap away) resolve forward. Raises ValueError for ``modulo < 2``.
    """
    if modulo < 2:
        raise ValueError(f"counter modulo must be >= 2, got {modulo!r}")
    if reference is None:
        return int(counter)
    d = (int(counter) - reference) % modulo
    if d > modulo // 2:
        d -= modulo
    return reference + d


@dataclass(frozen=True)
class TimeBase:
    """Which clock an MCAP message's log time is on (see the module docstring).

    log_time: ``"sim"`` (simulated time on :data:`SIM_EPOCH_NS`; lockstep runs) or ``"wall"``;
    sensor_period_ns: the sensor period ``T`` in ns (None: simulated time only where given
    explicitly); counter_modulo: the SENSOR counter's range; epoch_ns: the simulated clock's zero.
    Raises ValueError naming a bad value.
    """

    log_time: Literal["sim", "wall"] = "wall"
    sensor_period_ns: int | None = None
    counter_modulo: int = DEFAULT_COUNTER_MODULO
    epoch_ns: int = SIM_EPOCH_NS

    def __post_init__(self) -> None:
        if self.log_time not in ("sim", "wall"):
            raise ValueError(f"log_time must be 'sim' or 'wall', got {self.log_time!r}")
        if self.sensor_period_ns is not None and not (isinstance(self.sensor_period_ns, int)
                                                      and self.sensor_period_ns > 0):
            raise ValueError(f"sensor_period_ns must be a positive int, got {self.sensor_period_ns!r}")
        if self.counter_modulo < 2:
            raise ValueError(f"counter_modulo must be >= 2, got {self.counter_modulo!r}")

    @classmethod
    def lockstep(cls, sensor_period_ns: int, counter_modulo: int = DEFAULT_COUNTER_MODULO) -> TimeBase:
        """Log time = simulated time on :data:`SIM_EPOCH_NS`; publish time = wall time."""
        return cls("sim", int(sensor_period_ns), int(counter_modulo))

    @classmethod
    def realtime(cls, sensor_period_ns: int, counter_modulo: int = DEFAULT_COUNTER_MODULO) -> TimeBase:
        """Log time = publish time = wall time; simulated time in the messages' fields."""
        return cls("wall", int(sensor_period_ns), int(counter_modulo))

    @property
    def simulated(self) -> bool:
        """True when the log time is the simulated time."""
        return self.log_time == "sim"

    def as_metadata(self) -> dict[str, object]:
        """The log's metadata value ``time_base`` (stored as JSON): what a reader needs to map back.

        ``log_time``: "sim" or "wall"; ``epoch_ns``: the simulated clock's zero on the log-time axis
        (``log_time = epoch_ns + sim_time_ns`` when "sim"); ``publish_time``: which clock it is.
        """
        return {
            "log_time": self.log_time,
            "publish_time": "wall",
            "epoch_ns": self.epoch_ns,
            "epoch_utc": "2000-01-01T00:00:00Z" if self.epoch_ns == SIM_EPOCH_NS else None,
            "sensor_period_ns": self.sensor_period_ns,
            "counter_modulo": self.counter_modulo,
        }

    @classmethod
    def from_metadata(cls, value: object) -> TimeBase | None:
        """The inverse of :meth:`as_metadata` (a dict or its JSON text); None if absent or malformed."""
        import json

        try:
            d = json.loads(value) if isinstance(value, str) else value
            if not isinstance(d, dict):
                return None
            period = d.get("sensor_period_ns")
            return cls(str(d["log_time"]), None if period is None else int(period),  # type: ignore[arg-type]
                       int(d.get("counter_modulo", DEFAULT_COUNTER_MODULO)), int(d["epoch_ns"]))
        except (ValueError, KeyError, TypeError):
            return None


class SimClock:
    """Derives each message's simulated time (ns) from what it carries; see the module docstring.

    Single-threaded: the recorder's writer thread (or a live view's sender) owns one.
    """

    def __init__(self, base: TimeBase) -> None:
        self.base = base
        self._latest_k: dict[int, int] = {}  # corner -> latest sample index known
        self._walls: list[int] = []  # sorted wall ns of known samples
        self._sims: list[int] = []  # their simulated ns
        self.latest_ns: int | None = None  # the largest simulated time seen

    # -- the sources ---------------------------------------------------------------------------
    def _note(self, wall_ns: int, sim_ns: int) -> None:
        walls = self._walls
        if not walls or wall_ns >= walls[-1]:
            walls.append(wall_ns)
            self._sims.append(sim_ns)
        else:
            i = bisect.bisect_right(walls, wall_ns)
            walls.insert(i, wall_ns)
            self._sims.insert(i, sim_ns)
        if len(walls) > 2 * _MAP_CAP:
            del walls[:_MAP_CAP]
            del self._sims[:_MAP_CAP]
        if self.latest_ns is None or sim_ns > self.latest_ns:
            self.latest_ns = sim_ns

    def plant(self, corner: int, wall_ns: int, sim_ns: int) -> int:
        """A plant state at simulated ``sim_ns`` recorded at ``wall_ns``: noted; returns ``sim_ns``."""
        period = self.base.sensor_period_ns
        if period is not None:
            k = sim_ns // period
            if k > self._latest_k.get(corner, -1):
                self._latest_k[corner] = k
        self._note(wall_ns, sim_ns)
        return sim_ns

    def sample(self, corner: int | None, counter: int, wall_ns: int, *, note: bool = True) -> int | None:
        """Simulated time ``k * T`` of sample counter ``counter`` of ``corner`` (None: T unknown).

        ``corner`` None: a message of no particular corner (unwrapped against the latest sample of
        any). ``note``: the message was stamped at its sample's wall time (SENSOR frames, controller
        states), so ``(wall_ns, k * T)`` joins the wall -> sim map; commands and events do not.
        """
        period = self.base.sensor_period_ns
        if period is None:
            return None
        latest = self._latest_k
        ref = None if corner is None else latest.get(corner)
        if ref is None and latest:
            ref = max(latest.values())  # another corner's clock: the corners sample together
        k = unwrap_counter(counter, self.base.counter_modulo, ref)
        if corner is not None and k > latest.get(corner, k - 1):
            latest[corner] = k
        sim = k * period
        if note:
            self._note(wall_ns, sim)
        elif self.latest_ns is None or sim > self.latest_ns:
            self.latest_ns = sim
        return sim

    def at_wall(self, wall_ns: int) -> int | None:
        """Simulated time of the latest sample at or before ``wall_ns`` (the first one's before it;
        None before any)."""
        walls = self._walls
        if not walls:
            return None
        i = bisect.bisect_right(walls, wall_ns) - 1
        return self._sims[max(i, 0)]

    def has_samples(self) -> bool:
        """True once a sample (wall -> simulated pair) is known."""
        return bool(self._walls)

    def at_wall_many(self, wall_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`at_wall` of each of ``wall_ns`` (int64 ns, any order): ``(sim_ns, known)`` arrays,
        ``sim_ns`` 0 where ``known`` is False (no sample yet). Searches only the recent end of the
        map when every time lies within it (the recorder process's batches are recent)."""
        import numpy as np

        walls = self._walls
        n = len(wall_ns)
        if not walls or n == 0:
            return np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
        lo = int(np.min(wall_ns))
        tail = 4096
        start = len(walls) - tail if len(walls) > tail and walls[-tail] <= lo else 0
        w = np.array(walls[start:], dtype=np.int64)
        s = np.array(self._sims[start:], dtype=np.int64)
        i = np.searchsorted(w, wall_ns, side="right") - 1
        return s[np.maximum(i, 0)], np.ones(n, dtype=bool)

    # -- stamping ------------------------------------------------------------------------------
    def stamp(self, wall_ns: int, sim_ns: int | None) -> tuple[int, int]:
        """``(log_time, publish_time)`` in ns of a message with wall time ``wall_ns`` and simulated
        time ``sim_ns`` (None: unknown; the latest known, else 0, is used in ``log_time="sim"``)."""
        base = self.base
        if not base.simulated:
            return wall_ns, wall_ns
        if sim_ns is None:
            sim_ns = self.latest_ns if self.latest_ns is not None else 0
        return base.epoch_ns + sim_ns, wall_ns
