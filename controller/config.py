"""Controller configuration: one frozen dataclass, loaded from TOML, overridable from the CLI.

Every value is explicit (STANDARDS: no rc files, no environment variables). Units are SI and
named in the field (``_hz``, ``_s``, ``_m``, ``_a``). The CAN side (IDs, scaling, current ranges,
actuator gains) is *not* configured here: it comes from the DBC through ``bridge.contract``.

TOML layout (every key optional; unknown keys are an error)::

    K1 = 0.0
    K2 = 2.0
    sensor_rate_hz = 100.0
    velocity_source = "frame"        # "frame" | "fractional" | "derivative"
    q = 0.98
    [rt]
    sched_fifo_priority = 80
    cpu_affinity = [1]
    mlockall = true
    gc_freeze = true
    [security]
    key_file = "rig.key"             # SecOC authenticated frames (docs/security.md); absent: off;
                                     # a relative path is relative to this TOML file

Python 3.11+ reads TOML with the standard library ``tomllib``; on 3.10 the ``tomli`` backport
would be needed (it is not a dependency, and not installed in the project venv, which is 3.11).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller.errors import ConfigError

if TYPE_CHECKING:
    from bridge.settings import Field, Section, Settings

VELOCITY_SOURCES = ("frame", "fractional", "derivative")
FALLBACK_SOURCES = ("fractional", "derivative")
FRACTIONAL_SCHEMES = ("gl", "bdf2")


@dataclass(frozen=True)
class RtOptions:
    """Optional real-time settings of the live loop; each falls back with a warning if not permitted.

    sched_fifo_priority: SCHED_FIFO priority 1..99 for the loop's thread, or None to leave the policy.
    cpu_affinity: CPUs to pin the loop's thread to, or None.
    mlockall: lock all current and future pages (``mlockall(MCL_CURRENT | MCL_FUTURE)``).
    gc_freeze: ``gc.freeze()`` then ``gc.disable()`` for the duration of the run (process-wide).
    switch_interval_s: ``sys.setswitchinterval`` for the run (process-wide), or None. With other
        busy Python threads in the process (the plant on the virtual bus) the default 5 ms GIL
        switch interval is what a woken loop may wait; 1e-4 s cuts that wait.
    cpu_dma_latency_us: a PM QoS CPU latency request written to ``/dev/cpu_dma_latency`` and held
        for the run (system-wide while held; released when the loop ends), or None. 0 keeps idle
        CPUs out of deep idle states: they poll instead of halting, so a thread woken by a frame
        starts at once (on a KVM/Firecracker guest with ``cpuidle-haltpoll`` an idle vCPU halts
        and its wake-up costs a VM exit and an IPI otherwise). Costs a busy CPU while held.
    cpu_resume_latency_us: the same limit for the loop's CPUs only (``cpu_affinity``, else the
        CPUs the loop's thread may run on): each CPU's PM QoS resume latency
        (``/sys/devices/system/cpu/cpuN/power/pm_qos_resume_latency_us``) for the run, restored
        afterwards, or None. 0 keeps those CPUs polling when idle and lets the others halt.
    """

    sched_fifo_priority: int | None = None
    cpu_affinity: tuple[int, ...] | None = None
    mlockall: bool = False
    gc_freeze: bool = False
    switch_interval_s: float | None = None
    cpu_dma_latency_us: int | None = None
    cpu_resume_latency_us: int | None = None

    def __post_init__(self) -> None:
        for name in ("cpu_dma_latency_us", "cpu_resume_latency_us"):
            lat = getattr(self, name)
            if lat is not None and (not isinstance(lat, int) or isinstance(lat, bool)
                                    or not 0 <= lat <= 2_000_000_000):
                raise ConfigError(f"rt.{name} must be an int in 0..2e9 us, got {lat!r}")
        p = self.sched_fifo_priority
        if p is not None and (not isinstance(p, int) or isinstance(p, bool) or not 1 <= p <= 99):
            raise ConfigError(f"rt.sched_fifo_priority must be an int in 1..99, got {p!r}")
        si = self.switch_interval_s
        if si is not None and (isinstance(si, bool) or not isinstance(si, (int, float))
                               or not 1e-6 <= si <= 1.0):
            raise ConfigError(f"rt.switch_interval_s must be a number in [1e-6, 1] s, got {si!r}")
        if self.cpu_affinity is not None:
            if not isinstance(self.cpu_affinity, (list, tuple)):
                raise ConfigError(f"rt.cpu_affinity must be a list of CPU numbers, got {self.cpu_affinity!r}")
            cpus = tuple(self.cpu_affinity)
            if not cpus or any(not isinstance(c, int) or isinstance(c, bool) or c < 0 for c in cpus):
                raise ConfigError(
                    f"rt.cpu_affinity must be a non-empty list of CPU numbers >= 0, got {self.cpu_affinity!r}"
                )
            object.__setattr__(self, "cpu_affinity", cpus)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller needs besides the CAN contract.

    Law: u1 = K1*y, u2 = K2*z (feedback units of Eq. 12), currents I_i = u_i / actuator_gain(i).

    K1, K2: feedback gains (1/s in Eq. 12).
    corner: which corner's sensor frames to serve (0..3), and which damper command to send.
    sensor_rate_hz: nominal sensor rate; the period is the time base of the rate limit and estimators.
    timeout_periods: a sensor frame missing for this many periods is one timeout fault; each further
        period of silence is another.
    rate_limit_a_per_s: the largest |dI/dt| of a coil current, applied per sample over the nominal
        period; ``inf`` disables it. Transitions *to* the fail-safe current are never rate limited.
    semi_active: clip each channel whose feedback force would inject energy (u_i * z < 0) to zero.
    fail_safe_current1_a, fail_safe_current2_a: the currents commanded in INIT / FAIL_SAFE / LISTEN_ONLY
        (an unpowered MR damper is soft, so this is a configured constant, not "off").
    degrade_after: bad events (timeout, CRC, counter, implausible) that move ACTIVE to DEGRADED.
    fail_safe_after: bad events that move to FAIL_SAFE (fail-safe current, mode PASSIVE, fault bits).
    recover_after: a run of this many consecutive good frames clears the faults and returns to ACTIVE.
    init_frames: good frames needed to leave INIT.
    stroke_m: |y| above this is implausible. Default 1 m: 1.7x the largest |y| of the paper's model
        (0.58 m, uncontrolled, 60 s of the default sine road), well inside the DBC's +-2.62 m.
    max_step_m: |y_n - y_{n-1}| above this (per sample) is implausible; compared with the last
        *adopted* sample and never scaled by a counter jump. Default 0.1 m: 10 m/s over the default
        10 ms period (the model's largest displacement step per 10 ms is 0.041 m).
    max_velocity_mps: |z| above this is implausible - the frame's velocity, and the estimate when
        the law uses one. Default 8 m/s: 2x the model's largest |z| (4.08 m/s), inside the DBC's
        +-32.767 m/s.
    max_accel_mps2: |z_n - z_{n-1}| of two consecutive frame velocities above ``max_accel_mps2 * T``
        is implausible. Default 100 m/s^2 (1 m/s per sample at 100 Hz): the model's largest |dz/dt|
        is 24 m/s^2 uncontrolled, about 50 m/s^2 with the full +-5 A feedback current.
    max_velocity_mismatch_mps: when the law uses the frame's z, |z - (D^q y + u1)| above this is
        implausible: velocity and displacement must tell the same motion (Eq. 12, D^q1 y = z - u1,
        with the controller's estimator and the feedback term it commanded); checked once the
        estimator holds 10 samples since its start or the last gap. Default 1 m/s: 10x the largest
        mismatch of a lockstep run of the model with 0.1 mm sensor noise (0.09 m/s), an eighth of
        ``max_velocity_mps``.
    resync_frames: a sample counter that jumps (forward or back) is not adopted; a run of this many
        consecutive, mutually plausible frames re-synchronises to the new sequence. After a repeated
        or skipped alive counter (a second sender on the id may share it) this many in-sequence
        plausible frames must pass before a frame is acted on again.
    contest_after: sequence conflicts (repeated / skipped alive counter, stale sample counter,
        unexplained counter jump) that, without a run of ``recover_after`` good frames between them,
        mean a second sender on the SENSOR id: ``Fault.CONTESTED`` and FAIL_SAFE at once.
    velocity_source: "frame" (the frame's z when valid, else ``fallback``), "fractional" (always the
        fractional estimator), "derivative" (always the filtered derivative).
    fallback: the estimator used by ``velocity_source="frame"`` when the frame's z is invalid.
    q: order of the fractional-derivative estimator (z = D^q y + u1, Eq. 12).
    estimator_window: samples of memory kept by the fractional estimator (ring buffer).
    fractional_scheme: "gl" (Grünwald–Letnikov, first order) or "bdf2" (Lubich's fractional BDF2).
    derivative_tau_s: first-order low-pass time constant of the filtered derivative (0: none).
    status_period_s: period of the CTRL_STATUS heartbeat.
    listen_only: decode and compute but transmit nothing (state LISTEN_ONLY).
    latency_capacity: latency samples kept for percentiles (a ring; the max is exact over the run).
    answer_newest: when the loop falls behind (a sensor frame older than one period, and a newer one
        already queued), the older frames still go through the controller (checks, estimator, law)
        but only the newest is commanded: a command computed from a stale sample is delayed feedback,
        and a backlog that grows delays it without bound. Counted as ``superseded`` in the metrics.
    rt: real-time options of the live loop.
    key_file: the SecOC key file (``[security] key_file`` in TOML, ``--key`` on the CLI; created by
        ``mrhil key new``): SENSOR frames are verified and DAMPER_CMD frames signed (docs/security.md).
        None (the default): frames are not authenticated.
    """

    K1: float = 0.0
    K2: float = 0.0
    corner: int = 0
    sensor_rate_hz: float = 100.0
    timeout_periods: float = 3.0
    rate_limit_a_per_s: float = math.inf
    semi_active: bool = False
    fail_safe_current1_a: float = 0.0
    fail_safe_current2_a: float = 0.0
    degrade_after: int = 1
    fail_safe_after: int = 5
    recover_after: int = 10
    init_frames: int = 1
    stroke_m: float = 1.0
    max_step_m: float = 0.1
    max_velocity_mps: float = 8.0
    max_accel_mps2: float = 100.0
    max_velocity_mismatch_mps: float = 1.0
    resync_frames: int = 3
    contest_after: int = 3
    velocity_source: str = "frame"
    fallback: str = "fractional"
    q: float = 1.0
    estimator_window: int = 4096
    fractional_scheme: str = "bdf2"
    derivative_tau_s: float = 0.0
    status_period_s: float = 0.1
    listen_only: bool = False
    latency_capacity: int = 1 << 18
    answer_newest: bool = True
    rt: RtOptions = field(default_factory=RtOptions)
    key_file: str | None = None

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def period_s(self) -> float:
        """Nominal sensor period 1/sensor_rate_hz in seconds."""
        return 1.0 / self.sensor_rate_hz

    @property
    def period_ns(self) -> int:
        """Nominal sensor period in integer nanoseconds."""
        return round(1e9 / self.sensor_rate_hz)

    def replace(self, **changes: Any) -> ControllerConfig:
        """``dataclasses.replace`` with validation; ``rt`` may be given as a mapping."""
        if "rt" in changes and isinstance(changes["rt"], Mapping):
            changes["rt"] = _build_rt(changes["rt"], "rt")
        unknown = sorted(set(changes) - _FIELD_NAMES)
        if unknown:
            raise ConfigError(f"unknown controller setting {unknown[0]!r}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """A plain dict (TOML/JSON friendly except ``inf``), e.g. for recording metadata."""
        return dataclasses.asdict(self)


_FIELD_NAMES = {f.name for f in dataclasses.fields(ControllerConfig)}
_FLOATS = {
    "K1", "K2", "sensor_rate_hz", "timeout_periods", "rate_limit_a_per_s", "fail_safe_current1_a",
    "fail_safe_current2_a", "stroke_m", "max_step_m", "q", "derivative_tau_s", "status_period_s",
    "max_velocity_mps", "max_accel_mps2", "max_velocity_mismatch_mps",
}
_INTS = {"corner", "degrade_after", "fail_safe_after", "recover_after", "init_frames", "estimator_window",
         "latency_capacity", "resync_frames", "contest_after"}
_BOOLS = {"semi_active", "listen_only", "answer_newest"}
_STRS = {"velocity_source": VELOCITY_SOURCES, "fallback": FALLBACK_SOURCES,
         "fractional_scheme": FRACTIONAL_SCHEMES}


def _validate(c: ControllerConfig) -> None:
    for name in _FLOATS:
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{name} must be a number, got {v!r}")
        if isinstance(v, int) and not -1e308 <= v <= 1e308:  # float(v) would overflow
            raise ConfigError(f"{name} must be a number within +-1e308, got a {v.bit_length()}-bit integer")
        if math.isnan(v):
            raise ConfigError(f"{name} must not be NaN")
        object.__setattr__(c, name, float(v))
    for name in _INTS:
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{name} must be an integer, got {v!r}")
    for name in _BOOLS:
        if not isinstance(getattr(c, name), bool):
            raise ConfigError(f"{name} must be true or false, got {getattr(c, name)!r}")
    for name, allowed in _STRS.items():
        if getattr(c, name) not in allowed:
            raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {getattr(c, name)!r}")
    for name in ("K1", "K2", "fail_safe_current1_a", "fail_safe_current2_a"):
        if not math.isfinite(getattr(c, name)):
            raise ConfigError(f"{name} must be finite, got {getattr(c, name)!r}")
    positive = ("sensor_rate_hz", "timeout_periods", "rate_limit_a_per_s", "stroke_m", "max_step_m",
                "status_period_s", "max_velocity_mps", "max_accel_mps2", "max_velocity_mismatch_mps")
    for name in positive:
        if not getattr(c, name) > 0.0:
            raise ConfigError(f"{name} must be > 0, got {getattr(c, name)!r}")
    if not 0.0 < c.q <= 1.0:
        raise ConfigError(f"q must be in (0, 1], got {c.q!r}")
    if not (math.isfinite(c.derivative_tau_s) and c.derivative_tau_s >= 0.0):
        raise ConfigError(f"derivative_tau_s must be finite and >= 0, got {c.derivative_tau_s!r}")
    if not 0 <= c.corner <= 3:
        raise ConfigError(f"corner must be in 0..3, got {c.corner!r}")
    for name in ("degrade_after", "fail_safe_after", "recover_after", "init_frames", "resync_frames",
                 "contest_after"):
        if getattr(c, name) < 1:
            raise ConfigError(f"{name} must be >= 1, got {getattr(c, name)!r}")
    if c.fail_safe_after < c.degrade_after:
        raise ConfigError(
            f"fail_safe_after ({c.fail_safe_after}) must be >= degrade_after ({c.degrade_after})"
        )
    if not 2 <= c.estimator_window <= 1 << 20:
        raise ConfigError(f"estimator_window must be in 2..{1 << 20}, got {c.estimator_window!r}")
    if c.latency_capacity < 16:
        raise ConfigError(f"latency_capacity must be >= 16, got {c.latency_capacity!r}")
    if c.key_file is not None and (not isinstance(c.key_file, str) or not c.key_file):
        raise ConfigError(f"security.key_file must be a file name, got {c.key_file!r}")
    if not isinstance(c.rt, RtOptions):
        raise ConfigError(f"rt must be an RtOptions, got {type(c.rt).__name__}")


def _build_rt(table: Mapping[str, Any], where: str) -> RtOptions:
    known = {f.name for f in dataclasses.fields(RtOptions)}
    for key in table:
        if key not in known:
            raise ConfigError(f"unknown key {where}.{key!s} (known: {', '.join(sorted(known))})")
    kwargs = dict(table)
    if isinstance(kwargs.get("cpu_affinity"), list):
        kwargs["cpu_affinity"] = tuple(kwargs["cpu_affinity"])
    for key in ("mlockall", "gc_freeze"):
        if key in kwargs and not isinstance(kwargs[key], bool):
            raise ConfigError(f"{where}.{key} must be true or false, got {kwargs[key]!r}")
    return RtOptions(**kwargs)


def config_from_mapping(data: Mapping[str, Any], base: ControllerConfig | None = None) -> ControllerConfig:
    """Build a config from a mapping (a parsed TOML document), starting from ``base``.

    Raises ConfigError naming the first unknown key or bad value.
    """
    base = base or ControllerConfig()
    changes: dict[str, Any] = {}
    for key, value in data.items():
        if key not in _FIELD_NAMES and key != "security":
            raise ConfigError(f"unknown key {key!r} (known: {', '.join(sorted(_FIELD_NAMES))})")
        if key == "security":
            if not isinstance(value, Mapping) or set(value) - {"key_file"}:
                raise ConfigError(f"security must be a table with the one key key_file, got {value!r}")
            if "key_file" in value:
                changes["key_file"] = value["key_file"]
        elif key == "rt":
            if not isinstance(value, Mapping):
                raise ConfigError(f"rt must be a table, got {value!r}")
            changes["rt"] = _build_rt(value, "rt")
        else:
            changes[key] = value
    return base.replace(**changes)


def load_config(path: str | Path, base: ControllerConfig | None = None) -> ControllerConfig:
    """Read a TOML controller configuration.

    Raises ConfigError if the file cannot be read, is not TOML, or has an unknown key or bad value
    (the message names the file and the key/value).
    """
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - the project venv is 3.11
        try:
            import tomli as tomllib
        except ImportError as err:
            raise ConfigError("reading TOML on Python 3.10 needs the 'tomli' package") from err
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read controller config {str(p)!r}: {err.strerror or err}") from err
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:  # TOMLDecodeError, or an integer of > 4300 digits
        raise ConfigError(f"{str(p)!r} is not valid TOML: {err}") from err
    if is_vehicle_file(data):  # the sectioned vehicle file: validated whole (bridge.settings)
        from bridge.settings import SettingsError, validate

        try:
            settings = validate(data, source=str(p))
            cfg = config_from_settings(settings)
        except SettingsError as err:
            raise ConfigError(f"{p}: {err}") from err
        return cfg if base is None else base.replace(**_changed(cfg))
    sec = data.get("security")
    if isinstance(sec, dict) and isinstance(sec.get("key_file"), str) and sec["key_file"]:
        sec["key_file"] = str(p.parent / sec["key_file"])  # relative to the TOML file (absolute stays)
    try:
        return config_from_mapping(data, base)
    except ConfigError as err:
        raise ConfigError(f"{p}: {err}") from err
    except TypeError as err:  # pragma: no cover - defensive: a dataclass signature mismatch
        raise ConfigError(f"{p}: {err}") from err


def _changed(cfg: ControllerConfig) -> dict[str, Any]:
    """The fields of ``cfg`` that differ from ControllerConfig's defaults."""
    default = ControllerConfig()
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)
            if getattr(cfg, f.name) != getattr(default, f.name)}


