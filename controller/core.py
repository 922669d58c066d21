"""The deterministic controller: sensor frame in, damper command out - pure logic, no bus.

``Controller`` is the same object live (``controller.loop``), offline (the HIL rig's lockstep
reference) and in replay (``controller.replay``). Its output is a function only of the sequence of
calls ``on_sensor(reject, frame, t_rx_ns)`` / ``on_timeout(t_ns)``: timestamps feed the metrics and
the time-in-state accounting, never the commands (the rate limit and the estimators run on the
nominal sensor period).

Per good sensor frame of this corner (counter k, displacement y_k, velocity z_k if valid):

1. checks: a repeated sample counter (stale), an unexplained counter jump, |y_k| > stroke_m,
   |y_k - y_prev| > max_step_m * (samples elapsed) - each a bad event for ``controller.safety``;
2. velocity: z = z_k (source "frame" and valid), else z = D^q y + u1_applied (fractional estimator,
   Eq. 12) or z = dy/dt + u1_applied (filtered derivative), with u1_applied the K1 feedback term of
   the previous command (what the actuator holds now);
3. law (``controller.law``): u1 = K1 y, u2 = K2 z -> currents, saturation, rate limit, semi-active;
4. command: ACTIVE/DEGRADED -> the law's currents with mode ACTIVE; INIT/FAIL_SAFE -> the fail-safe
   currents with mode PASSIVE; LISTEN_ONLY -> the law's currents with mode LISTEN_ONLY. The sample
   counter k is echoed.

A rejected frame, an implausible frame or a timeout gives a *hold* command: the previous currents
(ACTIVE/DEGRADED) or the fail-safe currents (INIT/FAIL_SAFE), echoing the last good counter. Nothing
is returned before the first good sample (no counter to echo yet) or for frames of another corner /
unknown ids.

The returned :class:`ControlOutput` is one preallocated object overwritten by every call (no
allocation per sample); call :meth:`ControlOutput.copy` to keep one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from bridge.vocab import DamperMode, Fault
from controller.config import ControllerConfig
from controller.errors import ControllerInitializationError
from controller.estimator import FilteredDerivative, FractionalDerivative
from controller.estimator import warm_up as _warm_up_estimators
from controller.law import Law, LawParams
from controller.safety import Reason, Safety, State

if TYPE_CHECKING:  # bridge.codec / bridge.contract load cantools: imported where first needed
    import can

    from bridge.codec import Encoder, Frame, Reject
    from bridge.contract import Contract

CAUSE_SENSOR = "sensor"
CAUSE_REJECT = "reject"
CAUSE_IMPLAUSIBLE = "implausible"
CAUSE_TIMEOUT = "timeout"


class ControlOutput:
    """One controller decision: the command to send and the controller's internal state.

    Command: counter_echo, current1_a, current2_a, mode (``bridge.vocab.DamperMode``).
    State: t_ns (input timestamp), cause ("sensor" | "reject" | "implausible" | "timeout"), y_m,
    z_mps, z_source ("frame" | "fractional" | "derivative" | "hold"), u1, u2 (law feedback terms),
    current1_raw_a / current2_raw_a (before saturation), clip_flags (``controller.law.CLIP_*``),
    state (``controller.safety.State``), faults (``bridge.vocab.Fault`` bits), seq (index of this output).
    """

    __slots__ = ("cause", "clip_flags", "counter_echo", "current1_a", "current1_raw_a", "current2_a",
                 "current2_raw_a", "faults", "mode", "seq", "state", "t_ns", "u1", "u2", "y_m",
                 "z_mps", "z_source")

    def __init__(self, mode: DamperMode) -> None:
        self.t_ns = 0
        self.seq = -1
        self.cause = CAUSE_SENSOR
        self.counter_echo = 0
        self.current1_a = 0.0
        self.current2_a = 0.0
        self.mode = mode
        self.y_m = 0.0
        self.z_mps = 0.0
        self.z_source = "hold"
        self.u1 = 0.0
        self.u2 = 0.0
        self.current1_raw_a = 0.0
        self.current2_raw_a = 0.0
        self.clip_flags = 0
        self.state = State.INIT
        self.faults = 0

    @property
    def clipped(self) -> bool:
        """True when saturation, the rate limit or the semi-active constraint changed the command."""
        return self.clip_flags != 0

    def copy(self) -> ControlOutput:
        other = ControlOutput(self.mode)
        for name in self.__slots__:
            setattr(other, name, getattr(self, name))
        return other

    def record_fields(self) -> dict[str, Any]:
        """Keyword arguments for ``Recorder.controller_state`` (latency is added by the loop)."""
        return {
            "counter": self.counter_echo, "y_m": self.y_m, "z_mps": self.z_mps, "z_source": self.z_source,
            "u1": self.u1, "u2": self.u2, "current1_raw_a": self.current1_raw_a,
            "current2_raw_a": self.current2_raw_a, "current1_a": self.current1_a,
            "current2_a": self.current2_a, "clipped": self.clipped, "mode": self.mode.name,
            "state": self.state.name, "faults": int(self.faults),
        }

    def __repr__(self) -> str:
        return (f"ControlOutput(seq={self.seq}, cause={self.cause}, counter_echo={self.counter_echo}, "
                f"I1={self.current1_a:.6f} A, I2={self.current2_a:.6f} A, mode={self.mode.name}, "
                f"state={self.state.name}, faults={self.faults:#x})")


class Controller:
    """Deterministic controller for one corner (see the module docstring).

    config: the controller configuration; contract: ``bridge.contract.Contract`` (gains, ranges,
    ids and counter width come from its DBC).
    Raises ControllerInitializationError if the fail-safe currents lie outside the DBC range or the
    contract lacks what the controller needs.
    """

    def __init__(self, config: ControllerConfig, contract: Contract) -> None:
        from bridge.codec import Reject, SensorFrame

        self.config = config
        self.contract = contract
        self.corner = config.corner
        self._mode_active = DamperMode.ACTIVE
        self._mode_passive = DamperMode.PASSIVE
        self._mode_listen = DamperMode.LISTEN_ONLY
        self._ok = Reject.OK
        self._sensor_type = SensorFrame
        try:
            self.law = Law(LawParams.from_contract(contract, config.K1, config.K2, config.rate_limit_a_per_s,
                                                   config.period_s, config.semi_active))
            self.sensor_id = contract.frame_id("SENSOR", corner=config.corner)
            self.command_id = contract.frame_id("DAMPER_CMD", corner=config.corner)
            self.counter_modulo = contract.counter_modulo("SENSOR")  # 2**bits of SampleCounter
        except ControllerInitializationError:
            raise
        except Exception as err:
            raise ControllerInitializationError(f"contract does not fit the controller: {err}") from err
        p = self.law.params
        for i, (cur, lo, hi) in enumerate(((config.fail_safe_current1_a, p.min1_a, p.max1_a),
                                           (config.fail_safe_current2_a, p.min2_a, p.max2_a)), start=1):
            if not lo <= cur <= hi:
                raise ControllerInitializationError(
                    f"fail_safe_current{i}_a = {cur} A is outside the DBC range [{lo}, {hi}] A")
        self._fs1 = config.fail_safe_current1_a
        self._fs2 = config.fail_safe_current2_a
        self._gain1 = p.gain1
        # reject -> reason, built once (no per-frame lookups by name)
        self._reject_reason: dict[Reject, Reason] = {}
        for rej in Reject:
            self._reject_reason[rej] = Reason.__members__.get(rej.name, Reason.UNKNOWN)
        self._unknown_id = Reject.UNKNOWN_ID
        self.safety = Safety(config)
        src = config.velocity_source
        est_kind = src if src != "frame" else config.fallback
        self._use_frame_z = src == "frame"
        self._est_name = est_kind
        self.estimator: FractionalDerivative | FilteredDerivative
        if est_kind == "fractional":
            self.estimator = FractionalDerivative(config.q, config.period_s, config.estimator_window,
                                                  config.fractional_scheme)
        else:
            self.estimator = FilteredDerivative(config.period_s, config.derivative_tau_s)
        self._stroke = config.stroke_m
        self._max_step = config.max_step_m
        self.out = ControlOutput(DamperMode.PASSIVE)
        self._seq = -1
        self._have_sample = False
        self._last_counter = 0
        self._y_prev = 0.0
        self._z_prev = 0.0
        self._lost_since_good = False
        self._prev1 = self._fs1
        self._prev2 = self._fs2
        self._mode = DamperMode.PASSIVE
        self.ignored = 0  # frames of other corners / kinds / unknown ids

    # ---------------------------------------------------------------------------- inputs
    def on_sensor(self, reject: Reject, frame: Frame | None, t_rx_ns: int) -> ControlOutput | None:
        """Handle one decoded frame (``bridge.codec.Decoder.decode`` result) received at t_rx_ns.

        Returns the command to send, or None when there is nothing to send (INIT before the first
        good frame, frames of another corner or kind, unknown ids).
        """
        if reject is not self._ok:
            if reject is self._unknown_id:
                self.ignored += 1
                return None
            self.safety.bad(self._reject_reason[reject], t_rx_ns)
            self._lost_since_good = True
            return self._hold(t_rx_ns, CAUSE_REJECT)
        if type(frame) is not self._sensor_type or frame.corner != self.corner:
            self.ignored += 1
            return None
        y = frame.displacement_m
        counter = frame.counter
        delta = 1
        if self._have_sample:
            delta = (counter - self._last_counter) % self.counter_modulo
            if delta == 0 or delta > self.counter_modulo // 2:
                self.safety.bad(Reason.STALE_COUNTER, t_rx_ns)
                return self._hold(t_rx_ns, CAUSE_IMPLAUSIBLE)
        if not -self._stroke <= y <= self._stroke:
            self.safety.bad(Reason.OUTSIDE_STROKE, t_rx_ns)
            self._lost_since_good = True
            return self._hold(t_rx_ns, CAUSE_IMPLAUSIBLE)
        if self._have_sample:
            step_ok = abs(y - self._y_prev) <= self._max_step * delta
            self._y_prev = y
            self._last_counter = counter
            if delta > 1:
                self.estimator.hold(delta - 1)
                if not self._lost_since_good:
                    self.safety.bad(Reason.COUNTER_JUMP, t_rx_ns)
            if not step_ok:
                self.safety.bad(Reason.STEP_TOO_LARGE, t_rx_ns)
                self._lost_since_good = True
                self.estimator.hold(1)
                return self._hold(t_rx_ns, CAUSE_IMPLAUSIBLE)
        else:
            self._y_prev = y
            self._last_counter = counter
            self._have_sample = True
        self._lost_since_good = False
        state = self.safety.good(t_rx_ns)

        u1_applied = self._prev1 * self._gain1
        d = self.estimator.update(y)
        z_frame = frame.velocity_mps  # None unless velocity_valid
        if self._use_frame_z and z_frame is not None:
            z = z_frame
            z_source = "frame"
        else:
            z = d + u1_applied
            z_source = self._est_name
        self._z_prev = z
        law = self.law.compute(y, z, self._prev1, self._prev2)
        out = self.out
        if state is State.ACTIVE or state is State.DEGRADED:
            i1, i2, mode = law.current1_a, law.current2_a, self._mode_active
        elif state is State.LISTEN_ONLY:
            i1, i2, mode = law.current1_a, law.current2_a, self._mode_listen
        else:
            i1, i2, mode = self._fs1, self._fs2, self._mode_passive
        self._prev1 = i1
        self._prev2 = i2
        self._seq += 1
        out.seq = self._seq
        out.t_ns = t_rx_ns
        out.cause = CAUSE_SENSOR
        out.counter_echo = counter
        out.current1_a = i1
        out.current2_a = i2
        out.mode = mode
        out.y_m = y
        out.z_mps = z
        out.z_source = z_source
        out.u1 = law.u1
        out.u2 = law.u2
        out.current1_raw_a = law.current1_raw_a
        out.current2_raw_a = law.current2_raw_a
        out.clip_flags = law.clip_flags
        out.state = state
        out.faults = self.safety.faults
        return out

    def on_timeout(self, t_ns: int) -> ControlOutput | None:
        """No sensor frame within the deadline: count a timeout (not in INIT) and return a hold command
        (None before the first good sample)."""
        self.safety.bad(Reason.TIMEOUT, t_ns)
        if self.safety.state is not State.INIT:
            self._lost_since_good = True
        return self._hold(t_ns, CAUSE_TIMEOUT)

    def on_bus_event(self, bits: int, t_ns: int) -> None:
        """A transmit failure or bus error: ``Fault.BUS_OFF`` or ``Fault.BUS_ERROR`` bits."""
        self.safety.bus_event(bits, t_ns)

    def on_tx_ok(self) -> None:
        """The last command went out: clears bus fault bits."""
        self.safety.tx_ok()

    def start(self, t_ns: int) -> None:
        """Start the time-in-state accounting at the start of a run (optional)."""
        self.safety.start(t_ns)

    def finish(self, t_ns: int) -> None:
        """Close the time-in-state accounting at the end of a run."""
        self.safety.finish(t_ns)

    # ---------------------------------------------------------------------------- helpers
    def _hold(self, t_ns: int, cause: str) -> ControlOutput | None:
        state = self.safety.state
        if not self._have_sample:
            return None
        if state is State.ACTIVE or state is State.DEGRADED:
            i1, i2, mode = self._prev1, self._prev2, self._mode_active
        elif state is State.LISTEN_ONLY:
            i1, i2, mode = self._prev1, self._prev2, self._mode_listen
        else:
            i1, i2, mode = self._fs1, self._fs2, self._mode_passive
        self._prev1 = i1
        self._prev2 = i2
        out = self.out
        self._seq += 1
        out.seq = self._seq
        out.t_ns = t_ns
        out.cause = cause
        out.counter_echo = self._last_counter
        out.current1_a = i1
        out.current2_a = i2
        out.mode = mode
        out.y_m = self._y_prev
        out.z_mps = self._z_prev
        out.z_source = "hold"
        out.u1 = 0.0
        out.u2 = 0.0
        out.current1_raw_a = i1
        out.current2_raw_a = i2
        out.clip_flags = 0
        out.state = state
        out.faults = self.safety.faults
        return out

    @property
    def has_sample(self) -> bool:
        """True once a good sensor frame was accepted (from then on every input yields a command)."""
        return self._have_sample

    @property
    def state(self) -> State:
        return self.safety.state

    @property
    def faults(self) -> int:
        return self.safety.faults

    def encode(self, out: ControlOutput, encoder: Encoder) -> can.Message:
        """The DAMPER_CMD ``can.Message`` for ``out`` (this corner's ``Encoder``)."""
        return encoder.damper_command(out.counter_echo, out.current1_a, out.current2_a, out.mode)


def warm_up(contract: Contract, config: ControllerConfig | None = None) -> None:
    """Compile/load the numba kernels and exercise every path once, on a throwaway controller."""
    from bridge.codec import Encoder, Reject, SensorFrame

    _warm_up_estimators()
    cfg = config or ControllerConfig()
    ctl = Controller(cfg.replace(listen_only=False), contract)
    enc = Encoder(contract, corner=cfg.corner)
    for k in range(3):
        frame = SensorFrame(cfg.corner, k, 0.0, 0.0, k == 1, k)
        out = ctl.on_sensor(Reject.OK, frame, k)
        if out is not None:
            ctl.encode(out, enc)
    ctl.on_timeout(10)
    ctl.on_sensor(Reject.BAD_CRC, None, 11)


__all__ = ["CAUSE_IMPLAUSIBLE", "CAUSE_REJECT", "CAUSE_SENSOR", "CAUSE_TIMEOUT", "ControlOutput",
           "Controller", "Fault", "State", "warm_up"]
