"""Suspension parameters of Eq. 12 (SI units), with the paper's values as defaults."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from plant_sim.model.errors import ParameterError


@dataclass(frozen=True)
class SuspensionParams:
    """Quarter-car MR suspension of Eq. 12 (paper defaults).

    ``D^q1 y = z - K1 y``, ``D^q2 z = A0 ω² sin(ω t) - A y - B y³ - C z - D z³ - K2 z`` with
    ``A = k1/m``, ``B = k2/m``, ``C = c1/m``, ``D = c2/m``.

    Attributes:
        m: sprung mass [kg] (> 0).
        k1: linear stiffness [N/m]; k2: cubic stiffness [N/m³] (negative: softening).
        c1: linear damping [N s/m]; c2: cubic damping [N s³/m³].
        A0: sine road amplitude [m]; omega: sine road angular frequency [rad/s].
        K1: offline feedback gain of Eq. 12 on y [1/s^q1]; K2: on z [1/s^q2]. Model inputs of the
            offline ``simulate``/``analyze`` only: the online plant (``SuspensionPlant``, the HIL path)
            never reads them; its feedback comes per step from the controller, whose config owns the
            HIL gains. Default 0 (open loop).
        q1, q2: Caputo orders of the two equations, each in (0, 1].

    Raises:
        ParameterError: a value is not a finite real number, ``m <= 0`` or an order outside (0, 1];
            the message names the field and the value.
    """

    m: float = 240.0
    k1: float = 16000.0
    k2: float = -30000.0
    c1: float = 250.0
    c2: float = -25.0
    A0: float = 0.05
    omega: float = 8.0
    K1: float = 0.0
    K2: float = 0.0
    q1: float = 1.0
    q2: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                try:
                    coerced = float(value)
                except (TypeError, ValueError) as err:
                    raise ParameterError(f"{f.name}={value!r} must be a real number") from err
                object.__setattr__(self, f.name, coerced)
                value = coerced
            else:
                object.__setattr__(self, f.name, float(value))
            if not math.isfinite(value):
                raise ParameterError(f"{f.name}={value!r} must be finite")
        if not self.m > 0.0:
            raise ParameterError(f"m={self.m!r} must be > 0 (kg)")
        for name in ("q1", "q2"):
            q = getattr(self, name)
            if not (0.0 < q <= 1.0):
                raise ParameterError(f"{name}={q!r} must be in (0, 1]")

    def replace(self, **changes: Any) -> SuspensionParams:
        """Return a copy with ``changes`` applied and validated.

        Raises:
            ParameterError: an unknown field or an invalid value (named).
        """
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise ParameterError(
                f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}"
            )
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        """The fields as a plain dict of floats."""
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @property
    def A(self) -> float:
        """k1/m [1/s²]."""
        return self.k1 / self.m

    @property
    def B(self) -> float:
        """k2/m [1/(m² s²)]."""
        return self.k2 / self.m

    @property
    def C(self) -> float:
        """c1/m [1/s]."""
        return self.c1 / self.m

    @property
    def D(self) -> float:
        """c2/m [s/m²]."""
        return self.c2 / self.m
