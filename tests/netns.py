"""Run a test (or any command) inside a private network namespace where only loopback exists.

Tests that need a bus shared between processes without kernel CAN use python-can's
``udp_multicast``; on the host its packets would leave through the default interface. Inside
``unshare -n`` the namespace has only ``lo`` (brought up, multicast on, 224.0.0.0/4 routed to it), so
no packet can leave loopback.

* :func:`inside` - True in such a namespace (``MRHIL_IN_NETNS=1`` *and* ``lo`` the only interface; the
  marker without the isolation is an error, never trusted);
* :func:`run_test_inside` - re-run one pytest node id inside a fresh namespace and fail with its
  output unless it passed; where ``unshare`` cannot create one, skip - or fail when
  ``MRHIL_REQUIRE_NETNS`` is set;
* ``python tests/netns.py CMD ARGS...`` - run any command inside one (e.g. the vcan suite over
  ``MRHIL_HIL_BUS=udp_multicast:...``).
"""

from __future__ import annotations

import os
import shlex
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
IN_NETNS_ENV = "MRHIL_IN_NETNS"
REQUIRE_NETNS_ENV = "MRHIL_REQUIRE_NETNS"
# inside the new namespace: loopback up, multicast on it, every multicast group routed to it
SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"

__all__ = ["inside", "netns_argv", "require_inside", "run_test_inside", "unavailable_reason"]


def _interfaces() -> list[str]:
    return sorted(name for _index, name in socket.if_nameindex())


def inside() -> bool:
    """True in a private namespace made by this module; raises RuntimeError if only the marker says so."""
    if os.environ.get(IN_NETNS_ENV) != "1":
        return False
    names = _interfaces()
    if names != ["lo"]:
        raise RuntimeError(f"{IN_NETNS_ENV}=1 but this network namespace has interfaces {names}, "
                           f"not only lo: refusing to send multicast here")
    return True


def require_inside(what: str) -> None:
    """Fail the calling test unless it runs inside a private namespace (``what`` names the traffic)."""
    if not inside():
        pytest.fail(f"{what} would leave loopback on this host: run it inside a private network "
                    f"namespace (python tests/netns.py ...)", pytrace=False)


def _unshare_prefix() -> list[str]:
    # as root a network namespace alone; otherwise inside a user namespace mapping us to root
    return ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-r", "-n"]


def unavailable_reason() -> str | None:
    """None if a private namespace with multicast on ``lo`` can be made here, else why not."""
    if shutil.which("unshare") is None:
        return "unshare (util-linux) is not installed"
    if shutil.which("ip") is None:
        return "ip (iproute2) is not installed"
    try:
        proc = subprocess.run([*_unshare_prefix(), "sh", "-c", SETUP], capture_output=True, text=True,
                              timeout=30)
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"unshare failed: {type(err).__name__}: {err}"
    if proc.returncode != 0:
        return f"unshare -n failed (rc {proc.returncode}): {(proc.stderr or proc.stdout).strip()}"
    return None


def netns_argv(argv: list[str]) -> list[str]:
    """``argv`` wrapped to run in a fresh private namespace (with the ``MRHIL_IN_NETNS`` marker)."""
    inner = f"{SETUP} && exec env {IN_NETNS_ENV}=1 {shlex.join(argv)}"
    return [*_unshare_prefix(), "sh", "-c", inner]


def run_test_inside(nodeid: str, timeout_s: float = 600.0) -> None:
    """Run pytest node ``nodeid`` (``tests/x.py::test_y``) in a fresh namespace; fail unless it passed.

    Skips where no namespace can be made, unless ``MRHIL_REQUIRE_NETNS`` is set (then fails).
    """
    why = unavailable_reason()
    if why is not None:
        if os.environ.get(REQUIRE_NETNS_ENV):
            pytest.fail(f"{REQUIRE_NETNS_ENV} is set but no private network namespace: {why}", pytrace=False)
        pytest.skip(f"no private network namespace here ({why}); set {REQUIRE_NETNS_ENV}=1 to fail instead")
    argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", nodeid]
    proc = subprocess.run(netns_argv(argv), cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    out = (proc.stdout + proc.stderr)[-6000:]
    assert proc.returncode == 0, f"{nodeid} failed inside the private network namespace:\n{out}"
    assert " passed" in proc.stdout and "skipped" not in proc.stdout, f"{nodeid} did not pass:\n{out}"


def main(argv: list[str]) -> int:
    """``python tests/netns.py CMD ARGS...``: run CMD inside a private namespace; its exit status."""
    if not argv:
        print("usage: python tests/netns.py CMD [ARGS...]", file=sys.stderr)
        return 2
    why = unavailable_reason()
    if why is not None:
        print(f"netns: {why}", file=sys.stderr)
        return 1
    return subprocess.run(netns_argv(argv), cwd=ROOT).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
