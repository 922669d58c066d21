"""Exception tree of :mod:`plant_sim.model`.

``ModelError`` is the root; ``ModelInitializationError`` (also ``ValueError``) covers invalid
parameters (:class:`ParameterError`) and invalid road definitions or data (:class:`RoadError`);
``ModelOperationError`` covers failures while simulating or saving (:class:`ResultIOError`).
"""

from __future__ import annotations


class ModelError(Exception):
    """Root of the suspension-model errors."""


class ModelInitializationError(ModelError, ValueError):
    """A model input is invalid; the message names the offending value."""


class ParameterError(ModelInitializationError):
    """A suspension parameter is invalid (not finite, m <= 0, q outside (0, 1], ...)."""


class RoadError(ModelInitializationError):
    """A road definition or a road data file is invalid (the message names the row/column or value)."""


class ModelOperationError(ModelError, RuntimeError):
    """Simulating or saving failed at run time."""


class ResultIOError(ModelOperationError, OSError):
    """A simulation result could not be written or read."""
