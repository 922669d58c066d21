"""A real SocketCAN ``vcan0`` anywhere: natively where the kernel has one, else in User-Mode Linux.

``mrhil vcan run -- CMD`` (see :mod:`bridge.cli.vcan`) runs CMD with a working ``vcan0``:

* ``existing``: ``vcan0`` already exists on this machine, CMD runs directly;
* ``native``: ``modprobe vcan`` and ``ip link add dev vcan0 type vcan`` work here, CMD runs directly;
* ``uml``: the kernel has no CAN support, so CMD runs inside a User-Mode Linux 6.1 guest
  whose root file system is the host's own ``/`` (hostfs), with ``vcan0`` created from the
  UML package's own modules. See ``docs/ci-vcan.md``.
"""

from __future__ import annotations

from bridge.vcan.errors import (
    VcanError,
    VcanInitializationError,
    VcanOperationError,
    VcanTimeoutError,
)
from bridge.vcan.launcher import TIMEOUT_EXIT_CODE, Plan, UmlConfig, plan, run

__all__ = [
    "TIMEOUT_EXIT_CODE",
    "Plan",
    "UmlConfig",
    "VcanError",
    "VcanInitializationError",
    "VcanOperationError",
    "VcanTimeoutError",
    "plan",
    "run",
]
