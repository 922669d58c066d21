"""Exceptions of :mod:`bridge.vcan`, under the ``bridge`` tree (:mod:`bridge.errors`)."""

from __future__ import annotations

from bridge.errors import BridgeError, BridgeInitializationError, BridgeOperationError, BridgeTimeoutError


class VcanError(BridgeError):
    """Base of every error raised by :mod:`bridge.vcan`; the message names the cause."""


class VcanInitializationError(VcanError, BridgeInitializationError):
    """No way to get a vcan0: UML, its modules or gcc (for the ptrace shim) are missing or broken."""


class VcanOperationError(VcanError, BridgeOperationError):
    """The VM booted but failed while running: it panicked or did not report an exit code."""


class VcanTimeoutError(VcanError, BridgeTimeoutError):
    """The command did not finish within the requested timeout (the VM was killed)."""
