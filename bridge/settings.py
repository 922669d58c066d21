"""One configuration file, validated against one schema before anything is opened or sent.

A vehicle's TOML file (``examples/vehicle.toml``, printed by ``mrhil config example``) holds every
setting of every command that talks to a bus: ``[bus]``, ``[contract]``, ``[corners]``,
``[controller]``, ``[rt]``, ``[plant]``, ``[record]``, ``[security]`` and ``[arming]``. The schema
is data: each key is a :class:`Field` with its type, default, SI unit and allowed range, documented
once and used for validation, for the commented example and for ``--help``.

The sections of the packages above ``bridge`` (``[controller]``, ``[rt]``, ``[plant]``...) are
declared beside the dataclasses they build (``controller.config``, ``plant_sim.node_config``) and
found through the ``mrhil.settings`` entry-point group (``pyproject.toml``), like the ``mrhil``
subcommands: ``bridge`` never imports them, and every command validates the *whole* file.

Rules of :func:`validate` (each failure a :class:`SettingsError`, exit status 2, naming the key, the
value and the allowed range; the CLI turns it into a usage error before any bus is opened):

* unknown keys and tables are errors (the known ones are listed);
* a value of the wrong type, NaN, an infinity where the field has no "off" meaning, or a value
  outside its range (which also bounds absurd magnitudes) is an error;
* a value that switches a safety function off (outside the field's *safe* range: ``timeout_periods
  = inf``, ``fail_safe_after = 1e9`` ...) needs ``allow_unsafe = true`` at the top of the file (or
  ``--allow-unsafe``), and is then listed in :attr:`Settings.warnings`, printed at start;
* options given on the command line are validated as the same keys (the message names the flag).

Nothing hidden: python-can's ``~/.canrc`` / ``can.ini`` and its ``CAN_*`` environment variables
are consulted only with ``[bus] use_rc_files = true`` (see :func:`bridge.bus.open_bus`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from bridge.bus_settings import BusSettings
from bridge.errors import BridgeInitializationError

if TYPE_CHECKING:
    from bridge.contract import Contract

__all__ = [
    "CORNER_NAMES",
    "GROUP",
    "ArmingSettings",
    "BusSettings",
    "CornerSettings",
    "Field",
    "Override",
    "RecordSettings",
    "Section",
    "Settings",
    "SettingsError",
    "fmt_value",
    "load_settings",
    "read_toml",
    "schema",
    "validate",
]

GROUP = "mrhil.settings"
"""Entry-point group: each entry names a module attribute holding a tuple of :class:`Section`."""

CORNER_NAMES = ("FL", "FR", "RL", "RR")
"""Corner names in DBC order (corner index 0..3)."""

Scalar = bool | int | float | str
Value = Scalar | tuple[Scalar, ...] | dict[str, Scalar] | None
Kind = Literal["float", "int", "bool", "str", "path", "ints", "names", "ids", "options"]


class SettingsError(BridgeInitializationError, ValueError):
    """A configuration value that cannot be used: names the key, the value and what is allowed.

    ``exit_code`` 2: a usage error (the dispatcher of ``bridge.cli`` exits with it).
    """

    exit_code = 2

    def __init__(self, message: str, key: str = "") -> None:
        super().__init__(message)
        self.key = key


def fmt_value(v: object) -> str:
    """A value as the messages and the example show it (TOML-like: true, inf, 1e+300, [a, b])."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "inf" if v == math.inf else "-inf" if v == -math.inf else "nan" if v != v else f"{v:g}"
    if isinstance(v, int) and abs(v) >= 10**12:
        return f"{v:.3g}" if v.bit_length() < 1000 else f"a {v.bit_length()}-bit integer"
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt_value(x) for x in v) + "]"
    return repr(v)


