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
    from bridge.settings import Field, Section, Settings
    from plant_sim.model import Road, SuspensionParams

__all__ = [
    "PlantConfig",
    "PlantNodeError",
    "PlantNodeInitializationError",
    "PlantNodeOperationError",
    "divisor_for_rate",
    "plant_config_from_settings",
    "settings_sections",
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


# ---- the [plant] sections of the vehicle configuration (bridge.settings) -------------------------

def settings_sections() -> tuple[Section, ...]:
    """``[plant]``, ``[plant.model]``, ``[plant.actuator]`` and ``[plant.gate]`` (entry point
    ``mrhil.settings``): PlantConfig, SuspensionParams (no gains: the controller owns them),
    ActuatorConfig and GateConfig keys with their ranges; defaults are those dataclasses' own. The
    sensor rate is ``[contract] sensor_rate_hz`` and the corner the first of ``[corners] active``."""
    from bridge.settings import Field, Section
    from plant_sim.model.params import SuspensionParams

    d, sp, act, gate = PlantConfig(), SuspensionParams(), ActuatorConfig(), GateConfig()

    def num(obj: object, key: str, doc: str, unit: str, lo: float, hi: float, *, kind: str = "float",
            lo_open: bool = False, allow_inf: bool = False, safe_hi: float | None = None,
            flag: str | None = None, unsafe_doc: str = "") -> Field:
        return Field(key, kind, getattr(obj, key), doc, unit, lo, hi, lo_open=lo_open,  # type: ignore[arg-type]
                     allow_inf=allow_inf, safe_hi=safe_hi, flag=flag, unsafe_doc=unsafe_doc)

    plant = Section("plant", "The plant node (mrhil plant / hil): the fractional quarter-car on the bus.",
                    check=_check_rate, fields=(
        num(d, "h", "internal plant step; 1/h must be an integer multiple of the sensor rate", "s", 0.0, 0.1,
            lo_open=True, flag="--h"),
        num(d, "y0", "initial relative displacement", "m", -2.6, 2.6, flag="--y0"),
        num(d, "z0", "initial velocity state", "m/s", -32.0, 32.0, flag="--z0"),
        num(d, "tol", "tolerance of the online SOE solver", "", 1e-15, 1e-2, flag="--tol"),
        Field("road", "str", "sine", "road excitation (sine, sine:A0,OMEGA, iso8608:C, bump:H,L, "
              "chirp:A,F0,F1,T, csv:PATH)", flag="--road"),
        Field("publish_velocity", "bool", d.publish_velocity, "send z in the SENSOR frame (mrhil hil: on "
              "unless --no-velocity)", flag="--publish-velocity"),
        num(d, "noise_m", "sensor noise std on y", "m", 0.0, 1.0, flag="--noise-m"),
        num(d, "noise_mps", "sensor noise std on z", "m/s", 0.0, 10.0, flag="--noise-mps"),
        num(d, "seed", "seed of the sensor noise", "", 0, 2**63 - 1, kind="int", flag="--seed"),
        num(d, "delay_samples", "sensor transport delay", "periods", 0, 10_000, kind="int",
            flag="--delay-samples"),
        num(d, "lockstep_wait_s", "lockstep: wall-clock wait for each command", "s", 0.0, 3600.0,
            lo_open=True, flag="--lockstep-wait"),
        num(d, "lockstep_max_missing", "lockstep: consecutive missing commands before giving up", "commands",
            1, 1_000_000, kind="int"),
        num(d, "status_every", "periods per PLANT_STATUS", "periods", 1, 1_000_000, kind="int"),
    ))
    model = Section("plant.model", "The model of Eq. 12 (SuspensionParams; the paper's values).", (
        num(sp, "q1", "order of D^q1 y", "", 0.0, 1.0, lo_open=True, flag="--q1"),
        num(sp, "q2", "order of D^q2 z", "", 0.0, 1.0, lo_open=True, flag="--q2"),
        num(sp, "omega", "road frequency", "rad/s", 0.0, 1e4, lo_open=True, flag="--omega"),
        num(sp, "A0", "road amplitude", "m", 0.0, 2.6, flag="--A0"),
        num(sp, "m", "sprung mass", "kg", 0.0, 1e5, lo_open=True, flag="--m"),
        num(sp, "k1", "linear spring", "N/m", -1e9, 1e9, flag="--k1"),
        num(sp, "k2", "cubic spring", "N/m^3", -1e12, 1e12, flag="--k2"),
        num(sp, "c1", "linear damping", "N s/m", -1e9, 1e9, flag="--c1"),
        num(sp, "c2", "cubic damping", "N s^3/m^3", -1e12, 1e12, flag="--c2"),
    ))
    actuator = Section("plant.actuator", "The damper's coil model (ActuatorConfig).", (
        num(act, "time_constant_s", "coil time constant (0: none)", "s", 0.0, 10.0, flag="--coil-tau"),
        num(act, "timeout_s", "command timeout to the fail-safe current", "s", 0.0, 60.0, lo_open=True,
            safe_hi=1.0, unsafe_doc="the damper's command timeout", flag="--cmd-timeout"),
        num(act, "fail_safe_current1_a", "the damper's fail-safe coil current, channel 1 (0 A: unpowered, "
            "soft)", "A", -5.0, 5.0),
        num(act, "fail_safe_current2_a", "the damper's fail-safe coil current, channel 2", "A", -5.0, 5.0),
    ))
    g = Section("plant.gate", "The damper ECU's command gate (GateConfig, plant_sim.gate).", (
        num(gate, "max_rate_a_per_s", "largest |dI/dt| of a coil current target", "A/s", 0.0, 1e6,
            lo_open=True, allow_inf=True, safe_hi=1e4, unsafe_doc="the gate's di/dt limit"),
        Field("expected_mode", "str", gate.expected_mode, "the command mode that actuates",
              choices=("ACTIVE", "TEST")),
        num(gate, "max_echo_age", "periods the echoed sample may be old", "periods", 0, 1000, kind="int"),
        num(gate, "contest_after", "sequence conflicts that mean a second sender", "conflicts", 1, 2**31,
            kind="int", safe_hi=100, unsafe_doc="second-sender detection"),
        num(gate, "recover_periods", "clean periods that clear a contested state", "periods", 1, 1_000_000,
            kind="int"),
    ))
    return (plant, model, actuator, g)


def _check_rate(settings: Settings) -> None:
    """A file that sets ``plant.h``: the sensor rate must divide the internal rate 1/h by an integer
    (without it the plant commands check their own h, flags included, before opening anything)."""
    from bridge.settings import SettingsError

    if not settings.is_given("plant.h"):
        return
    h = float(settings.section("plant")["h"])  # type: ignore[arg-type]
    try:
        divisor_for_rate(h, settings.sensor_rate_hz)
    except PlantNodeInitializationError as err:
        rate = settings.sensor_rate_hz
        raise SettingsError(f"plant.h = {h:g} s and contract.sensor_rate_hz = {rate:g} Hz: {err}",
                            "plant.h") from None


def plant_config_from_settings(settings: Settings, **overrides: object) -> PlantConfig:
    """The PlantConfig of validated settings: ``[plant]`` and its sub-tables, the sensor rate of
    ``[contract]`` (else the DBC's cycle time), the first corner of ``[corners] active`` and
    ``[security] key_file``; ``overrides`` are PlantConfig fields on top.

    Raises PlantNodeInitializationError naming the value it rejects (e.g. a rate that does not
    divide 1/h).
    """
    from plant_sim.model import RoadError, parse_road
    from plant_sim.model.errors import ParameterError
    from plant_sim.model.params import SuspensionParams

    p = dict(settings.section("plant"))
    road_text = str(p.pop("road", "sine"))
    try:
        params = SuspensionParams().replace(**settings.section("plant.model"))  # type: ignore[arg-type]
        road = parse_road(road_text)
    except (ParameterError, RoadError, ValueError) as err:
        raise PlantNodeInitializationError(f"[plant]: {err}") from err
    try:
        actuator = ActuatorConfig(**settings.section("plant.actuator"))  # type: ignore[arg-type]
        gate = GateConfig(**settings.section("plant.gate"))  # type: ignore[arg-type]
    except PlantSimInitializationError as err:
        raise PlantNodeInitializationError(f"[plant]: {err}") from err
    divisor = divisor_for_rate(float(p["h"]), settings.sensor_rate_hz)  # type: ignore[arg-type]
    kw: dict[str, object] = dict(params=params, road=road, sensor_divisor=divisor,
                                 corner=settings.corners[0].index, key_file=settings.key_file,
                                 actuator=actuator, gate=gate, **p)
    kw.update(overrides)
    return PlantConfig(**kw)  # type: ignore[arg-type]


SETTINGS_KEYS: dict[str, str] = {
    "h": "plant.h", "y0": "plant.y0", "z0": "plant.z0", "tol": "plant.tol", "road": "plant.road",
    "sensor_rate": "contract.sensor_rate_hz", "publish_velocity": "plant.publish_velocity",
    "noise_m": "plant.noise_m", "noise_mps": "plant.noise_mps", "seed": "plant.seed",
    "delay_samples": "plant.delay_samples", "q1": "plant.model.q1", "q2": "plant.model.q2",
    "omega": "plant.model.omega", "A0": "plant.model.A0", "m": "plant.model.m", "k1": "plant.model.k1",
    "k2": "plant.model.k2", "c1": "plant.model.c1", "c2": "plant.model.c2",
    "coil_tau": "plant.actuator.time_constant_s", "cmd_timeout": "plant.actuator.timeout_s",
}
"""The plant options of ``plant_sim.cli.options`` (argparse dest) -> the configuration key each sets
(``--q`` sets both orders and ``--plant-fail-safe-current`` both currents: see
:func:`plant_overrides`)."""


def plant_overrides(args: object) -> dict[str, object]:
    """The plant options of ``args`` (an argparse namespace) as configuration overrides
    (``bridge.settings.Override``), validated with the file's ranges; see ``SETTINGS_KEYS``."""
    from bridge.cli.config import given_overrides
    from bridge.settings import Override

    ov: dict[str, object] = dict(given_overrides(args, SETTINGS_KEYS, {"sensor_rate": "--sensor-rate"}))  # type: ignore[arg-type]
    deferred = getattr(args, "_deferred_defaults", {})
    q = getattr(args, "q", None)
    if q is None and not getattr(args, "config", None):
        q = deferred.get("q")
    if q is not None:
        for key in ("plant.model.q1", "plant.model.q2"):
            ov.setdefault(key, Override(q, "--q"))
    fs = getattr(args, "plant_fail_safe_current", None)
    if fs is not None:
        ov["plant.actuator.fail_safe_current1_a"] = Override(fs[0], "--plant-fail-safe-current")
        ov["plant.actuator.fail_safe_current2_a"] = Override(fs[1], "--plant-fail-safe-current")
    return ov
