"""The controller's exception tree: Initialization and Operation subclasses of :class:`ControllerError`.

There is no timeout class: a sensor timeout is a safety event (``controller.safety``), never raised.
"""

from __future__ import annotations


class ControllerError(Exception):
    """Base of every error raised by ``controller``."""


class ControllerInitializationError(ControllerError):
    """The controller could not be set up (bad configuration, contract mismatch, bus not opened)."""


class ConfigError(ControllerInitializationError):
    """A configuration key or value is invalid; the message names the key and the value."""


class ControllerOperationError(ControllerError):
    """A failure while running (an unrecoverable bus error, a replay that cannot be read)."""


__all__ = [
    "ConfigError",
    "ControllerError",
    "ControllerInitializationError",
    "ControllerOperationError",
]
