"""Exceptions of ``bridge.mcap_log``: opening, writing and reading MCAP logs."""

from __future__ import annotations

try:  # share the bridge-wide base where it exists
    from bridge.errors import BridgeError as _Base
except ImportError:  # pragma: no cover - bridge.errors is written alongside this package
    _Base = Exception  # type: ignore[assignment,misc]


class LogError(_Base):  # type: ignore[misc,valid-type]
    """Base of every MCAP logging error; the message names the file."""


class LogInitializationError(LogError):
    """A log could not be opened or created (unwritable path, full disk, not an MCAP file)."""


class LogOperationError(LogError):
    """Writing or reading a log failed part-way (I/O error, corrupt record)."""


class LogTimeoutError(LogError):
    """The writer thread did not drain its queue in time when closing."""
