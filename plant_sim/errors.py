"""The one exception tree of ``plant_sim`` (issue #10).

Every error raised by the plant simulator derives from :class:`PlantSimError`, through one of three children
that say *when* it happened:

- :class:`PlantSimInitializationError` (also a ``ValueError``): bad arguments or configuration, raised before
  any work starts (orders ``q`` outside (0, 1], a non-positive step ``h``, a malformed road profile, ...).
- :class:`PlantSimOperationError` (also a ``RuntimeError``): something failed while running (a non-finite
  state, a failed worker, an unwritable result file, ...).
- :class:`PlantSimTimeoutError` (also a ``TimeoutError``): an operation ran out of time.

The sub-packages' own classes (``FdeError`` family, ``ModelError`` family, ``LyapunovError``, ...) keep their
names and their ``ValueError`` / ``RuntimeError`` bases and hang under these children.
"""

from __future__ import annotations

__all__ = [
    "PlantSimError",
    "PlantSimInitializationError",
    "PlantSimOperationError",
    "PlantSimTimeoutError",
]


class PlantSimError(Exception):
    """Root of every exception raised by ``plant_sim``."""


class PlantSimInitializationError(PlantSimError, ValueError):
    """Invalid arguments or configuration, detected before any work starts."""


class PlantSimOperationError(PlantSimError, RuntimeError):
    """A failure while an operation runs (simulation, analysis, node loop, result I/O)."""


class PlantSimTimeoutError(PlantSimOperationError, TimeoutError):
    """An operation of ``plant_sim`` ran out of time."""
