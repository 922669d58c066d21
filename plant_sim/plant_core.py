"""The plant's deterministic core: SENSOR frame out, DAMPER_CMD frame in, one period stepped - no bus.

``PlantCore`` is to ``plant_sim.node`` what ``controller.core`` is to ``controller.loop``: the same
object runs on a bus (``plant_sim.node.PlantNode``) and directly in the rig's lockstep reference
(``rig.reference``). It uses simulated time only, never the wall clock. Per sensor period ``k``
(``T = divisor * h`` seconds, ``t_k = k * T``):

1. ``sensor_message()``: ``y_k`` (and optionally ``z_k``) of the plant state at ``t_k``, plus optional
   seeded Gaussian noise, delayed by ``delay_samples`` periods, quantised by the DBC through the
   bridge ``Encoder``; SENSOR frame with counter ``k mod contract.counter_modulo("SENSOR")``;
2. ``apply(msg)``: a DAMPER_CMD frame decoded (``Decoder``), judged by the damper ECU's command gate
   (``plant_sim.gate``: decoder verdict, expected mode, echo age, second sender) and, if the gate lets
   it through, held in the actuator model (``plant_sim.actuator``: DBC range, di/dt limit, lag);
3. ``advance()``: ``divisor`` internal steps of the online plant, each with the actuator's feedback
   terms ``(u1, u2)`` held over the step: ``D^q1 y = z - u1``,
   ``D^q2 z = road - A y - B y^3 - C z - D z^3 - u2``.

The plant takes its feedback only as the actuator's ``u1``/``u2``: the gains ``K1``/``K2`` belong to
the controller's configuration, and ``SuspensionPlant`` ignores those of its ``SuspensionParams``.

PLANT_STATUS vocabulary (``bridge.vocab``): :data:`FAULT_BAD_FRAME` (E2E_ERROR), :data:`FAULT_LATE_CMD`
(LOOP_OVERRUN), :data:`FAULT_CMD_TIMEOUT` (WATCHDOG), :data:`FAULT_DIVERGED` (DIVERGED),
:data:`FAULT_CONTESTED` (CONTESTED: a second sender on the command id); states READY (no command
yet), ACTIVE, FAIL_SAFE (PASSIVE / LISTEN_ONLY command, command timeout, contested) and STOPPED.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from bridge.codec import DamperCommandFrame, Decoder, Encoder
from bridge.vocab import Fault, NodeState
from plant_sim.actuator import Actuator
from plant_sim.gate import CommandGate, GateVerdict
from plant_sim.node_config import PlantConfig, PlantNodeOperationError

if TYPE_CHECKING:
    import can

    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink

__all__ = [
    "FAULT_BAD_FRAME",
    "FAULT_CMD_TIMEOUT",
    "FAULT_CONTESTED",
    "FAULT_DIVERGED",
    "FAULT_LATE_CMD",
    "STATE_ACTIVE",
    "STATE_FAIL_SAFE",
    "STATE_READY",
    "STATE_STOPPED",
    "PlantCore",
]

FAULT_BAD_FRAME = Fault.E2E_ERROR  # a rejected DAMPER_CMD frame since the last status
FAULT_LATE_CMD = Fault.LOOP_OVERRUN  # a missed command deadline since the last status
FAULT_CMD_TIMEOUT = Fault.WATCHDOG  # the actuator fell to fail-safe on the command timeout
FAULT_DIVERGED = Fault.DIVERGED  # plant state not finite
FAULT_CONTESTED = Fault.CONTESTED  # a second sender on the command id: the gate holds fail-safe
_APPLIED = GateVerdict.APPLIED
_FAIL_SAFE = GateVerdict.FAIL_SAFE
STATE_READY = NodeState.READY  # no command received yet
STATE_ACTIVE = NodeState.ACTIVE  # the actuator follows ACTIVE/TEST commands
STATE_FAIL_SAFE = NodeState.FAIL_SAFE  # fail-safe current (PASSIVE / LISTEN_ONLY command, or command timeout)
STATE_STOPPED = NodeState.STOPPED  # diverged or stopped


class PlantCore:
    """The plant node's discrete loop without a bus (deterministic; simulated time only).

    ``sensor_message()`` builds SENSOR frame ``k``; ``apply(msg)`` decodes a DAMPER_CMD frame and
    hands it to the actuator (returns the decoded frame or None); ``advance()`` steps one period.
    Raises PlantNodeInitializationError (or the model's initialization error) on a bad configuration.
    """

    def __init__(self, config: PlantConfig, contract: Contract) -> None:
        from plant_sim.model import SuspensionParams, SuspensionPlant

        self.config = config
        self.contract = contract
        self.params = config.params if config.params is not None else SuspensionParams()
        self.plant = SuspensionPlant(self.params, road=config.road, h=config.h, y0=config.y0, z0=config.z0,
                                     tol=config.tol)
        gains = (float(contract.actuator_gain(1)), float(contract.actuator_gain(2)))
        r1, r2 = contract.current_range(1), contract.current_range(2)
        ranges = ((float(r1[0]), float(r1[1])), (float(r2[0]), float(r2[1])))
        self.actuator = Actuator(config.actuator, gains, ranges, config.h,
                                 max_rate_a_per_s=config.gate.max_rate_a_per_s)
        self.encoder = Encoder(contract, corner=config.corner)
        self.decoder = Decoder(contract)
        self.cmd_id = contract.frame_id("DAMPER_CMD", corner=config.corner)
        self.counter_modulo = contract.counter_modulo("SENSOR")
        self.gate = CommandGate(config.gate, self.counter_modulo)  # CounterEcho carries SampleCounter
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
        counters start afresh (an E2E receiver re-synchronises after such a gap); the command gate
        forgets its conflict history too.
        """
        self.decoder.reset()
        self.gate.resync()

    def reject_counts(self) -> dict[str, int]:
        """Rejected DAMPER_CMD frames by reason name (over every controller of the run)."""
        out: dict[str, int] = {}
        for k, v in self.decoder.counts.items():
            name = k.name
            if name != "OK" and v:
                out[name] = out.get(name, 0) + int(v)
        return out

    def gate_counts(self) -> dict[str, int]:
        """The command gate's decisions by verdict name (``plant_sim.gate.GateVerdict``), non-zero only."""
        return {v.name: n for v, n in zip(GateVerdict, self.gate.counts, strict=True) if n}

    # -- the three phases of a period ---------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Simulated time of the current sample ``t_k = n * h`` (s)."""
        return self.plant.n * self.config.h

    @property
    def counter(self) -> int:
        """Counter carried by SENSOR frame ``k`` (``k`` modulo the DBC counter range)."""
        return self.k % self.counter_modulo

    def sensor_message(self) -> can.Message:
        """Sample the state at ``t_k`` and build SENSOR frame ``k`` (noise, delay, DBC quantisation)."""
        cfg = self.config
        self.gate.begin_period(self.counter)
        y, z = self.y, self.z
        if cfg.noise_m > 0.0:
            y += cfg.noise_m * float(self.rng.standard_normal())
        if cfg.noise_mps > 0.0:
            z += cfg.noise_mps * float(self.rng.standard_normal())
        self._delay.append((y, z))
        ys, zs = self._delay[0]
        return self.encoder.sensor(self.counter, ys, zs if cfg.publish_velocity else None)

    def apply(self, msg: can.Message) -> DamperCommandFrame | None:
        """Decode a DAMPER_CMD frame for this corner, let the command gate judge it and hold what it
        lets through in the actuator: the frame if it was applied (or a fail-safe request), else None.
        While the gate is contested every frame on the id keeps the actuator at the fail-safe current."""
        if msg.arbitration_id != self.cmd_id:
            return None
        reject, frame = self.decoder.decode(msg)
        cmd = frame if type(frame) is DamperCommandFrame else None
        gate = self.gate
        verdict = gate.check(reject, cmd)
        if verdict is _APPLIED and cmd is not None:
            self.actuator.command(self.t_s, cmd.current1_a, cmd.current2_a, True)
        elif verdict is _FAIL_SAFE or gate.contested:
            self.actuator.command(self.t_s, 0.0, 0.0, False)  # currents ignored: the fail-safe current
        if cmd is None or (verdict is not _APPLIED and verdict is not _FAIL_SAFE):
            return None
        self.last_echo = cmd.counter_echo
        return cmd

    def advance(self) -> None:
        """Step ``divisor`` internal steps with the actuator's feedback terms held over each step.

        Raises PlantNodeOperationError if the model fails (``diverged`` is then True); a non-finite
        state sets ``diverged`` without raising.
        """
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

    # -- status and recording -----------------------------------------------------------------
    @property
    def state(self) -> NodeState:
        """PLANT_STATUS state: STOPPED (diverged), READY (no command yet), FAIL_SAFE or ACTIVE."""
        if self.diverged:
            return STATE_STOPPED
        if self.actuator.last_cmd_t_s == -math.inf:
            return STATE_READY
        return STATE_FAIL_SAFE if self.actuator.fail_safe else STATE_ACTIVE

    @property
    def faults(self) -> Fault:
        """The core's own PLANT_STATUS fault bits: WATCHDOG (fail-safe after the command timeout),
        DIVERGED and CONTESTED (a second sender on the command id); the node adds what it saw on the
        bus (bad frames, late commands)."""
        act = self.actuator
        faults = Fault(0)
        timed_out = act.last_cmd_t_s > -math.inf and self.t_s - act.last_cmd_t_s > act.config.timeout_s
        if act.fail_safe and timed_out:
            faults |= FAULT_CMD_TIMEOUT
        if self.diverged:
            faults |= FAULT_DIVERGED
        if self.gate.contested:
            faults |= FAULT_CONTESTED
        return faults

    def record(self, recorder: RecordSink, t_ns: int) -> None:
        """Record the plant state after ``advance`` (``u``/currents: those of the last internal step).

        ``t_ns``: wall time (ns since the Unix epoch). The state's simulated time goes with it as
        ``sim_time_ns = n * round(h * 1e9)`` (integer ns: consecutive states are exactly
        ``divisor * round(h * 1e9)`` ns apart, the sensor period the rig's time base uses).
        """
        plant = self.plant
        act = self.actuator
        n = int(plant.n)
        recorder.plant_state(
            t_ns, step=n, y_m=self.y, z_mps=self.z, x_m=float(plant.x), road_m=float(plant.road_m),
            u1=act.u1, u2=act.u2, current1_a=act.current1_a, current2_a=act.current2_a,
            fail_safe=act.fail_safe, sim_time_ns=n * round(self.config.h * 1e9), corner=self.config.corner,
        )