@dataclass(frozen=True)
class Field:
    """One key of the schema.

    kind: float | int | bool | str | path (a file, relative to the TOML file) | ints (list of ints) |
    names (list of strings from ``choices``) | ids (table name -> 11-bit CAN id) | options (table
    name -> scalar); lo / hi: the allowed closed range (``lo_open``: lo excluded); allow_inf: +inf is
    allowed and means "off"; safe_lo / safe_hi: outside this range (but inside lo..hi) the value
    switches a safety function off and needs ``allow_unsafe``; nullable: the key may be absent and
    then means None (TOML has no null); default_text: how ``--help`` and the example state a
    default that lives elsewhere (the DBC's cycle time); flag: the command-line option for it;
    example: a value shown (commented out) in the example file for a key that is unset by default.
    """

    key: str
    kind: Kind
    default: Value
    doc: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] = ()
    allow_inf: bool = False
    safe_lo: float | None = None
    safe_hi: float | None = None
    unsafe_doc: str = ""
    nullable: bool = False
    default_text: str | None = None
    flag: str | None = None
    example: Value = None

    def range_text(self) -> str:
        """The allowed values as text, e.g. ``(0, 1] `` or ``1..99`` or ``frame | fractional``."""
        if self.choices:
            return " | ".join(self.choices)
        if self.kind == "bool":
            return "true | false"
        if self.kind in ("str", "path", "options"):
            return "a string" if self.kind != "options" else "a table of python-can options"
        if self.kind == "ids":
            return "a table of KIND or MESSAGE_NAME = CAN id 0..0x7FF"
        if self.lo is None and self.hi is None:
            return "any" + (" integer" if self.kind in ("int", "ints") else " number")
        lo = "-inf" if self.lo is None else fmt_value(float(self.lo) if self.kind == "float" else self.lo)
        hi = "inf" if self.hi is None else fmt_value(float(self.hi) if self.kind == "float" else self.hi)
        if self.kind in ("int", "ints"):
            text = f"{lo}..{hi}"
        else:
            text = f"{'(' if self.lo_open else '['}{lo}, {hi}]"
        if self.allow_inf:
            text += " or inf (off)"
        return text

    def allowed(self) -> str:
        """``range_text`` plus the unit and, where there is one, the safe range."""
        unit = f" {self.unit}" if self.unit else ""
        return f"{self.range_text()}{unit}{self.safe_text()}"

    def safe_text(self) -> str:
        """``"; above 100 only with allow_unsafe = true"`` (empty without a safe range)."""
        parts = []
        if self.safe_lo is not None:
            parts.append(f"below {fmt_value(self.safe_lo)}")
        if self.safe_hi is not None:
            parts.append(f"above {fmt_value(self.safe_hi)}")
        return f"; {' or '.join(parts)} only with allow_unsafe = true" if parts else ""

    def check(self, value: object, where: str) -> Value:
        """The validated value (ints of a float field as float, lists as tuples).

        Raises SettingsError naming ``where``, the value and the allowed range.
        """
        def bad(why: str) -> SettingsError:
            return SettingsError(f"{where} = {fmt_value(value)} {why}; allowed: {self.allowed()}", where)

        k = self.kind
        if k == "bool":
            if not isinstance(value, bool):
                raise bad(f"is not true or false ({type(value).__name__})")
            return value
        if k in ("str", "path"):
            if not isinstance(value, str) or not value or "\0" in value:
                raise bad("is not a non-empty string")
            if self.choices and value not in self.choices:
                raise bad("is not one of the choices")
            return value
        if k in ("ints", "names"):
            if not isinstance(value, (list, tuple)) or not value:
                raise bad("is not a non-empty list")
            inner = Field(self.key, "int" if k == "ints" else "str", None, self.doc, lo=self.lo, hi=self.hi,
                          choices=self.choices)
            items = tuple(inner.check(v, f"{where}[{i}]") for i, v in enumerate(value))
            if len(set(items)) != len(items):
                raise bad("lists an entry twice")
            return items
        if k == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise bad(f"is not an integer ({type(value).__name__})")
            self._in_range(float(value) if value.bit_length() < 1000 else math.copysign(math.inf, value), bad)
            return value
        if k == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise bad(f"is not a number ({type(value).__name__})")
            if isinstance(value, int) and value.bit_length() >= 1000:
                raise bad("is an absurd magnitude")
            v = float(value)
            if math.isnan(v):
                raise bad("is NaN")
            if math.isinf(v) and not (self.allow_inf and v > 0):
                raise bad("is infinite")
            self._in_range(v, bad)
            return v
        raise bad("has a kind this schema cannot check")  # pragma: no cover - ids/options: own checks

    def _in_range(self, v: float, bad: Callable[[str], SettingsError]) -> None:
        if math.isinf(v) and self.allow_inf and v > 0:
            return
        lo, hi = self.lo, self.hi
        if lo is not None and (v < lo or (self.lo_open and v == lo)):
            raise bad("is out of range")
        if hi is not None and v > hi:
            raise bad("is out of range")

    def is_unsafe(self, v: Value) -> bool:
        """True when ``v`` lies outside the safe range (it switches a safety function off)."""
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            return False
        low = self.safe_lo is not None and v < self.safe_lo
        return low or (self.safe_hi is not None and v > self.safe_hi)


