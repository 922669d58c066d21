"""Optional real-time settings for the control loop, each with a warning fallback.

* SCHED_FIFO at a priority (``os.sched_setscheduler(0, ...)``: on Linux pid 0 is the calling
  *thread*, so calling this from the loop's thread affects only that thread);
* CPU affinity (``os.sched_setaffinity(0, cpus)``, also per thread on Linux);
* ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes (process-wide);
* ``gc.freeze()`` + ``gc.disable()`` for the run (process-wide), undone by :meth:`RtGuard.restore`;
* ``sys.setswitchinterval`` (the GIL hand-off interval, process-wide), restored afterwards;
* a PM QoS CPU latency request (``/dev/cpu_dma_latency``, the interface cyclictest uses): the
  int32 written stays in force while the file is open, and closing it (:meth:`RtGuard.restore`,
  or the process ending) withdraws it.

Where a setting is not permitted (no CAP_SYS_NICE, RLIMIT_MEMLOCK, no such CPU, not Linux) it is
skipped and a warning string is collected and emitted with ``warnings.warn`` - never raised.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import sys
import warnings

from controller.config import RtOptions

_MCL_CURRENT = 1
_MCL_FUTURE = 2
CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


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
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opt.sched_fifo_priority))
                    self.applied.append(f"SCHED_FIFO:{opt.sched_fifo_priority}")
                except OSError as err:
                    self._old_policy = None
                    self._warn(f"cannot set SCHED_FIFO priority {opt.sched_fifo_priority}: {err} "
                               "(needs CAP_SYS_NICE or an rtprio limit); running SCHED_OTHER")
            else:
                self._warn("SCHED_FIFO is not supported on this platform")
        if opt.mlockall:
            name = ctypes.util.find_library("c")
            try:
                libc = ctypes.CDLL(name, use_errno=True)
                if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                    code = ctypes.get_errno()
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
                os.sched_setscheduler(0, self._old_policy[0], os.sched_param(self._old_policy[1]))
            except OSError:
                pass
            self._old_policy = None
        if self._old_affinity is not None:
            try:
                os.sched_setaffinity(0, self._old_affinity)
            except OSError:
                pass
            self._old_affinity = None


__all__ = ["RtGuard", "RtWarning"]
