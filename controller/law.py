"""The variable-feedback control law and its current mapping.

For a sample (y, z) (Eq. 12 feedback terms, SI):

    u1 = K1 * y,  u2 = K2 * z                                   (feedback units of Eq. 12)
    semi-active (optional): u_i := 0 where u_i * z < 0            (the force would inject energy
                                                                   relative to the relative velocity z)
    I_i,raw = u_i / g_i                                          (g_i = contract.actuator_gain(i), units/A)
    I_i,sat = clip(I_i,raw, contract.current_range(i))
    I_i     = clip(I_i,sat, I_i,prev - dI_max, I_i,prev + dI_max),  dI_max = (di/dt)_max * T

The rate limit acts per sample over the nominal sensor period T, so the law is a pure function of
the sample sequence (the same live, offline and in replay). The gains and ranges come from the
contract (the DBC), never from literals here.

Plain float math on a preallocated :class:`LawOutput`; nothing is allocated per sample beyond the
Python floats themselves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from controller.errors import ConfigError

if TYPE_CHECKING:
    from bridge.contract import Contract

# bits of LawOutput.clip_flags
CLIP_SEMI_ACTIVE_1 = 1 << 0
CLIP_SEMI_ACTIVE_2 = 1 << 1
CLIP_SATURATED_1 = 1 << 2
CLIP_SATURATED_2 = 1 << 3
CLIP_RATE_1 = 1 << 4
CLIP_RATE_2 = 1 << 5


class LawOutput:
    """The result of one law evaluation (overwritten in place by :meth:`Law.compute`)."""

    __slots__ = ("clip_flags", "current1_a", "current1_raw_a", "current2_a", "current2_raw_a",
                 "u1", "u2")

    def __init__(self) -> None:
        self.u1 = 0.0
        self.u2 = 0.0
        self.current1_raw_a = 0.0
        self.current2_raw_a = 0.0
        self.current1_a = 0.0
        self.current2_a = 0.0
        self.clip_flags = 0


@dataclass(frozen=True)
class LawParams:
    """Constants of the law: gains, actuator gains (units per ampere) and current ranges (A)."""

    K1: float
    K2: float
    gain1: float
    gain2: float
    min1_a: float
    max1_a: float
    min2_a: float
    max2_a: float
    max_step_a: float  # rate limit per sample, A (inf: off)
    semi_active: bool

    def __post_init__(self) -> None:
        for name in ("gain1", "gain2"):
            g = getattr(self, name)
            if not (math.isfinite(g) and g != 0.0):
                raise ConfigError(f"actuator {name} must be finite and non-zero, got {g!r}")
        if not self.min1_a <= self.max1_a or not self.min2_a <= self.max2_a:
            raise ConfigError(
                f"current ranges must be ordered, got ({self.min1_a}, {self.max1_a}) and "
                f"({self.min2_a}, {self.max2_a})"
            )
        if not self.max_step_a > 0.0:
            raise ConfigError(f"rate limit step must be > 0 A, got {self.max_step_a!r}")

    @classmethod
    def from_contract(cls, contract: Contract, K1: float, K2: float, rate_limit_a_per_s: float,
                      period_s: float, semi_active: bool) -> LawParams:
        """Take gains and ranges from ``bridge.contract`` (``actuator_gain(i)``, ``current_range(i)``)."""
        lo1, hi1 = contract.current_range(1)
        lo2, hi2 = contract.current_range(2)
        return cls(K1=float(K1), K2=float(K2), gain1=float(contract.actuator_gain(1)),
                   gain2=float(contract.actuator_gain(2)), min1_a=float(lo1), max1_a=float(hi1),
                   min2_a=float(lo2), max2_a=float(hi2), max_step_a=float(rate_limit_a_per_s) * period_s,
                   semi_active=bool(semi_active))


class Law:
    """Evaluate the law of the module docstring; :meth:`compute` writes into ``self.out``."""

    def __init__(self, params: LawParams) -> None:
        self.params = params
        self.out = LawOutput()
        p = params
        self._k1, self._k2 = p.K1, p.K2
        self._inv_g1, self._inv_g2 = 1.0 / p.gain1, 1.0 / p.gain2
        self._lo1, self._hi1, self._lo2, self._hi2 = p.min1_a, p.max1_a, p.min2_a, p.max2_a
        self._step = p.max_step_a
        self._semi = p.semi_active

    def compute(self, y_m: float, z_mps: float, prev1_a: float, prev2_a: float) -> LawOutput:
        """Return the law's output for (y, z) given the previously commanded currents."""
        out = self.out
        flags = 0
        u1 = self._k1 * y_m
        u2 = self._k2 * z_mps
        if self._semi:
            if u1 * z_mps < 0.0:
                u1 = 0.0
                flags |= CLIP_SEMI_ACTIVE_1
            if u2 * z_mps < 0.0:
                u2 = 0.0
                flags |= CLIP_SEMI_ACTIVE_2
        raw1 = u1 * self._inv_g1
        raw2 = u2 * self._inv_g2
        i1 = raw1
        if i1 > self._hi1:
            i1 = self._hi1
            flags |= CLIP_SATURATED_1
        elif i1 < self._lo1:
            i1 = self._lo1
            flags |= CLIP_SATURATED_1
        i2 = raw2
        if i2 > self._hi2:
            i2 = self._hi2
            flags |= CLIP_SATURATED_2
        elif i2 < self._lo2:
            i2 = self._lo2
            flags |= CLIP_SATURATED_2
        step = self._step
        if i1 > prev1_a + step:
            i1 = prev1_a + step
            flags |= CLIP_RATE_1
        elif i1 < prev1_a - step:
            i1 = prev1_a - step
            flags |= CLIP_RATE_1
        if i2 > prev2_a + step:
            i2 = prev2_a + step
            flags |= CLIP_RATE_2
        elif i2 < prev2_a - step:
            i2 = prev2_a - step
            flags |= CLIP_RATE_2
        out.u1 = u1
        out.u2 = u2
        out.current1_raw_a = raw1
        out.current2_raw_a = raw2
        out.current1_a = i1
        out.current2_a = i2
        out.clip_flags = flags
        return out

    def feedback_of(self, current1_a: float, current2_a: float) -> tuple[float, float]:
        """The feedback terms (u1, u2) = (g1 * I1, g2 * I2) that the actuator applies for these currents."""
        return current1_a * self.params.gain1, current2_a * self.params.gain2


__all__ = [
    "CLIP_RATE_1",
    "CLIP_RATE_2",
    "CLIP_SATURATED_1",
    "CLIP_SATURATED_2",
    "CLIP_SEMI_ACTIVE_1",
    "CLIP_SEMI_ACTIVE_2",
    "Law",
    "LawOutput",
    "LawParams",
]
