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
it. A hold output (a sensor timeout or a rejected frame: the core repeats the currents it holds,
``z_source = "hold"``) repeats the ramp's current and never ends the ramp: only the law's own output
reached is ``ramp done``. ``disarm()`` (the enable frame with ``data[0] = 0``) returns to DISARMED.
Listen-only outputs pass unchanged (nothing is sent anyway). The core's held currents (``u1_applied``
of the velocity estimate, the law's rate-limit reference) are the gated ones: what the actuator
really holds.

The node state in CTRL_STATUS is the safety machine's; a disarmed command is told apart by its
mode (PASSIVE) and by the recorded events (``corner FL: armed``, ``ramp done``, ``disarmed``).

Corners: a loop serving 1 to 4 corners (``controller.loop.ControlLoop``) gets one gate per corner
(:class:`Arming` holds one :class:`ArmedController` per served corner, in the loop's order). Each
corner ramps on its own: its own fail-safe currents, its own ``r_c`` (its law's current range), its
own state. A corner whose core goes fail-safe during its ramp commands its fail-safe current at once
and ramps again from it when it recovers; the other corners' gates never see it. ``--arm``, SIGUSR1
and the enable frame arm every served corner; an enable frame with a second byte ``data[1] != 0``
arms (or disarms) only the corners whose bit is set (bit c: corner c, 0 FL ... 3 RR).
"""

from __future__ import annotations

import enum
import math
import signal
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING

from bridge.vocab import DamperMode
from controller.core import Controller, ControlOutput
from controller.corners import corner_name

if TYPE_CHECKING:
    import can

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
            self.sink.event(t_ns, "warning" if state is ArmState.DISARMED else "info", "controller",
                            f"corner {corner_name(self.config.corner)}: {text}")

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
                self._to(ArmState.RAMPING, out.t_ns, "fail-safe: the return ramps from the fail-safe current")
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
            if i1 == t1 and i2 == t2 and out.z_source != "hold":  # a hold (timeout, bad frame) repeats
                self._to(ArmState.ARMED, out.t_ns, "ramp done: the law's output")  # the ramp: not done
        else:
            self._last1, self._last2 = out.current1_a, out.current2_a
            return out
        out.current1_a, out.current2_a = i1, i2
        self._prev1, self._prev2 = i1, i2  # what the actuator holds: the estimator's u1 and the rate limit
        self._last1, self._last2 = i1, i2
        return out


class Arming:
    """The arming of one ``mrhil control`` run: a gated controller per served corner, SIGUSR1 and the
    enable frame.

    ``controllers``: one :class:`ArmedController` per corner, in the loop's corner order (give them to
    ``ControlLoop(controller=arming.controllers)``); ``controller``: the first one. Build it with
    :meth:`from_settings`; :meth:`start` installs the SIGUSR1 handler (main thread) and the
    enable-frame listener (its own bus handle, receiving only that id, sending nothing); :meth:`stop`
    removes them. ``enable_frames``: enable frames received; ``ignored_frames``: those with an unknown
    ``data[0]`` or a corner mask that names no served corner.
    """

    def __init__(self, controllers: ArmedController | Sequence[ArmedController],
                 settings: ArmingSettings) -> None:
        ctls = (controllers,) if isinstance(controllers, ArmedController) else tuple(controllers)
        if not 1 <= len(ctls) <= 4:
            raise ValueError(f"arming serves 1 to 4 corners, got {len(ctls)} controllers")
        corners = [c.config.corner for c in ctls]
        if len(set(corners)) != len(corners):
            raise ValueError(f"arming: corners must be distinct, got {[corner_name(c) for c in corners]!r}")
        self.controllers = ctls
        self.controller = ctls[0]
        self.settings = settings
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._old_handler: object = None
        self.enable_frames = 0
        self.ignored_frames = 0

    @classmethod
    def from_settings(cls, settings: ArmingSettings, config: ControllerConfig | Sequence[ControllerConfig],
                      contract: Contract, *, arm: bool = False) -> Arming | None:
        """None when arming is not used (no ``require_enable`` and no ``--arm``): the plain controllers.
        ``config``: the served corners' configurations (one, or one per corner in the loop's order);
        each corner gets its own gate with ``settings.ramp_s``. Raises ValueError for a bad ``ramp_s``
        or a corner given twice."""
        if not (settings.require_enable or arm):
            return None
        cfgs = (config,) if not isinstance(config, Sequence) else tuple(config)
        return cls([ArmedController(c, contract, settings.ramp_s, armed=arm) for c in cfgs], settings)

    @property
    def corners(self) -> tuple[str, ...]:
        """The served corners' names (``FL`` ...), in the loop's order."""
        return tuple(corner_name(c.config.corner) for c in self.controllers)

    def states(self) -> dict[str, ArmState]:
        """Each corner's gate state, by corner name."""
        return {corner_name(c.config.corner): c.arm_state for c in self.controllers}

    def arm(self, mask: int = 0) -> None:
        """Arm the corners whose bit is set in ``mask`` (bit c: corner c; 0: every served corner)."""
        for c in self._selected(mask):
            c.arm()

    def disarm(self, mask: int = 0) -> None:
        """Disarm the corners of ``mask`` (as :meth:`arm`): fail-safe currents with their next output."""
        for c in self._selected(mask):
            c.disarm()

    def _selected(self, mask: int) -> tuple[ArmedController, ...]:
        if not mask:
            return self.controllers
        return tuple(c for c in self.controllers if mask >> c.config.corner & 1)

    def describe(self) -> str:
        c = self.controller
        state = "armed at start (--arm)" if c.arm_state is ArmState.RAMPING else (
            "DISARMED: fail-safe currents until SIGUSR1" + (
                f" or an enable frame on id {self.settings.enable_frame_id:#x}"
                if self.settings.enable_frame_id is not None else ""))
        corners = "" if len(self.controllers) == 1 else (
            f"corners {','.join(self.corners)}, each its own ramp; ")
        return (f"arming: {corners}{state}; ramp {c.ramp_s:g} s over the DBC current range "
                f"({c.ramp_step1_a:g} / {c.ramp_step2_a:g} A per sample)")

    def start(self, bus: BusSettings, sink: RecordSink | None = None) -> None:
        """Install SIGUSR1 (main thread only) and, with an ``enable_frame_id``, the frame listener."""
        for c in self.controllers:
            c.sink = sink
        if threading.current_thread() is threading.main_thread():
            self._old_handler = signal.signal(signal.SIGUSR1, lambda *_: self.arm())
        if self.settings.enable_frame_id is not None:
            from bridge.bus import open_bus

            fid = self.settings.enable_frame_id
            listener = open_bus(bus, can_filters=[{"can_id": fid, "can_mask": 0x7FF, "extended": False}])
            self._thread = threading.Thread(target=self._listen, args=(listener, fid), name="mrhil-arming",
                                            daemon=True)
            self._thread.start()

    def on_enable_frame(self, data: bytes) -> bool:
        """Act on an enable frame's payload: ``data[0]`` 1 arms, 0 disarms; ``data[1]`` (optional, 0:
        every corner) the corner mask. False (counted in ``ignored_frames``) for another ``data[0]``
        or a mask naming no served corner."""
        self.enable_frames += 1
        mask = data[1] if len(data) > 1 else 0
        if data[0] not in (0, 1) or (mask and not self._selected(mask)):
            self.ignored_frames += 1
            return False
        (self.arm if data[0] == 1 else self.disarm)(mask)
        return True

    def _listen(self, bus: can.BusABC, fid: int) -> None:
        import bridge.bus as _bus

        try:
            while not self._stop.is_set():
                msg, event = _bus.recv(bus, 0.1)
                if event is not None:  # link lost (the bus reopens itself after an unplug): no spin
                    self._stop.wait(0.05)
                if msg is None or msg.arbitration_id != fid or msg.is_extended_id or not msg.data:
                    continue
                self.on_enable_frame(bytes(msg.data))
        finally:
            bus.shutdown()

    def stop(self) -> None:
        """Remove the SIGUSR1 handler and stop the listener (waits up to 1 s)."""
        if self._old_handler is not None:
            signal.signal(signal.SIGUSR1, self._old_handler)  # type: ignore[arg-type]
            self._old_handler = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
