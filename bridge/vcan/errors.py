"""Exceptions of :mod:`bridge.vcan`."""

from __future__ import annotations


class VcanError(Exception):
    """Base of every error raised by :mod:`bridge.vcan`; the message names the cause."""


class VcanInitializationError(VcanError):
    """No way to get a vcan0: UML, its modules or gcc (for the ptrace shim) are missing or broken."""


class VcanOperationError(VcanError):
    """The VM booted but failed while running: it panicked or did not report an exit code."""


class VcanTimeoutError(VcanError):
    """The command did not finish within the requested timeout (the VM was killed)."""
