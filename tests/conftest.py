"""Shared pytest fixtures and the switches that turn every environment skip into a failure.

The rule: a test may skip only because its *environment* lacks something it needs, and only through
:func:`require` (or the ``vcan`` marker, below). Each such need has a ``MRHIL_REQUIRE_*`` switch; set to
``1`` it turns the skip into a failure naming what is missing. ``./run.sh test`` sets every switch
its lane can satisfy, so CI runs 0 skipped tests and a missing tool can never pass as a skip.

==========================  ====================================================================  ========
switch                      what must be there                                                    CI lane
==========================  ====================================================================  ========
``MRHIL_REQUIRE_VCAN``      a CAN_RAW socket binds vcan0 (every ``vcan``-marked test)             vcan
``MRHIL_REQUIRE_UML``       ``mrhil vcan run``'s User-Mode Linux path can be used                 host
``MRHIL_REQUIRE_GCC``       gcc (the UML ptrace shim is compiled from C)                          host
``MRHIL_REQUIRE_AVX512``    the CPU has AVX-512 (the shim's per-thread zmm test)                  host [1]
``MRHIL_REQUIRE_ANALYSIS``  the ``analysis`` extra (Dask, matplotlib): :func:`import_or_require`  host
``MRHIL_REQUIRE_NETNS``     ``unshare -n`` makes a private network namespace (tests/netns)        host
``MRHIL_REQUIRE_RT``        root with SCHED_FIFO and mlockall permitted (:func:`rt_caps`)         host
==========================  ====================================================================  ========

[1] run.sh sets it where ``/proc/cpuinfo`` lists ``avx512f``: on a CPU without it the shim passes every
call through and the tested code path does not exist, so there is nothing the skip could hide.

Situations that are legitimately different are not skips at all:

* *vcan0 provided natively* (``mrhil vcan run`` would take the ``existing`` / ``native`` path). The tests
  of the VM itself (guest log, no VM left behind, zmm state) pass ``--force-uml``: they test the VM
  wherever the UML kernel is installed, so on a CAN-capable CI host they still run, in UML, and they
  depend only on ``MRHIL_REQUIRE_UML``. The tests of the user-facing contract (exit codes, cwd/env,
  timeout, exit 127) run on whichever path :func:`bridge.vcan.plan` picks, and pass on every path.
  The one case where the VM cannot run is *inside* a UML guest (no nested UML): :func:`in_uml_guest`
  detects it, and there the VM tests skip with ``MRHIL_REQUIRE_UML`` reporting it as a failure if set.
  CI never runs the host lane in the guest, so that skip cannot occur there.
* *Not privileged for real-time settings.* The real-time tests do not skip: without privileges they
  assert that each refused setting is reported (a warning naming it) and did not take effect;
  ``MRHIL_REQUIRE_RT=1`` makes "not privileged" itself a failure (CI runs as root).
* *No /dev/cpu_dma_latency* (the UML guest, some containers): the tests assert that the PM QoS
  request is reported as refused, naming the file.

* *Python 3.10* (no ``tomllib``): not an environment skip; ``tests/test_cli.py`` falls back to the
  ``tomli`` backport, as ``controller.config`` does.

Probes answer "present" or "absent" for the causes they expect (ENODEV, EAFNOSUPPORT, EPERM, ...) and
raise on anything else, so an unexpected error fails the test instead of turning into a skip.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import importlib
import os
import resource
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import pytest

from bridge.vcan.launcher import vcan_exists

pytest_plugins = ["matrix_plugin"]  # the fault/attack matrix (tests/matrix_plugin.py, issue #11)

REQUIRE_VCAN_ENV = "MRHIL_REQUIRE_VCAN"
REQUIRE_UML_ENV = "MRHIL_REQUIRE_UML"
REQUIRE_GCC_ENV = "MRHIL_REQUIRE_GCC"
REQUIRE_AVX512_ENV = "MRHIL_REQUIRE_AVX512"
REQUIRE_ANALYSIS_ENV = "MRHIL_REQUIRE_ANALYSIS"
REQUIRE_RT_ENV = "MRHIL_REQUIRE_RT"
VCAN_CHANNEL_ENV = "MRHIL_VCAN_CHANNEL"
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
CAP_IPC_LOCK = 14  # linux/capability.h

# errnos that mean "vcan0 is not there" (no AF_CAN in the kernel, no such interface), not a broken probe
_VCAN_ABSENT = {errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT, errno.ENODEV, errno.ENXIO, errno.EADDRNOTAVAIL}


def required(env_name: str) -> bool:
    """True if the switch ``env_name`` is set to ``1``."""
    return os.environ.get(env_name, "") == "1"


def require(env_name: str, condition: bool, reason: str) -> None:
    """Skip the calling test unless ``condition``; fail instead when ``env_name=1`` is set.

    ``reason`` says what is missing (it is shown in both cases).
    """
    if condition:
        return
    if required(env_name):
        pytest.fail(f"{env_name}=1 but {reason}", pytrace=False)
    pytest.skip(f"{reason} (set {env_name}=1 to make this a failure)")


def import_or_require(module: str, env_name: str, why: str) -> ModuleType:
    """Import ``module``; where it is not installed, :func:`require` (skip, or fail under ``env_name=1``).

    Only a missing ``module`` itself counts as absent: an import error inside it (a broken install, a
    missing dependency of it) propagates and fails the test.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name != module:
            raise
        require(env_name, False, f"{module} is not installed ({why})")
        raise  # not reached: require() skipped or failed


