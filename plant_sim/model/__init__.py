"""The suspension model of Eq. 12: parameters, rhs, roads, offline ``simulate`` and the online plant.

``SuspensionPlant`` (the constant-memory online plant, :mod:`plant_sim.model.plant`), ``pack_params`` and
``suspension_rhs`` are imported on first use. Errors: the ``ModelError`` family, under
:class:`plant_sim.errors.PlantSimError`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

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

if TYPE_CHECKING:
    from plant_sim.model.plant import SuspensionPlant
    from plant_sim.model.suspension import pack_params, suspension_rhs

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


#: Names served from a module that loads numba kernels, on first use (PEP 562), so this package stays light.
_LAZY = {
    "SuspensionPlant": "plant_sim.model.plant",
    "pack_params": "plant_sim.model.suspension",
    "suspension_rhs": "plant_sim.model.suspension",
}


def __getattr__(name: str) -> object:
    """Import a kernel-backed name on first use (PEP 562 lazy module attribute; no object forwarding)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'plant_sim.model' has no attribute {name!r}")
    value: object = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
