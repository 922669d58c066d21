"""Exception family of :mod:`plant_sim.fde`, under the package tree of :mod:`plant_sim.errors`.

``FdeError`` (a :class:`~plant_sim.errors.PlantSimError`) groups the solver's errors.
``FdeInitializationError`` (a :class:`~plant_sim.errors.PlantSimInitializationError`, so also a
``ValueError``) is raised for bad inputs before any step is taken; ``FdeOperationError`` (a
:class:`~plant_sim.errors.PlantSimOperationError`, so also a ``RuntimeError``) for a failure while
stepping (a missing backend, a diverged online step). Divergence of an offline solution is *not* an
exception: it is reported by ``FdeSolution.status``.
"""

from __future__ import annotations

from plant_sim.errors import PlantSimError, PlantSimInitializationError, PlantSimOperationError


class FdeError(PlantSimError):
    """Root of the fractional-solver errors."""


class FdeInitializationError(FdeError, PlantSimInitializationError):
    """A solver input is invalid; the message names the offending value."""


class FdeOperationError(FdeError, PlantSimOperationError):
    """The solver failed while running (not offline divergence, which is a status)."""
