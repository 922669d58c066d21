"""The suspension model of Eq. 12: parameters, rhs, roads, offline ``simulate`` and the online plant.

``SuspensionPlant`` (the constant-memory online plant, :mod:`plant_sim.model.plant`) is imported on
first use.
"""

from __future__ import annotations

from typing import Any

from plant_sim.model.errors import (
    ModelError,
    ModelInitializationError,
    ModelOperationError,
    ParameterError,
    ResultIOError,
    RoadError,
)
from plant_sim.model.params import SuspensionParams
from plant_sim.model.roads import BumpRoad, ChirpRoad, CsvRoad, Iso8608Road, Road, SineRoad, parse_road
from plant_sim.model.simulate import SimulationResult, simulate

__all__ = [
    "BumpRoad",
    "ChirpRoad",
    "CsvRoad",
    "Iso8608Road",
    "ModelError",
    "ModelInitializationError",
    "ModelOperationError",
    "ParameterError",
    "ResultIOError",
    "Road",
    "RoadError",
    "SimulationResult",
    "SineRoad",
    "SuspensionParams",
    "SuspensionPlant",
    "pack_params",
    "parse_road",
    "simulate",
    "suspension_rhs",
]


def __getattr__(name: str) -> Any:
    if name == "SuspensionPlant":
        from plant_sim.model.plant import SuspensionPlant

        return SuspensionPlant
    if name in ("pack_params", "suspension_rhs"):
        from plant_sim.model import suspension

        return getattr(suspension, name)
    raise AttributeError(f"module 'plant_sim.model' has no attribute {name!r}")
