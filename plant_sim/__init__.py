"""mrhil plant_sim: the fractional-order quarter-car plant, its offline solvers and analyses, the plant node.

Sub-packages: :mod:`plant_sim.fde` (Caputo solvers), :mod:`plant_sim.model` (Eq. 12, roads, offline
``simulate``, the online ``SuspensionPlant``), :mod:`plant_sim.analysis` (classification, sweeps, the paper
report). Every error raised here derives from :class:`~plant_sim.errors.PlantSimError`. ``plant_sim`` never
imports ``controller`` or ``rig``: the HIL rig (``rig``) composes the plant and the controller.
"""

from plant_sim.errors import (
    PlantSimError,
    PlantSimInitializationError,
    PlantSimOperationError,
    PlantSimTimeoutError,
)

__all__ = ["PlantSimError", "PlantSimInitializationError", "PlantSimOperationError", "PlantSimTimeoutError"]
