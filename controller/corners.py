"""Corners of one controller process: their configurations, and the gains reload (SIGHUP).

One ``controller.loop.ControlLoop`` serves 1 to 4 corners (0 FL, 1 FR, 2 RL, 3 RR: the DBC's
``KIND_FL`` ... ``KIND_RR`` messages, named by ``bridge.doctor.CORNER_NAMES``). Each corner has its own
``ControllerConfig`` (its ``corner``, gains, limits, fail-safe currents, timeouts) and so its own
``controller.core.Controller``: ids, state machine and fault bits. What the loop shares - one bus,
one thread, one sensor rate, the heartbeat period, listen-only, answer-newest, the real-time settings,
the latency ring size and the key file - is the first corner's and must agree (:func:`check_corners`).

Gains reload: :class:`GainReloader` runs a loader (e.g. "re-read and validate ``--config``") on its own
thread when :meth:`GainReloader.trigger` is called (from a SIGHUP handler: nothing but an
``Event.set`` happens in the handler), and hands a valid :class:`GainUpdate` to the loop
(``ControlLoop.request_gains``), which applies it between two frames, off the per-frame path
(:func:`apply_gains`: a new ``controller.law.Law`` for the corner, ``u1 = K1 y``, ``u2 = K2 z``; the
law holds no state, the rate limit works on the controller's previous currents) and records it. An
invalid file keeps the old gains and is logged as an error (``bridge.logfmt``).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from bridge.doctor.report import CORNER_NAMES, corner_name, parse_corners
from bridge.logfmt import log_event
from controller.config import ControllerConfig
from controller.errors import ConfigError

if TYPE_CHECKING:
    import can

    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from bridge.secoc import SecureEndpoint
    from controller.core import Controller

__all__ = [
    "CORNER_NAMES",
    "SHARED_SETTINGS",
    "CornerSlot",
    "GainReloader",
    "GainUpdate",
    "apply_gain_update",
    "apply_gains",
    "auth_totals",
    "check_corners",
    "corner_configs",
    "corner_name",
    "corner_totals",
    "parse_corners",
]

SHARED_SETTINGS = (
    "sensor_rate_hz",
    "status_period_s",
    "listen_only",
    "answer_newest",
    "rt",
    "latency_capacity",
    "key_file",
)
"""Settings of the loop rather than of a corner: every corner's must equal the first corner's."""


def corner_configs(
    base: ControllerConfig, corners: Sequence[int], per_corner: Mapping[int, Mapping[str, Any]] | None = None
) -> tuple[ControllerConfig, ...]:
    """One ControllerConfig per corner of ``corners``: ``base`` with ``corner`` set and the corner's own
    changes from ``per_corner`` (``{corner: {setting: value}}``, e.g. its gains). Raises ConfigError
    naming a bad corner, a duplicate, or a corner-specific change of a shared setting."""
    cs = tuple(corners)
    if not cs:
        raise ConfigError("no corner given")
    for c in cs:
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 3:
            raise ConfigError(f"corner must be in 0..3 ({', '.join(CORNER_NAMES)}), got {c!r}")
    if len(set(cs)) != len(cs):
        raise ConfigError(f"corners must be distinct, got {[corner_name(c) for c in cs]!r}")
    extra = dict(per_corner or {})
    unknown = sorted(set(extra) - set(cs))
    if unknown:
        raise ConfigError(
            f"settings given for corner {corner_name(unknown[0])}, which is not served "
            f"(corners: {', '.join(corner_name(c) for c in cs)})"
        )
    out = []
    for c in cs:
        changes = dict(extra.get(c, {}))
        shared = sorted(set(changes) & set(SHARED_SETTINGS))
        if shared:
            raise ConfigError(f"{shared[0]} is a setting of the loop, not of corner {corner_name(c)}")
        changes.pop("corner", None)
        out.append(base.replace(corner=c, **changes))
    return check_corners(out)


def check_corners(configs: Sequence[ControllerConfig]) -> tuple[ControllerConfig, ...]:
    """``configs`` as a tuple, checked: 1..4 distinct corners that agree on :data:`SHARED_SETTINGS`.
    Raises ConfigError naming the corner and the setting."""
    cfgs = tuple(configs)
    if not 1 <= len(cfgs) <= 4:
        raise ConfigError(f"a loop serves 1 to 4 corners, got {len(cfgs)}")
    seen: set[int] = set()
    first = cfgs[0]
    for cfg in cfgs:
        if cfg.corner in seen:
            raise ConfigError(f"corner {corner_name(cfg.corner)} given twice")
        seen.add(cfg.corner)
        for name in SHARED_SETTINGS:
            if getattr(cfg, name) != getattr(first, name):
                raise ConfigError(
                    f"corner {corner_name(cfg.corner)}: {name} = {getattr(cfg, name)!r} differs "
                    f"from corner {corner_name(first.corner)}'s {getattr(first, name)!r} "
                    "(a setting of the loop)"
                )
    return cfgs


@dataclass(frozen=True)
class GainUpdate:
    """New feedback gains per corner, ``{corner: (K1, K2)}`` (Eq. 12's units), and where they came from."""

    gains: Mapping[int, tuple[float, float]]
    source: str

    def __post_init__(self) -> None:
        for c, (k1, k2) in self.gains.items():
            if not 0 <= c <= 3:
                raise ConfigError(f"gains for corner {c!r}: corner must be in 0..3")
            for name, v in (("K1", k1), ("K2", k2)):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"corner {corner_name(c)}: {name} must be a finite number, got {v!r}")


