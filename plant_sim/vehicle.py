"""Four quarter-cars: one ``PlantCore`` per corner, with per-corner roads and the front-to-rear delay.

A vehicle here is up to four independent quarter-cars (the paper's model, Eq. 7/12, per corner:
``D^q1 y = z - u1``, ``D^q2 z = -f''(t) - A y - B y^3 - C z - D z^3 - u2``), coupled only through the
road: the rear wheel of a side runs over the road its front wheel ran over ``tau = wheelbase_m /
speed_mps`` seconds earlier, so ``f_rear(t) = f_front(t - tau)`` (:class:`DelayedRoad`). Corners are
numbered as in the DBC: 0 FL, 1 FR, 2 RL, 3 RR (``bridge.doctor.CORNER_NAMES``).

:func:`corner_plant_configs` turns one ``PlantConfig`` (the front-left corner's, as ``mrhil plant``
builds it) into the per-corner configurations: each gets its corner, its road (``left``/``right``: the
front road of each side, default the base config's road for both; rear = the delayed front) and its
own noise seed (``seed + corner``, so corners do not share noise). A corner of the base config's
corner alone (one corner, FL) is exactly the base config: the single-corner plant is unchanged.

:class:`SensorFault` is the fault injector of the HIL tests: over ``[start_s, stop_s)`` of simulated
time a corner's SENSOR frames go out with a corrupted CRC (``"bad_crc"``) or not at all
(``"silent"``); ``plant_sim.node.PlantNode`` applies it and does not wait, in lockstep, for the
echo of a frame it corrupted or withheld.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from plant_sim.node_config import PlantConfig, PlantNodeInitializationError

if TYPE_CHECKING:
    from plant_sim.model import Road

__all__ = [
    "DEFAULT_SPEED_MPS",
    "DEFAULT_WHEELBASE_M",
    "DelayedRoad",
    "FaultKind",
    "SensorFault",
    "corner_plant_configs",
    "rear_delay_s",
]

DEFAULT_WHEELBASE_M = 2.7  # m, a mid-size car
DEFAULT_SPEED_MPS = 20.0  # m/s (72 km/h); the ISO 8608 roads' default speed too
REAR = (2, 3)  # RL, RR
FaultKind = Literal["bad_crc", "silent"]


def rear_delay_s(wheelbase_m: float, speed_mps: float) -> float:
    """The front-to-rear delay ``tau = wheelbase_m / speed_mps`` (s); raises on a bad value."""
    for name, v in (("wheelbase_m", wheelbase_m), ("speed_mps", speed_mps)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0.0):
            raise PlantNodeInitializationError(f"`{name}` must be a finite number > 0, got {v!r}")
    return float(wheelbase_m) / float(speed_mps)


@dataclass(frozen=True)
class DelayedRoad:
    """``road`` delayed by ``delay_s`` seconds: ``f(t) = road.f(t - delay_s)`` (and its derivatives)."""

    road: Road
    delay_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0.0):
            raise PlantNodeInitializationError(f"`delay_s` must be finite and >= 0, got {self.delay_s!r}")

    def _t(self, t: ArrayLike) -> NDArray[np.float64]:
        return np.asarray(t, dtype=np.float64) - self.delay_s

    def f(self, t: ArrayLike) -> NDArray[np.float64]:
        return np.asarray(self.road.f(self._t(t)), dtype=np.float64)

    def df(self, t: ArrayLike) -> NDArray[np.float64]:
        return np.asarray(self.road.df(self._t(t)), dtype=np.float64)

    def d2f(self, t: ArrayLike) -> NDArray[np.float64]:
        return np.asarray(self.road.d2f(self._t(t)), dtype=np.float64)

    def describe(self) -> str:
        return f"{self.road.describe()} delayed {self.delay_s:g} s"


@dataclass(frozen=True)
class SensorFault:
    """Corner ``corner``'s SENSOR frames over ``[start_s, stop_s)`` (simulated s): ``"bad_crc"`` sends
    them with a corrupted E2E CRC, ``"silent"`` does not send them. Raises on a bad value."""

    corner: int
    start_s: float
    stop_s: float
    kind: FaultKind = "bad_crc"

    def __post_init__(self) -> None:
        if not (isinstance(self.corner, int) and 0 <= self.corner <= 3):
            raise PlantNodeInitializationError(f"fault corner must be in 0..3, got {self.corner!r}")
        if not (
            math.isfinite(self.start_s) and math.isfinite(self.stop_s) and 0.0 <= self.start_s < self.stop_s
        ):
            raise PlantNodeInitializationError(
                "fault window must satisfy 0 <= start_s < stop_s (finite), "
                f"got [{self.start_s!r}, {self.stop_s!r})"
            )
        if self.kind not in ("bad_crc", "silent"):
            raise PlantNodeInitializationError(f"fault kind must be 'bad_crc' or 'silent', got {self.kind!r}")

    def active(self, t_s: float) -> bool:
        """True when a SENSOR frame of sample time ``t_s`` (s) falls in the window."""
        return self.start_s <= t_s < self.stop_s


def corner_plant_configs(
    base: PlantConfig,
    corners: Sequence[int],
    *,
    wheelbase_m: float = DEFAULT_WHEELBASE_M,
    speed_mps: float = DEFAULT_SPEED_MPS,
    roads: Mapping[str, Road | None] | None = None,
) -> tuple[PlantConfig, ...]:
    """One PlantConfig per corner of ``corners`` (0 FL, 1 FR, 2 RL, 3 RR), from ``base``.

    roads: ``{"left": road, "right": road}``, the front road of each side (default: ``base.road``,
    None meaning the paper's sine of ``base.params``); the rear corners get their side's front road
    delayed by :func:`rear_delay_s`. Each corner's noise seed is ``base.seed + corner``, except that
    a single corner equal to ``base.corner`` keeps ``base`` unchanged. Raises
    PlantNodeInitializationError naming a bad corner, duplicate or road key.
    """
    from plant_sim.model import SineRoad, SuspensionParams

    cs = tuple(corners)
    if not cs or len(set(cs)) != len(cs) or any(not (isinstance(c, int) and 0 <= c <= 3) for c in cs):
        raise PlantNodeInitializationError(f"corners must be distinct corners in 0..3, got {list(cs)!r}")
    if len(cs) == 1 and cs[0] == base.corner and not roads:
        return (base,)
    tau = rear_delay_s(wheelbase_m, speed_mps)
    sides = dict(roads or {})
    unknown = set(sides) - {"left", "right"}
    if unknown:
        raise PlantNodeInitializationError(f"road sides are 'left' and 'right', got {sorted(unknown)!r}")
    params = base.params if base.params is not None else SuspensionParams()
    default = base.road if base.road is not None else SineRoad(params.A0, params.omega)
    out: list[PlantConfig] = []
    for c in cs:
        front = sides.get("left" if c % 2 == 0 else "right") or default
        road: Road | None = DelayedRoad(front, tau) if c in REAR else front
        if road is default and base.road is None:
            road = None  # the paper's sine, evaluated analytically in the plant (as the single corner)
        out.append(dataclasses.replace(base, corner=c, road=road, seed=base.seed + c))
    return tuple(out)
