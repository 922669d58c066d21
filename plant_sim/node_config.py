"""The plant node's configuration and its errors (shared by ``plant_sim.plant_core`` and ``plant_sim.node``).

The sensor period is ``T = sensor_divisor * h`` seconds (``h``: the plant's internal step), so the
sensor rate ``1 / T`` must divide the internal rate ``1 / h`` by an integer (:func:`divisor_for_rate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from plant_sim.actuator import ActuatorConfig
from plant_sim.errors import PlantSimError, PlantSimInitializationError, PlantSimOperationError
from plant_sim.gate import GateConfig

if TYPE_CHECKING:
    from plant_sim.model import Road, SuspensionParams

__all__ = [
    "PlantConfig",
    "PlantNodeError",
    "PlantNodeInitializationError",
    "PlantNodeOperationError",
    "divisor_for_rate",
]


class PlantNodeError(PlantSimError):
    """Base of the plant node's errors."""


class PlantNodeInitializationError(PlantNodeError, PlantSimInitializationError):
    """A bad plant node configuration; the message names the offending value."""


class PlantNodeOperationError(PlantNodeError, PlantSimOperationError):
    """The plant node failed while running (bus failure, diverged state)."""


def divisor_for_rate(h: float, sensor_rate_hz: float) -> int:
    """Return the integer ``divisor`` with ``sensor_rate_hz * divisor * h == 1`` (``h`` in s).

    Raises PlantNodeInitializationError when the rate is not an integer divisor of ``1/h``.
    """
    if not (math.isfinite(sensor_rate_hz) and sensor_rate_hz > 0.0):
        raise PlantNodeInitializationError(f"sensor rate must be positive, got {sensor_rate_hz!r} Hz")
    ratio = 1.0 / (h * sensor_rate_hz)
    divisor = round(ratio)
    if divisor < 1 or abs(ratio - divisor) > 1e-9 * max(1.0, ratio):
        raise PlantNodeInitializationError(
            f"sensor rate {sensor_rate_hz!r} Hz must divide the internal rate {1.0 / h:g} Hz "
            f"by an integer (h = {h!r} s)"
        )
    return int(divisor)


@dataclass(frozen=True)
class PlantConfig:
    """Plant node configuration (SI units).

    params: ``plant_sim.model.SuspensionParams`` (None: the paper's defaults); its feedback gains
    ``K1``/``K2`` are not used: the feedback is the actuator's ``u1``/``u2``, commanded over the bus
    by the controller, which owns the gains;
    road: a road object of ``plant_sim.model`` (None: the sine road of ``params``);
    h: internal step, seconds; sensor_divisor: internal steps per sensor period;
    publish_velocity: send z in the SENSOR frame (else velocity invalid);
    noise_m / noise_mps: standard deviations of Gaussian sensor noise (seeded by ``seed``);
    delay_samples: sensor transport delay in periods; lockstep_wait_s: wall-clock wait for one
    command in lockstep before counting it missing; lockstep_max_missing: consecutive missing commands
    after which a lockstep run gives up (the controller is gone); status_every: periods per PLANT_STATUS;
    gate: the damper ECU's command gate (``plant_sim.gate``: di/dt limit, expected mode, echo age,
    second-sender detection); key_file: the SecOC key file (``mrhil plant --key``; docs/security.md):
    SENSOR frames signed, DAMPER_CMD frames verified; None (the default): not authenticated.
    """

    params: SuspensionParams | None = None
    road: Road | None = None
    h: float = 0.001
    sensor_divisor: int = 10
    y0: float = 0.0
    z0: float = 0.0
    tol: float = 1e-10
    corner: int = 0
    publish_velocity: bool = False
    noise_m: float = 0.0
    noise_mps: float = 0.0
    seed: int = 0
    delay_samples: int = 0
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    lockstep_wait_s: float = 1.0
    lockstep_max_missing: int = 5
    status_every: int = 10
    gate: GateConfig = field(default_factory=GateConfig)
    key_file: str | None = None

    def __post_init__(self) -> None:
        if self.key_file is not None and (not isinstance(self.key_file, str) or not self.key_file):
            raise PlantNodeInitializationError(f"`key_file` must be a file name, got {self.key_file!r}")
        if not isinstance(self.gate, GateConfig):
            raise PlantNodeInitializationError(f"`gate` must be a GateConfig, got {type(self.gate).__name__}")
        if not (math.isfinite(self.h) and self.h > 0.0):
            raise PlantNodeInitializationError(f"`h` must be a positive step in seconds, got {self.h!r}")
        if int(self.sensor_divisor) != self.sensor_divisor or self.sensor_divisor < 1:
            raise PlantNodeInitializationError(
                f"`sensor_divisor` must be a positive integer, got {self.sensor_divisor!r}"
            )
        if self.delay_samples < 0:
            raise PlantNodeInitializationError(f"`delay_samples` must be >= 0, got {self.delay_samples!r}")
        for name in ("noise_m", "noise_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise PlantNodeInitializationError(f"`{name}` must be >= 0, got {v!r}")
        if self.lockstep_wait_s <= 0.0:
            raise PlantNodeInitializationError(f"`lockstep_wait_s` must be > 0, got {self.lockstep_wait_s!r}")
        if self.lockstep_max_missing < 1:
            raise PlantNodeInitializationError(
                f"`lockstep_max_missing` must be >= 1, got {self.lockstep_max_missing!r}")
        if self.status_every < 1:
            raise PlantNodeInitializationError(f"`status_every` must be >= 1, got {self.status_every!r}")

    @property
    def period_s(self) -> float:
        """Sensor period ``T = divisor * h`` in seconds."""
        return self.sensor_divisor * self.h

    @property
    def sensor_rate_hz(self) -> float:
        return 1.0 / self.period_s
