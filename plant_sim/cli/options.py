"""Plant-node options (model, sensor, actuator) shared by ``mrhil plant`` and ``mrhil hil``.

The model options mirror ``mrhil simulate`` (SuspensionParams fields; ``--q`` sets both orders). No
feedback gains here: K1/K2 belong to the controller's configuration, the plant model never carries
them. Only argparse here: the heavy imports happen in the functions that build configurations.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from bridge.cli import show_default

if TYPE_CHECKING:
    from plant_sim.actuator import ActuatorConfig
    from plant_sim.model import Road, SuspensionParams
    from plant_sim.node import PlantConfig

__all__ = [
    "DEFAULT_BUS",
    "actuator_config_from_args",
    "add_actuator_args",
    "add_model_args",
    "add_sensor_args",
    "paper_default",
    "paper_text",
    "params_from_args",
    "plant_config_from_args",
    "road_from_args",
]

DEFAULT_BUS = "virtual:mrhil-hil"

_PARAM_FIELDS = ("m", "k1", "k2", "c1", "c2", "A0", "omega", "q1", "q2")


def add_model_args(p: argparse.ArgumentParser, *, q_default: float | None = None,
                   omega_default: float | None = None) -> None:
    """Model options (SI): ``--q/--q1/--q2 --omega --A0 --m --k1 --k2 --c1 --c2 --y0 --z0 --h --tol``.

    ``q_default``/``omega_default`` override the paper defaults of SuspensionParams for this command.
    """
    extra = []
    if q_default is not None:
        extra.append(f"q = {q_default:g}")
    if omega_default is not None:
        extra.append(f"omega = {omega_default:g}")
    title = "model (Eq. 12; defaults: the paper's SuspensionParams" + (
        f", except {', '.join(extra)})" if extra else ")")
    g = p.add_argument_group(title)
    q = g.add_argument("--q", type=float, default=q_default, help="both fractional orders q1 = q2")
    if q_default is None:
        show_default(q, lambda: f"the paper's q1 = {paper_default('q1'):g}, q2 = {paper_default('q2'):g}")
    for flag, text in (("--q1", "order of D^q1 y"), ("--q2", "order of D^q2 z")):
        name = flag[2:]
        show_default(g.add_argument(flag, type=float, default=None, help=text),
                     paper_text(name, "--q, else "))
    om = g.add_argument("--omega", type=float, default=omega_default, help="road frequency, rad/s")
    if omega_default is None:
        show_default(om, lambda: f"the paper's {paper_default('omega'):g}")
    for flag, text in (("--A0", "road amplitude, m"), ("--m", "sprung mass, kg"),
                       ("--k1", "linear spring, N/m"), ("--k2", "cubic spring, N/m^3"),
                       ("--c1", "linear damping, N s/m"), ("--c2", "cubic damping, N s^3/m^3")):
        name = flag[2:]
        show_default(g.add_argument(flag, type=float, default=None, help=text),
                     paper_text(name))
    g.add_argument("--road", default="sine",
                   help="road excitation, the grammar of mrhil simulate (sine, sine:A0,OMEGA, iso8608:C, "
                        "bump:H,L, chirp:A,F0,F1,T, csv:PATH; default: the paper's sine)")
    g.add_argument("--y0", type=float, default=0.0, help="initial relative displacement, m")
    g.add_argument("--z0", type=float, default=0.0, help="initial velocity state, m/s")
    g.add_argument("--h", type=float, default=0.001, help="internal plant step, s (default: 0.001, 1 kHz)")
    g.add_argument("--tol", type=float, default=1e-10, help="tolerance of the online SOE solver")


def add_sensor_args(p: argparse.ArgumentParser, *, rate_default: float | None = None) -> None:
    """Sensor options: rate (an integer divisor of 1/h), velocity, noise, delay. ``rate_default``
    None: the contract's (1000 / the DBC's SENSOR GenMsgCycleTime, ms), resolved by the settings."""
    g = p.add_argument_group("sensor")
    rate = g.add_argument("--sensor-rate", type=float, default=rate_default, metavar="HZ",
                          help="sensor frame rate, Hz; must divide 1/h by an integer")
    if rate_default is None:
        from bridge.cli.config import contract_rate_text

        show_default(rate, contract_rate_text)
    g.add_argument("--publish-velocity", action="store_true", help="send z in the SENSOR frame")
    g.add_argument("--noise-m", type=float, default=0.0, help="sensor noise std on y, m")
    g.add_argument("--noise-mps", type=float, default=0.0, help="sensor noise std on z, m/s")
    g.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    g.add_argument("--delay-samples", type=int, default=0, help="sensor transport delay, periods")


def add_actuator_args(p: argparse.ArgumentParser) -> None:
    """Actuator options: coil lag, command timeout, fail-safe currents."""
    g = p.add_argument_group("actuator")
    show_default(g.add_argument("--coil-tau", type=float, default=None, metavar="S",
                                help="coil time constant, s"),
                 lambda: _actuator_default("time_constant_s"))
    show_default(g.add_argument("--cmd-timeout", type=float, default=None, metavar="S",
                                help="command timeout to the fail-safe current, s"),
                 lambda: _actuator_default("timeout_s"))
    show_default(g.add_argument("--plant-fail-safe-current", type=float, nargs=2, default=None,
                                metavar=("I1_A", "I2_A"), help="the damper's fail-safe coil currents, A"),
                 lambda: f"{_actuator_default('fail_safe_current1_a')} "
                         f"{_actuator_default('fail_safe_current2_a')}")


def paper_text(name: str, prefix: str = "") -> Callable[[], str]:
    """A ``--help`` default text: ``"{prefix}the paper's {value}"``, the value asked for when shown."""
    def describe() -> str:
        return f"{prefix}the paper's {paper_default(name):g}"

    return describe


def paper_default(name: str) -> float:
    """The paper's value of SuspensionParams field ``name`` (SI), for ``--help``."""
    from plant_sim.model import SuspensionParams

    return float(getattr(SuspensionParams(), name))


