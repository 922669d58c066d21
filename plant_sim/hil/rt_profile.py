"""The rig's real-time profile (``mrhil hil --rt``): which settings go to which thread.

On a machine with CPUs ``c_0 < ... < c_n`` (this process's affinity):

* the controller's loop thread: SCHED_FIFO 80 pinned to ``c_n``, ``mlockall``, gc frozen, and a
  PM QoS CPU latency request of 0 us (idle CPUs poll instead of halting while the run lasts);
* everything else (the plant, the recorder's writer, the bus monitor, child processes): pinned to
  ``c_0 .. c_{n-1}``, policy unchanged, so none of it evicts the controller's caches or competes for
  its CPU.

With one CPU nothing is pinned. Settings given explicitly in the controller's ``[rt]`` table win
over the profile's (see :func:`merge_rt`). Each setting that the OS refuses falls back with a
warning (``controller.rt``).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

from controller.config import RtOptions

__all__ = ["CONTROLLER_FIFO_PRIORITY", "merge_rt", "realtime_profile"]

CONTROLLER_FIFO_PRIORITY = 80


def _available_cpus() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def realtime_profile(cpus: Sequence[int] | None = None) -> tuple[RtOptions, RtOptions]:
    """``(controller, rest)`` RtOptions of the profile for ``cpus`` (default: this process's CPUs)."""
    avail = sorted(set(cpus)) if cpus is not None else _available_cpus()
    if not avail:
        raise ValueError("realtime_profile: no CPUs given")
    pin = len(avail) >= 2
    controller = RtOptions(
        sched_fifo_priority=CONTROLLER_FIFO_PRIORITY,
        cpu_affinity=(avail[-1],) if pin else None,
        mlockall=True,
        gc_freeze=True,
        cpu_dma_latency_us=0,
    )
    rest = RtOptions(cpu_affinity=tuple(avail[:-1]) if pin else None)
    return controller, rest


def merge_rt(explicit: RtOptions, profile: RtOptions) -> RtOptions:
    """``explicit``'s settings where they differ from the defaults, else ``profile``'s."""
    default = RtOptions()
    values = {}
    for f in dataclasses.fields(RtOptions):
        mine = getattr(explicit, f.name)
        values[f.name] = mine if mine != getattr(default, f.name) else getattr(profile, f.name)
    return RtOptions(**values)