def apply_gains(ctl: Controller, contract: Contract, K1: float, K2: float) -> tuple[float, float]:
    """Give ``ctl`` the gains ``K1``, ``K2`` (a new Law, the config updated); returns the old ones.

    Call it from the loop's own thread, between two frames. Raises ConfigError for a gain the law
    refuses (the controller then keeps its law)."""
    from controller.law import Law, LawParams

    cfg = ctl.config
    old = (cfg.K1, cfg.K2)
    try:
        law = Law(
            LawParams.from_contract(contract, K1, K2, cfg.rate_limit_a_per_s, cfg.period_s, cfg.semi_active)
        )
        new_cfg = cfg.replace(K1=float(K1), K2=float(K2))
    except ConfigError:
        raise
    except Exception as err:
        raise ConfigError(
            f"corner {corner_name(cfg.corner)}: gains K1={K1!r}, K2={K2!r} refused: {err}"
        ) from err
    ctl.law = law
    ctl.config = new_cfg
    return old


GainLoader = Callable[[], GainUpdate]
"""Reads and validates the gains (e.g. from ``--config``); raises ConfigError when they are invalid."""


class GainReloader:
    """Runs ``load`` on its own thread each time :meth:`trigger` is called and hands a valid update to
    ``deliver`` (``ControlLoop.request_gains``); an error keeps the old gains and is logged (and given
    to ``on_error``, e.g. to record it). Start with :meth:`start`, end with :meth:`close`."""

    def __init__(
        self,
        load: GainLoader,
        deliver: Callable[[GainUpdate], None],
        *,
        on_error: Callable[[str], None] | None = None,
        source: str = "controller",
    ) -> None:
        self._load = load
        self._deliver = deliver
        self._on_error = on_error
        self._source = source
        self._wake = threading.Event()
        self._closed = False
        self.reloads = 0
        self.failures = 0
        self._thread = threading.Thread(target=self._run, name="gain-reloader", daemon=True)

    def start(self) -> GainReloader:
        self._thread.start()
        return self

    def trigger(self) -> None:
        """Ask for a reload (async-signal-safe enough for a Python signal handler: one Event.set)."""
        self._wake.set()

    def close(self) -> None:
        self._closed = True
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._closed:
                return
            try:
                update = self._load()
            except Exception as err:  # ConfigError, or anything a broken file provokes: keep the old gains
                self.failures += 1
                text = f"gains not reloaded, the old ones stay: {err}"
                log_event(self._source, "reload_failed", "error", error=str(err))
                if self._on_error is not None:
                    self._on_error(text)
                continue
            self.reloads += 1
            log_event(
                self._source,
                "reload_requested",
                "info",
                source=update.source,
                gains={corner_name(c): {"K1": k[0], "K2": k[1]} for c, k in update.gains.items()},
            )
            self._deliver(update)


