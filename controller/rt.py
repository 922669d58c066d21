"""Optional real-time settings for the control loop, each with a warning fallback.

* SCHED_FIFO at a priority (``os.sched_setscheduler(0, ...)``: on Linux pid 0 is the calling
  *thread*, so calling this from the loop's thread affects only that thread);
* CPU affinity (``os.sched_setaffinity(0, cpus)``, also per thread on Linux);
* ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes (process-wide);
* ``gc.freeze()`` + ``gc.disable()`` for the run (process-wide), undone by :meth:`RtGuard.restore`;
* ``sys.setswitchinterval`` (the GIL hand-off interval, process-wide), restored afterwards;
* a PM QoS CPU latency request (``/dev/cpu_dma_latency``, the interface cyclictest uses): the
  int32 written stays in force while the file is open, and closing it (:meth:`RtGuard.restore`,
  or the process ending) withdraws it;
* a per-CPU PM QoS resume latency for the loop's CPUs only (:mod:`controller.pmqos`), restored
  by :meth:`RtGuard.restore` or, should the process die, by its guardian.

Where a setting is not permitted (no CAP_SYS_NICE, RLIMIT_MEMLOCK, no such CPU, not Linux) it is
skipped and a warning string is collected and emitted with ``warnings.warn`` - never raised.

The real-time profile (:func:`realtime_profile`: SCHED_FIFO 80, mlockall, gc frozen, the loop
pinned to the highest CPU and that CPU's resume latency 0 us) is what ``mrhil hil --rt`` gives the
loop and what a deployment (``mrhil control``, the systemd unit) gets *by default* where the process has the
privileges for it (:func:`service_rt`: root, CAP_SYS_NICE or an RLIMIT_RTPRIO that permits the
priority, :func:`rt_privileges`); without them it is reported as not applied and nothing fails.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import gc
import os
import struct
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

from controller.config import RtOptions
from controller.pmqos import CPU_RESUME_LATENCY_PATH, ResumeLatencyHold

_MCL_CURRENT = 1
_MCL_FUTURE = 2
CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


CONTROLLER_FIFO_PRIORITY = 80
_CAP_SYS_NICE = 23  # linux/capability.h


def profile_cpu(allowed: set[int] | None = None) -> int | None:
    """The CPU the real-time profile pins the loop to: the highest of ``allowed`` (this process's
    CPUs by default), since CPU 0 takes most of the housekeeping; None with a single CPU."""
    if allowed is None:
        allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    return max(allowed) if len(allowed) > 1 else None


def realtime_profile(allowed: set[int] | None = None) -> RtOptions:
    """The controller loop's RtOptions under the real-time profile (``--rt``, and a privileged
    service by default): SCHED_FIFO 80, mlockall, gc frozen, the loop pinned to
    :func:`profile_cpu` (the recorder process then runs on the others) and that CPU's PM QoS
    resume latency 0 (it polls when idle, the others may halt)."""
    cpu = profile_cpu(allowed)
    return RtOptions(sched_fifo_priority=CONTROLLER_FIFO_PRIORITY, mlockall=True, gc_freeze=True,
                     cpu_affinity=None if cpu is None else (cpu,), cpu_resume_latency_us=0)


def resume_latency_cpus(options: RtOptions) -> list[int]:
    """The CPUs whose resume latency ``options.cpu_resume_latency_us`` holds: ``cpu_affinity``,
    else those the calling thread may run on."""
    if options.cpu_affinity is not None:
        return sorted(options.cpu_affinity)
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def resume_latency_paths(options: RtOptions) -> list[str]:
    """The files :func:`resume_latency_cpus` names (what ``mrhil doctor`` checks)."""
    return [CPU_RESUME_LATENCY_PATH.format(cpu=c) for c in resume_latency_cpus(options)]


def merge_rt(explicit: RtOptions, profile: RtOptions) -> RtOptions:
    """``explicit``'s settings where they differ from the defaults, else ``profile``'s."""
    default = RtOptions()
    values = {}
    for f in dataclasses.fields(RtOptions):
        mine = getattr(explicit, f.name)
        values[f.name] = mine if mine != getattr(default, f.name) else getattr(profile, f.name)
    return RtOptions(**values)


@dataclass(frozen=True)
class RtPrivileges:
    """What this process may do for real time: ``root`` (effective uid 0), ``cap_sys_nice`` (in the
    effective capability set, ``/proc/self/status`` CapEff), ``rtprio_limit`` (RLIMIT_RTPRIO soft
    limit: the highest SCHED_FIFO priority allowed without the capability)."""

    root: bool
    cap_sys_nice: bool
    rtprio_limit: int

    def permits(self, priority: int = CONTROLLER_FIFO_PRIORITY) -> bool:
        """True when SCHED_FIFO at ``priority`` is allowed."""
        return self.root or self.cap_sys_nice or self.rtprio_limit >= priority

    def describe(self) -> str:
        return (f"root {'yes' if self.root else 'no'}, CAP_SYS_NICE {'yes' if self.cap_sys_nice else 'no'}, "
                f"RLIMIT_RTPRIO {self.rtprio_limit}")


def _cap_eff(status_path: str = "/proc/self/status") -> int:
    try:
        for line in Path(status_path).read_text().splitlines():
            if line.startswith("CapEff:"):
                return int(line.split()[1], 16)
    except (OSError, ValueError, IndexError):
        pass
    return 0


def rt_privileges() -> RtPrivileges:
    """This process's :class:`RtPrivileges` (Linux; elsewhere: none)."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
        limit = 99 if soft == resource.RLIM_INFINITY else int(soft)
    except (ImportError, AttributeError, OSError, ValueError):
        limit = 0
    geteuid = getattr(os, "geteuid", None)
    return RtPrivileges(root=geteuid is not None and geteuid() == 0,
                        cap_sys_nice=bool(_cap_eff() >> _CAP_SYS_NICE & 1), rtprio_limit=limit)


