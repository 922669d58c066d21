"""The rig's exception tree: one root, :class:`RigError`, and a child per phase where it is raised.

* :class:`RigInitializationError`: a bad configuration, or a part (recorder, plant process,
  controller process) that could not be started;
* :class:`RigOperationError`: a part that failed while the run was going (plant, controller);
* :class:`RigTimeoutError`: a part that did not answer in time (a spawned process).

Messages name the part (bus, plant, controller, recorder) and the cause.
"""

from __future__ import annotations

__all__ = ["RigError", "RigInitializationError", "RigOperationError", "RigTimeoutError"]


class RigError(Exception):
    """The rig failed; the message names the part (bus, plant, controller, recorder) and the cause."""


class RigInitializationError(RigError):
    """A configuration was rejected, or a part of the rig could not be started."""


class RigOperationError(RigError):
    """A part of the rig failed during the run."""


class RigTimeoutError(RigError):
    """A part of the rig did not answer within its time budget (seconds named in the message)."""
