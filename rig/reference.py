"""The offline reference of the HIL loop: the same discrete loop as a lockstep run, with no bus.

Per sensor period ``k`` (see ``plant_sim.node`` and ``plant_sim.plant_core``):

    SENSOR bytes  = PlantCore.sensor_message()           (plant Encoder: DBC quantisation, E2E)
    (reject, f)   = controller Decoder.decode(SENSOR)     (the bytes a bus would carry)
    out           = Controller.on_sensor(reject, f, t)    (controller.core, the live loop's core)
    DAMPER bytes  = Controller.encode(out, controller Encoder)
    PlantCore.apply(DAMPER)                                (plant Decoder -> actuator model)
    PlantCore.advance()                                    (divisor internal steps, u held)

so the command computed from sample ``k`` acts over ``[t_k, t_{k+1})`` — the one-sample delay of the
lockstep rig. Segments (e.g. an uncontrolled then a controlled one) each use a fresh controller,
encoder and decoder, and the plant re-synchronises its command decoder, exactly as the rig does.
A lockstep HIL run must reproduce this bit for bit (``tests/test_hil_lockstep.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from plant_sim.node import PlantConfig
from plant_sim.plant_core import PlantCore

if TYPE_CHECKING:
    from bridge.contract import Contract
    from controller.config import ControllerConfig

__all__ = ["ReferenceResult", "run_reference"]


@dataclass
class ReferenceResult:
    """Everything the reference loop produced, one entry per period.

    sensor_data / command_data: payload bytes of every SENSOR and DAMPER_CMD frame (a period whose
    controller returned nothing has no command entry); steps, y_m, z_mps, x_m, u1, u2: the plant state
    after each period (what the rig records on ``/plant/state``).
    """

    sensor_data: list[bytes] = field(default_factory=list)
    command_data: list[bytes] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    y_m: list[float] = field(default_factory=list)
    z_mps: list[float] = field(default_factory=list)
    x_m: list[float] = field(default_factory=list)
    u1: list[float] = field(default_factory=list)
    u2: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, NDArray[np.float64]]:
        names = ("y_m", "z_mps", "x_m", "u1", "u2")
        return {k: np.asarray(getattr(self, k), dtype=np.float64) for k in names}


def run_reference(plant_config: PlantConfig, segments: Sequence[tuple[int, ControllerConfig]],
                  contract: Contract) -> ReferenceResult:
    """Run the discrete loop offline: ``segments`` is ``[(periods, ControllerConfig), ...]``.

    Raises whatever PlantCore / Controller raise on a bad configuration.
    """
    from bridge.codec import Decoder, Encoder
    from controller.core import Controller

    core = PlantCore(plant_config, contract)
    res = ReferenceResult()
    period_ns = round(plant_config.period_s * 1e9)
    for periods, ccfg in segments:
        ctl = Controller(ccfg, contract)
        enc = Encoder(contract, corner=ccfg.corner)
        dec = Decoder(contract)
        core.resync()
        for _ in range(int(periods)):
            t_ns = core.k * period_ns
            smsg = core.sensor_message()
            res.sensor_data.append(bytes(smsg.data))
            reject, frame = dec.decode(smsg)
            out = ctl.on_sensor(reject, frame, t_ns)
            if out is not None:
                cmsg = ctl.encode(out, enc)
                res.command_data.append(bytes(cmsg.data))
                core.apply(cmsg)
            core.advance()
            act = core.actuator
            res.steps.append(int(core.plant.n))
            res.y_m.append(core.y)
            res.z_mps.append(core.z)
            res.x_m.append(float(core.plant.x))
            res.u1.append(act.u1)
            res.u2.append(act.u2)
        ctl.finish(core.k * period_ns)
    return res
