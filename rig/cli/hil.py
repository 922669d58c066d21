"""``mrhil hil``: the main job — a closed-loop HIL run of plant, controller and recorder.

    mrhil hil                       # lockstep on the embedded virtual bus -> out/hil.mcap, out/hil.rrd
    mrhil hil --q 0.98 --omega 7.78 --K1 0 --K2 0 --duration 300
    mrhil hil --bus socketcan:vcan0 --mode realtime --duration 30   # 1 kHz: the DBC's SENSOR cycle
    mrhil hil --sensor-rate 100 --duration 300                       # a 100 Hz bench run
    mrhil hil --bus socketcan:can0 --no-plant --record out/vehicle.mcap --duration 60   # vehicle mode
    mrhil hil --corners FL,FR,RL,RR --sensor-fault FR:8:10 --before 0 --duration 40   # four corners
    mrhil hil --rotate-mb 64 --log-format json     # MCAP split every 64 MB; JSON lines on stdout

The run is an uncontrolled segment (``--before`` seconds, K1 = K2 = 0, through the bus) followed by
the controlled one (``--duration`` seconds with ``--K1/--K2``) on the same plant. The summary gives the
motion class of each segment from the recorded MCAP (plant_sim.analysis.classify.classify_series),
RMS/peak of x and y, latency, deadline misses and faults; ``--json`` prints it as JSON on stdout.

Four corners (``--corners``): one quarter-car per corner in the plant node (the rear roads are the
front ones delayed by ``--wheelbase / --vehicle-speed``), one controller process for all of them
(each corner its own gains, ``[corners.X]`` of ``--config``), and the summary, MCAP (the ``corner``
field of every state) and Rerun view (a tab per corner) per corner. ``--sensor-fault`` makes the
plant corrupt a corner's SENSOR frames over a window of simulated time (the HIL fault test).
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import TYPE_CHECKING, Any

from bridge.cli import HelpFormatter
from bridge.cli.config import defer_defaults, print_start
from bridge.cli.key import KEY_HELP, check_key_option
from bridge.cli.service import add_log_format_arg, add_rotation_args, rotation_from_args, start_logging
from bridge.strict_json import dumps
from plant_sim.cli.options import (
    DEFAULT_BUS,
    add_actuator_args,
    add_model_args,
    add_sensor_args,
)
from plant_sim.errors import PlantSimError
from plant_sim.node_config import SETTINGS_KEYS, plant_config_from_settings
from rig.cli.corners import add_corner_args, corner_overrides, hil_corner_settings

if TYPE_CHECKING:
    from bridge.settings import Settings
    from controller.config import ControllerConfig
    from rig.config import HilConfig

# Defaults of the main job: the chaos-control case of the paper's Section 5 (q = 0.98, omega = 7.78)
# and gains that bring it to period-1 through the bus (see tests/test_hil_virtual.py for how found).
DEFAULT_Q = 0.98
DEFAULT_OMEGA = 7.78
DEFAULT_K1 = 0.0
DEFAULT_K2 = 2.0
# The sensor rate has no default of its own here: --sensor-rate, else the config's [contract]
# sensor_rate_hz, else the DBC's SENSOR cycle time (1 ms: 1 kHz), as for mrhil control and plant.


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "hil", help="closed-loop HIL run: plant node + controller + recorder (MCAP, Rerun, summary)",
        description=__doc__, formatter_class=HelpFormatter,
    )
    p.add_argument("--bus", default=DEFAULT_BUS,
                   help=f"bus spec (default: {DEFAULT_BUS}, embedded, threads; others: separate processes)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="plant pacing: lockstep (deterministic, as fast as the loop) or realtime")
    p.add_argument("--duration", type=float, default=80.0, metavar="S",
                   help="controlled segment, simulated seconds (vehicle mode: wall seconds)")
    p.add_argument("--before", type=float, default=120.0, metavar="S",
                   help="uncontrolled segment run first (K1 = K2 = 0 through the bus); 0: none")
    p.add_argument("--transient", type=float, default=20.0, metavar="S",
                   help="seconds discarded at the start of each segment before classifying")
    p.add_argument("--K1", type=float, default=None,
                   help=f"feedback gain K1 (default: --config's, else {DEFAULT_K1:g})")
    p.add_argument("--K2", type=float, default=None,
                   help=f"feedback gain K2 (default: --config's, else {DEFAULT_K2:g})")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="the vehicle configuration (TOML, `mrhil config example`; a flat controller file "
                        "works too): [bus], [contract], [corners], [controller], [rt], [plant], [record], "
                        "[security]; the flags given win (default: none: the defaults shown here)")
    p.add_argument("--allow-unsafe", action="store_true",
                   help="accept values that switch a safety function off (each is printed as a warning)")
    p.add_argument("--record", default="out/hil.mcap", metavar="FILE.mcap", help="MCAP output")
    p.add_argument("--rerun", default=None, metavar="spawn|connect|FILE.rrd",
                   help="Rerun output (default: a .rrd next to the MCAP; 'none' for no Rerun output)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--key", metavar="FILE", default=None,
                   help=KEY_HELP.replace("(default: off)", "for both the plant and the controller "
                                         "(default: the --config's [security] key_file, else off)"))
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (shown on stderr in simulated seconds when stderr is a terminal)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no progress lines on stderr")
    p.add_argument("--no-plant", action="store_true", help="vehicle mode: controller and recorder only")
    topo = p.add_mutually_exclusive_group()
    topo.add_argument("--processes", dest="processes", action="store_const", const=True, default=None,
                      help="run plant and controller as separate processes (default off the virtual bus)")
    topo.add_argument("--threads", dest="processes", action="store_const", const=False,
                      help="run everything in this process on threads (needs a virtual bus)")
    p.add_argument("--rt", action="store_true",
                   help="real-time profile for the controller loop: SCHED_FIFO 80, mlockall, gc frozen, "
                        "the loop pinned to the highest CPU and that CPU's PM QoS resume latency 0 us (the "
                        "controller config's [rt] settings win; refused settings warn)")
    p.add_argument("--no-velocity", action="store_true",
                   help="displacement-only sensor: the controller estimates z (fractional estimator)")
    add_corner_args(p)
    add_rotation_args(p, "MCAP", "wall ")
    add_log_format_arg(p)
    add_model_args(p, q_default=DEFAULT_Q, omega_default=DEFAULT_OMEGA)
    add_sensor_args(p)
    add_actuator_args(p)
    defer_defaults(p, {**SETTINGS_KEYS, "q": "plant.model.q1/q2", "bus": "[bus]", "record": "[record] path"})
    p.set_defaults(func=run)
    return p


def _settings(args: argparse.Namespace) -> Settings:
    """The vehicle configuration (``--config``, else this command's defaults) with the flags on top,
    validated before anything is opened. Raises bridge.cli.UsageError (exit 2) naming the key or flag."""
    from bridge.cli.config import load_for_command
    from bridge.settings import Override
    from controller.config import vehicle_document
    from plant_sim.node_config import plant_overrides

    ov: dict[str, Override] = plant_overrides(args)  # type: ignore[assignment]
    for name, default in (("K1", DEFAULT_K1), ("K2", DEFAULT_K2)):
        v = getattr(args, name)
        if v is not None or not args.config:
            ov[f"controller.{name}"] = Override(default if v is None else v, f"--{name}")
    ov.pop("plant.publish_velocity", None)
    ov.update(corner_overrides(args))
    if args.key:
        ov["security.key_file"] = Override(args.key, "--key")
    settings = load_for_command(args.config, ov, allow_unsafe=args.allow_unsafe, adapt=vehicle_document)
    if args.no_velocity or not settings.is_given("plant.publish_velocity"):  # hil: z published by default
        ov["plant.publish_velocity"] = Override(not args.no_velocity, "--no-velocity")
        settings = load_for_command(args.config, ov, allow_unsafe=args.allow_unsafe, adapt=vehicle_document)
    return settings


def _controller_config(settings: Settings) -> ControllerConfig:
    """The controller's configuration from the validated settings (the gains: ``--K1/--K2``, else the
    file's, else this command's defaults). The feedback gains live here only (the plant model carries
    none). Raises UsageError."""
    from bridge.cli import UsageError
    from controller.config import config_from_settings
    from controller.errors import ConfigError

    try:
        return config_from_settings(settings)
    except ConfigError as err:
        raise UsageError(str(err)) from err


def run(args: argparse.Namespace) -> int:
    from bridge.cli import UsageError
    from rig.config import HilConfig
    from rig.errors import RigError

    for name in ("duration", "before", "transient"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            raise UsageError(f"--{name} must be a finite number of seconds >= 0, got {v!r}")
    if args.duration <= 0:
        raise UsageError(f"--duration must be > 0, got {args.duration!r}")
    settings = _settings(args)  # the file and the flags, validated before anything is opened or sent
    # the [bus] settings themselves travel to every open_bus (use_rc_files...); --bus SPEC replaces them
    bus_settings = settings.bus if args.config and not args.bus else None
    args.bus = args.bus or (bus_settings.spec() if bus_settings is not None else DEFAULT_BUS)
    args.record = args.record or settings.record.path or "out/hil.mcap"
    if args.no_plant and args.bus.startswith("virtual"):
        raise UsageError(f"--no-plant needs a real bus (the vehicle's), got --bus {args.bus!r}")
    target = args.rerun
    if target is not None and not (
        target in ("spawn", "connect", "none") or target.startswith(("connect=", "connect:", "rerun://",
                                                                     "rerun+http://", "rerun+https://"))
        or target.endswith(".rrd")
    ):
        raise UsageError(f"--rerun must be spawn, connect[=URL], a rerun+http:// URL, FILE.rrd or none; "
                         f"got {target!r}")
    if args.processes is False and not args.bus.startswith("virtual"):
        raise UsageError(f"--threads needs a virtual bus, got --bus {args.bus!r}")
    try:
        plant = plant_config_from_settings(settings)
    except PlantSimError as err:
        raise UsageError(str(err)) from err
    controller = _controller_config(settings)
    key = settings.key_file  # one switch: the same key for the plant and the controller
    check_key_option(key, "--key" if args.key else "[security] key_file")
    fail_safe = (controller.fail_safe_current1_a, controller.fail_safe_current2_a)
    print_start(settings, "hil", None if args.quiet else fail_safe)  # --quiet: the unsafe warnings only
    if args.rt:
        from rig.rt_profile import merge_rt, realtime_profile

        controller = controller.replace(rt=merge_rt(controller.rt, realtime_profile()))
    corners = hil_corner_settings(settings, args)
    rotate_bytes, rotate_s = rotation_from_args(args, settings.record)
    from bridge.settings import SettingsError

    try:
        contract = settings.contract()  # [contract]: its DBC, id overrides and FD, for every node
    except SettingsError as err:
        raise UsageError(str(err)) from err
    try:
        cfg = HilConfig(
            plant=plant, controller=controller, bus=args.bus, mode=args.mode,
            before_s=0.0 if args.no_plant else args.before, duration_s=args.duration,
            transient_s=args.transient, record=args.record, rerun=args.rerun, no_plant=args.no_plant,
            processes=args.processes, rotate_bytes=rotate_bytes, rotate_s=rotate_s, bus_settings=bus_settings,
            contract=contract,
            **corners,
        )
    except RigError as err:
        raise UsageError(str(err)) from err
    logs = start_logging(args)
    try:
        return _run(args, cfg, logs is not None and logs.json)
    finally:
        if logs is not None:
            logs.close()


def _run(args: argparse.Namespace, cfg: HilConfig, json_lines: bool) -> int:
    """Run ``cfg`` and print its summary (``json_lines``: as the last JSON line on stdout)."""
    from bridge.cli import CommandError
    from bridge.logfmt import log_event
    from rig.errors import RigError
    from rig.run import run_hil
    from rig.summary import format_summary

    def say(text: str) -> None:
        if json_lines:
            log_event("hil", "progress", "info", text=text)
        elif not args.quiet:
            from tqdm import tqdm  # write() keeps a progress bar below the line intact

            tqdm.write(f"mrhil hil: {text}", file=sys.stderr)

    from bridge.signals import StopSignals

    with StopSignals("mrhil hil") as signals:  # SIGTERM -> exit 0, SIGINT -> 130: a clean early end
        try:
            summary = run_hil(cfg, log=say, progress=not (args.no_progress or args.quiet or json_lines),
                              stop=signals.event)
        except RigError as err:
            raise CommandError(str(err)) from err
    if json_lines:
        log_event("hil", "summary", "info", **summary)
    elif args.json:
        sys.stdout.write(dumps(summary, indent=2))
        sys.stdout.write("\n")
    else:
        print(format_summary(summary))
    if signals.stopped:
        print(signals.note(), file=sys.stderr if args.json or json_lines else sys.stdout)
    return signals.exit_code()  # a log that was not completed raised above (rig.run: exit 1)
