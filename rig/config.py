"""The rig's configuration: :class:`HilConfig`, its :class:`Segment` plan and the controller it runs.

A run is a list of *segments* on one continuing plant (its fractional memory included): by default
an uncontrolled segment (the controller runs with K1 = K2 = 0, so its zero commands still cross the
bus) and then the controlled one with the configured gains. The feedback gains are the
controller's (``ControllerConfig.K1/K2``) only; the plant model never carries them.

Corners (``HilConfig.corners``, default ``(0,)``: FL alone, as before): the plant runs one quarter-car
per corner (``plant_sim.vehicle.corner_plant_configs``: per-corner roads, the rear ones delayed by
``wheelbase_m / speed_mps``) and one controller process serves them all
(``controller.corners.corner_configs``; ``corner_settings`` gives a corner its own gains, fail-safe
currents and rate limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from bridge.bus_settings import BusSettings, BusTarget
from bridge.contract import Contract
from controller.config import ControllerConfig
from plant_sim.cli.options import DEFAULT_BUS
from plant_sim.node import PlantConfig
from plant_sim.vehicle import DEFAULT_SPEED_MPS, DEFAULT_WHEELBASE_M, SensorFault
from rig.errors import RigInitializationError

__all__ = ["HilConfig", "RigMode", "Segment", "controller_config_for", "corner_controllers", "corner_plants",
           "plan_segments"]

# plant pacing: lockstep (deterministic, as fast as the loop) or realtime (the wall clock)
RigMode = Literal["lockstep", "realtime"]


@dataclass(frozen=True)
class Segment:
    """One stretch of the run: ``periods`` sensor periods under controller configuration ``controller``
    (the first corner's); ``corners``: every corner's (``(controller,)`` for one corner)."""

    name: str
    periods: int
    controller: ControllerConfig
    corners: tuple[ControllerConfig, ...] = ()

    def __post_init__(self) -> None:
        if not self.corners:
            object.__setattr__(self, "corners", (self.controller,))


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
    corners: the corners run (0 FL, 1 FR, 2 RL, 3 RR; empty, the default: the plant config's corner
    alone); corner_settings: ``{corner: {ControllerConfig field: value}}`` where a corner's own
    gains, fail-safe currents or rate limit differ from ``controller``'s (K1 = K2 = 0 still holds
    in the uncontrolled segment); wheelbase_m and speed_mps: the front-to-rear road delay
    ``wheelbase_m / speed_mps`` (s); faults: sensor faults the plant injects
    (``plant_sim.vehicle.SensorFault``); rotate_bytes / rotate_s: split the MCAP into numbered files
    (``bridge.mcap_log.rotate``; None: one file). bus_settings: the configuration's ``[bus]`` the
    bus came from (None: ``bus``, a spec string, is all); given, every bus of the run is opened with
    them (:attr:`bus_target`: ``use_rc_files`` and the other settings hold) and ``bus`` is set to
    their spec (what logs and the summary show). contract: the run's CAN contract (a config's
    ``[contract]``: its DBC, id overrides, FD), for every node, process and the recorder (None: the
    packaged DBC).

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
    corners: tuple[int, ...] = ()
    corner_settings: dict[int, dict[str, Any]] = field(default_factory=dict)
    wheelbase_m: float = DEFAULT_WHEELBASE_M
    speed_mps: float = DEFAULT_SPEED_MPS
    faults: tuple[SensorFault, ...] = ()
    rotate_bytes: int | None = None
    rotate_s: float | None = None
    bus_settings: BusSettings | None = None
    contract: Contract | None = None

    def __post_init__(self) -> None:
        if self.bus_settings is not None:
            if not isinstance(self.bus_settings, BusSettings):
                raise RigInitializationError(f"bus_settings must be BusSettings, got {self.bus_settings!r}")
            object.__setattr__(self, "bus", self.bus_settings.spec())
        if self.contract is not None and not isinstance(self.contract, Contract):
            raise RigInitializationError(
                f"contract must be a bridge.contract.Contract, got {type(self.contract).__name__}")
        cs = tuple(self.corners) or (self.plant.corner,)
        if not cs or len(set(cs)) != len(cs) or any(isinstance(c, bool) or not isinstance(c, int)
                                                    or not 0 <= c <= 3 for c in cs):
            raise RigInitializationError(f"corners must be distinct corners in 0..3, got {list(cs)!r}")
        object.__setattr__(self, "corners", cs)
        for c in list(self.corner_settings) + [f.corner for f in self.faults]:
            if c not in cs:
                raise RigInitializationError(f"corner {c!r} is given settings or a fault but is not run "
                                             f"(corners: {list(cs)!r})")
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
    def bus_target(self) -> BusTarget:
        """What every ``open_bus`` of the run gets: ``bus_settings`` when given, else the spec ``bus``."""
        return self.bus_settings if self.bus_settings is not None else self.bus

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
    changes: dict[str, Any] = {"sensor_rate_hz": cfg.plant.sensor_rate_hz, "q": q, "corner": cfg.corners[0]}
    if cfg.mode == "lockstep" and not cfg.no_plant:
        wide = cfg.first_wait_s * cfg.plant.sensor_rate_hz
        changes["timeout_periods"] = max(float(base.timeout_periods), wide)
    return base.replace(**changes)


def corner_controllers(cfg: HilConfig, base: ControllerConfig, *, uncontrolled: bool = False
                       ) -> tuple[ControllerConfig, ...]:
    """Every corner's controller configuration: :func:`controller_config_for` ``base`` per corner of
    ``cfg.corners`` with the corner's ``cfg.corner_settings``; ``uncontrolled``: K1 = K2 = 0 at every
    corner. Raises RigInitializationError."""
    from controller.corners import corner_configs
    from controller.errors import ConfigError

    ccfg = controller_config_for(cfg, base)
    try:
        cfgs = corner_configs(ccfg, cfg.corners, cfg.corner_settings)
        return tuple(c.replace(K1=0.0, K2=0.0) for c in cfgs) if uncontrolled else cfgs
    except ConfigError as err:
        raise RigInitializationError(str(err)) from err


def corner_plants(cfg: HilConfig) -> tuple[PlantConfig, ...]:
    """Every corner's plant configuration (``plant_sim.vehicle.corner_plant_configs``: per-corner roads,
    the rear ones delayed by ``wheelbase_m / speed_mps``). Raises RigInitializationError."""
    from plant_sim.node import PlantNodeError
    from plant_sim.vehicle import corner_plant_configs

    try:
        return corner_plant_configs(cfg.plant, cfg.corners, wheelbase_m=cfg.wheelbase_m,
                                    speed_mps=cfg.speed_mps)
    except PlantNodeError as err:
        raise RigInitializationError(str(err)) from err


def plan_segments(cfg: HilConfig) -> list[Segment]:
    """The segments of the run: ``before`` (K1 = K2 = 0 at every corner) if ``before_s > 0``, then
    ``after`` (the configured gains, a corner's own ``corner_settings`` where given)."""
    period = cfg.plant.period_s
    segs: list[Segment] = []
    n_before = round(cfg.before_s / period)
    if n_before > 0:
        zero = corner_controllers(cfg, cfg.controller, uncontrolled=True)
        segs.append(Segment("before", n_before, zero[0], zero))
    after = corner_controllers(cfg, cfg.controller)
    segs.append(Segment("after", max(1, round(cfg.duration_s / period)), after[0], after))
    return segs
