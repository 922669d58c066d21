"""``mrhil config``: the one configuration file of a vehicle.

    mrhil config example [--out FILE]     print the fully commented example (examples/vehicle.toml)
    mrhil config check FILE [--json]      validate FILE; print the effective configuration

``check`` exits 0 for a valid file and 2 for an invalid one (the message names the key, the value and
the allowed range). Every command that talks to a bus (``control``, ``plant``, ``hil``, ``record``,
``replay --bus``, ``doctor``) reads the same file with ``--config``; see ``bridge.settings``.

Also the helpers those commands share: :func:`load_for_command` (a SettingsError becomes a usage
error, exit 2) and :func:`print_start` (the unsafe-setting warnings and the fail-safe currents,
on stderr at start).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, TextIO

from bridge.cli import HelpFormatter
from bridge.strict_json import dumps

if TYPE_CHECKING:
    from bridge.settings import Field, Override, Section, Settings, Value

__all__ = ["add_subparser", "contract_rate_text", "effective_dict", "load_for_command", "print_start",
           "render_example"]

HEADER = """\
# mrhil vehicle configuration: one file for every command that talks to the bus
# (mrhil control / plant / hil / record / replay --bus / doctor, each with --config FILE).
#
# Printed by `mrhil config example` (this file is examples/vehicle.toml, tested to equal it);
# check a file with `mrhil config check FILE`. Every key is shown with its default, unit and
# allowed range; a commented-out key is unset by default (TOML has no null). Units are SI.
# Unknown keys, wrong types, NaN, infinities and values outside a range are errors (exit 2), and
# nothing is opened or sent before the whole file is valid. Values that switch a safety function
# off need `allow_unsafe = true` below and are printed as warnings at start. Relative paths are
# relative to this file. python-can's ~/.canrc, can.ini and CAN_* environment variables are never
# read unless [bus] use_rc_files = true.
"""


def toml_value(v: Value) -> str:
    """``v`` as a TOML literal (floats keep a decimal point or exponent; inf is ``inf``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "inf" if v == math.inf else "-inf" if v == -math.inf else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML literal for {v!r}")


def _describe(f: Field) -> list[str]:
    """The comment lines above a key: what it is, then type/range/unit and the default."""
    default = f.default_text if f.default_text is not None else toml_value(f.default)
    flag = f" (command line: {f.flag})" if f.flag else ""
    return [f"# {f.key}: {f.doc}{flag}", f"#   allowed: {f.allowed()}; default: {default}"]


def _field_lines(f: Field, prefix: str = "") -> list[str]:
    lines = _describe(f)
    if f.kind in ("ids", "options"):
        return lines  # a sub-table, written after the section's keys
    if f.default is None:
        example = f.example if f.example is not None else f.lo if f.lo is not None else "..."
        lines.append(f"# {f.key} = {toml_value(example)}")  # type: ignore[arg-type]
    else:
        lines.append(f"{prefix}{f.key} = {toml_value(f.default)}")
    return lines


def _section_lines(sec: Section) -> list[str]:
    lines = ["", f"[{sec.name}]", f"# {sec.doc}"]
    for f in sec.fields:
        lines.extend(_field_lines(f))
    for f in sec.fields:
        if f.kind == "ids":
            lines += ["", f"# [{sec.name}.{f.key}]",
                      "# SENSOR = 0x110          # a kind: every corner, base + corner",
                      "# DAMPER_CMD_RL = 0x122   # one message by name"]
        elif f.kind == "options":
            lines += ["", f"# [{sec.name}.{f.key}]",
                      "# rx_queue_size = 1024   # e.g. for interface = \"virtual\""]
    if sec.items:
        lines += ["", f"# {sec.item_doc}", f"# [{sec.name}.{sec.items[0]}]"]
        for f in sec.item_fields:
            lines += [*_describe(f), f"# {f.key} = {toml_value(f.example)}"]
    return lines


def render_example() -> str:
    """The commented example of the whole schema (``examples/vehicle.toml``)."""
    from bridge.settings import ROOT_FIELDS, schema

    lines = [*HEADER.rstrip("\n").split("\n"), ""]
    for f in ROOT_FIELDS:
        lines.extend(_field_lines(f))
    for sec in schema():
        lines.extend(_section_lines(sec))
    return "\n".join(lines) + "\n"


def effective_dict(settings: Settings) -> dict[str, Any]:
    """The effective configuration for ``check``: every table with defaults filled in (unset: null;
    inf: "inf"), plus ``effective``: what the commands derive (sensor rate from the DBC, the
    corners resolved against [controller], the bus as python-can gets it) and the warnings."""
    out = settings.to_dict()
    out["effective"] = {
        "sensor_rate_hz": settings.sensor_rate_hz,
        "sensor_rate_from": "contract.sensor_rate_hz" if settings.is_given("contract.sensor_rate_hz")
        else "the DBC's SENSOR GenMsgCycleTime",
        "bus": settings.bus.effective(),
        "corners": [dict(vars(c)) for c in settings.corners],
        "warnings": list(settings.warnings),
        "source": settings.source,
    }
    return out


def _toml_lines(table: Mapping[str, Any], name: str = "") -> list[str]:
    lines = [f"[{name}]"] if name else []
    subs = []
    for k, v in table.items():
        if isinstance(v, Mapping):
            subs.append((k, v))
        elif v is None:
            lines.append(f"# {k}: unset")
        else:
            lines.append(f"{k} = {toml_value(math.inf if v == 'inf' else v)}")
    for k, v in subs:
        lines += ["", *_toml_lines(v, f"{name}.{k}" if name else k)]
    return lines


def load_for_command(path: str | None, overrides: Mapping[str, Override] | None = None, *,
                     allow_unsafe: bool = False,
                     adapt: Callable[[dict[str, object]], dict[str, object]] | None = None) -> Settings:
    """Validate ``path`` (None: defaults) with the command line's ``overrides`` (``adapt``: see
    ``bridge.settings.load_settings``); a SettingsError is a :class:`bridge.cli.UsageError` (exit 2)
    naming the key, the value and the range. The contract of ``[contract]`` is loaded too."""
    from bridge.cli import UsageError
    from bridge.settings import SettingsError, load_settings

    try:
        settings = load_settings(path, overrides, allow_unsafe=allow_unsafe, adapt=adapt)
        settings.contract()  # the DBC and its id overrides are part of the file's validity
        return settings
    except SettingsError as err:
        raise UsageError(str(err)) from err


def contract_rate_text() -> str:
    """The sensor rate's default for ``--help`` (``--sensor-rate`` of control, plant and hil): 1000 /
    the packaged DBC's SENSOR GenMsgCycleTime (ms), with its value; a ``--config`` may name another DBC."""
    from bridge.contract import load_contract

    cycle = load_contract().message("SENSOR", 0).cycle_time_ms
    shown = f"{1000.0 / cycle:g} Hz" if cycle else "none: the DBC gives no cycle time"
    return f"1000 / the DBC's SENSOR GenMsgCycleTime (ms): {shown}"


def print_start(settings: Settings, command: str, fail_safe: tuple[float, float] | None = None,
                out: TextIO | None = None) -> None:
    """At start, on stderr: each accepted unsafe setting, and the fail-safe currents with what 0 A is."""
    out = out if out is not None else sys.stderr
    for w in settings.warnings:
        print(f"mrhil {command}: WARNING: {w}", file=out)
    if fail_safe is not None:
        i1, i2 = fail_safe
        zero = " (0 A: coils unpowered - the MR damper at its soft, passive minimum)" if i1 == i2 == 0 else ""
        print(f"mrhil {command}: fail-safe currents I1 = {i1:g} A, I2 = {i2:g} A{zero}", file=out)


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("config", help="the vehicle configuration file: example, check",
                              description=__doc__, formatter_class=HelpFormatter)
    sub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    ex = sub.add_parser("example", help="print the fully commented example configuration",
                        formatter_class=HelpFormatter)
    ex.add_argument("--out", metavar="FILE", help="write it to FILE instead of stdout (default: stdout)")
    ex.set_defaults(func=run_example)
    ck = sub.add_parser("check", help="validate a file and print the effective configuration",
                        formatter_class=HelpFormatter)
    ck.add_argument("file", metavar="FILE")
    ck.add_argument("--json", action="store_true", help="print the effective configuration as strict JSON")
    ck.set_defaults(func=run_check)


def run_example(args: argparse.Namespace) -> int:
    text = render_example()
    if args.out:
        from pathlib import Path

        from bridge.cli import CommandError
        from bridge.files import atomic_output

        try:
            with atomic_output(args.out) as tmp:
                Path(tmp).write_text(text, encoding="utf-8")
        except OSError as err:
            raise CommandError(f"cannot write {args.out!r}: {err.strerror or err}") from err
        return 0
    sys.stdout.write(text)
    return 0


def run_check(args: argparse.Namespace) -> int:
    settings = load_for_command(args.file)
    eff = effective_dict(settings)
    if args.json:
        print(dumps(eff, indent=2))
        return 0
    print(f"# {args.file}: valid. The effective configuration (defaults filled in):")
    effective = eff.pop("effective")
    allow = eff.pop("allow_unsafe", False)
    print(f"allow_unsafe = {toml_value(bool(allow))}")
    for name, table in eff.items():
        print()
        print("\n".join(_toml_lines(table, name)))
    print()
    print(f"# sensor rate: {effective['sensor_rate_hz']:g} Hz ({effective['sensor_rate_from']})")
    print(f"# bus as python-can gets it: {effective['bus']['spec']} (rc files and CAN_* environment: "
          f"{'read' if effective['bus']['use_rc_files'] else 'not read'})")
    for c in effective["corners"]:
        print(f"# corner {c['name']}: K1 = {c['K1']:g}, K2 = {c['K2']:g} 1/s, fail-safe "
              f"{c['fail_safe_current1_a']:g} / {c['fail_safe_current2_a']:g} A")
    for w in effective["warnings"]:
        print(f"# WARNING: {w}")
    return 0


def defer_defaults(parser: argparse.ArgumentParser, keys: Mapping[str, str]) -> None:
    """Let ``--config`` supply what a flag does not: each option whose ``dest`` is in ``keys``
    (dest -> the configuration key it sets) gets the default None, and ``--help`` shows
    "the config's KEY, else DEFAULT". :func:`given_overrides` then tells given flags from defaults."""
    deferred: dict[str, object] = {}
    for action in parser._actions:
        if action.dest in keys and action.option_strings:
            real = action.default
            deferred[action.dest] = real
            action.default = None
            before = getattr(action, "default_text", None)
            setattr(action, "default_text", _deferred_text(keys[action.dest], real, before))  # noqa: B010
    parser.set_defaults(_deferred_defaults=deferred)


def _deferred_text(key: str, real: object, before: Callable[[], object] | None) -> Callable[[], str]:
    def describe() -> str:
        if before is not None:
            shown: object = before()
        else:
            shown = "none" if real is None else " ".join(map(str, real)) if isinstance(real, list) else real
        return f"the config's {key}, else {shown}"

    return describe


def given_overrides(args: argparse.Namespace, keys: Mapping[str, str],
                    flags: Mapping[str, str] | None = None) -> dict[str, Override]:
    """The flags of ``keys`` (dest -> configuration key) given on the command line as overrides;
    without ``--config`` the deferred defaults count as given (the command's own defaults)."""
    from bridge.settings import Override

    deferred: Mapping[str, object] = getattr(args, "_deferred_defaults", {})
    use_defaults = not getattr(args, "config", None)
    out: dict[str, Override] = {}
    for dest, key in keys.items():
        v = getattr(args, dest, None)
        if v is None and use_defaults:
            v = deferred.get(dest)
        if v is None or v is False:
            continue
        out[key] = Override(tuple(v) if isinstance(v, list) else v,
                            (flags or {}).get(dest, "--" + dest.replace("_", "-")))
    return out


def available_memory_bytes() -> int:
    """The machine's available physical memory (bytes; ``sysconf``), else its total, else 2**40."""
    import os

    for pages in ("SC_AVPHYS_PAGES", "SC_PHYS_PAGES"):
        try:
            return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf(pages))
        except (ValueError, OSError, AttributeError):
            continue
    return 1 << 40


def refuse_if_too_big(nbytes: float, what: str, hint: str) -> None:
    """Raise :class:`bridge.cli.UsageError` (exit 2) with the estimate when a run that needs
    ``nbytes`` of memory would not fit in what the machine has available (nothing is allocated)."""
    from bridge.cli import UsageError

    have = available_memory_bytes()
    if not nbytes <= have:
        raise UsageError(f"{what} needs about {_bytes(nbytes)} of memory; {_bytes(have)} is available: "
                         f"refused ({hint})")


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"  # pragma: no cover