__all__ = [
    "FALLBACK_SOURCES",
    "FRACTIONAL_SCHEMES",
    "VELOCITY_SOURCES",
    "ControllerConfig",
    "RtOptions",
    "config_from_mapping",
    "config_from_settings",
    "is_vehicle_file",
    "load_config",
    "settings_sections",
    "vehicle_document",
]


# ---- the [controller] and [rt] sections of the vehicle configuration (bridge.settings) --------------

_SAFETY_TEXT = {
    "timeout_periods": "the sensor timeout",
    "fail_safe_after": "the move to FAIL_SAFE",
    "degrade_after": "the move to DEGRADED",
    "stroke_m": "the displacement range check",
    "max_step_m": "the displacement step check",
    "max_velocity_mps": "the velocity range check",
    "max_accel_mps2": "the velocity step check",
    "max_velocity_mismatch_mps": "the y/z consistency check",
    "contest_after": "second-sender detection",
}


def settings_sections() -> tuple[Section, ...]:
    """``[controller]`` and ``[rt]``: every ControllerConfig / RtOptions key with its range (entry point
    ``mrhil.settings``). Defaults are ControllerConfig's own; the sensor rate is ``[contract]``'s, the
    corner ``[corners]``'s and the key file ``[security]``'s."""
    from bridge.settings import Field, Section

    d = ControllerConfig()

    def num(key: str, doc: str, unit: str, lo: float, hi: float, *, lo_open: bool = False,
            allow_inf: bool = False, safe_hi: float | None = None, flag: str | None = None,
            kind: str = "float") -> Field:
        return Field(key, kind, getattr(d, key), doc, unit, lo, hi, lo_open=lo_open,  # type: ignore[arg-type]
                     allow_inf=allow_inf, safe_hi=safe_hi, unsafe_doc=_SAFETY_TEXT.get(key, ""), flag=flag)

    fs_doc = ("commanded in INIT, FAIL_SAFE and while disarmed. 0 A: coil unpowered - a semi-active MR "
              "damper is then at its soft, passive-viscous minimum (the hardware's own fail-safe)")
    controller = Section("controller", "The damper controller (controller.config.ControllerConfig).", (
        num("K1", "gain K1 of u1 = K1*y (Eq. 12)", "1/s", -1e4, 1e4, flag="--K1"),
        num("K2", "gain K2 of u2 = K2*z (Eq. 12)", "1/s", -1e4, 1e4, flag="--K2"),
        num("timeout_periods", "sensor timeout: periods without a frame until a timeout fault", "periods",
            0.5, 1e6, allow_inf=True, safe_hi=100.0, flag="--timeout-periods"),
        num("rate_limit_a_per_s", "largest |dI/dt| of a coil current", "A/s", 0.0, 1e6, lo_open=True,
            allow_inf=True, flag="--rate-limit"),
        Field("semi_active", "bool", d.semi_active, "clip energy-injecting feedback to zero",
              flag="--semi-active"),
        num("fail_safe_current1_a", f"fail-safe current of channel 1, {fs_doc}", "A", -5.0, 5.0,
            flag="--fail-safe-current1"),
        num("fail_safe_current2_a", "fail-safe current of channel 2 (as channel 1)", "A", -5.0, 5.0,
            flag="--fail-safe-current2"),
        num("degrade_after", "bad events that move ACTIVE to DEGRADED", "events", 1, 1_000_000, kind="int",
            safe_hi=100, flag="--degrade-after"),
        num("fail_safe_after", "bad events that move to FAIL_SAFE", "events", 1, 2**31, kind="int",
            safe_hi=100, flag="--fail-safe-after"),
        num("recover_after", "good frames in a row that clear the faults", "frames", 1, 1_000_000, kind="int",
            flag="--recover-after"),
        num("init_frames", "good frames needed to leave INIT", "frames", 1, 1_000_000, kind="int"),
        num("stroke_m", "|y| above this is implausible", "m", 0.0, 1e3, lo_open=True, allow_inf=True,
            safe_hi=2.62, flag="--stroke"),
        num("max_step_m", "|y_n - y_(n-1)| per sample above this is implausible", "m", 0.0, 1e3, lo_open=True,
            allow_inf=True, safe_hi=1.0, flag="--max-step"),
        num("max_velocity_mps", "|z| above this is implausible", "m/s", 0.0, 1e4, lo_open=True,
            allow_inf=True, safe_hi=32.767),
        num("max_accel_mps2", "|z_n - z_(n-1)| / T above this is implausible", "m/s^2", 0.0, 1e7,
            lo_open=True, allow_inf=True, safe_hi=1e4),
        num("max_velocity_mismatch_mps", "|z - (D^q y + u1)| above this is implausible", "m/s", 0.0, 1e4,
            lo_open=True, allow_inf=True, safe_hi=16.0),
        num("resync_frames", "consecutive plausible frames that re-synchronise a counter jump", "frames", 1,
            1000, kind="int"),
        num("contest_after", "sequence conflicts that mean a second sender", "conflicts", 1, 2**31,
            kind="int", safe_hi=100),
        Field("velocity_source", "str", d.velocity_source, "where z comes from", choices=VELOCITY_SOURCES,
              flag="--velocity-source"),
        Field("fallback", "str", d.fallback, "estimator when the frame's z is invalid",
              choices=FALLBACK_SOURCES),
        num("q", "order of the fractional velocity estimator", "", 0.0, 1.0, lo_open=True, flag="--q"),
        num("estimator_window", "fractional estimator memory", "samples", 2, 1 << 20, kind="int",
            flag="--estimator-window"),
        Field("fractional_scheme", "str", d.fractional_scheme, "gl (first order) or bdf2 (Lubich)",
              choices=FRACTIONAL_SCHEMES, flag="--fractional-scheme"),
        num("derivative_tau_s", "filtered derivative time constant (0: none)", "s", 0.0, 10.0,
            flag="--derivative-tau"),
        num("status_period_s", "CTRL_STATUS heartbeat period", "s", 1e-3, 10.0, flag="--status-period"),
        Field("listen_only", "bool", d.listen_only, "compute and record the commands, send none",
              flag="--listen-only"),
        num("latency_capacity", "latency samples kept for percentiles", "samples", 16, 1 << 24, kind="int"),
        Field("answer_newest", "bool", d.answer_newest, "when behind, command only the newest frame"),
    ))
    r = RtOptions()
    rt = Section("rt", "Real-time settings of the controller loop (each falls back with a warning).", (
        Field("sched_fifo_priority", "int", r.sched_fifo_priority, "SCHED_FIFO priority", "", 1, 99,
              nullable=True, default_text="not set", flag="--sched-fifo", example=80),
        Field("cpu_affinity", "ints", r.cpu_affinity, "CPUs to pin the loop to", "", 0, 4095, nullable=True,
              default_text="not pinned", flag="--cpu", example=(1,)),
        Field("mlockall", "bool", r.mlockall, "mlockall(MCL_CURRENT | MCL_FUTURE)", flag="--mlockall"),
        Field("gc_freeze", "bool", r.gc_freeze, "gc.freeze() and disable the GC while running",
              flag="--gc-freeze"),
        Field("switch_interval_s", "float", r.switch_interval_s, "sys.setswitchinterval while running", "s",
              1e-6, 1.0, nullable=True, default_text="unchanged", flag="--switch-interval", example=1e-4),
        Field("cpu_dma_latency_us", "int", r.cpu_dma_latency_us, "PM QoS CPU latency request", "us", 0,
              2_000_000_000, nullable=True, default_text="none", flag="--cpu-latency-us", example=0),
        Field("cpu_resume_latency_us", "int", r.cpu_resume_latency_us,
              "PM QoS resume latency of the loop's CPUs only", "us", 0, 2_000_000_000, nullable=True,
              default_text="none", example=0),
    ))
    return (controller, rt)