RT_MODES = ("auto", "on", "off")


@dataclass(frozen=True)
class RtDecision:
    """What :func:`service_rt` chose: the options to apply, whether the profile is in them, why."""

    options: RtOptions
    profile: bool
    reason: str

    def as_record(self) -> dict[str, object]:
        """The decision as a JSON-friendly dict (MCAP metadata, the start log line)."""
        return {"profile": self.profile, "reason": self.reason}


def service_rt(explicit: RtOptions, mode: str = "auto", privileges: RtPrivileges | None = None) -> RtDecision:
    """The real-time settings a service run gets: ``mode`` "auto" (the default) merges the
    :func:`realtime_profile` under ``explicit`` (its own settings win, :func:`merge_rt`) when the
    process has the privileges (:func:`rt_privileges`, or ``privileges`` given), else keeps
    ``explicit`` and says why; "on" merges it whatever the privileges (a refused setting is a
    warning at start); "off" keeps ``explicit``. Raises ValueError naming an unknown mode."""
    if mode not in RT_MODES:
        raise ValueError(f"real-time mode must be one of {', '.join(RT_MODES)}, got {mode!r}")
    if mode == "off":
        return RtDecision(explicit, False, "real-time profile off (--rt off)")
    priv = privileges if privileges is not None else rt_privileges()
    merged = merge_rt(explicit, realtime_profile())
    if mode == "on":
        return RtDecision(merged, True, f"real-time profile on (--rt on; {priv.describe()})")
    prio = merged.sched_fifo_priority or CONTROLLER_FIFO_PRIORITY
    if priv.permits(prio):
        return RtDecision(merged, True, f"real-time profile applied by default ({priv.describe()})")
    return RtDecision(explicit, False, f"real-time profile not applied: no privileges for SCHED_FIFO "
                                       f"{prio} ({priv.describe()}); running with the default settings")


def set_scheduler(policy: int, priority: int) -> None:
    """``sched_setscheduler`` of the calling thread (Linux: pid 0 is the thread); raises OSError.
    The one place the policy is set (a test fakes it here)."""
    os.sched_setscheduler(0, policy, os.sched_param(priority))


def lock_memory() -> int:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: 0, or the errno it failed with. Raises OSError /
    AttributeError where libc or mlockall is unavailable. The one place memory is locked."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    return 0 if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0 else ctypes.get_errno()


class ProcessPolicy:
    """Under the profile (``decision.profile``), the calling thread - the process's main thread,
    before the recorder's writer thread or process and the helper threads are started, which
    inherit it - at SCHED_FIFO at the loop's priority: what ``CPUSchedulingPolicy=fifo`` does for
    the systemd unit. Without it a SCHED_OTHER writer that holds the GIL the FIFO loop waits for is
    preempted by every ordinary process (priority inversion on the GIL: p99 37x the recorder-off one
    in ``benchmarks/loop.py --corners 4``, against 1.7x with the whole process at FIFO).

    :meth:`apply` never raises (a refusal is in :attr:`warning`); :meth:`restore` puts the old
    policy back (an in-process caller's thread is left as it was)."""

    def __init__(self, decision: RtDecision) -> None:
        self.decision = decision
        self.applied: str | None = None
        self.warning: str | None = None
        self._old: tuple[int, int] | None = None

    def apply(self) -> ProcessPolicy:
        prio = self.decision.options.sched_fifo_priority
        if not self.decision.profile or prio is None or not hasattr(os, "sched_setscheduler"):
            return self
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            set_scheduler(os.SCHED_FIFO, prio)
        except OSError as err:
            self.warning = f"cannot set SCHED_FIFO {prio} for the process's threads: {err}"
            return self
        self._old = old
        self.applied = f"process SCHED_FIFO:{prio}"
        return self

    def restore(self) -> None:
        if self._old is not None:
            with contextlib.suppress(OSError):
                set_scheduler(*self._old)
            self._old = None


class RtWarning(RuntimeWarning):
    """A real-time setting could not be applied."""