class CornerSlot:
    """One corner of the loop: its configuration, Controller, Encoder, SecOC endpoint and counters.

    The loop's per-frame path reads and writes these attributes directly (``__slots__``, no
    properties): ``deadline`` (wall s: the next sensor timeout), the latency ring ``latency`` (int64
    ns, ``n_lat`` samples, ``lat_sum`` / ``lat_max`` ns) and the counters of ``controller.loop``'s
    metrics. ``metrics()`` gives the corner's entry of ``LoopMetrics.corners``.
    """

    __slots__ = (
        "auth_at_status",
        "commands",
        "config",
        "controller",
        "corner",
        "deadline",
        "early",
        "encode_cmd",
        "encoder",
        "index",
        "last_state",
        "lat_max",
        "lat_sum",
        "latency",
        "misses",
        "misses_at_status",
        "n_lat",
        "name",
        "on_sensor",
        "rec_cmd",
        "rec_latency_ns",
        "rec_msg",
        "rec_out",
        "secure",
        "sensor_id",
        "sensors",
        "sent",
        "superseded",
        "timeout_s",
        "timeouts",
        "verify",
    )

    def __init__(
        self,
        index: int,
        config: ControllerConfig,
        contract: Contract,
        controller: Controller,
        secure: SecureEndpoint | None,
        latency_capacity: int,
    ) -> None:
        import numpy as np

        from bridge.codec import Encoder

        self.index = index
        self.config = config
        self.corner = config.corner
        self.name = corner_name(config.corner)
        self.controller = controller
        self.on_sensor = controller.on_sensor
        self.encoder = Encoder(contract, corner=config.corner)
        self.encode_cmd = self.encoder.damper_command
        self.sensor_id = controller.sensor_id
        self.secure = secure
        self.verify = secure.verify if secure is not None else None
        self.timeout_s = config.timeout_periods * config.period_s
        self.latency = np.zeros(latency_capacity, dtype=np.int64)
        self.rec_msg: can.Message | None = None  # an iteration whose recording waits for the burst's end
        self.rec_cmd: can.Message | None = None
        self.rec_latency_ns = -1
        self.rec_out: Any = None
        self.reset()

    def reset(self) -> None:
        """Zero the per-run counters (a run starts)."""
        self.deadline = math.inf
        self.sensors = self.commands = self.sent = self.timeouts = self.superseded = self.early = 0
        self.n_lat = self.lat_sum = self.lat_max = self.misses = 0
        self.misses_at_status = self.auth_at_status = 0
        self.last_state = self.controller.state

    def latency_kept(self) -> Any:
        """The latency samples kept (ns, int64 array; the last ``latency.size`` when more were taken)."""
        return self.latency[: min(self.n_lat, self.latency.shape[0])]

    def metrics(self) -> dict[str, Any]:
        """The corner's metrics (JSON-friendly; latency in us, NaN without samples)."""
        import numpy as np

        ctl = self.controller
        p50 = p99 = mx = mean = math.nan
        if self.n_lat:
            p50, p99 = (float(v) / 1e3 for v in np.percentile(self.latency_kept(), [50.0, 99.0]))
            mx, mean = self.lat_max / 1e3, self.lat_sum / self.n_lat / 1e3
        return {
            "corner": self.corner,
            "name": self.name,
            "sensor_frames": self.sensors,
            "commands": self.commands,
            "commands_sent": self.sent,
            "timeouts": self.timeouts,
            "deadline_misses": self.misses,
            "superseded": self.superseded,
            "latency_samples": self.n_lat,
            "latency_excluded": self.early,
            "latency_p50_us": p50,
            "latency_p99_us": p99,
            "latency_max_us": mx,
            "latency_mean_us": mean,
            "final_state": ctl.state.name,
            "faults": int(ctl.faults),
            "transitions": ctl.safety.transitions,
            "time_in_state_s": ctl.safety.time_in_state_s(),
            "bad_events": ctl.safety.counts_by_reason(),
            "K1": ctl.config.K1,
            "K2": ctl.config.K2,
        }


