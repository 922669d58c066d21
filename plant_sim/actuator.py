"""The MR damper actuator model of the plant node: commanded coil currents -> feedback terms.

Per internal plant step of length ``h`` (seconds) the model does, in this order:

1. target current (per channel ``c`` in {1, 2})::

       I_target_c = I_cmd_c                 if a command is held, its mode is ACTIVE or TEST,
                                            and it is younger than ``timeout_s`` (simulated time)
       I_target_c = I_failsafe_c            otherwise (no command yet, PASSIVE / LISTEN_ONLY, timeout)

   then saturation ``I_target_c <- clip(I_target_c, I_min_c, I_max_c)`` (the DBC range) and, while
   a command is followed, the rate limit of the damper ECU's gate (``plant_sim.gate``)::

       I_target_c <- clip(I_target_c, I_prev_c - R h, I_prev_c + R h)      R = max_rate_a_per_s

   where ``I_prev_c`` is the last step's target (the coil current itself when leaving the fail-safe
   current), so that ``|dI_c/dt| <= R`` also after the coil lag below. Falling to the fail-safe
   current is not rate limited: it follows the coil's own time constant;
2. first-order coil lag with time constant ``tau`` (exact discretisation, ``tau = 0`` is no lag)::

       I_c <- I_c + (1 - exp(-h / tau)) * (I_target_c - I_c)

3. the feedback terms held over the step, through the contract's actuator gains::

       u_c = gain_c * I_c            (u1 enters D^q1 y = z - u1, u2 enters D^q2 z = ... - u2)

The model is deterministic: it uses the simulated time only, never the wall clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant_sim.errors import PlantSimInitializationError

__all__ = ["Actuator", "ActuatorConfig", "ActuatorError"]


class ActuatorError(PlantSimInitializationError):
    """A bad actuator configuration; the message names the offending value."""


@dataclass(frozen=True)
class ActuatorConfig:
    """Actuator model settings (SI units).

    time_constant_s: first-order coil lag ``tau`` in seconds (0: the current follows the command at once).
    timeout_s: a command older than this (simulated seconds) drops the damper to the fail-safe current.
    fail_safe_current1_a / fail_safe_current2_a: currents of the fail-safe (passive) damper, amperes.
    """

    time_constant_s: float = 0.002
    timeout_s: float = 0.05
    fail_safe_current1_a: float = 0.0
    fail_safe_current2_a: float = 0.0

    def __post_init__(self) -> None:
        for name in ("time_constant_s", "timeout_s", "fail_safe_current1_a", "fail_safe_current2_a"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ActuatorError(f"`{name}` must be finite, got {value!r}")
        if self.time_constant_s < 0.0:
            raise ActuatorError(f"`time_constant_s` must be >= 0, got {self.time_constant_s!r}")
        if self.timeout_s <= 0.0:
            raise ActuatorError(f"`timeout_s` must be > 0, got {self.timeout_s!r}")


class Actuator:
    """Coil lag, saturation, command timeout and fail-safe for one damper corner.

    gains: ``(gain1, gain2)`` feedback units per ampere (``contract.actuator_gain(1/2)``).
    ranges: ``((min1_a, max1_a), (min2_a, max2_a))`` (``contract.current_range(1/2)``).
    h: the internal step of the plant in seconds.
    max_rate_a_per_s: the gate's |dI/dt| limit on a followed command, A/s (inf: none).

    Raises ActuatorError on a non-positive ``h``, non-finite gains, an empty range or a rate <= 0.
    """

    __slots__ = (
        "_alpha", "_cmd1", "_cmd2", "_fs1", "_fs2", "_g1", "_g2", "_has_cmd", "_hi1", "_hi2",
        "_lo1", "_lo2", "_step", "_tgt1", "_tgt2", "_timeout_s", "active", "config", "current1_a",
        "current2_a", "fail_safe", "h", "last_cmd_t_s", "timeouts", "u1", "u2",
    )

    def __init__(
        self,
        config: ActuatorConfig,
        gains: tuple[float, float],
        ranges: tuple[tuple[float, float], tuple[float, float]],
        h: float,
        max_rate_a_per_s: float = math.inf,
    ) -> None:
        if not max_rate_a_per_s > 0.0:
            raise ActuatorError(f"`max_rate_a_per_s` must be > 0 A/s, got {max_rate_a_per_s!r}")
        if not (math.isfinite(h) and h > 0.0):
            raise ActuatorError(f"`h` must be a positive finite step in seconds, got {h!r}")
        for i, g in enumerate(gains, start=1):
            if not math.isfinite(g):
                raise ActuatorError(f"actuator gain {i} must be finite, got {g!r}")
        for i, (lo, hi) in enumerate(ranges, start=1):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ActuatorError(f"current range {i} must be finite with min <= max, got {(lo, hi)!r}")
        self.config = config
        self.h = float(h)
        self._g1, self._g2 = float(gains[0]), float(gains[1])
        (self._lo1, self._hi1), (self._lo2, self._hi2) = (
            (float(ranges[0][0]), float(ranges[0][1])),
            (float(ranges[1][0]), float(ranges[1][1])),
        )
        tau = config.time_constant_s
        self._alpha = 1.0 if tau == 0.0 else -math.expm1(-self.h / tau)
        self._timeout_s = config.timeout_s
        self._fs1 = min(max(config.fail_safe_current1_a, self._lo1), self._hi1)
        self._fs2 = min(max(config.fail_safe_current2_a, self._lo2), self._hi2)
        self._cmd1 = self._fs1
        self._cmd2 = self._fs2
        self._has_cmd = False
        self.active = False
        self.last_cmd_t_s = -math.inf
        self.current1_a = self._fs1
        self.current2_a = self._fs2
        self._step = float(max_rate_a_per_s) * self.h  # largest target change per internal step, A
        self._tgt1 = self._fs1
        self._tgt2 = self._fs2
        self.u1 = self._g1 * self.current1_a
        self.u2 = self._g2 * self.current2_a
        self.fail_safe = True
        self.timeouts = 0

    def command(self, t_s: float, current1_a: float, current2_a: float, active: bool) -> None:
        """Hold a received command from simulated time ``t_s``; ``active`` False means PASSIVE/LISTEN_ONLY."""
        self._cmd1 = current1_a
        self._cmd2 = current2_a
        self.active = active
        self._has_cmd = True
        self.last_cmd_t_s = t_s

    def advance(self, t_s: float) -> tuple[float, float]:
        """Update the coil currents for the step starting at simulated time ``t_s``; return ``(u1, u2)``."""
        fresh = self._has_cmd and (t_s - self.last_cmd_t_s) <= self._timeout_s
        if self._has_cmd and not fresh and not self.fail_safe:
            self.timeouts += 1
        if fresh and self.active:
            t1 = min(max(self._cmd1, self._lo1), self._hi1)
            t2 = min(max(self._cmd2, self._lo2), self._hi2)
            if self.fail_safe:  # re-engaging: the ramp starts from the coil's present current
                self._tgt1 = self.current1_a
                self._tgt2 = self.current2_a
            step = self._step
            if t1 > self._tgt1 + step:
                t1 = self._tgt1 + step
            elif t1 < self._tgt1 - step:
                t1 = self._tgt1 - step
            if t2 > self._tgt2 + step:
                t2 = self._tgt2 + step
            elif t2 < self._tgt2 - step:
                t2 = self._tgt2 - step
            self.fail_safe = False
        else:
            t1 = self._fs1
            t2 = self._fs2
            self.fail_safe = True
        self._tgt1 = t1
        self._tgt2 = t2
        a = self._alpha
        if a == 1.0:  # no lag: exactly the target
            self.current1_a = t1
            self.current2_a = t2
        else:
            self.current1_a += a * (t1 - self.current1_a)
            self.current2_a += a * (t2 - self.current2_a)
        self.u1 = self._g1 * self.current1_a
        self.u2 = self._g2 * self.current2_a
        return self.u1, self.u2
