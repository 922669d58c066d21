"""``mrhil control``: run the real-time controller on a bus.

    mrhil control --bus virtual:hil [--config FILE.toml] [--K1 X --K2 X --q Q ...]
                  [--duration S] [--record FILE.mcap] [--json]

Settings come from ``--config`` (TOML, see ``controller.config``) and are overridden by the flags
given. The loop runs until ``--duration`` elapses or SIGINT/SIGTERM; then the metrics are printed.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TextIO

from bridge.cli import HelpFormatter, show_default
from bridge.cli.key import KEY_HELP, check_key_option
from bridge.cli.service import (
    add_log_format_arg,
    add_rotation_args,
    install_sighup,
    rotation_from_args,
    start_logging,
)
from bridge.signals import StopSignals
from bridge.strict_json import dumps

if TYPE_CHECKING:
    from bridge.bus_settings import BusSettings
    from bridge.contract import Contract
    from bridge.mcap_log import Recorder, RecorderProcess, RecordSink
    from bridge.settings import Override, Settings
    from controller.config import ControllerConfig
    from controller.corners import GainUpdate
    from controller.loop import LoopMetrics

_OVERRIDES: tuple[tuple[str, str, Any, str], ...] = (
    ("--K1", "K1", float, "gain K1 of u1 = K1*y"),
    ("--K2", "K2", float, "gain K2 of u2 = K2*z"),
    ("--corner", "corner", int, "corner 0..3 (FL, FR, RL, RR)"),
    ("--sensor-rate", "sensor_rate_hz", float, "nominal sensor rate, Hz"),
    ("--timeout-periods", "timeout_periods", float, "sensor timeout in periods"),
    ("--rate-limit", "rate_limit_a_per_s", float, "coil current rate limit, A/s (inf: off)"),
    ("--fail-safe-current1", "fail_safe_current1_a", float, "fail-safe current of channel 1, A"),
    ("--fail-safe-current2", "fail_safe_current2_a", float, "fail-safe current of channel 2, A"),
    ("--degrade-after", "degrade_after", int, "bad events to DEGRADED"),
    ("--fail-safe-after", "fail_safe_after", int, "bad events to FAIL_SAFE"),
    ("--recover-after", "recover_after", int, "good frames in a row to recover"),
    ("--stroke", "stroke_m", float, "plausible |y| limit, m"),
    ("--max-step", "max_step_m", float, "plausible |dy| per sample, m"),
    ("--velocity-source", "velocity_source", str, "frame | fractional | derivative"),
    ("--q", "q", float, "order of the fractional velocity estimator"),
    ("--estimator-window", "estimator_window", int, "fractional estimator memory, samples"),
    ("--fractional-scheme", "fractional_scheme", str, "gl | bdf2"),
    ("--derivative-tau", "derivative_tau_s", float, "filtered derivative time constant, s"),
    ("--status-period", "status_period_s", float, "CTRL_STATUS heartbeat period, s"),
)


def add_config_args(p: argparse.ArgumentParser, defaults: str = "--config's") -> None:
    """The controller settings as flags (shared by ``mrhil control`` and ``mrhil replay --controller``).

    ``defaults`` names where an omitted flag's value comes from, in ``--help`` (then ControllerConfig's
    own default, shown).
    """
    p.add_argument("--config", metavar="FILE.toml",
                   help="the vehicle configuration (TOML, `mrhil config example`; a flat controller file "
                        "works too) (default: none: every key's default)")
    p.add_argument("--allow-unsafe", action="store_true",
                   help="accept values that switch a safety function off (each is printed as a warning)")
    for flag, dest, typ, text in _OVERRIDES:
        action = p.add_argument(flag, dest=f"cfg_{dest}", type=typ, default=None, help=text,
                                metavar=typ.__name__.upper())
        show_default(action, _config_text(defaults, dest))
    p.add_argument("--semi-active", dest="cfg_semi_active", action="store_const", const=True, default=None,
                   help="clip energy-injecting feedback to zero")


def _config_text(defaults: str, name: str) -> Callable[[], str]:
    """A ``--help`` default text: where the value comes from, then ControllerConfig's default."""
    def describe() -> str:
        return f"{defaults}, else {_config_default(name)}"

    return describe


def _config_default(name: str) -> str:
    """ControllerConfig's default of field ``name``, for ``--help`` (the sensor rate: the contract's,
    as ``bridge.settings.Settings.sensor_rate_hz`` resolves it)."""
    from controller.config import ControllerConfig

    if name == "sensor_rate_hz":
        from bridge.cli.config import contract_rate_text

        return contract_rate_text()
    v = getattr(ControllerConfig(), name)
    return f"{v:g}" if isinstance(v, float) else str(v)


