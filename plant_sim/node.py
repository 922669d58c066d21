"""The plant node: the fractional quarter-car (``SuspensionPlant``) on a CAN bus.

The discrete loop, per sensor period ``k`` (period ``T = divisor * h``, ``t_k = k * T``):

1. sample: ``y_k`` (and optionally ``z_k``) of the plant state at ``t_k``, plus optional seeded
   Gaussian noise, delayed by ``delay_samples`` periods, quantised by the DBC through the bridge
   ``Encoder``; published as SENSOR frame with counter ``k`` (modulo the counter width);
2. command: DAMPER_CMD frames are decoded (``Decoder``) and handed to the actuator model
   (``plant_sim.actuator``): ``lockstep`` waits for the frame echoing counter ``k``; ``realtime``
   keeps receiving until the wall-clock deadline ``t_k + T`` and holds the latest command (zero-order
   hold), counting a period whose own echo did not arrive in time as a deadline miss;
3. step: ``divisor`` internal steps of the online plant, each with the actuator's feedback terms
   ``(u1, u2)`` held over the step: ``D^q1 y = z - u1``, ``D^q2 z = road - A y - B y^3 - C z - D z^3 - u2``.

So the command computed from sample ``k`` acts over ``[t_k, t_{k+1})``: one sample of delay with a
zero-order hold. ``PlantCore`` is that loop without a bus (``plant_sim.hil.reference`` drives it
directly); ``PlantNode`` puts it on a bus. PLANT_STATUS frames go out every ``status_every`` periods.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from plant_sim.actuator import Actuator, ActuatorConfig

__all__ = [
    "PlantConfig",
    "PlantCore",
    "PlantMetrics",
    "PlantNode",
    "PlantNodeError",
    "PlantNodeOperationError",
    "divisor_for_rate",
]

Mode = Literal["lockstep", "realtime"]

# PLANT_STATUS fault bits and states, as the DBC's comments define them (State value table NodeState;
# Faults: 0 SENSOR_TIMEOUT, 1 E2E_ERROR, 2 RANGE_ERROR, 3 LOOP_OVERRUN, ..., 7 WATCHDOG, 8 DIVERGED).
FAULT_BAD_FRAME = 1 << 1  # E2E_ERROR: a rejected DAMPER_CMD frame since the last status
FAULT_LATE_CMD = 1 << 3  # LOOP_OVERRUN: a missed command deadline since the last status
FAULT_CMD_TIMEOUT = 1 << 7  # WATCHDOG: the actuator fell to fail-safe on the command timeout
FAULT_DIVERGED = 1 << 8  # DIVERGED: plant state not finite
STATE_READY = 1  # no command received yet
STATE_ACTIVE = 2  # the actuator follows ACTIVE/TEST commands
STATE_FAIL_SAFE = 4  # fail-safe current (PASSIVE / LISTEN_ONLY command, or command timeout)
STATE_STOPPED = 5  # diverged or stopped


class PlantNodeError(Exception):
    """Base of the plant node's errors."""


class PlantNodeInitializationError(PlantNodeError, ValueError):
    """A bad plant node configuration; the message names the offending value."""


class PlantNodeOperationError(PlantNodeError):
    """The plant node failed while running (bus failure, diverged state)."""


def divisor_for_rate(h: float, sensor_rate_hz: float) -> int:
    """Return the integer ``divisor`` with ``sensor_rate_hz * divisor * h == 1``.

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

    params: ``plant_sim.model.SuspensionParams`` (None: the paper's defaults);
    road: a road object of ``plant_sim.model`` (None: the sine road of ``params``);
    h: internal step, seconds; sensor_divisor: internal steps per sensor period;
    publish_velocity: send z in the SENSOR frame (else velocity invalid);
    noise_m / noise_mps: standard deviations of Gaussian sensor noise (seeded by ``seed``);
    delay_samples: sensor transport delay in periods; lockstep_wait_s: wall-clock wait for one
    command in lockstep before counting it missing; lockstep_max_missing: consecutive missing commands
    after which a lockstep run gives up (the controller is gone); status_every: periods per PLANT_STATUS.
    """

    params: Any = None
    road: Any = None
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

    def __post_init__(self) -> None:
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


