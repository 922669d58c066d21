"""Arming: the controller starts in fail-safe and goes active only when the operator enables it.

``[arming] require_enable = true`` (or ``mrhil control --arm``) puts an :class:`ArmedController`
in the loop: the ``controller.core.Controller`` with a gate on its outputs.

* DISARMED: every command is the fail-safe currents with mode PASSIVE (the safety state machine,
  the estimator and the law run as usual, so the first armed command is warm).
* RAMPING (after ``arm()``: ``--arm`` at start, SIGUSR1, or the enable frame): the commanded current
  of each channel moves towards the law's output by at most ``r_c * T`` per sample,
  ``r_c = (I_max,c - I_min,c) / ramp_s`` (the DBC's current range of channel c crossed in
  ``ramp_s`` seconds; T the nominal sensor period), starting from the fail-safe current:
  ``I_n = I_(n-1) + clip(I_law,n - I_(n-1), -r_c T, r_c T)``. It is per sample, on the nominal
  period, like the law's own rate limit, so a replay of the same frames gives the same commands.
* ARMED once both channels have reached the law's output: the law's commands pass unchanged.

A fail-safe output of the core (INIT / FAIL_SAFE: mode PASSIVE) always passes at once (a transition
*to* the fail-safe current is never rate limited) and makes the next active output ramp again from
it. ``disarm()`` (the enable frame with ``data[0] = 0``) returns to DISARMED. Listen-only outputs
pass unchanged (nothing is sent anyway). The core's held currents (``u1_applied`` of the velocity
estimate, the law's rate-limit reference) are the gated ones: what the actuator really holds.

The node state in CTRL_STATUS is the safety machine's; a disarmed command is told apart by its
mode (PASSIVE) and by the recorded events (``armed``, ``ramp done``, ``disarmed``).
"""

from __future__ import annotations

import enum
import math
import signal
import threading
from typing import TYPE_CHECKING

from bridge.vocab import DamperMode
from controller.core import Controller, ControlOutput

if TYPE_CHECKING:
    from bridge.bus_settings import BusSettings
    from bridge.codec import Frame, Reject
    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from bridge.settings import ArmingSettings
    from controller.config import ControllerConfig

__all__ = ["ArmState", "ArmedController", "Arming"]


class ArmState(enum.Enum):
    """Where the arming gate stands."""

    DISARMED = "disarmed"
    RAMPING = "ramping"
    ARMED = "armed"


class ArmedController(Controller):
    """The controller with the arming gate of the module docstring.

    ramp_s: seconds to cross the DBC's current range (0: no ramp, straight to the law's output);
    armed: start RAMPING (``--arm``) instead of DISARMED. ``arm()`` / ``disarm()`` may be called
    from any thread (a signal handler, the enable-frame listener); they take effect with the next
    output.
    """

    def __init__(self, config: ControllerConfig, contract: Contract, ramp_s: float,
                 armed: bool = False) -> None:
        super().__init__(config, contract)
        if not (math.isfinite(ramp_s) and ramp_s >= 0.0):
            raise ValueError(f"ramp_s must be a finite number of seconds >= 0, got {ramp_s!r}")
        p = self.law.params
        self.ramp_s = ramp_s
        per_sample = config.period_s / ramp_s if ramp_s > 0 else math.inf
        self.ramp_step1_a = (p.max1_a - p.min1_a) * per_sample  # A per sample, channel 1
        self.ramp_step2_a = (p.max2_a - p.min2_a) * per_sample
        self.arm_state = ArmState.RAMPING if armed else ArmState.DISARMED
        self._arm_request = threading.Event()
        self._disarm_request = threading.Event()
        self._last1 = self._fs1
        self._last2 = self._fs2
        self.sink: RecordSink | None = None
        self.transitions: list[tuple[int, ArmState]] = []

    def arm(self) -> None:
        """Request arming (thread-safe; a signal handler may call it)."""
        self._arm_request.set()

    def disarm(self) -> None:
        """Request disarming: back to the fail-safe currents with the next output (thread-safe)."""
        self._disarm_request.set()

    def on_sensor(self, reject: Reject, frame: Frame | None, t_rx_ns: int) -> ControlOutput | None:
        out = super().on_sensor(reject, frame, t_rx_ns)
        return None if out is None else self._gate(out)

    def on_timeout(self, t_ns: int) -> ControlOutput | None:
        out = super().on_timeout(t_ns)
        return None if out is None else self._gate(out)

    def _to(self, state: ArmState, t_ns: int, text: str) -> None:
        self.arm_state = state
        self.transitions.append((t_ns, state))
        if self.sink is not None:
            self.sink.event(t_ns, "warning" if state is ArmState.DISARMED else "info", "controller", text)

    def _gate(self, out: ControlOutput) -> ControlOutput:
        """Apply the arming gate to the core's output ``out`` (in place)."""
        if self._disarm_request.is_set():
            self._disarm_request.clear()
            if self.arm_state is not ArmState.DISARMED:
                self._to(ArmState.DISARMED, out.t_ns, "disarmed: fail-safe currents")
        if self._arm_request.is_set():
            self._arm_request.clear()
            if self.arm_state is ArmState.DISARMED:
                self._to(ArmState.RAMPING, out.t_ns,
                         f"armed: ramp to the law's output over {self.ramp_s:g} s")
        if out.mode is not DamperMode.ACTIVE:
            if out.mode is DamperMode.PASSIVE and self.arm_state is ArmState.ARMED:
                self.arm_state = ArmState.RAMPING  # after a fail-safe, ramp up again from it
            if out.mode is DamperMode.PASSIVE:
                self._last1, self._last2 = out.current1_a, out.current2_a
            return out
        if self.arm_state is ArmState.DISARMED:
            i1, i2 = self._fs1, self._fs2
            out.mode = DamperMode.PASSIVE
        elif self.arm_state is ArmState.RAMPING:
            t1, t2 = out.current1_a, out.current2_a
            s1, s2 = self.ramp_step1_a, self.ramp_step2_a
            i1 = t1 if abs(t1 - self._last1) <= s1 else self._last1 + math.copysign(s1, t1 - self._last1)
            i2 = t2 if abs(t2 - self._last2) <= s2 else self._last2 + math.copysign(s2, t2 - self._last2)
            if i1 == t1 and i2 == t2:
                self._to(ArmState.ARMED, out.t_ns, "ramp done: the law's output")
        else:
            self._last1, self._last2 = out.current1_a, out.current2_a
            return out
        out.current1_a, out.current2_a = i1, i2
        self._prev1, self._prev2 = i1, i2  # what the actuator holds: the estimator's u1 and the rate limit
        self._last1, self._last2 = i1, i2
        return out


