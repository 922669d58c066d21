"""The ``bridge`` exception tree.

Every error ``bridge`` raises on purpose derives from :class:`BridgeError`, split the way
python-can splits its own (initialization, operation, timeout)::

    BridgeError
    ├── BridgeInitializationError      something could not be set up: fix the input and retry
    │   ├── ContractError              the DBC (or its vocabulary), an ID override or an option is invalid
    │   └── BusInitializationError     a bus spec is malformed or the driver refused to open it
    │       └── BusSpecError           the bus spec string itself is malformed (also a ValueError)
    ├── BridgeOperationError           something failed while running
    │   └── EncodeError                a value cannot be encoded (NaN/inf, wrong type); also a ValueError
    └── BridgeTimeoutError             an operation ran out of time

Bus trouble while running is not raised: :mod:`bridge.bus` returns it as typed ``BusEvent`` values.

Driver errors are wrapped with ``raise ... from err`` so the original cause stays attached.
Other ``bridge`` sub-packages (recording, replay) subclass the three middle classes.
"""

from __future__ import annotations

__all__ = [
    "BridgeError",
    "BridgeInitializationError",
    "BridgeOperationError",
    "BridgeTimeoutError",
    "BusInitializationError",
    "BusSpecError",
    "ContractError",
    "EncodeError",
]


class BridgeError(Exception):
    """Base class of every error raised on purpose by ``bridge``."""


class BridgeInitializationError(BridgeError):
    """Something could not be set up (bad input, missing driver, unreadable file)."""


class BridgeOperationError(BridgeError):
    """Something failed while running."""


class BridgeTimeoutError(BridgeError, TimeoutError):
    """An operation ran out of time."""


class ContractError(BridgeInitializationError):
    """The CAN contract (DBC file, ID overrides, options) is invalid; the message names the culprit."""


class BusInitializationError(BridgeInitializationError):
    """A bus spec is malformed, or python-can could not open the bus it names."""


class BusSpecError(BusInitializationError, ValueError):
    """A bus spec string is malformed (a usage error: the CLI exits 2)."""

    exit_code = 2


class EncodeError(BridgeOperationError, ValueError):
    """A value cannot be encoded into a frame (NaN, infinity, wrong type); the message names it.

    ``reject`` holds the :class:`bridge.codec.Reject` member that the encoder counted.
    """

    def __init__(self, message: str, reject: object = None) -> None:
        super().__init__(message)
        self.reject = reject
