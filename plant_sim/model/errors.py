"""Exception family of :mod:`plant_sim.model`, under the package tree of :mod:`plant_sim.errors`.

``ModelError`` (a :class:`~plant_sim.errors.PlantSimError`) groups the model's errors.
``ModelInitializationError`` (a :class:`~plant_sim.errors.PlantSimInitializationError`, so also a
``ValueError``) covers invalid parameters (:class:`ParameterError`) and invalid road definitions or
data (:class:`RoadError`); ``ModelOperationError`` (a :class:`~plant_sim.errors.PlantSimOperationError`,
so also a ``RuntimeError``) covers failures while simulating or saving (:class:`ResultIOError`).
"""

from __future__ import annotations

from plant_sim.errors import PlantSimError, PlantSimInitializationError, PlantSimOperationError


class ModelError(PlantSimError):
    """Root of the suspension-model errors."""


class ModelInitializationError(ModelError, PlantSimInitializationError):
    """A model input is invalid; the message names the offending value."""


class ParameterError(ModelInitializationError):
    """A suspension parameter is invalid (not finite, m <= 0, q outside (0, 1], ...)."""


class RoadError(ModelInitializationError):
    """A road definition or a road data file is invalid (the message names the row/column or value)."""


class ModelOperationError(ModelError, PlantSimOperationError):
    """Simulating or saving failed at run time."""


class ResultIOError(ModelOperationError, OSError):
    """A simulation result could not be written or read."""
