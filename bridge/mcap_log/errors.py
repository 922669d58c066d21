"""Exceptions of ``bridge.mcap_log``: opening, writing and reading MCAP logs.

``LogError`` and its subclasses sit under the ``bridge`` tree of :mod:`bridge.errors`::

    LogInitializationError(BridgeInitializationError, LogError)   cannot open/create/parse the file
    LogOperationError(BridgeOperationError, LogError)             an I/O error part-way
    LogTimeoutError(BridgeTimeoutError, LogError)                 the writer did not drain in time
"""

from __future__ import annotations

from bridge.errors import BridgeError, BridgeInitializationError, BridgeOperationError, BridgeTimeoutError


class LogError(BridgeError):
    """Base of every MCAP logging error; the message names the file."""


class LogInitializationError(BridgeInitializationError, LogError):
    """A log could not be opened or created (unwritable path, full disk, not an MCAP file)."""


class LogOperationError(BridgeOperationError, LogError):
    """Writing or reading a log failed part-way (I/O error, corrupt record)."""


class LogTimeoutError(BridgeTimeoutError, LogError):
    """The writer thread did not drain its queue in time when closing."""