@dataclass(frozen=True)
class Section:
    """A table of the file. ``name`` is dotted for a nested table (``plant.model``); ``items``: the
    names of per-item sub-tables (``[corners.FL]``) that take ``item_fields``; ``check``: a
    cross-field check on the validated values (raises SettingsError)."""

    name: str
    doc: str
    fields: tuple[Field, ...]
    items: tuple[str, ...] = ()
    item_fields: tuple[Field, ...] = ()
    item_doc: str = ""
    check: Callable[[Settings], None] | None = None

    def field(self, key: str) -> Field:
        for f in self.fields:
            if f.key == key:
                return f
        raise KeyError(f"{self.name}.{key}")


@dataclass(frozen=True)
class Override:
    """A command-line value for a schema key: ``flag`` names it in error messages."""

    value: Value
    flag: str


ROOT_FIELDS = (
    Field("allow_unsafe", "bool", False, "accept settings that switch a safety function off (each is "
          "printed as a warning at start)", flag="--allow-unsafe"),
)


SECTION_ORDER = ("bus", "contract", "corners", "controller", "rt", "plant", "record", "security", "arming")
"""The order of the tables in the example and in ``mrhil config check``."""

_SCHEMA: tuple[Section, ...] | None = None


def schema() -> tuple[Section, ...]:
    """Every section: the bridge's, then those of the ``mrhil.settings`` entry points (cached)."""
    global _SCHEMA
    if _SCHEMA is None:
        from importlib import import_module
        from importlib.metadata import entry_points

        sections: list[Section] = []
        for ep in entry_points(group=GROUP):
            module, _, attr = ep.value.partition(":")
            found = getattr(import_module(module), attr)
            sections.extend(found() if callable(found) else found)
        top = [s.name.split(".")[0] for s in sections]
        order = {n: i for i, n in enumerate(SECTION_ORDER)}
        ranked = sorted(zip(top, sections, strict=True), key=lambda p: order.get(p[0], len(order)))
        _SCHEMA = tuple(s for _, s in ranked)
    return _SCHEMA


# ---- reading and validating ------------------------------------------------------------------