@dataclass
class PlantMetrics:
    """What a plant node run counted (JSON-friendly via ``as_dict``)."""

    mode: str = "lockstep"
    periods: int = 0
    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    commands_ok: int = 0
    commands_stale: int = 0
    deadline_misses: int = 0
    missing_commands: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    fail_safe_periods: int = 0
    actuator_timeouts: int = 0
    overruns: int = 0
    round_trip_ns: dict[str, float] = field(default_factory=dict)
    diverged: bool = False

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _percentiles(values_ns: list[int]) -> dict[str, float]:
    if not values_ns:
        return {}
    a = np.asarray(values_ns, dtype=np.float64)
    return {
        "n": float(a.size),
        "p50_ns": float(np.percentile(a, 50)),
        "p99_ns": float(np.percentile(a, 99)),
        "max_ns": float(a.max()),
    }


class PlantCore:
    """The plant node's discrete loop without a bus (deterministic; simulated time only).

    ``sensor_message()`` builds SENSOR frame ``k``; ``apply(msg)`` decodes a DAMPER_CMD frame and
    hands it to the actuator (returns the decoded frame or None); ``advance()`` steps one period.
    Raises PlantNodeInitializationError on a bad configuration.
    """

    def __init__(self, config: PlantConfig, contract: Any) -> None:
        from bridge.codec import DamperMode, Decoder, Encoder, Reject
        from plant_sim.model import SuspensionParams, SuspensionPlant

        self.config = config
        self.contract = contract
        params = config.params if config.params is not None else SuspensionParams()
        if params.K1 != 0.0 or params.K2 != 0.0:  # the feedback comes over the bus, never built in
            params = params.replace(K1=0.0, K2=0.0)
        self.params = params
        self.plant = SuspensionPlant(params, road=config.road, h=config.h, y0=config.y0, z0=config.z0,
                                     tol=config.tol)
        gains = (float(contract.actuator_gain(1)), float(contract.actuator_gain(2)))
        ranges = (tuple(contract.current_range(1)), tuple(contract.current_range(2)))
        self.actuator = Actuator(config.actuator, gains, ranges, config.h)  # type: ignore[arg-type]
        self.encoder = Encoder(contract, corner=config.corner)
        self.decoder = Decoder(contract)
        self._reject_ok = Reject.OK
        self._active_modes = {DamperMode.ACTIVE, DamperMode.TEST}
        self._cmd_id = contract.frame_id("DAMPER_CMD", corner=config.corner)
        self.counter_modulo = _counter_modulo(contract, "SENSOR", config.corner)
        self.rng = np.random.default_rng(config.seed)
        self.k = 0
        self.y = float(config.y0)
        self.z = float(config.z0)
        self.last_echo = -1
        self._delay: deque[tuple[float, float]] = deque(maxlen=config.delay_samples + 1)
        self.diverged = False

    def resync(self) -> None:
        """Forget the E2E alive-counter history of received commands (a new controller took over).

        The HIL rig calls this when it hands the bus to a new controller instance, whose alive
        counters start afresh (an E2E receiver re-synchronises after such a gap).
        """
        self.decoder.reset()

    def reject_counts(self) -> dict[str, int]:
        """Rejected DAMPER_CMD frames by reason name (over every controller of the run)."""
        out: dict[str, int] = {}
        for k, v in getattr(self.decoder, "counts", {}).items():
            name = getattr(k, "name", str(k))
            if name != "OK" and v:
                out[name] = out.get(name, 0) + int(v)
        return out

    # -- the three phases of a period ---------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Simulated time of the current sample ``t_k = n * h``."""
        return self.plant.n * self.config.h

    @property
    def counter(self) -> int:
        """Counter carried by SENSOR frame ``k`` (``k`` modulo the DBC counter range)."""
        return self.k % self.counter_modulo

    def sensor_message(self) -> Any:
        """Sample the state at ``t_k`` and build SENSOR frame ``k`` (noise, delay, DBC quantisation)."""
        cfg = self.config
        y, z = self.y, self.z
        if cfg.noise_m > 0.0:
            y += cfg.noise_m * float(self.rng.standard_normal())
        if cfg.noise_mps > 0.0:
            z += cfg.noise_mps * float(self.rng.standard_normal())
        self._delay.append((y, z))
        ys, zs = self._delay[0]
        return self.encoder.sensor(self.counter, ys, zs if cfg.publish_velocity else None)

    def apply(self, msg: Any) -> Any:
        """Decode a DAMPER_CMD frame for this corner and hold it in the actuator; None if rejected/other."""
        if msg.arbitration_id != self._cmd_id:
            return None
        reject, frame = self.decoder.decode(msg)
        if reject is not self._reject_ok or frame is None:
            return None
        self.actuator.command(self.t_s, frame.current1_a, frame.current2_a, frame.mode in self._active_modes)
        self.last_echo = frame.counter_echo
        return frame

    def advance(self) -> None:
        """Step ``divisor`` internal steps with the actuator's feedback terms held over each step."""
        from plant_sim.model import ModelError

        plant = self.plant
        act = self.actuator
        h = self.config.h
        try:
            for _ in range(self.config.sensor_divisor):
                u1, u2 = act.advance(plant.n * h)
                y, z = plant.step(u1, u2)
        except ModelError as err:
            self.diverged = True
            raise PlantNodeOperationError(f"plant: {err}") from err
        self.y, self.z = float(y), float(z)
        if not (math.isfinite(self.y) and math.isfinite(self.z)):
            self.diverged = True
        self.k += 1

    def record(self, recorder: Any, t_ns: int) -> None:
        """Record the plant state after ``advance`` (``u``/currents: those of the last internal step)."""
        plant = self.plant
        act = self.actuator
        recorder.plant_state(
            t_ns, step=int(plant.n), y_m=self.y, z_mps=self.z, x_m=float(plant.x), road_m=float(plant.road_m),
            u1=act.u1, u2=act.u2, current1_a=act.current1_a, current2_a=act.current2_a,
            fail_safe=act.fail_safe,
        )


