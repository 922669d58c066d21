"""The damper ECU's command gate: which DAMPER_CMD frames the actuator may act on (pure, no bus).

The plant node stands in for the damper ECU, and like a vehicle's safety gate (the idea of
opendbc/panda's ``safety`` hooks) it does not trust whoever builds a valid frame from the public
DBC. Per sensor period ``k`` (:meth:`CommandGate.begin_period`, called when SENSOR frame ``k`` goes out)
each frame on this corner's DAMPER_CMD id is judged (:meth:`CommandGate.check`), in this order:

1. the decoder's verdict: a rejected frame is never applied (``REJECTED``); a repeated or skipped
   E2E alive counter is also a *sequence conflict* (a second sender on the id shares the sequence);
2. mode: PASSIVE and LISTEN_ONLY are a fail-safe request, always honoured (``FAIL_SAFE``: the
   actuator goes to its fail-safe current); a mode other than the expected one (``GateConfig.
   expected_mode``: ACTIVE on a vehicle, TEST on a bench) is refused (``WRONG_MODE``);
3. contested: while a second sender is detected nothing but fail-safe is applied (``CONTESTED``);
   after any sequence conflict nothing is applied until a period without one has passed
   (``SUSPENDED``): the frame that won the alive counter may be the forged one;
4. echo: the command must answer a sample already sent and no older than ``max_echo_age`` periods
   (``FUTURE`` / ``STALE``) and be newer than the last applied one (``STALE``; a second command
   for the sample already answered in this period is ``DUPLICATE`` and a sequence conflict);
5. otherwise ``APPLIED``. The actuator then clips the currents to the DBC range and moves its
   target by at most ``max_rate_a_per_s * h`` per internal step (:mod:`plant_sim.actuator`).

``contest_after`` sequence conflicts without a run of ``recover_periods`` clean periods (no conflict)
between them mean a second sender: the gate is *contested* (``Fault.CONTESTED`` in PLANT_STATUS) and
the actuator stays fail-safe until ``recover_periods`` clean periods have passed. A lost command
stream falls to the fail-safe current by the actuator's ``timeout_s``; a stale one (echoes that no
longer advance) is not applied, so it times out the same way.

All decisions use the counters only (no clock): the same frames give the same verdicts live, in the
lockstep reference and in replay.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from bridge.codec import DamperCommandFrame, Reject
from bridge.vocab import DamperMode
from plant_sim.errors import PlantSimInitializationError

__all__ = ["EXPECTED_MODES", "CommandGate", "GateConfig", "GateError", "GateVerdict"]

EXPECTED_MODES = ("ACTIVE", "TEST")
_OK = Reject.OK
_REPEATED = Reject.COUNTER_REPEATED
_SKIPPED = Reject.COUNTER_SKIPPED


class GateError(PlantSimInitializationError):
    """A bad gate configuration; the message names the offending value."""


class GateVerdict(enum.IntEnum):
    """What the gate decided for one frame on the command id."""

    APPLIED = 0
    """An expected-mode command for the newest sample: the actuator follows it (limited)."""
    FAIL_SAFE = 1
    """A PASSIVE / LISTEN_ONLY command: the actuator goes to the fail-safe current."""
    REJECTED = 2
    """The decoder rejected the frame (CRC, DLC, alive counter, range)."""
    WRONG_MODE = 3
    """A mode other than the expected one (e.g. TEST on a vehicle)."""
    STALE = 4
    """Echo older than ``max_echo_age`` periods, or not newer than the last applied command."""
    FUTURE = 5
    """Echo of a sample this plant has not sent yet."""
    DUPLICATE = 6
    """A second command for the sample already answered in this period (a sequence conflict)."""
    CONTESTED = 7
    """The id is contested (a second sender): nothing but fail-safe is applied."""
    SUSPENDED = 8
    """A sequence conflict in this or the last period: nothing is applied until a clean period."""


@dataclass(frozen=True)
class GateConfig:
    """Command gate settings.

    max_rate_a_per_s: the largest |dI/dt| of a coil current target, A/s (the DBC gives the range, not
        the rate). Default 250 A/s: the full 10 A swing in 40 ms (4 periods at 100 Hz), 25x the
        steepest current of a normal run (about 10 A/s at K2 = 2); inf switches the limit off.
    expected_mode: the command mode that actuates: "ACTIVE" (a vehicle) or "TEST" (a bench).
    max_echo_age: how many periods old the echoed sample may be (0: only the current one; <= 1000).
    contest_after: sequence conflicts (repeated / skipped alive counter, a duplicate answer) that,
        without ``recover_periods`` clean periods between them, mean a second sender.
    recover_periods: clean periods that clear the conflict count and a contested state.
    """

    max_rate_a_per_s: float = 250.0
    expected_mode: str = "ACTIVE"
    max_echo_age: int = 1
    contest_after: int = 2
    recover_periods: int = 10

    def __post_init__(self) -> None:
        r = self.max_rate_a_per_s
        if isinstance(r, bool) or not isinstance(r, (int, float)) or math.isnan(r) or not r > 0.0:
            raise GateError(f"`max_rate_a_per_s` must be > 0 A/s, got {r!r}")
        if self.expected_mode not in EXPECTED_MODES:
            raise GateError(f"`expected_mode` must be one of {', '.join(EXPECTED_MODES)}, "
                            f"got {self.expected_mode!r}")
        for name, low, high in (("max_echo_age", 0, 1000), ("contest_after", 1, 1_000_000),
                                ("recover_periods", 1, 1_000_000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= high:
                raise GateError(f"`{name}` must be an integer in {low}..{high}, got {v!r}")


_APPLIED = GateVerdict.APPLIED


class CommandGate:
    """The gate of the module docstring for one corner; ``counter_modulo``: 2^bits of the counters.

    ``counts[verdict]`` counts every decision; ``contested`` is the current state and
    ``contested_events`` how often it was entered. O(1) per frame, nothing allocated.
    """

    __slots__ = ("_applied_in_period", "_clean_run", "_contest_after", "_counter", "_expected",
                 "_half", "_has_applied", "_last_echo", "_max_age", "_modulo", "_period_conflict",
                 "_recover", "_suspended", "config", "conflicts", "contested", "contested_events", "counts")

    def __init__(self, config: GateConfig, counter_modulo: int) -> None:
        self.config = config
        self._modulo = int(counter_modulo)
        self._half = self._modulo // 2
        self._expected = DamperMode[config.expected_mode]
        self._max_age = config.max_echo_age
        self._contest_after = config.contest_after
        self._recover = config.recover_periods
        self._counter = 0
        self._last_echo = 0
        self._has_applied = False
        self._applied_in_period = False
        self._period_conflict = False
        self._suspended = False
        self._clean_run = 0
        self.conflicts = 0
        self.contested = False
        self.contested_events = 0
        self.counts = [0] * len(GateVerdict)

    def begin_period(self, counter: int) -> None:
        """Sensor frame ``counter`` went out: close the last period (clean or not), open this one."""
        self._suspended = self._period_conflict
        if self._period_conflict:
            self._clean_run = 0
        else:
            self._clean_run += 1
            if self._clean_run >= self._recover:
                self.conflicts = 0
                self.contested = False
        self._period_conflict = False
        self._applied_in_period = False
        self._counter = counter % self._modulo

    def resync(self) -> None:
        """A new controller took over (the rig's segment switch): forget the period and conflicts."""
        self._applied_in_period = False
        self._period_conflict = False
        self._suspended = False
        self._clean_run = 0
        self.conflicts = 0
        self.contested = False

    def _conflict(self) -> None:
        self._period_conflict = True
        self._suspended = True
        self._clean_run = 0
        self.conflicts += 1
        if self.conflicts >= self._contest_after and not self.contested:
            self.contested = True
            self.contested_events += 1

    def check(self, reject: Reject, frame: DamperCommandFrame | None) -> GateVerdict:
        """Judge one decoded frame of this corner's command id (module docstring, steps 1-5)."""
        if reject is _OK and frame is not None and frame.mode is self._expected and not self.contested \
                and not self._suspended:  # the common case, inline
            echo = frame.counter_echo % self._modulo
            if (self._counter - echo) % self._modulo <= self._max_age and (
                    not self._has_applied or 0 < (echo - self._last_echo) % self._modulo < self._half):
                self._last_echo = echo
                self._has_applied = True
                self._applied_in_period = True
                self.counts[_APPLIED] += 1
                return _APPLIED
        v = self._check(reject, frame)
        self.counts[v] += 1
        return v

    def _check(self, reject: Reject, frame: DamperCommandFrame | None) -> GateVerdict:
        if reject is not _OK or frame is None:
            if reject is _REPEATED or reject is _SKIPPED:
                self._conflict()
            return GateVerdict.REJECTED
        mode = frame.mode
        if mode is DamperMode.PASSIVE or mode is DamperMode.LISTEN_ONLY:
            return GateVerdict.FAIL_SAFE
        if mode is not self._expected:
            return GateVerdict.WRONG_MODE
        if self.contested:
            return GateVerdict.CONTESTED
        if self._suspended:
            return GateVerdict.SUSPENDED
        echo = frame.counter_echo % self._modulo
        age = (self._counter - echo) % self._modulo
        if age >= self._half:
            return GateVerdict.FUTURE
        if age > self._max_age:
            return GateVerdict.STALE
        if self._has_applied:
            ahead = (echo - self._last_echo) % self._modulo
            if ahead == 0 or ahead >= self._half:
                if ahead == 0 and self._applied_in_period:
                    self._conflict()
                    return GateVerdict.DUPLICATE
                return GateVerdict.STALE
        self._last_echo = echo
        self._has_applied = True
        self._applied_in_period = True
        return GateVerdict.APPLIED