def read_toml(path: str | Path) -> dict[str, object]:
    """Parse the TOML file ``path``. Raises SettingsError for a missing/unreadable file or bad TOML
    (the message has tomllib's line and column)."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - the project venv is 3.11
        import tomli as tomllib
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise SettingsError(f"cannot read configuration {str(p)!r}: {err.strerror or err}", "file") from err
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:  # TOMLDecodeError, or an integer of > 4300 digits
        raise SettingsError(f"{str(p)!r} is not valid TOML: {err}", "file") from err


def load_settings(path: str | Path | None, overrides: Mapping[str, Override] | None = None, *,
                  allow_unsafe: bool = False,
                  adapt: Callable[[dict[str, object]], dict[str, object]] | None = None) -> Settings:
    """Read and validate ``path`` (None: every default) with ``overrides`` (``"section.key"`` ->
    :class:`Override`, from the command line) on top; ``adapt`` rewrites an older layout of the
    document first (``controller.config.vehicle_document``). Raises SettingsError (exit 2)."""
    doc = read_toml(path) if path is not None else {}
    if adapt is not None:
        doc = adapt(doc)
    try:
        return validate(doc, source=None if path is None else str(path), overrides=overrides,
                        allow_unsafe=allow_unsafe)
    except SettingsError as err:
        if path is None or str(err).startswith(str(path)):
            raise
        raise SettingsError(f"{path}: {err}", err.key) from None


def _walk(doc: Mapping[str, object], sections: Mapping[str, Section], prefix: str,
          out: dict[str, dict[str, object]]) -> None:
    """Collect the raw tables of ``doc`` under ``prefix`` into ``out`` by section name; unknown
    keys and tables raise SettingsError."""
    for key, value in doc.items():
        name = f"{prefix}{key}"
        sec = sections.get(name)
        if sec is not None:
            if not isinstance(value, Mapping):
                raise SettingsError(f"{name} = {fmt_value(value)} must be a table [{name}]", name)
            own = {k: v for k, v in value.items() if f"{name}.{k}" not in sections and k not in sec.items}
            out[name] = own
            for item in sec.items:
                if item in value:
                    if not isinstance(value[item], Mapping):
                        where = f"{name}.{item}"
                        raise SettingsError(f"{where} must be a table [{where}]", where)
                    out[f"{name}.{item}"] = dict(value[item])
            _walk({k: v for k, v in value.items() if f"{name}.{k}" in sections}, sections, f"{name}.", out)
            continue
        if not prefix and any(f.key == key for f in ROOT_FIELDS):
            out.setdefault("", {})[key] = value
            continue
        known = sorted({n.split(".")[0] if not prefix else n for n in sections if n.startswith(prefix)})
        if not prefix:
            known += [f.key for f in ROOT_FIELDS]
        raise SettingsError(f"unknown {'table or key' if not prefix else 'table'} {name!r} "
                            f"(known: {', '.join(known)})", name)


def validate(doc: Mapping[str, object], *, source: str | None = None,
             overrides: Mapping[str, Override] | None = None, allow_unsafe: bool = False) -> Settings:
    """Validate a parsed TOML document against :func:`schema`; returns the effective :class:`Settings`.

    ``overrides``: command-line values (``"section.key"`` or ``"corners.FL.K2"``), validated as the
    same keys. Raises SettingsError (see the module docstring).
    """
    sections = {s.name: s for s in schema()}
    raw: dict[str, dict[str, object]] = {}
    _walk(doc, sections, "", raw)
    values: dict[str, dict[str, Value]] = {}
    given: set[str] = set()
    unsafe_fields: list[tuple[str, Field, Value]] = []
    root = raw.get("", {})
    for f in ROOT_FIELDS:
        values.setdefault("", {})[f.key] = f.check(root[f.key], f.key) if f.key in root else f.default
    for name, sec in sections.items():
        table = raw.get(name, {})
        _check_keys(name, table, sec.fields)
        values[name] = _fields(name, table, sec.fields, given, unsafe_fields, source)
        for item in sec.items:
            full = f"{name}.{item}"
            if full in raw:
                _check_keys(full, raw[full], sec.item_fields)
                values[full] = _fields(full, raw[full], sec.item_fields, given, unsafe_fields, source)
    for dotted, ov in (overrides or {}).items():
        _apply_override(dotted, ov, sections, values, given, unsafe_fields)
    allow = bool(values[""]["allow_unsafe"]) or allow_unsafe
    warnings: list[str] = []
    for where, f, v in unsafe_fields:
        what = f.unsafe_doc or f.doc
        text = f"{where} = {fmt_value(v)} switches {what} off (allowed: {f.allowed()})"
        if not allow:
            raise SettingsError(f"{text}; set allow_unsafe = true at the top of the file (or --allow-unsafe) "
                                "to accept it", where)
        warnings.append(f"UNSAFE: {where} = {fmt_value(v)} switches {what} off")
    settings = Settings(values, frozenset(given), tuple(warnings), source, frozenset(overrides or ()))
    for sec in sections.values():
        if sec.check is not None:
            sec.check(settings)
    return settings


def _check_keys(name: str, table: Mapping[str, object], fields: Iterable[Field]) -> None:
    known = {f.key for f in fields}
    for key in table:
        if key not in known:
            raise SettingsError(f"unknown key {name}.{key} (known in [{name}]: {', '.join(sorted(known))})",
                                f"{name}.{key}")


def _fields(name: str, table: Mapping[str, object], fields: Iterable[Field], given: set[str],
            unsafe: list[tuple[str, Field, Value]], source: str | None) -> dict[str, Value]:
    out: dict[str, Value] = {}
    for f in fields:
        where = f"{name}.{f.key}"
        if f.key not in table:
            out[f.key] = f.default
            continue
        v = _check_value(f, table[f.key], where)
        if f.kind == "path" and isinstance(v, str) and source is not None:
            v = str(Path(source).parent / v)  # relative to the TOML file (an absolute path stays)
        out[f.key] = v
        given.add(where)
        if f.is_unsafe(v):
            unsafe.append((where, f, v))
    return out


def _check_value(f: Field, value: object, where: str) -> Value:
    if f.kind == "ids":
        if not isinstance(value, Mapping):
            raise SettingsError(f"{where} must be a table of KIND/MESSAGE_NAME = CAN id", where)
        idf = Field(f.key, "int", None, "", lo=0, hi=0x7FF)
        return {str(k): idf.check(v, f"{where}.{k}") for k, v in value.items()}  # type: ignore[misc]
    if f.kind == "options":
        if not isinstance(value, Mapping):
            raise SettingsError(f"{where} must be a table of python-can options", where)
        for k, v in value.items():
            if isinstance(v, (dict, list)) or (isinstance(v, float) and not math.isfinite(v)):
                raise SettingsError(f"{where}.{k} = {fmt_value(v)} must be a finite number, a string or "
                                    "a bool", f"{where}.{k}")
        return dict(value)  # type: ignore[arg-type]
    return f.check(value, where)


def _apply_override(dotted: str, ov: Override, sections: Mapping[str, Section],
                    values: dict[str, dict[str, Value]], given: set[str],
                    unsafe: list[tuple[str, Field, Value]]) -> None:
    name, _, key = dotted.rpartition(".")
    where = f"{ov.flag} ({dotted})" if ov.flag else dotted
    if name == "":
        f = next(r for r in ROOT_FIELDS if r.key == key)
        values[""][key] = f.check(ov.value, where)
        return
    parent, _, item = name.rpartition(".")
    if name in sections:
        f = sections[name].field(key)
    elif parent in sections and item in sections[parent].items:
        f = next(x for x in sections[parent].item_fields if x.key == key)
        values.setdefault(name, {x.key: x.default for x in sections[parent].item_fields})
    else:  # pragma: no cover - a programming error of the CLI
        raise KeyError(dotted)
    v = _check_value(f, ov.value, where)
    values[name][key] = v
    given.add(dotted)
    if f.is_unsafe(v):
        unsafe.append((where, f, v))


# ---- typed views -----------------------------------------------------------------------------

@dataclass(frozen=True)
class CornerSettings:
    """One corner as served: ``name`` (FL/FR/RL/RR), ``index`` (0..3, DBC order), feedback gains
    ``K1``/``K2`` (1/s, Eq. 12), fail-safe coil currents (A) and the current rate limit (A/s, inf: off);
    each from ``[corners.NAME]``, else ``[controller]``."""

    name: str
    index: int
    K1: float
    K2: float
    fail_safe_current1_a: float
    fail_safe_current2_a: float
    rate_limit_a_per_s: float


@dataclass(frozen=True)
class RecordSettings:
    """``[record]``: MCAP path (None: no recording), rotation by size (bytes) and time (s)."""

    path: str | None = None
    rotate_bytes: int | None = None
    rotate_s: float | None = None


@dataclass(frozen=True)
class ArmingSettings:
    """``[arming]``: start disarmed until enabled; ramp time (s) over the DBC current range; enable id."""

    require_enable: bool = False
    ramp_s: float = 1.0
    enable_frame_id: int | None = None


@dataclass(frozen=True)
class Settings:
    """The validated, effective configuration: ``values[section][key]`` with defaults filled in.

    ``given``: the dotted keys set by the file or the command line; ``warnings``: unsafe settings
    accepted by ``allow_unsafe`` (print them at start); ``source``: the file (None: defaults);
    ``from_command_line``: the dotted keys the command line set (they win over per-corner tables).
    """

    values: Mapping[str, Mapping[str, Value]]
    given: frozenset[str]
    warnings: tuple[str, ...] = ()
    source: str | None = None
    from_command_line: frozenset[str] = frozenset()
    _cache: dict[str, object] = field(default_factory=dict, compare=False, repr=False)

    def section(self, name: str) -> Mapping[str, Value]:
        return self.values.get(name, {})

    def is_given(self, dotted: str) -> bool:
        return dotted in self.given

    @property
    def bus(self) -> BusSettings:
        return BusSettings.from_section(self.section("bus"))

    def contract(self) -> Contract:
        """The contract of ``[contract]`` (loaded once). Raises SettingsError naming the DBC/override."""
        if "contract" not in self._cache:
            from bridge.contract import load_contract
            from bridge.errors import ContractError

            c = self.section("contract")
            try:
                self._cache["contract"] = load_contract(
                    dbc_path=c.get("dbc"), id_overrides=c.get("ids") or None,  # type: ignore[arg-type]
                    fd=bool(c.get("fd")))
            except ContractError as err:
                raise SettingsError(f"[contract]: {err}", "contract") from err
        return self._cache["contract"]  # type: ignore[return-value]

    @property
    def sensor_rate_hz(self) -> float:
        """``[contract] sensor_rate_hz``, else 1000 / the DBC's SENSOR GenMsgCycleTime (ms)."""
        v = self.section("contract").get("sensor_rate_hz")
        if isinstance(v, float):
            return v
        cycle = self.contract().message("SENSOR", 0).cycle_time_ms
        if not cycle:
            raise SettingsError("the DBC gives SENSOR no GenMsgCycleTime: set [contract] sensor_rate_hz",
                                "contract.sensor_rate_hz")
        return 1000.0 / cycle

    @property
    def record(self) -> RecordSettings:
        r = self.section("record")
        return RecordSettings(r.get("path"), r.get("rotate_bytes"), r.get("rotate_s"))  # type: ignore[arg-type]

    @property
    def key_file(self) -> str | None:
        v = self.section("security").get("key_file")
        return v if isinstance(v, str) else None

    @property
    def arming(self) -> ArmingSettings:
        a = self.section("arming")
        return ArmingSettings(bool(a.get("require_enable")), float(a.get("ramp_s", 1.0)),  # type: ignore[arg-type]
                              a.get("enable_frame_id"))  # type: ignore[arg-type]

    @property
    def corners(self) -> tuple[CornerSettings, ...]:
        """The served corners in ``[corners] active`` order, each resolved against ``[controller]``."""
        ctl = self.section("controller")
        out = []
        for name in self.section("corners").get("active") or ("FL",):  # type: ignore[union-attr]
            own = self.section(f"corners.{name}")

            def pick(key: str, default: float, own: Mapping[str, Value] = own) -> float:
                v = own.get(key)
                if isinstance(v, (int, float)) and f"controller.{key}" not in self.from_command_line:
                    return float(v)
                return float(ctl.get(key, default))  # type: ignore[arg-type]

            out.append(CornerSettings(str(name), CORNER_NAMES.index(str(name)), pick("K1", 0.0),
                                      pick("K2", 0.0), pick("fail_safe_current1_a", 0.0),
                                      pick("fail_safe_current2_a", 0.0),
                                      pick("rate_limit_a_per_s", math.inf)))
        return tuple(out)

    def to_dict(self) -> dict[str, object]:
        """The effective configuration as nested tables (None where a key is unset; inf as "inf")."""
        out: dict[str, object] = {}
        for name, vals in self.values.items():
            node = out
            if name:
                for part in name.split("."):
                    node = node.setdefault(part, {})  # type: ignore[assignment]
            for k, v in vals.items():
                node[k] = (str(v) if isinstance(v, float) and math.isinf(v)
                           else list(v) if isinstance(v, tuple) else v)
        return out