def _counter_modulo(contract: Any, kind: str, corner: int) -> int:
    """Range of the DBC's ``SampleCounter`` signal of ``kind`` (it wraps modulo ``2**length``)."""
    spec = contract.message(kind, corner).signals["SampleCounter"]
    return 1 << int(spec.length)


class PlantNode:
    """``PlantCore`` on a bus: ``run()`` paces it in ``lockstep`` or ``realtime`` mode.

    bus: an open python-can bus (``bridge.bus.open_bus``) receiving at least DAMPER_CMD frames.
    recorder: optional object with ``plant_state``/``event`` (``bridge.mcap_log.Recorder``).
    Raises PlantNodeOperationError when the bus fails or the plant diverges (the run stops first).
    """

    def __init__(self, config: PlantConfig, contract: Any, bus: Any, *, mode: Mode = "lockstep",
                 recorder: Any = None, core: PlantCore | None = None) -> None:
        if mode not in ("lockstep", "realtime"):
            raise PlantNodeInitializationError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        self.config = config
        self.contract = contract
        self.bus = bus
        self.mode = mode
        self.recorder = recorder
        self.core = core if core is not None else PlantCore(config, contract)
        self.metrics = PlantMetrics(mode=mode)
        self._faults_since_status = 0
        self._status_overruns = 0
        # sensor send -> matching command receive, ns: the last 2^20 kept for percentiles, max exact
        self._rt: deque[int] = deque(maxlen=1 << 20)
        self._rt_max = 0
        self._sent_ns = 0

    # -- helpers ------------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        from bridge.bus import send

        event = send(self.bus, msg)
        if event is not None:
            self._event("warning", f"send failed: {event}")

    def _event(self, level: str, text: str) -> None:
        if self.recorder is not None:
            self.recorder.event(time.time_ns(), level, "plant", text)

    def _status(self) -> None:
        core = self.core
        faults = self._faults_since_status
        act = core.actuator
        timed_out = act.last_cmd_t_s > -math.inf and core.t_s - act.last_cmd_t_s > act.config.timeout_s
        if act.fail_safe and timed_out:
            faults |= FAULT_CMD_TIMEOUT
        if core.diverged:
            faults |= FAULT_DIVERGED
        state = _plant_state_value(core)
        try:
            msg = core.encoder.status("PLANT_STATUS", state, faults, self._status_overruns)
        except Exception as err:  # a status frame must never stop the plant
            self._event("warning", f"PLANT_STATUS not encoded: {err}")
            return
        self._send(msg)
        self._faults_since_status = 0

    def _receive(self, deadline: float, wanted_echo: int, stop: Callable[[], bool],
                 until_echo: bool = False) -> bool:
        """Receive commands until ``wanted_echo`` arrives (lockstep) or ``deadline`` (perf_counter s).

        ``until_echo`` (the start-up handshake): wait for the echo in either mode, and do not count
        its round trip (it measures the controller's start-up, not the loop).
        """
        core = self.core
        bus = self.bus
        got = False
        lockstep = self.mode == "lockstep" or until_echo
        m = self.metrics
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0 or stop():
                return got
            msg = bus.recv(timeout=remaining)
            if msg is None:
                continue
            frame = core.apply(msg)
            if frame is None:
                if msg.arbitration_id == core._cmd_id:
                    self._faults_since_status |= FAULT_BAD_FRAME
                continue
            if frame.counter_echo == wanted_echo:
                m.commands_ok += 1
                if not until_echo:
                    rt = time.perf_counter_ns() - self._sent_ns
                    self._rt.append(rt)
                    if rt > self._rt_max:
                        self._rt_max = rt
                got = True
                if lockstep:
                    return True
            else:
                m.commands_stale += 1

    def run(self, *, periods: int | None = None, duration_s: float | None = None,
            stop_event: threading.Event | None = None, first_wait_s: float | None = None) -> PlantMetrics:
        """Run ``periods`` sensor periods (or ``duration_s`` of simulated time) or until ``stop_event``.

        first_wait_s: start-up handshake: the first period waits up to this long (wall clock) for its
        command in either mode (a controller starting up); realtime pacing starts after it.
        Returns the metrics (accumulated over calls). Raises PlantNodeOperationError if the plant
        state becomes non-finite.
        """
        cfg = self.config
        if periods is None:
            if duration_s is None:
                raise PlantNodeInitializationError("give `periods` or `duration_s`")
            periods = round(duration_s / cfg.period_s)
        if periods < 0:
            raise PlantNodeInitializationError(f"`periods` must be >= 0, got {periods!r}")
        stop = stop_event.is_set if stop_event is not None else (lambda: False)
        core = self.core
        m = self.metrics
        rec = self.recorder
        lockstep = self.mode == "lockstep"
        period = cfg.period_s
        wait = cfg.lockstep_wait_s
        t_wall0 = time.perf_counter()
        next_deadline = t_wall0 + period
        missing_run = 0
        self._event("info", f"plant node start: mode={self.mode} periods={periods} T={period:g}s")
        try:
            for i in range(periods):
                if stop():
                    break
                wanted = core.counter
                msg = core.sensor_message()
                self._sent_ns = time.perf_counter_ns()
                self._send(msg)
                if i == 0 and first_wait_s is not None:
                    got = self._receive(time.perf_counter() + max(first_wait_s, wait), wanted, stop,
                                        until_echo=True)
                    if not got and not stop():
                        m.missing_commands += 1
                        m.deadline_misses += 1
                        self._faults_since_status |= FAULT_LATE_CMD
                    next_deadline = time.perf_counter() + period
                elif lockstep:
                    got = self._receive(time.perf_counter() + wait, wanted, stop)
                    if not got and not stop():
                        m.missing_commands += 1
                        m.deadline_misses += 1
                        self._faults_since_status |= FAULT_LATE_CMD
                        missing_run += 1
                        if missing_run >= cfg.lockstep_max_missing:
                            self._status()
                            raise PlantNodeOperationError(
                                f"lockstep: no command for {missing_run} consecutive periods "
                                f"({cfg.lockstep_wait_s:g} s wait each) at t = {core.t_s:.6g} s: "
                                "is the controller running and transmitting?")
                    else:
                        missing_run = 0
                else:
                    got = self._receive(next_deadline, wanted, stop)
                    if not got:
                        m.deadline_misses += 1
                        self._faults_since_status |= FAULT_LATE_CMD
                    next_deadline += period
                    if time.perf_counter() > next_deadline:  # fell a whole period behind: resync
                        m.overruns += 1
                        self._status_overruns += 1
                        next_deadline = time.perf_counter() + period
                try:
                    core.advance()
                except PlantNodeOperationError:
                    m.diverged = True
                    self._status()
                    raise
                m.periods += 1
                if core.actuator.fail_safe:
                    m.fail_safe_periods += 1
                if rec is not None:
                    core.record(rec, time.time_ns())
                if core.diverged:
                    m.diverged = True
                    self._status()
                    raise PlantNodeOperationError(
                        f"plant state not finite at t = {core.t_s:.6g} s (y = {core.y!r}, z = {core.z!r})"
                    )
                if core.k % cfg.status_every == 0:
                    self._status()
        finally:
            m.steps = int(core.plant.n)
            m.sim_time_s = core.t_s
            m.wall_time_s = time.perf_counter() - t_wall0
            m.actuator_timeouts = core.actuator.timeouts
            m.rejected = core.reject_counts()
            m.round_trip_ns = _percentiles(list(self._rt))
            if m.round_trip_ns:
                m.round_trip_ns["max_ns"] = float(self._rt_max)
            self._event("info", f"plant node stop: {m.periods} periods, {m.deadline_misses} deadline misses")
        return m


def _plant_state_value(core: PlantCore) -> int:
    """PLANT_STATUS state (DBC NodeState): READY, ACTIVE, FAIL_SAFE or STOPPED (diverged)."""
    if core.diverged:
        return STATE_STOPPED
    if core.actuator.last_cmd_t_s == -math.inf:
        return STATE_READY
    return STATE_FAIL_SAFE if core.actuator.fail_safe else STATE_ACTIVE