def apply_gain_update(
    slots: Sequence[CornerSlot], update: GainUpdate, contract: Contract, recorder: RecordSink | None
) -> int:
    """Apply ``update`` to the corners of ``slots`` (from the loop's thread) and record each change:
    a ``ControllerEventKind.NOTE`` controller event and a JSON record on ``/events`` from source
    ``controller.config`` (``{"record": "gains", "corner", "name", "K1", "K2", "previous", "source"}``).
    A corner not served, or gains the law refuses, keep the old gains and are logged and recorded as
    errors. Returns the number of corners whose gains changed."""
    from bridge.strict_json import dumps
    from bridge.vocab import ControllerEventKind

    by_corner = {s.corner: s for s in slots}
    t_ns = time.time_ns()
    done = 0
    for corner, (k1, k2) in update.gains.items():
        slot = by_corner.get(corner)
        try:
            if slot is None:
                raise ConfigError(f"gains for corner {corner_name(corner)}, which this loop does not serve")
            old = apply_gains(slot.controller, contract, k1, k2)
        except ConfigError as err:
            log_event("controller", "reload_failed", "error", error=str(err), source=update.source)
            if recorder is not None:
                recorder.event(t_ns, "ERROR", "controller", f"gains not reloaded: {err}")
            continue
        done += 1
        log_event(
            "controller",
            "gains",
            corner=slot.name,
            K1=k1,
            K2=k2,
            previous={"K1": old[0], "K2": old[1]},
            source=update.source,
        )
        if recorder is not None:
            recorder.controller_event(
                t_ns,
                ControllerEventKind.NOTE,
                slot.controller.out.counter_echo,
                f"corner {slot.name}: gains K1 {old[0]:g} -> {k1:g}, K2 {old[1]:g} -> "
                f"{k2:g} ({update.source})",
            )
            recorder.event(
                t_ns,
                "INFO",
                "controller.config",
                dumps(
                    {
                        "record": "gains",
                        "corner": slot.corner,
                        "name": slot.name,
                        "K1": k1,
                        "K2": k2,
                        "previous": {"K1": old[0], "K2": old[1]},
                        "source": update.source,
                    },
                    sort_keys=True,
                ),
            )
    return done


def corner_totals(slots: Sequence[CornerSlot]) -> dict[str, Any]:
    """``LoopMetrics`` fields over every corner: summed counters and the latency figures (us) over
    all the corners' samples (NaN-free only when there were samples: then all four are set)."""
    import numpy as np

    out: dict[str, Any] = {
        "sensor_frames": sum(s.sensors for s in slots), "commands": sum(s.commands for s in slots),
        "commands_sent": sum(s.sent for s in slots), "timeouts": sum(s.timeouts for s in slots),
        "deadline_misses": sum(s.misses for s in slots), "superseded": sum(s.superseded for s in slots),
        "latency_excluded": sum(s.early for s in slots), "latency_samples": sum(s.n_lat for s in slots),
    }
    n_lat = out["latency_samples"]
    if n_lat:
        p50, p99 = np.percentile(np.concatenate([s.latency_kept() for s in slots]), [50.0, 99.0])
        out.update(latency_p50_us=float(p50) / 1e3, latency_p99_us=float(p99) / 1e3,
                   latency_max_us=max(s.lat_max for s in slots) / 1e3,
                   latency_mean_us=sum(s.lat_sum for s in slots) / n_lat / 1e3)
    return out


def auth_totals(slots: Sequence[CornerSlot]) -> dict[str, Any]:
    """``LoopMetrics`` SecOC fields over every corner's endpoint (empty without authentication)."""
    secures = [s.secure for s in slots if s.secure is not None]
    if not secures:
        return {}
    from bridge.secoc import AuthResult

    rejected: dict[str, int] = {}
    for sec in secures:
        for k, v in sec.rejected().items():
            rejected[k] = rejected.get(k, 0) + v
    return {"auth_verified": sum(sec.counts[AuthResult.OK] for sec in secures), "auth_rejected": rejected,
            "auth_sessions": sum(sec.sessions for sec in secures)}
