"""``mrhil hil``'s corner options: ``--corners``, ``--wheelbase``, ``--vehicle-speed``, ``--sensor-fault``."""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bridge.settings import Override, Settings
    from plant_sim.vehicle import SensorFault

__all__ = ["add_corner_args", "corner_overrides", "hil_corner_settings", "parse_sensor_fault"]


def add_corner_args(p: argparse.ArgumentParser) -> None:
    from plant_sim.vehicle import DEFAULT_SPEED_MPS, DEFAULT_WHEELBASE_M

    p.add_argument("--corners", metavar="LIST", default=None,
                   help="corners run, e.g. FL or FL,FR,RL,RR or 0,3: one quarter-car each, one controller "
                        "for all (default: the config's [corners] active, else FL)")
    p.add_argument("--wheelbase", type=float, default=DEFAULT_WHEELBASE_M, metavar="M",
                   help=f"wheelbase: the rear roads lag the front ones by wheelbase / vehicle speed "
                        f"(default: {DEFAULT_WHEELBASE_M:g} m)")
    p.add_argument("--vehicle-speed", type=float, default=DEFAULT_SPEED_MPS, metavar="MPS",
                   help=f"vehicle speed for the front-to-rear delay (default: {DEFAULT_SPEED_MPS:g} m/s)")
    p.add_argument("--sensor-fault", action="append", default=[], metavar="CORNER:START:STOP[:KIND]",
                   help="the plant corrupts a corner's SENSOR frames over [START, STOP) simulated seconds: "
                        "KIND bad_crc (default) or silent; repeatable")


def corner_overrides(args: argparse.Namespace) -> dict[str, Override]:
    """``--corners`` as the configuration key ``corners.active``. Raises bridge.cli.UsageError."""
    from bridge.cli import UsageError
    from bridge.settings import CORNER_NAMES, Override
    from controller.corners import parse_corners

    if not getattr(args, "corners", None):
        return {}
    try:
        cs = parse_corners(args.corners)
    except ValueError as err:
        raise UsageError(f"--corners: {err}") from err
    return {"corners.active": Override(tuple(CORNER_NAMES[c] for c in cs), "--corners")}


def parse_sensor_fault(text: str) -> SensorFault:
    """``"FR:8:10"`` / ``"1:8:10:silent"`` -> SensorFault. Raises ValueError naming the bad part."""
    from controller.corners import parse_corners
    from plant_sim.errors import PlantSimError
    from plant_sim.vehicle import SensorFault

    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise ValueError(f"{text!r} is not CORNER:START:STOP[:KIND]")
    (corner,) = parse_corners(parts[0])
    try:
        start, stop = float(parts[1]), float(parts[2])
    except ValueError:
        raise ValueError(f"{text!r}: START and STOP must be seconds") from None
    kind = parts[3] if len(parts) == 4 else "bad_crc"
    if kind not in ("bad_crc", "silent"):
        raise ValueError(f"{text!r}: KIND must be bad_crc or silent, got {kind!r}")
    try:
        return SensorFault(corner, start, stop, kind)  # type: ignore[arg-type]
    except PlantSimError as err:
        raise ValueError(f"{text!r}: {err}") from err


def hil_corner_settings(settings: Settings, args: argparse.Namespace) -> dict[str, Any]:
    """HilConfig's corner fields (``corners``, ``corner_settings``, ``wheelbase_m``, ``speed_mps``,
    ``faults``) from the validated settings and the flags. Raises bridge.cli.UsageError."""
    from bridge.cli import UsageError

    corners = settings.corners
    keys = ("K1", "K2", "fail_safe_current1_a", "fail_safe_current2_a", "rate_limit_a_per_s")
    per = {c.index: {k: getattr(c, k) for k in keys} for c in corners} if len(corners) > 1 else {}
    for name in ("wheelbase", "vehicle_speed"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number > 0, got {v!r}")
    faults = []
    for text in getattr(args, "sensor_fault", []) or []:
        try:
            faults.append(parse_sensor_fault(text))
        except ValueError as err:
            raise UsageError(f"--sensor-fault: {err}") from err
    return {"corners": tuple(c.index for c in corners), "corner_settings": per, "wheelbase_m": args.wheelbase,
            "speed_mps": args.vehicle_speed, "faults": tuple(faults)}
