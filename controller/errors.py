"""The controller's exception tree (STANDARDS: Initialization / Operation / Timeout subclasses)."""

from __future__ import annotations


class ControllerError(Exception):
    """Base of every error raised by ``controller``."""


class ControllerInitializationError(ControllerError):
    """The controller could not be set up (bad configuration, contract mismatch, bus not opened)."""


class ConfigError(ControllerInitializationError):
    """A configuration key or value is invalid; the message names the key and the value."""


class ControllerOperationError(ControllerError):
    """A failure while running (an unrecoverable bus error, a replay that cannot be read)."""


class ControllerTimeoutError(ControllerOperationError):
    """An operation did not complete within its deadline."""


__all__ = [
    "ConfigError",
    "ControllerError",
    "ControllerInitializationError",
    "ControllerOperationError",
    "ControllerTimeoutError",
]