def vcan_channel() -> str:
    return os.environ.get(VCAN_CHANNEL_ENV, "vcan0")


def _vcan_absence_is_expected(channel: str) -> None:
    """Re-probe an absent ``channel``; raise RuntimeError if the cause is not an expected absence."""
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return
    try:
        with socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except OSError as err:
        if err.errno not in _VCAN_ABSENT:
            raise RuntimeError(f"unexpected error probing {channel}: {err!r}") from err


def vcan_available(channel: str | None = None) -> tuple[bool, str]:
    """Return (available, reason) for a SocketCAN raw socket bound to ``channel``.

    Raises RuntimeError when the probe fails for an unexpected reason (EPERM, EMFILE, ...).
    """
    name = channel or vcan_channel()
    ok, reason = vcan_exists(name)
    if not ok:
        _vcan_absence_is_expected(name)
    return ok, reason


def in_uml_guest() -> bool:
    """True inside a User-Mode Linux guest (``/proc/cpuinfo``: ``vendor_id : User Mode Linux``)."""
    try:
        return "User Mode Linux" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not any(item.get_closest_marker("vcan") for item in items):
        return
    ok, reason = vcan_available()
    if ok or required(REQUIRE_VCAN_ENV):
        return  # required-but-missing fails in pytest_runtest_setup
    for item in items:
        if item.get_closest_marker("vcan"):
            item.add_marker(pytest.mark.skip(reason=f"vcan0 not available: {reason} "
                                                    f"(set {REQUIRE_VCAN_ENV}=1 to make this a failure)"))


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan") is None or not required(REQUIRE_VCAN_ENV):
        return
    ok, reason = vcan_available()
    if not ok:
        pytest.fail(f"{REQUIRE_VCAN_ENV}=1 but vcan0 is not available: {reason}", pytrace=False)


# ----------------------------------------------------------------------------- real-time privileges
@dataclass(frozen=True)
class RtCaps:
    """What this process may do, probed without changing it (see :func:`probe_rt`).

    ``fifo``: a thread may take SCHED_FIFO at ``fifo_priority``; ``mlock``: mlockall of the whole
    process is permitted (CAP_IPC_LOCK, or an unlimited RLIMIT_MEMLOCK); ``qos``: the PM QoS device
    ``/dev/cpu_dma_latency`` exists and opens for writing; ``resume``: the per-CPU PM QoS resume
    latency file of every CPU the real-time profile holds (:func:`profile_resume_paths`) is writable.
    """

    root: bool
    fifo: bool
    fifo_priority: int
    mlock: bool
    qos: bool
    why_not: str
    resume: bool = False

    @property
    def privileged(self) -> bool:
        return self.root and self.fifo and self.mlock


