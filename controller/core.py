"""The deterministic controller: sensor frame in, damper command out - pure logic, no bus.

``Controller`` is the same object live (``controller.loop``), offline (the HIL rig's lockstep
reference) and in replay (``controller.replay``). Its output is a function only of the sequence of
calls ``on_sensor(reject, frame, t_rx_ns)`` / ``on_timeout(t_ns)``: timestamps feed the metrics, the
time-in-state accounting, the period grid of holds and the silence test of step 1 - never the law
(the rate limit and the estimators run on the nominal sensor period).

Per good sensor frame of this corner (counter k, displacement y_k, velocity z_k if valid):

1. sequence: k must be the next sample counter (the last one + 1, mod 2^16), or skip at most as
   many samples as frames were rejected by the decoder since the last adopted one (those frames
   were the missing samples). A frame with another counter is never adopted by itself: a stale or
   repeated counter, and a jump not explained by frames lost since the last good one, are
   *sequence conflicts*; a jump (forward or back) starts a
   re-synchronisation run that adopts the new sequence after ``resync_frames`` consecutive, mutually
   plausible frames (a real frame in the old sequence drops it). After a repeated or skipped alive
   counter (another sender may share the id) ``resync_frames`` in-sequence frames must pass before
   one is acted on again. ``contest_after`` conflicts without a run of ``recover_after`` good frames
   between them mean a second sender: ``Fault.CONTESTED`` and FAIL_SAFE (``controller.safety``).
   After a silence of at least half the counter range (2^15 sensor periods since the last adopted
   sample, a timeout between: a long link loss) the counter may have wrapped: the frame is never
   compared with that stale sample, nor called stale for being "behind" - the sequence
   re-synchronises (a run of ``resync_frames``, as after a jump) and the estimator restarts;
2. plausibility (``ControllerConfig``): |y_k| <= stroke_m, |y_k - y_ref| <= max_step_m against the last
   *adopted* sample (never scaled by a counter jump), |z_k| <= max_velocity_mps and
   |z_k - z_ref| <= max_accel_mps2 * T for two consecutive frame velocities, and - when the law uses
   z_k - |z_k - (D^q y + u1_applied)| <= max_velocity_mismatch_mps (y and z must tell one motion,
   Eq. 12); each failure a bad event. A displacement or velocity step failure starts (or goes on
   with) a re-synchronisation run of ``resync_frames`` mutually plausible frames (a real
   discontinuity; the estimator keeps its memory, so the y/z check stays on).
   The counter, y and z are adopted (become the reference) only from a frame that passed every check;
3. velocity: z = z_k (source "frame" and valid), else z = D^q y + u1_applied (fractional estimator,
   Eq. 12) or z = dy/dt + u1_applied (filtered derivative), with u1_applied the K1 feedback term of
   the previous command (what the actuator holds now); an estimate beyond max_velocity_mps is refused;
4. law (``controller.law``): u1 = K1 y, u2 = K2 z -> currents, saturation, rate limit, semi-active;
5. command: ACTIVE/DEGRADED -> the law's currents with mode ACTIVE; INIT/FAIL_SAFE -> the fail-safe
   currents with mode PASSIVE; LISTEN_ONLY -> the law's currents with mode LISTEN_ONLY. The sample
   counter k is echoed.

At most one command per sensor period, whatever arrives: the in-sequence frame of a period (the next
sample counter) is always answered - with the law's command, or a *hold* when it is implausible or a
re-synchronisation is pending - and opens the period. A frame that brings no new sample (rejected by
the decoder, out of sequence, out of range) is answered with a hold only when the period's sample is
overdue, i.e. its rx time is in slot n >= 2 of the period grid after the last in-sequence frame
(slot n = [t_anchor + (n - 1/2) T, t_anchor + (n + 1/2) T)): the hold of the missing sample n - 1,
once per slot. Every other such frame is counted in ``suppressed`` and returns None - also when it
moved the safety state (the fail-safe command then goes out with the next due hold or sample).
While a second sender is detected (contested) every command, in-sequence ones included, is
limited to one per slot of a fixed period grid starting at the detection. A hold carries the
previous currents (ACTIVE/DEGRADED) or the fail-safe currents (INIT/FAIL_SAFE) and echoes the last
adopted counter (a hold answering an adopted sample while a re-synchronisation is pending has cause
"sensor" and echoes it). Timeouts (``on_timeout``,
called by the loop at the period rate once the sensor is silent) always return a hold; they do not
move the slot grid, so the commands stay a function of the frames' own timestamps (replay).
Nothing is returned before the first good sample (no counter to echo yet) or for frames of another
corner / unknown ids.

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

_MAX_HOLD = 64  # longest gap (samples) the estimator bridges by holding; beyond it, it restarts
_WARM_SAMPLES = 10  # estimator samples (since a start or a gap) before the y/z consistency check
_VELOCITY_MISMATCH = Reason.VELOCITY_MISMATCH
_OUTSIDE_STROKE = Reason.OUTSIDE_STROKE
_VELOCITY_RANGE = Reason.VELOCITY_RANGE
_STEP_TOO_LARGE = Reason.STEP_TOO_LARGE
_VELOCITY_STEP = Reason.VELOCITY_STEP
_STALE_COUNTER = Reason.STALE_COUNTER
_COUNTER_JUMP = Reason.COUNTER_JUMP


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
        self._repeated = Reject.COUNTER_REPEATED
        self._skipped = Reject.COUNTER_SKIPPED
        # plausibility limits (SI): stroke, per-sample displacement step, velocity range and step
        self._stroke = config.stroke_m
        self._max_step = config.max_step_m
        self._vmax = config.max_velocity_mps
        self._max_dz = config.max_accel_mps2 * config.period_s
        self._max_mismatch = config.max_velocity_mismatch_mps
        self._resync_frames = config.resync_frames
        self._contest_after = config.contest_after
        self._recover_after = config.recover_after
        self._period_ns = config.period_ns
        self._half_period_ns = config.period_ns // 2
        self._wrap_ns = (self.counter_modulo // 2) * config.period_ns  # a silence the counter may wrap in
        self.out = ControlOutput(DamperMode.PASSIVE)
        self._seq = -1
        self._have_sample = False
        self._last_counter = 0  # the last adopted sample counter (echoed by holds)
        self._expected = 0  # the sample counter the next in-sequence frame carries
        self._est_counter = 0  # the counter of the last sample fed to the estimator
        self._est_n = 0  # samples fed to the estimator since it (re)started or held a gap
        self._y_prev = 0.0  # the last adopted displacement (the step check's reference)
        self._zf_prev = 0.0  # the last adopted frame velocity, valid iff _zf_valid
        self._zf_valid = False
        self._z_prev = 0.0
        self._lost_since_good = False
        self._t_adopted_ns = 0  # rx time of the last adopted sample
        self._timed_out = False  # a timeout was counted since the last adopted sample
        self._restart = False  # after a silence the counter may have wrapped in: re-synchronising
        self._missed = 0  # frames rejected by the decoder since the last adopted one
        self._resync_left = 0  # in-sequence plausible frames still needed after a sequence conflict
        self._chain_len = 0  # re-synchronisation candidate: consecutive plausible out-of-sequence frames
        self._chain_counter = 0
        self._chain_y = 0.0
        self._chain_zf = 0.0
        self._chain_zf_valid = False
        self._chain_first = 0  # counter of the chain's first frame
        self._chain_ys = [0.0] * config.resync_frames
        self._conflicts = 0
        self._t_contest_ns = 0  # start of the fixed command grid while contested
        self._contest_slot = -1
        self._t_anchor_ns = 0  # rx time of the last in-sequence frame (this period's frame)
        self._hold_slot = 0  # the last period slot after the anchor a non-sequence frame was answered in
        self._prev1 = self._fs1
        self._prev2 = self._fs2
        self._mode = DamperMode.PASSIVE
        self.ignored = 0  # frames of other corners / kinds / unknown ids
        self.suppressed = 0  # frames not answered: this sensor period had its command already
        self.contested_events = 0  # times a second sender on the sensor id was detected

    # ---------------------------------------------------------------------------- inputs
    def on_sensor(self, reject: Reject, frame: Frame | None, t_rx_ns: int) -> ControlOutput | None:
        """Handle one decoded frame (``bridge.codec.Decoder.decode`` result) received at t_rx_ns.

        Returns the command to send, or None when there is nothing to send: INIT before the first
        good frame, frames of another corner or kind, unknown ids, and frames that bring no new
        sample while this sensor period had its command already (see the module docstring).
        """
        if reject is not self._ok:
            if reject is self._unknown_id:
                self.ignored += 1
                return None
            self.safety.bad(self._reject_reason[reject], t_rx_ns)
            self._lost_since_good = True
            self._missed += 1
            if reject is self._repeated or reject is self._skipped:
                # someone may share this id's alive sequence: act again only after a clean run
                self._resync_left = self._resync_frames
                self._chain_len = 0
                self._conflict(t_rx_ns)
            return self._hold_if_due(t_rx_ns, CAUSE_REJECT)
        if type(frame) is not self._sensor_type or frame.corner != self.corner:
            self.ignored += 1
            return None
        y = frame.displacement_m
        zf = frame.velocity_mps  # None unless velocity_valid
        counter = frame.counter
        m = self.counter_modulo
        vmax = self._vmax
        reason: Reason | None = None
        if not -self._stroke <= y <= self._stroke:
            reason = _OUTSIDE_STROKE
        elif zf is not None and not -vmax <= zf <= vmax:
            reason = _VELOCITY_RANGE
        if not self._have_sample:
            if reason is not None:
                self.safety.bad(reason, t_rx_ns)
                return None
            self._have_sample = True
            self._est_counter = (counter - 1) % m
            self._t_anchor_ns = t_rx_ns
        elif self._timed_out and (self._restart or t_rx_ns - self._t_adopted_ns >= self._wrap_ns):
            return self._silence(counter, y, zf, reason, t_rx_ns)  # the counter may have wrapped
        elif (counter - self._expected) % m > self._missed:
            return self._out_of_sequence(counter, y, zf, reason, t_rx_ns)
        else:  # this period's sample (after at most as many samples as frames rejected since the
            # last adopted one): always answered, and it opens the period
            self._t_anchor_ns = t_rx_ns
            self._hold_slot = 0
            if reason is None:
                if abs(y - self._y_prev) > self._max_step:
                    reason = _STEP_TOO_LARGE
                elif zf is not None and self._zf_valid and abs(zf - self._zf_prev) > self._max_dz:
                    reason = _VELOCITY_STEP
            if reason is not None:
                return self._implausible(reason, counter, y, zf, t_rx_ns)
        self._expected = (counter + 1) % m
        if (counter - self._est_counter - 1) % m:
            d = self._feed(counter, y)  # after a gap
        else:
            self._est_counter = counter
            self._est_n += 1
            d = self.estimator.update(y)
        # the velocity the law would use: Eq. 12 gives z = D^q y + u1 (u1: the feedback commanded);
        # the frame's z must agree with it (once the estimator is warm), an estimate must be in range
        z_est = d + self._prev1 * self._gain1
        if self._use_frame_z and zf is not None:
            if self._est_n > _WARM_SAMPLES and abs(zf - z_est) > self._max_mismatch:
                reason = _VELOCITY_MISMATCH  # z and y tell different motions
        elif not -vmax <= z_est <= vmax:
            reason = _VELOCITY_RANGE
        if reason is not None:  # not adopted
            self._chain_len = 0
            self.safety.bad(reason, t_rx_ns)
            self._lost_since_good = True
            return self._hold(t_rx_ns, CAUSE_IMPLAUSIBLE)
        self._last_counter = counter  # adopted: the reference of the step checks and of the echo
        self._t_adopted_ns = t_rx_ns
        self._timed_out = False
        self._missed = 0
        self._y_prev = y
        if zf is None:
            self._zf_valid = False
        else:
            self._zf_prev = zf
            self._zf_valid = True
        self._chain_len = 0
        if self._resync_left:
            self._resync_left -= 1
            if self._resync_left:  # plausible and in sequence, but the clean run is not complete
                self.safety.good(t_rx_ns)
                return self._hold(t_rx_ns, CAUSE_SENSOR)  # answers (echoes) this adopted sample
        return self._act(counter, y, zf, d, t_rx_ns)

    def _act(self, counter: int, y: float, zf: float | None, d: float, t_rx_ns: int) -> ControlOutput | None:
        """The adopted sample (counter, y, zf; ``d`` its D^q y) through the law: the command."""
        u1_applied = self._prev1 * self._gain1
        if self._use_frame_z and zf is not None:
            z = zf
            z_source = "frame"
        else:
            z = d + u1_applied
            z_source = self._est_name
        self._lost_since_good = False
        state = self.safety.good(t_rx_ns)
        if self._conflicts and self.safety.good_run >= self._recover_after:
            self._conflicts = 0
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
        if self._conflicts >= self._contest_after:
            return self._contest_gate(out, t_rx_ns)
        return out

    def _contest_gate(self, out: ControlOutput, t_ns: int) -> ControlOutput | None:
        """Contested: one command per slot of a fixed period grid, whatever the frames claim."""
        if out.cause is CAUSE_TIMEOUT:
            return out
        slot = (t_ns - self._t_contest_ns) // self._period_ns
        if slot > self._contest_slot:
            self._contest_slot = slot
            return out
        self._seq -= 1
        self.suppressed += 1
        return None

    def _adopt(self, counter: int, y: float, zf: float | None, t_rx_ns: int) -> None:
        """Make (counter, y, zf) the reference of the step checks and of the echo; drop any chain."""
        self._last_counter = counter
        self._t_adopted_ns = t_rx_ns
        self._timed_out = False
        self._restart = False
        self._missed = 0
        self._y_prev = y
        if zf is None:
            self._zf_valid = False
        else:
            self._zf_prev = zf
            self._zf_valid = True
        self._chain_len = 0

    def _feed(self, counter: int, y: float) -> float:
        """Feed sample ``counter`` to the estimator, first holding the samples it missed since the last
        one fed (up to ``_MAX_HOLD``; a longer gap restarts it); returns the estimate."""
        est = self.estimator
        gap = (counter - self._est_counter - 1) % self.counter_modulo
        if gap:  # the held samples make the next few estimates unreliable: the check re-warms
            self._est_n = 0
            if gap <= _MAX_HOLD:
                est.hold(gap)
            else:
                est.reset()
        self._est_counter = counter
        self._est_n += 1
        return est.update(y)

    def _implausible(self, reason: Reason, counter: int, y: float, zf: float | None,
                     t_rx_ns: int) -> ControlOutput | None:
        """This period's sample, implausible: counted, answered with a hold, never adopted. A step
        failure may start or continue a re-synchronisation run (a real discontinuity)."""
        self._expected = (counter + 1) % self.counter_modulo
        if reason is _STEP_TOO_LARGE or reason is _VELOCITY_STEP:
            if self._extend_chain(counter, y, zf):
                return self._adopt_chain(counter, y, zf, t_rx_ns)
        else:
            self._chain_len = 0
        self.safety.bad(reason, t_rx_ns)
        self._lost_since_good = True
        return self._hold(t_rx_ns, CAUSE_IMPLAUSIBLE)

    def _out_of_sequence(self, counter: int, y: float, zf: float | None, reason: Reason | None,
                         t_rx_ns: int) -> ControlOutput | None:
        """A frame whose sample counter is not the next one: never adopted by itself. A jump starts a
        re-synchronisation run (``resync_frames`` consecutive plausible frames adopt it); a stale or
        repeated counter, and a jump not explained by frames lost since the last good one, are
        sequence conflicts. Answered only when this period's sample is overdue."""
        if reason is not None:
            self._chain_len = 0
            self.safety.bad(reason, t_rx_ns)
            self._lost_since_good = True
            return self._hold_if_due(t_rx_ns, CAUSE_IMPLAUSIBLE)
        if self._extend_chain(counter, y, zf):
            return self._adopt_chain(counter, y, zf, t_rx_ns)
        if self._chain_len > 1:  # continues a chain: an intact, plausible frame, not yet acted on;
            # the sequence followed now (no in-sequence frame came since it began): its sample
            self.safety.good(t_rx_ns)
            self._t_anchor_ns = t_rx_ns
            self._hold_slot = 0
            return self._hold(t_rx_ns, CAUSE_IMPLAUSIBLE)
        if self._restart:
            self.safety.good(t_rx_ns)  # after the silence the counter may have moved anywhere, wrapped too
        elif (counter - self._expected) % self.counter_modulo >= self.counter_modulo // 2:
            self.safety.bad(_STALE_COUNTER, t_rx_ns)  # behind: a repeat, a replay or another sender
            self._conflict(t_rx_ns)
        elif not self._lost_since_good:
            self.safety.bad(_COUNTER_JUMP, t_rx_ns)  # ahead, and no frame was lost to explain it
            self._conflict(t_rx_ns)
        else:
            self.safety.good(t_rx_ns)  # a jump over frames lost (and counted) since the last good one
        return self._hold_if_due(t_rx_ns, CAUSE_IMPLAUSIBLE)

    def _extend_chain(self, counter: int, y: float, zf: float | None) -> bool:
        """Continue the re-synchronisation chain with this frame (or start one); True when the chain
        is ``resync_frames`` long and must be adopted."""
        n = self._chain_len
        if n and (counter == (self._chain_counter + 1) % self.counter_modulo
                  and abs(y - self._chain_y) <= self._max_step
                  and (zf is None or not self._chain_zf_valid or abs(zf - self._chain_zf) <= self._max_dz)):
            n += 1
        else:
            n = 1
            self._chain_first = counter
        self._chain_len = n
        self._chain_counter = counter
        self._chain_y = y
        self._chain_zf_valid = zf is not None
        if zf is not None:
            self._chain_zf = zf
        if n >= self._resync_frames:
            return True
        self._chain_ys[n - 1] = y
        return False

    def _adopt_chain(self, counter: int, y: float, zf: float | None, t_rx_ns: int) -> ControlOutput | None:
        """Re-synchronise to the chain ending with this frame: its earlier samples go to the
        estimator (after holding the gap before it; into a restarted one after a silence the counter
        may have wrapped in), then this frame is acted on."""
        n = self._chain_len
        first = self._chain_first
        if self._restart:  # the samples before the silence are no history of the run's: start afresh
            self.estimator.reset()
            self._est_n = 0
            self._est_counter = (first - 1) % self.counter_modulo
        for i in range(n - 1):
            self._feed((first + i) % self.counter_modulo, self._chain_ys[i])
        self._expected = (counter + 1) % self.counter_modulo
        self._t_anchor_ns = t_rx_ns
        self._hold_slot = 0
        self._resync_left = 0
        self._adopt(counter, y, zf, t_rx_ns)
        return self._act(counter, y, zf, self._feed(counter, y), t_rx_ns)

    def _conflict(self, t_ns: int) -> None:
        """A sequence conflict; ``contest_after`` of them without a clean run: a second sender."""
        self._conflicts += 1
        if self._conflicts >= self._contest_after:
            if self._conflicts == self._contest_after:  # entering: the command grid starts here
                self._t_contest_ns = t_ns
                self._contest_slot = -1
            self.contested_events += 1
            self.safety.contested(t_ns)

    def _silence(self, counter: int, y: float, zf: float | None, reason: Reason | None,
                 t_rx_ns: int) -> ControlOutput | None:
        """A frame at least half the counter range of sensor periods after the last adopted sample,
        a timeout between (``t_rx - t_adopted >= (2^16 / 2) T``): its counter may have wrapped, so
        it is ahead, behind or "the next one" by chance. The last adopted sample is then no
        reference (no step check against it, no stale-counter conflict) and no estimator history:
        the sequence re-synchronises (``resync_frames``, as after a jump) and the estimator restarts."""
        if not self._restart:
            self._restart = True
            self._chain_len = 0  # a run begun before the silence does not go on across it
        return self._out_of_sequence(counter, y, zf, reason, t_rx_ns)

    def _hold_if_due(self, t_ns: int, cause: str) -> ControlOutput | None:
        """The hold for a frame that brought no new sample: only when the next sample is overdue by
        more than half a period (slot >= 2: 1.5 periods after the last in-sequence frame), and once
        per slot - the hold of the missing sample ``slot - 1``."""
        slot = (t_ns - self._t_anchor_ns + self._half_period_ns) // self._period_ns
        if slot >= 2 and slot > self._hold_slot:
            self._hold_slot = slot
            return self._hold(t_ns, cause)
        self.suppressed += 1
        return None

    def on_timeout(self, t_ns: int) -> ControlOutput | None:
        """No sensor frame within the deadline: count a timeout (not in INIT) and return a hold command
        (None before the first good sample)."""
        self.safety.bad(Reason.TIMEOUT, t_ns)
        if self.safety.state is not State.INIT:
            self._lost_since_good = True
        self._timed_out = self._have_sample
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
        """The hold command (previous or fail-safe currents), echoing the last adopted counter."""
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
        if self._conflicts >= self._contest_after:
            return self._contest_gate(out, t_ns)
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