def config_from_args(args: argparse.Namespace,
                     base: ControllerConfig | None = None) -> tuple[ControllerConfig, dict[str, Any]]:
    """(ControllerConfig, {changed key: value}) from ``--config`` and the override flags.

    Raises bridge.cli.UsageError naming the bad file, key or value.
    """
    from bridge.cli import UsageError
    from bridge.settings import SettingsError, validate
    from controller.config import ControllerConfig, load_config
    from controller.errors import ConfigError

    checked = {k: v for k, v in settings_overrides(args).items() if k.startswith(("controller.", "rt."))}
    try:  # the flags' values against the configuration's ranges (exit 2 naming the flag)
        validate({}, overrides=checked, allow_unsafe=bool(getattr(args, "allow_unsafe", False)))
    except SettingsError as err:
        raise UsageError(str(err)) from err
    changes: dict[str, Any] = {}
    for _, dest, _, _ in _OVERRIDES:
        v = getattr(args, f"cfg_{dest}", None)
        if v is not None:
            changes[dest] = v
    if getattr(args, "cfg_semi_active", None):
        changes["semi_active"] = True
    rt: dict[str, Any] = {}
    if getattr(args, "sched_fifo", None) is not None:
        rt["sched_fifo_priority"] = args.sched_fifo
    if getattr(args, "cpu", None):
        try:
            rt["cpu_affinity"] = tuple(int(c) for c in args.cpu.split(","))
        except ValueError:
            raise UsageError(
                f"--cpu must be a comma-separated list of CPU numbers, got {args.cpu!r}") from None
    if getattr(args, "mlockall", False):
        rt["mlockall"] = True
    if getattr(args, "gc_freeze", False):
        rt["gc_freeze"] = True
    if getattr(args, "switch_interval", None) is not None:
        rt["switch_interval_s"] = args.switch_interval
    if getattr(args, "cpu_latency_us", None) is not None:
        rt["cpu_dma_latency_us"] = args.cpu_latency_us
    try:
        cfg = base if base is not None else ControllerConfig()
        if getattr(args, "config", None):
            cfg = load_config(args.config, cfg)
        if rt:
            merged = {**cfg.rt.__dict__, **rt}
            changes["rt"] = merged
        return cfg.replace(**changes), changes
    except ConfigError as err:
        raise UsageError(str(err)) from err


_RT_FLAGS = (("sched_fifo", "sched_fifo_priority", "--sched-fifo"), ("switch_interval", "switch_interval_s",
             "--switch-interval"), ("cpu_latency_us", "cpu_dma_latency_us", "--cpu-latency-us"))