def config_from_settings(settings: Settings, corner: str | int | None = None) -> ControllerConfig:
    """The ControllerConfig of ``corner`` (a name or index; None: the first served) from validated
    settings: ``[controller]``, ``[rt]``, the corner's ``[corners.X]`` values, ``[contract]
    sensor_rate_hz`` (else the DBC's cycle time) and ``[security] key_file``.

    Raises ConfigError for a corner not served or a value ControllerConfig refuses.
    """
    from bridge.settings import CORNER_NAMES

    corners = settings.corners
    if corner is None:
        pick = corners[0]
    else:
        name = CORNER_NAMES[corner] if isinstance(corner, int) and 0 <= corner < 4 else str(corner)
        found = [c for c in corners if c.name == name]
        if not found:
            raise ConfigError(f"corner {corner!r} is not served: corners.active = "
                              f"{[c.name for c in corners]}")
        pick = found[0]
    values = dict(settings.section("controller"))
    rt = {k: v for k, v in settings.section("rt").items() if v is not None}
    values.update(K1=pick.K1, K2=pick.K2, fail_safe_current1_a=pick.fail_safe_current1_a,
                  fail_safe_current2_a=pick.fail_safe_current2_a, rate_limit_a_per_s=pick.rate_limit_a_per_s,
                  corner=pick.index, sensor_rate_hz=settings.sensor_rate_hz, key_file=settings.key_file)
    try:
        return ControllerConfig(**values, rt=_build_rt(rt, "rt"))  # type: ignore[arg-type]
    except TypeError as err:  # pragma: no cover - a schema key ControllerConfig lacks
        raise ConfigError(str(err)) from err