class Arming:
    """The arming of one ``mrhil control`` run: the gated controller, SIGUSR1 and the enable frame.

    Build it with :meth:`from_settings`; :meth:`start` installs the SIGUSR1 handler (main thread)
    and the enable-frame listener (its own bus handle, receiving only that id, sending nothing);
    :meth:`stop` removes them.
    """

    def __init__(self, controller: ArmedController, settings: ArmingSettings) -> None:
        self.controller = controller
        self.settings = settings
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._old_handler: object = None
        self.enable_frames = 0

    @classmethod
    def from_settings(cls, settings: ArmingSettings, config: ControllerConfig, contract: Contract, *,
                      arm: bool = False) -> Arming | None:
        """None when arming is not used (no ``require_enable`` and no ``--arm``): the plain controller."""
        if not (settings.require_enable or arm):
            return None
        return cls(ArmedController(config, contract, settings.ramp_s, armed=arm), settings)

    def describe(self) -> str:
        c = self.controller
        state = "armed at start (--arm)" if c.arm_state is ArmState.RAMPING else (
            "DISARMED: fail-safe currents until SIGUSR1" + (
                f" or an enable frame on id {self.settings.enable_frame_id:#x}"
                if self.settings.enable_frame_id is not None else ""))
        return (f"arming: {state}; ramp {c.ramp_s:g} s over the DBC current range "
                f"({c.ramp_step1_a:g} / {c.ramp_step2_a:g} A per sample)")

    def start(self, bus: BusSettings, sink: RecordSink | None = None) -> None:
        """Install SIGUSR1 (main thread only) and, with an ``enable_frame_id``, the frame listener."""
        self.controller.sink = sink
        if threading.current_thread() is threading.main_thread():
            self._old_handler = signal.signal(signal.SIGUSR1, lambda *_: self.controller.arm())
        if self.settings.enable_frame_id is not None:
            from bridge.bus import open_bus

            fid = self.settings.enable_frame_id
            listener = open_bus(bus, can_filters=[{"can_id": fid, "can_mask": 0x7FF, "extended": False}])
            self._thread = threading.Thread(target=self._listen, args=(listener, fid), name="mrhil-arming",
                                            daemon=True)
            self._thread.start()

    def _listen(self, bus: object, fid: int) -> None:
        import bridge.bus as _bus

        try:
            while not self._stop.is_set():
                msg, _ = _bus.recv(bus, 0.1)  # type: ignore[arg-type]
                if msg is None or msg.arbitration_id != fid or msg.is_extended_id or not msg.data:
                    continue
                self.enable_frames += 1
                if msg.data[0] == 1:
                    self.controller.arm()
                elif msg.data[0] == 0:
                    self.controller.disarm()
        finally:
            bus.shutdown()  # type: ignore[attr-defined]

    def stop(self) -> None:
        """Remove the SIGUSR1 handler and stop the listener (waits up to 1 s)."""
        if self._old_handler is not None:
            signal.signal(signal.SIGUSR1, self._old_handler)  # type: ignore[arg-type]
            self._old_handler = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