def settings_overrides(args: argparse.Namespace) -> dict[str, Override]:
    """The command line's values as keys of the vehicle configuration (``bridge.settings``), so that
    they are validated with the file's ranges and the messages name the flag."""
    from bridge.cli import UsageError
    from bridge.settings import CORNER_NAMES, Override

    ov: dict[str, Override] = {}
    if getattr(args, "corners", None):
        from controller.corners import parse_corners

        try:
            served = parse_corners(args.corners)
        except ValueError as err:
            raise UsageError(f"--corners: {err}") from err
        ov["corners.active"] = Override(tuple(CORNER_NAMES[c] for c in served), "--corners")
    for flag, dest, _, _ in _OVERRIDES:
        v = getattr(args, f"cfg_{dest}", None)
        if v is None:
            continue
        if dest == "corner":
            if "corners.active" in ov:
                raise UsageError("give --corner or --corners, not both")
            name = CORNER_NAMES[v] if 0 <= v < len(CORNER_NAMES) else str(v)
            ov["corners.active"] = Override((name,), flag)
        elif dest == "sensor_rate_hz":
            ov["contract.sensor_rate_hz"] = Override(v, flag)
        else:
            ov[f"controller.{dest}"] = Override(v, flag)
    if getattr(args, "cfg_semi_active", None):
        ov["controller.semi_active"] = Override(True, "--semi-active")
    if getattr(args, "cfg_listen_only_flag", False):
        ov["controller.listen_only"] = Override(True, "--listen-only")
    for attr, key, flag in _RT_FLAGS:
        if getattr(args, attr, None) is not None:
            ov[f"rt.{key}"] = Override(getattr(args, attr), flag)
    for attr, key, flag in (("mlockall", "mlockall", "--mlockall"),
                            ("gc_freeze", "gc_freeze", "--gc-freeze")):
        if getattr(args, attr, False):
            ov[f"rt.{key}"] = Override(True, flag)
    if getattr(args, "cpu", None):
        try:
            ov["rt.cpu_affinity"] = Override(tuple(int(c) for c in args.cpu.split(",")), "--cpu")
        except ValueError:
            raise UsageError(
                f"--cpu must be a comma-separated list of CPU numbers, got {args.cpu!r}") from None
    for attr, key, flag in (("key", "security.key_file", "--key"), ("dbc", "contract.dbc", "--dbc"),
                            ("record", "record.path", "--record")):
        if getattr(args, attr, None):
            ov[key] = Override(getattr(args, attr), flag)
    return ov


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The validated vehicle configuration of ``--config`` (a vehicle file, or a flat controller
    file) with the command line on top. Raises bridge.cli.UsageError (exit 2) naming the key, the
    value and its range, before anything is opened."""
    from bridge.cli.config import load_for_command
    from controller.config import vehicle_document

    return load_for_command(getattr(args, "config", None), settings_overrides(args),
                            allow_unsafe=bool(getattr(args, "allow_unsafe", False)), adapt=vehicle_document)


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("control", help="run the real-time damper controller on a bus",
                              description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--bus", metavar="SPEC",
                   help="bus, e.g. virtual:hil or socketcan:vcan0 (default: the config's [bus], else "
                        "virtual:mrhil-hil)")
    p.add_argument("--dbc", metavar="FILE", help="DBC contract (default: the config's [contract] dbc, "
                   "else the packaged one)")
    add_config_args(p)
    p.add_argument("--key", metavar="FILE", default=None,
                   help=KEY_HELP.replace("(default: off)",
                                         "(default: the config's [security] key_file, else off)"))
    p.add_argument("--listen-only", dest="cfg_listen_only_flag", action="store_true",
                   help="compute and record the commands it would send, send none (recorded with mode "
                        "LISTEN_ONLY; replay the MCAP in mode 2 to see them)")
    p.add_argument("--corners", metavar="LIST", default=None,
                   help="corners served by this one process, e.g. FL,FR,RL,RR or 0,3 (each its own ids, "
                        "gains, state machine; default: the config's [corners] active, else FL)")
    p.add_argument("--arm", action="store_true",
                   help="armed at start: each served corner ramps from its fail-safe current to the law's "
                        "output (without it, [arming] require_enable = true waits for SIGUSR1 or the enable "
                        "frame)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGINT)")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="record frames and controller state to MCAP (default: the config's [record] path, "
                        "else no recording)")
    p.add_argument("--sched-fifo", type=int, metavar="PRIO",
                   help="SCHED_FIFO priority 1..99 (default: the config's [rt], else not set)")
    p.add_argument("--cpu", metavar="N[,N...]",
                   help="pin the loop to these CPUs (default: the config's [rt], else not pinned)")
    p.add_argument("--mlockall", action="store_true", help="mlockall(MCL_CURRENT|MCL_FUTURE)")
    p.add_argument("--gc-freeze", action="store_true", help="gc.freeze() and disable the GC while running")
    p.add_argument("--switch-interval", type=float, metavar="S",
                   help="sys.setswitchinterval while running (default: the config's [rt], else unchanged)")
    p.add_argument("--cpu-latency-us", type=int, metavar="US",
                   help="hold a PM QoS CPU latency request while running (/dev/cpu_dma_latency; 0: idle "
                        "CPUs poll instead of sleeping; default: the config's [rt], else none)")
    p.add_argument("--rt", choices=("auto", "on", "off"), default="auto",
                   help="the real-time profile (SCHED_FIFO 80 for the process and its loop, mlockall, gc "
                        "frozen, CPU latency 0 us; [rt] settings win): auto applies it where the process "
                        "has the privileges (root, CAP_SYS_NICE or RLIMIT_RTPRIO), else reports it as not "
                        "applied (default: auto)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    add_rotation_args(p)
    add_log_format_arg(p)
    p.set_defaults(func=run)


def _print_metrics(m: LoopMetrics, out: TextIO | None = None) -> None:
    out = out if out is not None else sys.stdout  # not bound at import: a test may replace sys.stdout
    def us(v: float) -> str:
        return "n/a" if math.isnan(v) else f"{v:.1f} us"

    print(f"controller: {m.sensor_frames} sensor frames, {m.commands_sent} commands sent, "
          f"{m.timeouts} timeouts, {m.deadline_misses} deadline misses, {m.superseded} superseded "
          f"(behind: not commanded) in {m.wall_s:.2f} s", file=out)
    print(f"latency ({m.latency_samples} samples): p50 {us(m.latency_p50_us)}, p99 {us(m.latency_p99_us)}, "
          f"max {us(m.latency_max_us)} [{m.latency_source}]", file=out)
    print(f"final state {m.final_state}, faults {m.faults:#06x}, rejected {m.rejected or 'none'}, "
          f"bad events {m.bad_events or 'none'}, bus events {m.bus_events or 'none'}", file=out)
    states = ", ".join(f"{k} {v:.2f} s" for k, v in m.time_in_state_s.items() if v)
    print(f"time in state: {states}", file=out)
    for w in m.rt_warnings:
        print(f"rt warning: {w}", file=out)
    if len(m.corners) > 1:
        for name, c in m.corners.items():
            print(f"  {name}: {c['commands_sent']} commands, {c['timeouts']} timeouts, "
                  f"{c['deadline_misses']} deadline misses, latency p50 {us(c['latency_p50_us'])} "
                  f"p99 {us(c['latency_p99_us'])}, "
                  f"final state {c['final_state']}, faults {c['faults']:#06x}", file=out)


def _corner_configs(settings: Settings, first: ControllerConfig) -> tuple[ControllerConfig, ...]:
    """One ControllerConfig per served corner (``first`` is the first corner's). Raises UsageError."""
    from bridge.cli import UsageError
    from controller.config import config_from_settings
    from controller.corners import check_corners
    from controller.errors import ConfigError

    try:
        return check_corners([first] + [config_from_settings(settings, c.name) for c in settings.corners[1:]])
    except ConfigError as err:
        raise UsageError(str(err)) from err


def _gain_loader(args: argparse.Namespace) -> Callable[[], GainUpdate]:
    """SIGHUP: re-read and validate ``--config`` (with the same flags on top) into a GainUpdate of
    every served corner's K1/K2; raises (UsageError, ConfigError) when the file is not valid."""
    from controller.corners import GainUpdate

    source = f"SIGHUP: {args.config}" if args.config else "SIGHUP: no --config (the flags' gains)"

    def load() -> GainUpdate:
        settings = settings_from_args(args)
        return GainUpdate({c.index: (c.K1, c.K2) for c in settings.corners}, source)

    return load


def _reload_failed(recorder: RecordSink | None) -> Callable[[str], None]:
    """Record a refused reload as an error event (the old gains stay)."""
    def note(text: str) -> None:
        if recorder is not None:
            import time

            recorder.event(time.time_ns(), "ERROR", "controller", text)

    return note


def _configuration(settings: Settings, args: argparse.Namespace
                   ) -> tuple[ControllerConfig, Contract, BusSettings]:
    """The controller's config, the contract and the bus of validated settings (``--bus`` wins over
    ``[bus]``). Raises bridge.cli.UsageError."""
    from bridge.bus import settings_of
    from bridge.cli import UsageError
    from bridge.errors import BusSpecError
    from controller.config import config_from_settings
    from controller.errors import ConfigError

    try:
        cfg = config_from_settings(settings)
    except ConfigError as err:
        raise UsageError(str(err)) from err
    bus = settings.bus
    if args.bus:
        try:
            bus = settings_of(args.bus)
        except BusSpecError as err:
            raise UsageError(f"--bus: {err}") from err
    return cfg, settings.contract(), bus


def run(args: argparse.Namespace) -> int:
    from bridge.cli import CommandError, UsageError

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0, got {args.duration!r}")
    settings = settings_from_args(args)  # the whole file and the flags, validated before anything opens
    cfg, contract, bus_settings = _configuration(settings, args)
    cfgs = _corner_configs(settings, cfg)
    check_key_option(cfg.key_file, "--key" if args.key else "[security] key_file")
    rotate_bytes, rotate_s = rotation_from_args(args, settings.record)

    from bridge.bus import open_bus
    from bridge.cli.config import print_start
    from controller.arming import Arming
    from controller.corners import GainReloader
    from controller.errors import ControllerError
    from controller.loop import ControlLoop
    from controller.replay import config_metadata
    from controller.rt import ProcessPolicy, service_rt

    rt = service_rt(cfg.rt, args.rt)  # a deployment's default: the profile where privileged
    cfg = cfg.replace(rt=rt.options)
    cfgs = tuple(c.replace(rt=rt.options) for c in cfgs)
    try:  # one gate per served corner, each its own ramp (controller.arming)
        arming = Arming.from_settings(settings.arming, cfgs, contract, arm=args.arm)
    except ValueError as err:
        raise UsageError(f"[arming]: {err}") from err
    print_start(settings, "control", (cfg.fail_safe_current1_a, cfg.fail_safe_current2_a))
    print(f"mrhil control: {rt.reason}", file=sys.stderr)
    if arming is not None:
        print(f"mrhil control: {arming.describe()}", file=sys.stderr)
    record_path = args.record or settings.record.path
    try:
        bus = open_bus(bus_settings, contract=contract, kinds=("SENSOR",))
    except Exception as err:
        from bridge.errors import BusSpecError

        if isinstance(err, BusSpecError):
            raise UsageError(f"--bus: {err}") from err
        raise CommandError(f"cannot open bus {bus_settings.spec()!r}: {err}") from err
    recorder: Recorder | RecorderProcess | None = None
    logs = start_logging(args)  # --log-format json: JSON lines on stdout, the metrics the last one
    signals = StopSignals("mrhil control").install()  # SIGTERM -> exit 0, SIGINT -> 130 (bridge.signals)
    stop = signals.event
    policy = ProcessPolicy(rt).apply()  # as the unit's CPUSchedulingPolicy: the recorder inherits it
    if policy.warning is not None:
        print(f"mrhil control: {policy.warning}", file=sys.stderr)
    try:
        if record_path:
            from bridge.mcap_log import open_recorder
            from bridge.mcap_log.procsink import RecorderProcess, recorder_cpus

            meta = {**config_metadata(cfg), "bus": args.bus or bus_settings.spec(),
                    "bus_settings": bus_settings.effective(),
                    "rt_decision": {**rt.as_record(), "process": policy.applied or policy.warning}}
            try:  # on SocketCAN/udp_multicast a recorder process reads the bus itself (issue #15)
                recorder = open_recorder(record_path, contract, meta, interface=bus_settings.interface,
                                         channel=bus_settings.channel, options=bus_settings.options,
                                         rotate_bytes=rotate_bytes,
                                         rotate_s=rotate_s, tx_kinds=("DAMPER_CMD", "CTRL_STATUS"),
                                         cpu_affinity=recorder_cpus(cfg.rt.cpu_affinity))
            except Exception as err:
                raise CommandError(f"cannot record to {record_path!r}: {err}") from err
            if isinstance(recorder, RecorderProcess):  # what the recorder process runs at, and where
                print(f"mrhil control: recorder process pid {recorder.pid}: {recorder.policy}",
                      file=sys.stderr)
        if arming is not None:
            arming.start(bus_settings, recorder)  # SIGUSR1 / the enable frame arm it from now on
        try:
            from bridge.notify import notifier_from_env

            notifier = notifier_from_env()  # systemd Type=notify: READY=1, WATCHDOG=1 from the loop
        except ValueError as err:
            raise CommandError(f"systemd notification: {err}") from err
        try:
            loop = ControlLoop(cfgs, contract, bus, recorder=recorder, notifier=notifier,
                               fail_safe_on_stop=True,  # the last command: PASSIVE (bridge.signals)
                               controller=None if arming is None else arming.controllers,
                               rt_decision=rt)
            reloader = GainReloader(_gain_loader(args), loop.request_gains, on_error=_reload_failed(recorder))
            unhook = install_sighup(reloader.start().trigger)  # SIGHUP: re-read --config, new gains
            try:
                metrics = loop.run(stop_event=stop, duration_s=args.duration)
            finally:
                unhook()
                reloader.close()
        except ControllerError as err:
            raise CommandError(str(err)) from err
    finally:
        signals.restore()
        policy.restore()
        if logs is not None:
            logs.close()
        if arming is not None:
            arming.stop()
        if recorder is not None:
            recorder.close()
        bus.shutdown()
    json_lines = logs is not None
    if json_lines:
        from bridge.logfmt import json_line

        print(json_line("controller", "metrics", "info", **metrics.as_dict()))
    elif args.json:
        print(dumps(metrics.as_dict(), default=str, sort_keys=True))
    else:
        _print_metrics(metrics)
    if signals.stopped:
        print(signals.note(), file=sys.stderr if args.json or json_lines else sys.stdout)
    if recorder is not None and not recorder.completed:
        raise CommandError(recorder.outcome())  # exit 1: the log was not written as asked
    if recorder is not None and not (args.json or json_lines):
        print(recorder.outcome())
    return signals.exit_code()