class RtGuard:
    """Apply :class:`RtOptions` in :meth:`apply` (in the loop's thread); :meth:`restore` undoes it."""

    def __init__(self, options: RtOptions) -> None:
        self.options = options
        self.warnings: list[str] = []
        self.applied: list[str] = []
        self._gc_was_enabled = gc.isenabled()
        self._old_policy: tuple[int, int] | None = None
        self._old_affinity: set[int] | None = None
        self._gc_frozen = False
        self._old_switch: float | None = None
        self._qos_fd: int | None = None
        self._resume: ResumeLatencyHold | None = None

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        warnings.warn(text, RtWarning, stacklevel=3)

    def apply(self) -> RtGuard:
        opt = self.options
        if opt.cpu_affinity is not None:
            if hasattr(os, "sched_setaffinity"):
                try:
                    self._old_affinity = os.sched_getaffinity(0)
                    os.sched_setaffinity(0, set(opt.cpu_affinity))
                    self.applied.append(f"affinity={sorted(opt.cpu_affinity)}")
                except OSError as err:
                    self._warn(f"cannot set CPU affinity {list(opt.cpu_affinity)}: {err}")
            else:
                self._warn("CPU affinity is not supported on this platform")
        if opt.sched_fifo_priority is not None:
            if hasattr(os, "sched_setscheduler"):
                try:
                    self._old_policy = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
                    set_scheduler(os.SCHED_FIFO, opt.sched_fifo_priority)
                    self.applied.append(f"SCHED_FIFO:{opt.sched_fifo_priority}")
                except OSError as err:
                    self._old_policy = None
                    self._warn(f"cannot set SCHED_FIFO priority {opt.sched_fifo_priority}: {err} "
                               "(needs CAP_SYS_NICE or an rtprio limit); running SCHED_OTHER")
            else:
                self._warn("SCHED_FIFO is not supported on this platform")
        if opt.mlockall:
            try:
                code = lock_memory()
                if code != 0:
                    self._warn(f"mlockall failed: {os.strerror(code)} (RLIMIT_MEMLOCK?); pages stay pageable")
                else:
                    self.applied.append("mlockall")
            except (OSError, AttributeError) as exc:
                self._warn(f"mlockall unavailable: {exc}")
        if opt.switch_interval_s is not None:
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(opt.switch_interval_s)
            self.applied.append(f"switchinterval={opt.switch_interval_s:g}s")
        if opt.cpu_dma_latency_us is not None:
            self._request_cpu_latency(opt.cpu_dma_latency_us)
        if opt.cpu_resume_latency_us is not None:
            hold = ResumeLatencyHold(resume_latency_cpus(opt), opt.cpu_resume_latency_us,
                                     CPU_RESUME_LATENCY_PATH).apply()
            for text in hold.warnings:
                self._warn(text)
            if hold.applied:
                self.applied.append(hold.applied)
                self._resume = hold
        if opt.gc_freeze:
            gc.collect()
            gc.freeze()
            gc.disable()
            self._gc_frozen = True
            self.applied.append("gc frozen+disabled")
        return self

    def _request_cpu_latency(self, latency_us: int) -> None:
        try:
            fd = os.open(CPU_DMA_LATENCY_PATH, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
        except OSError as err:
            self._warn(f"cannot request a CPU latency of {latency_us} us: {CPU_DMA_LATENCY_PATH}: "
                       f"{err.strerror or err}; idle CPUs may sleep deeply")
            return
        try:
            os.write(fd, struct.pack("=i", latency_us))
        except OSError as err:
            os.close(fd)
            self._warn(f"cannot request a CPU latency of {latency_us} us: write to "
                       f"{CPU_DMA_LATENCY_PATH}: {err.strerror or err}")
            return
        self._qos_fd = fd
        self.applied.append(f"cpu_dma_latency={latency_us}us")

    def restore(self) -> None:
        if self._resume is not None:
            self._resume.restore()
            self._resume = None
        if self._qos_fd is not None:
            try:
                os.close(self._qos_fd)
            except OSError:
                pass
            self._qos_fd = None
        if self._old_switch is not None:
            sys.setswitchinterval(self._old_switch)
            self._old_switch = None
        if self._gc_frozen:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
            self._gc_frozen = False
        if self._old_policy is not None:
            try:
                set_scheduler(self._old_policy[0], self._old_policy[1])
            except OSError:
                pass
            self._old_policy = None
        if self._old_affinity is not None:
            try:
                os.sched_setaffinity(0, self._old_affinity)
            except OSError:
                pass
            self._old_affinity = None


__all__ = ["CONTROLLER_FIFO_PRIORITY", "RT_MODES", "ProcessPolicy", "RtDecision",
           "RtGuard", "RtPrivileges", "RtWarning", "merge_rt", "profile_cpu", "realtime_profile",
           "resume_latency_cpus", "resume_latency_paths", "rt_privileges", "service_rt"]