def _fifo_permitted(priority: int) -> tuple[bool, str]:
    """Try SCHED_FIFO ``priority`` on a throwaway thread (the policy dies with it)."""
    if not hasattr(os, "sched_setscheduler"):
        return False, "no os.sched_setscheduler on this platform"
    out: dict[str, BaseException | None] = {}

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            out["err"] = None
        except BaseException as exc:  # handed to the caller, which raises what it does not expect
            out["err"] = exc

    th = threading.Thread(target=probe, name="rt-probe")
    th.start()
    th.join()
    err = out["err"]
    if err is None:
        return True, ""
    if isinstance(err, PermissionError):  # EPERM: no CAP_SYS_NICE / rtprio limit / RT budget
        return False, f"SCHED_FIFO {priority} refused: {err}"
    raise RuntimeError(f"unexpected error probing SCHED_FIFO {priority}: {err!r}") from err


def _cap_effective(bit: int) -> bool:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("CapEff:"):
            return bool(int(line.split()[1], 16) >> bit & 1)
    return False


def _qos_writable() -> tuple[bool, str]:
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except (FileNotFoundError, PermissionError) as err:
        return False, f"{CPU_DMA_LATENCY}: {err.strerror}"
    os.close(fd)  # opening adds a request at the default value; closing withdraws it
    return True, ""


def profile_resume_paths() -> list[str]:
    """The per-CPU resume latency files the real-time profile holds: its loop CPU's, or every CPU's
    of this process where it pins nothing (one CPU)."""
    from controller.rt import realtime_profile, resume_latency_paths

    return resume_latency_paths(realtime_profile())


def probe_rt(fifo_priority: int) -> RtCaps:
    """Probe the real-time privileges; raises RuntimeError on an unexpected probe error."""
    root = os.geteuid() == 0
    fifo, why_fifo = _fifo_permitted(fifo_priority)
    soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    mlock = (os.path.exists("/proc/self/status") and _cap_effective(CAP_IPC_LOCK)) or \
        soft == resource.RLIM_INFINITY
    qos, why_qos = _qos_writable()
    why = "; ".join(w for w in (
        "" if root else f"euid {os.geteuid()} is not root", why_fifo,
        "" if mlock else "no CAP_IPC_LOCK and a finite RLIMIT_MEMLOCK", why_qos) if w)
    resume = all(os.path.exists(p) and os.access(p, os.W_OK) for p in profile_resume_paths())
    return RtCaps(root, fifo, fifo_priority, mlock, qos, why, resume)


def rt_caps(fifo_priority: int) -> RtCaps:
    """:func:`probe_rt`, failing the test under ``MRHIL_REQUIRE_RT=1`` when not privileged."""
    caps = probe_rt(fifo_priority)
    if required(REQUIRE_RT_ENV) and not caps.privileged:
        pytest.fail(f"{REQUIRE_RT_ENV}=1 but this process is not privileged for real time: {caps.why_not}",
                    pytrace=False)
    return caps


def vm_locked_kib() -> int:
    """``VmLck`` of this process from ``/proc/self/status``, KiB (0 where absent)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    return 0


def munlockall() -> None:
    """Undo any mlockall of this process (RtGuard.restore leaves it in force: it is process-wide)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.munlockall() != 0:
        raise OSError(ctypes.get_errno(), "munlockall failed")


def qos_fds_open() -> int:
    """How many file descriptors of this process are open on ``/dev/cpu_dma_latency``.

    A PM QoS request lives exactly as long as its descriptor: this says whether *this* process holds
    one, which the aggregate target cannot (other processes may hold lower requests at any time).
    """
    count = 0
    for fd in Path("/proc/self/fd").iterdir():
        try:
            if os.readlink(fd) == CPU_DMA_LATENCY:
                count += 1
        except OSError:  # the descriptor closed while listing (the listing's own fd among them)
            continue
    return count


def cpu_latency_target_us() -> int | None:
    """The kernel's aggregate PM QoS CPU latency target (int32 us), or None without the device."""
    import struct

    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_RDONLY)
    except (FileNotFoundError, PermissionError):
        return None
    try:
        return struct.unpack("=i", os.read(fd, 4))[0]
    finally:
        os.close(fd)