def vehicle_document(data: dict[str, Any]) -> dict[str, Any]:
    """A flat controller file (ControllerConfig keys at the top, ``[rt]``, ``[security]``) rewritten as
    the sectioned vehicle document: ``sensor_rate_hz`` -> ``[contract]``, ``corner`` -> ``[corners]
    active``, ``key_file`` -> ``[security]``, the rest -> ``[controller]``. A vehicle file is returned
    as it is."""
    from bridge.settings import CORNER_NAMES

    if is_vehicle_file(data) or not data:
        return data
    flat = dict(data)
    doc: dict[str, Any] = {}
    for table in ("rt", "security"):
        if table in flat:
            doc[table] = flat.pop(table)
    if "key_file" in flat:
        doc.setdefault("security", {})
        if isinstance(doc["security"], dict):
            doc["security"]["key_file"] = flat.pop("key_file")
    if "sensor_rate_hz" in flat:
        doc["contract"] = {"sensor_rate_hz": flat.pop("sensor_rate_hz")}
    if "corner" in flat:
        c = flat.pop("corner")
        ok = isinstance(c, int) and not isinstance(c, bool) and 0 <= c < len(CORNER_NAMES)
        doc["corners"] = {"active": [CORNER_NAMES[c] if ok else c]}
    doc["controller"] = flat
    return doc


def is_vehicle_file(data: Mapping[str, Any]) -> bool:
    """True for the sectioned vehicle format (``[controller]``, ``[bus]``... tables), False for the
    flat controller-only format (ControllerConfig keys at the top, ``[rt]``, ``[security]``)."""
    from bridge.settings import SECTION_ORDER

    tops = set(SECTION_ORDER) - {"rt", "security"}
    return bool(tops & set(data)) or "allow_unsafe" in data
