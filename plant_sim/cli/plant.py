"""``mrhil plant``: the fractional quarter-car plant node on a CAN bus (stands in for the vehicle).

    mrhil plant --bus socketcan:vcan0 --mode realtime --sensor-rate 1000 --duration 60
    mrhil plant --bus socketcan:vcan0 --mode lockstep --sensor-rate 100 --q 0.98 --omega 7.78

It publishes SENSOR frames, applies DAMPER_CMD frames through the actuator model and sends
PLANT_STATUS; ``--record`` writes the plant state (and the frames it sees) to an MCAP.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import TYPE_CHECKING, Any, cast

from bridge.cli import HelpFormatter
from bridge.cli.config import defer_defaults
from bridge.cli.key import KEY_HELP, check_key_option
from bridge.cli.service import add_log_format_arg, start_logging
from bridge.signals import StopSignals
from bridge.strict_json import dumps, finite
from plant_sim.cli.options import (
    DEFAULT_BUS,
    add_actuator_args,
    add_model_args,
    add_sensor_args,
)
from plant_sim.node_config import SETTINGS_KEYS

if TYPE_CHECKING:
    import can

    from bridge.bus_settings import BusTarget
    from bridge.contract import Contract
    from bridge.mcap_log import Recorder
    from bridge.settings import Settings
    from plant_sim.node_config import PlantConfig
    from plant_sim.plant_core import PlantCore


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "plant", help="run the plant node (fractional quarter-car + MR actuator) on a CAN bus",
        description=__doc__, formatter_class=HelpFormatter,
    )
    p.add_argument("--bus", default=DEFAULT_BUS,
                   help="bus spec for bridge.bus.open_bus")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime", help="pacing mode")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds to run (default: until SIGINT/SIGTERM)")
    p.add_argument("--corner", type=int, default=0, help="corner 0..3 (FL, FR, RL, RR)")
    p.add_argument("--corners", metavar="LIST", default=None,
                   help="run one quarter-car per corner, e.g. FL,FR,RL,RR (the rear roads lag the front ones "
                        "by --wheelbase / --vehicle-speed; default: --corner alone)")
    p.add_argument("--wheelbase", type=float, default=2.7, metavar="M", help="wheelbase (default: 2.7 m)")
    p.add_argument("--vehicle-speed", type=float, default=20.0, metavar="MPS",
                   help="vehicle speed for the front-to-rear delay (default: 20 m/s)")
    add_log_format_arg(p)
    p.add_argument("--lockstep-wait", type=float, default=1.0, metavar="S",
                   help="lockstep: wall-clock wait for each command before counting it missing")
    p.add_argument("--record", default=None, metavar="FILE.mcap",
                   help="record plant state and frames (default: no recording)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON on stdout")
    p.add_argument("--key", metavar="FILE", default=None, help=KEY_HELP)
    p.add_argument("--config", metavar="FILE.toml", default=None,
                   help="the vehicle configuration (TOML, `mrhil config example`): [bus], [contract], "
                        "[corners], [plant], [security]; the flags given win (default: none)")
    p.add_argument("--allow-unsafe", action="store_true",
                   help="accept values that switch a safety function off (each is printed as a warning)")
    add_model_args(p)
    add_sensor_args(p)  # default: the contract's SENSOR cycle (bridge.settings)
    add_actuator_args(p)
    defer_defaults(p, {**SETTINGS_KEYS, "q": "plant.model.q1/q2", "corner": "corners.active",
                       "lockstep_wait": "plant.lockstep_wait_s", "bus": "[bus]"})
    p.set_defaults(func=run)
    return p


def _settings(args: argparse.Namespace) -> Settings:
    """The vehicle configuration (``--config``, else defaults) with the plant flags on top, validated
    before anything is opened. Raises bridge.cli.UsageError (exit 2) naming the key or flag."""
    from bridge.cli.config import load_for_command
    from bridge.settings import CORNER_NAMES, Override
    from plant_sim.node_config import plant_overrides

    ov: dict[str, Override] = plant_overrides(args)  # type: ignore[assignment]
    corner = args.corner if args.corner is not None else (None if args.config else 0)
    if getattr(args, "corners", None):
        from bridge.cli import UsageError
        from bridge.doctor.report import parse_corners

        try:
            served = parse_corners(args.corners)
        except ValueError as err:
            raise UsageError(f"--corners: {err}") from err
        ov["corners.active"] = Override(tuple(CORNER_NAMES[c] for c in served), "--corners")
        corner = None
    if corner is not None:
        name = CORNER_NAMES[corner] if 0 <= corner < len(CORNER_NAMES) else str(corner)
        ov["corners.active"] = Override((name,), "--corner")
    if args.lockstep_wait is not None or not args.config:
        ov["plant.lockstep_wait_s"] = Override(1.0 if args.lockstep_wait is None else args.lockstep_wait,
                                               "--lockstep-wait")
    for attr, key in (("key", "security.key_file"), ("record", "record.path")):
        if getattr(args, attr):
            ov[key] = Override(getattr(args, attr), f"--{attr}")
    return load_for_command(args.config, ov, allow_unsafe=args.allow_unsafe)


def run(args: argparse.Namespace) -> int:
    from bridge.cli import CommandError, UsageError
    from bridge.cli.config import print_start
    from plant_sim.node import PlantNode, PlantNodeError
    from plant_sim.node_config import plant_config_from_settings

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {args.duration!r}")
    settings = _settings(args)
    try:
        cfg = plant_config_from_settings(settings)
    except PlantNodeError as err:
        raise UsageError(str(err)) from err
    check_key_option(cfg.key_file, "--key" if args.key else "[security] key_file")
    args.record = args.record or settings.record.path
    contract = settings.contract()
    # a --config's [bus] settings themselves go to open_bus (use_rc_files...); --bus SPEC replaces them
    target: BusTarget = args.bus or (settings.bus if args.config else DEFAULT_BUS)
    args.bus = target if isinstance(target, str) else target.spec()
    print_start(settings, "plant")
    bus = _open(target, contract)
    signals = StopSignals("mrhil plant").install()  # SIGTERM -> exit 0, SIGINT -> 130 (bridge.signals)
    rec = _recorder(args.record, contract, cfg, args, target)
    logs = start_logging(args)  # --log-format json: JSON lines on stdout, the metrics the last one
    try:
        cores = _cores(cfg, settings, args, contract)
        node = PlantNode(cfg, contract, bus, mode=args.mode, recorder=rec, cores=cores)
        periods = None if args.duration is None else round(args.duration / cfg.period_s)
        metrics = node.run(periods=periods if periods is not None else 2**62, stop_event=signals.event)
    except PlantNodeError as err:
        raise CommandError(str(err)) from err
    finally:
        signals.restore()
        bus.shutdown()
        if rec is not None:
            rec.close()
        if logs is not None:
            logs.close()
    out = metrics.as_dict()
    if logs is not None:
        from bridge.logfmt import json_line

        print(json_line("plant", "metrics", "info", **out))
    elif args.json:
        sys.stdout.write(dumps(out, indent=2))
        sys.stdout.write("\n")
    else:
        rt = out.get("round_trip_ns") or {}
        print(f"mrhil plant: {out['periods']} periods ({out['sim_time_s']:g} s simulated, "
              f"{out['wall_time_s']:.2f} s wall), commands ok {out['commands_ok']}, "
              f"deadline misses {out['deadline_misses']}, fail-safe periods {out['fail_safe_periods']}, "
              f"round trip p99 {rt.get('p99_ns', float('nan')) / 1e3:.1f} us")
    quiet = args.json or logs is not None
    if signals.stopped:
        print(signals.note(), file=sys.stderr if quiet else sys.stdout)
    if rec is not None and not rec.completed:
        raise CommandError(rec.outcome())  # exit 1: the log was not written as asked
    if rec is not None and not quiet:
        print(rec.outcome())
    return signals.exit_code()


def _cores(cfg: PlantConfig, settings: Settings, args: argparse.Namespace, contract: Contract
           ) -> tuple[PlantCore, ...]:
    """One PlantCore per served corner (``plant_sim.vehicle.corner_plant_configs``). Raises UsageError."""
    from bridge.cli import UsageError
    from plant_sim.node import PlantNodeError
    from plant_sim.plant_core import PlantCore
    from plant_sim.vehicle import corner_plant_configs

    try:
        cfgs = corner_plant_configs(cfg, [c.index for c in settings.corners], wheelbase_m=args.wheelbase,
                                    speed_mps=args.vehicle_speed)
        return tuple(PlantCore(c, contract) for c in cfgs)
    except PlantNodeError as err:
        raise UsageError(str(err)) from err


def _open(spec: BusTarget, contract: Contract) -> can.BusABC:
    from bridge.bus import open_bus
    from bridge.cli import CommandError, UsageError

    try:
        return open_bus(spec, contract=contract, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    except Exception as err:
        from bridge.errors import BusSpecError

        if isinstance(err, BusSpecError):
            raise UsageError(f"--bus: {err}") from err
        shown = spec if isinstance(spec, str) else spec.spec()
        raise CommandError(f"cannot open bus {shown!r}: {err}") from err


def plant_metadata(cfg: PlantConfig) -> dict[str, Any]:
    """The plant node's configuration as a JSON object (SI; the recorder stores it as JSON, not a repr):
    every PlantConfig field, ``params`` and ``actuator`` as objects of their fields, ``road`` as its
    description (None: the sine road of ``params``); non-finite numbers as null."""
    import dataclasses

    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == "road":
            out["road"] = None if v is None else v.describe()
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            out[f.name] = dataclasses.asdict(v)
        else:
            out[f.name] = v
    return cast("dict[str, Any]", finite(out))


def _recorder(path: str | None, contract: Contract, cfg: PlantConfig, args: argparse.Namespace,
              target: BusTarget) -> Recorder | None:
    if path is None:
        return None
    from bridge.bus import settings_of
    from bridge.cli import CommandError
    from bridge.mcap_log import Recorder

    meta = {"command": "mrhil plant", "mode": args.mode, "bus": args.bus,
            "bus_settings": settings_of(target).effective(), "plant": plant_metadata(cfg)}
    try:
        rec = Recorder(path, contract, metadata=meta)
        rec.__enter__()
        return rec
    except Exception as err:
        raise CommandError(f"cannot record to {path!r}: {err}") from err
