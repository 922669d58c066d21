"""The rig's configuration: :class:`HilConfig`, its :class:`Segment` plan and the controller it runs.

A run is a list of *segments* on one continuing plant (its fractional memory included): by default
an uncontrolled segment (the controller runs with K1 = K2 = 0, so its zero commands still cross the
bus) and then the controlled one with the configured gains. The feedback gains are the
controller's (``ControllerConfig.K1/K2``) only; the plant model never carries them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from controller.config import ControllerConfig
from plant_sim.cli.options import DEFAULT_BUS
from plant_sim.node import PlantConfig
from rig.errors import RigInitializationError

__all__ = ["HilConfig", "RigMode", "Segment", "controller_config_for", "plan_segments"]

# plant pacing: lockstep (deterministic, as fast as the loop) or realtime (the wall clock)
RigMode = Literal["lockstep", "realtime"]


@dataclass(frozen=True)
class Segment:
    """One stretch of the run: ``periods`` sensor periods under controller configuration ``controller``."""

    name: str
    periods: int
    controller: ControllerConfig


@dataclass(frozen=True)
class HilConfig:
    """Configuration of a HIL run (SI units; durations in simulated seconds unless ``no_plant``).

    plant: the plant node; controller: the controlled segment's ControllerConfig (its sensor rate and
    q are set from the plant); before_s: length of the uncontrolled segment run first (0: none);
    duration_s: length of the controlled segment; transient_s: discarded at the start of each segment
    when classifying; record: the MCAP path; rerun: None (a ``.rrd`` next to the MCAP), "spawn",
    "connect" / "connect:ADDR", a ``.rrd`` path, or "none"; processes: None picks embedded threads for
    ``virtual:`` buses and separate processes otherwise; first_wait_s: how long the plant waits for the
    first command of a segment (controller start-up, JIT) before it counts it missing.
    switch_interval_s: the interpreter's thread switch interval during the run (``sys.setswitchinterval``;
    CPython's default 5 ms lets a busy thread - the recorder's writer - hold the GIL for 5 ms while the
    plant or controller thread waits; None leaves it). Restored afterwards.

    Raises RigInitializationError naming the value it rejects.
    """

    plant: PlantConfig
    controller: ControllerConfig
    bus: str = DEFAULT_BUS
    mode: RigMode = "lockstep"
    before_s: float = 60.0
    duration_s: float = 60.0
    transient_s: float = 20.0
    record: str = "out/hil.mcap"
    rerun: str | None = None
    no_plant: bool = False
    processes: bool | None = None
    first_wait_s: float = 30.0
    switch_interval_s: float | None = 0.0002
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if getattr(self.controller, "listen_only", False) and not self.no_plant:
            raise RigInitializationError(
                "a listen-only controller sends no commands: use it with --no-plant only")
        if self.mode not in ("lockstep", "realtime"):
            raise RigInitializationError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        for name in ("before_s", "duration_s", "transient_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise RigInitializationError(f"`{name}` must be a finite number of seconds >= 0, got {v!r}")
        if self.duration_s <= 0.0:
            raise RigInitializationError(f"`duration_s` must be > 0, got {self.duration_s!r}")

    @property
    def use_processes(self) -> bool:
        """True: plant and controller run as spawned processes; False: threads of this process."""
        if self.processes is not None:
            return self.processes
        return not self.bus.startswith("virtual")


def controller_config_for(cfg: HilConfig, base: ControllerConfig) -> ControllerConfig:
    """The controller configuration the rig runs: sensor rate and estimator order from the plant.

    ``q`` is the plant's ``q1`` (1.0 without model parameters). In lockstep the sensor timeout is
    widened to ``first_wait_s`` (wall-clock gaps there are the machine's load, not the loop's
    timing; the plant counts missing commands instead).
    """
    params = cfg.plant.params
    q = float(getattr(params, "q1", 1.0)) if params is not None else 1.0
    changes: dict[str, Any] = {"sensor_rate_hz": cfg.plant.sensor_rate_hz, "q": q, "corner": cfg.plant.corner}
    if cfg.mode == "lockstep" and not cfg.no_plant:
        wide = cfg.first_wait_s * cfg.plant.sensor_rate_hz
        changes["timeout_periods"] = max(float(base.timeout_periods), wide)
    return base.replace(**changes)


def plan_segments(cfg: HilConfig) -> list[Segment]:
    """The segments of the run: ``before`` (K1 = K2 = 0) if ``before_s > 0``, then ``after``."""
    ccfg = controller_config_for(cfg, cfg.controller)
    period = cfg.plant.period_s
    segs: list[Segment] = []
    n_before = round(cfg.before_s / period)
    if n_before > 0:
        segs.append(Segment("before", n_before, ccfg.replace(K1=0.0, K2=0.0)))
    segs.append(Segment("after", max(1, round(cfg.duration_s / period)), ccfg))
    return segs