def _actuator_default(name: str) -> str:
    from plant_sim.actuator import ActuatorConfig

    return f"{getattr(ActuatorConfig(), name):g}"


def params_from_args(args: argparse.Namespace) -> SuspensionParams:
    """SuspensionParams from the model options; K1/K2 stay at their default 0 (the bus carries the feedback).

    Raises bridge.cli.UsageError naming the value SuspensionParams rejects.
    """
    from bridge.cli import UsageError
    from plant_sim.model import SuspensionParams

    changes: dict[str, float] = {}
    for name in _PARAM_FIELDS:
        v = getattr(args, name, None)
        if v is not None:
            changes[name] = float(v)
    q = getattr(args, "q", None)
    if q is not None:
        changes.setdefault("q1", float(q))
        changes.setdefault("q2", float(q))
    for k, v in changes.items():
        if not math.isfinite(v):
            raise UsageError(f"--{k} must be finite, got {v!r}")
    try:
        return SuspensionParams().replace(**changes)
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from err


def road_from_args(args: argparse.Namespace) -> Road | None:
    """The road of ``--road`` (None: the paper's sine of the parameters). Raises UsageError."""
    from bridge.cli import UsageError
    from plant_sim.model import RoadError, parse_road

    try:
        return parse_road(getattr(args, "road", "sine") or "sine")
    except RoadError as err:
        raise UsageError(f"--road: {err}") from err


def actuator_config_from_args(args: argparse.Namespace) -> ActuatorConfig:
    """ActuatorConfig from the actuator options (SI: s, A). Raises bridge.cli.UsageError on a bad value."""
    from bridge.cli import UsageError
    from plant_sim.actuator import ActuatorConfig, ActuatorError

    kw: dict[str, float] = {}
    if getattr(args, "coil_tau", None) is not None:
        kw["time_constant_s"] = args.coil_tau
    if getattr(args, "cmd_timeout", None) is not None:
        kw["timeout_s"] = args.cmd_timeout
    fs = getattr(args, "plant_fail_safe_current", None)
    if fs is not None:
        kw["fail_safe_current1_a"], kw["fail_safe_current2_a"] = float(fs[0]), float(fs[1])
    try:
        return ActuatorConfig(**kw)
    except ActuatorError as err:
        raise UsageError(str(err)) from err


def plant_config_from_args(args: argparse.Namespace, **overrides: Any) -> PlantConfig:
    """PlantConfig from model, sensor and actuator options. Raises bridge.cli.UsageError on a bad value."""
    from bridge.cli import UsageError
    from plant_sim.node import PlantConfig, PlantNodeError, divisor_for_rate

    params = params_from_args(args)
    road = road_from_args(args)
    try:
        divisor = divisor_for_rate(args.h, args.sensor_rate)
        kw: dict[str, Any] = dict(
            params=params, road=road, h=args.h, sensor_divisor=divisor, y0=args.y0, z0=args.z0, tol=args.tol,
            publish_velocity=args.publish_velocity, noise_m=args.noise_m, noise_mps=args.noise_mps,
            seed=args.seed, delay_samples=args.delay_samples, actuator=actuator_config_from_args(args),
        )
        kw.update(overrides)
        return PlantConfig(**kw)
    except PlantNodeError as err:
        raise UsageError(str(err)) from err
