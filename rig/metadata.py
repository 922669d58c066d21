"""The MCAP metadata of a rig run: the one place where the rig writes q and the feedback gains.

Keys (record ``mrhil``; non-string values are stored as strict JSON by the Recorder (non-finite
numbers as null; never a Python repr), which also stamps
``software``, ``software_version`` and ``created_unix_ns`` on every log it writes, the rig's included):

* the controller that ran (the last segment's; vehicle mode: the only one), as
  ``controller.replay.config_metadata`` writes it for a mode-2 replay: ``controller`` (its whole
  ``ControllerConfig``), ``K1``, ``K2`` (feedback gains, 1/s^q) and ``q`` (its estimator order);
* ``segments``: name, sensor periods, K1 and K2 of each segment (the first corner's; ``corners``:
  ``{corner: {K1, K2}}`` every corner's - the only per-segment gains);
* ``corners`` (0 FL .. 3 RR), ``wheelbase_m`` and ``speed_mps`` (the rear roads' delay) and
  ``sensor_faults`` (the faults the plant injected, ``plant_sim.vehicle.SensorFault``);
* the plant model's physical parameters, SI: ``q1``, ``q2``, ``omega`` (rad/s), ``A0`` (m), ``m`` (kg),
  ``k1``, ``k2``, ``c1``, ``c2``; no gains (the plant model carries none);
* ``bus_settings``: the effective bus settings python-can got (``bridge.bus_settings.BusSettings``);
* the run and plant-node settings: ``command``, ``bus``, ``mode``, ``no_plant``, ``sensor_rate_hz``,
  ``h_s``, ``sensor_divisor``, ``actuator``, ``publish_velocity``, ``noise_m``, ``noise_mps``, ``seed``,
  ``delay_samples``;
* then ``HilConfig.metadata`` (the caller's own keys, which win).
"""

from __future__ import annotations

from dataclasses import asdict
from typing import TYPE_CHECKING, Any, cast

from bridge.strict_json import finite
from controller.replay import config_metadata
from rig.config import HilConfig, Segment, controller_config_for

if TYPE_CHECKING:
    from bridge.bus_settings import BusTarget

__all__ = ["MODEL_KEYS", "run_metadata"]

# the plant model's physical parameters recorded (SuspensionParams fields; its K1/K2 are not among them)
MODEL_KEYS = ("q1", "q2", "omega", "A0", "m", "k1", "k2", "c1", "c2")


def _bus_settings(spec: BusTarget) -> dict[str, Any]:
    """The effective bus settings of ``spec`` (interface, channel, bit rates, FD, own messages, rc
    files: never read)."""
    from bridge.bus import settings_of

    return settings_of(spec).effective()


def run_metadata(cfg: HilConfig, segments: list[Segment]) -> dict[str, Any]:
    """The metadata record of the run's MCAP (see the module docstring for the keys)."""
    p = cfg.plant
    params = p.params
    meta: dict[str, Any] = {
        "command": "mrhil hil", "bus": cfg.bus, "mode": cfg.mode, "no_plant": cfg.no_plant,
        "sensor_rate_hz": p.sensor_rate_hz, "h_s": p.h, "sensor_divisor": p.sensor_divisor,
        "actuator": asdict(p.actuator), "publish_velocity": p.publish_velocity,
        "noise_m": p.noise_m, "noise_mps": p.noise_mps, "seed": p.seed, "delay_samples": p.delay_samples,
        "segments": [{"name": s.name, "periods": s.periods, "K1": s.controller.K1, "K2": s.controller.K2,
                      "corners": {str(c.corner): {"K1": c.K1, "K2": c.K2} for c in s.corners}}
                     for s in segments],
        "corners": list(cfg.corners), "wheelbase_m": cfg.wheelbase_m, "speed_mps": cfg.speed_mps,
        "sensor_faults": [asdict(f) for f in cfg.faults],
    }
    # what controller.replay (mode 2) reads: the configuration of the (last) controller that ran
    ran = segments[-1].controller if segments else controller_config_for(cfg, cfg.controller)
    meta.update(config_metadata(ran))
    meta["bus_settings"] = _bus_settings(cfg.bus_target)  # what python-can got (bridge.bus_settings)
    if params is not None:
        for k in MODEL_KEYS:
            if hasattr(params, k):
                meta[k] = getattr(params, k)
    meta.update(cfg.metadata)
    # strict JSON in the log: a non-finite number is null (the controller's own "inf" settings are
    # already strings, see controller.replay.config_metadata)
    return cast("dict[str, Any]", finite(meta))
