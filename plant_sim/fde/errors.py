"""Exception tree of :mod:`plant_sim.fde`.

``FdeError`` is the root. ``FdeInitializationError`` (also a ``ValueError``) is raised for bad
inputs before any step is taken; ``FdeOperationError`` for a failure while stepping (a missing
backend, an rhs that raises); ``FdeTimeoutError`` is reserved for wall-clock limits.
Divergence of the solution is *not* an exception: it is reported by ``FdeSolution.status``.
"""

from __future__ import annotations


class FdeError(Exception):
    """Root of the fractional-solver errors."""


class FdeInitializationError(FdeError, ValueError):
    """A solver input is invalid; the message names the offending value."""


class FdeOperationError(FdeError, RuntimeError):
    """The solver failed while running (not divergence, which is a status)."""


class FdeTimeoutError(FdeOperationError, TimeoutError):
    """A solver run exceeded a wall-clock limit."""
