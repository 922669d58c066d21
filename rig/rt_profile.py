"""The rig's real-time profile (``mrhil hil --rt``): the settings the controller's loop thread gets.

SCHED_FIFO 80, ``mlockall``, gc frozen for the run, and a PM QoS CPU latency request of 0 us (idle
CPUs poll instead of halting while the run lasts). Nothing is pinned: on the 2-vCPU machine this
was measured on, pinning the controller to one CPU and the plant, recorder and monitor to the other
gave a higher p99 (1 kHz, 20 s runs: 201 / 249 us pinned against 182 / 178 us unpinned), because
the scheduler can no longer put a woken thread on whichever CPU is free. Users with isolated cores
pin through the controller config's ``[rt] cpu_affinity``.

Settings given explicitly in the controller's ``[rt]`` table win over the profile's (see
:func:`merge_rt`). Each setting that the OS refuses falls back with a warning (``controller.rt``).
"""

from __future__ import annotations

import dataclasses

from controller.config import RtOptions

__all__ = ["CONTROLLER_FIFO_PRIORITY", "merge_rt", "realtime_profile"]

CONTROLLER_FIFO_PRIORITY = 80


def realtime_profile() -> RtOptions:
    """The controller loop's RtOptions under ``--rt``."""
    return RtOptions(sched_fifo_priority=CONTROLLER_FIFO_PRIORITY, mlockall=True, gc_freeze=True,
                     cpu_dma_latency_us=0)


def merge_rt(explicit: RtOptions, profile: RtOptions) -> RtOptions:
    """``explicit``'s settings where they differ from the defaults, else ``profile``'s."""
    default = RtOptions()
    values = {}
    for f in dataclasses.fields(RtOptions):
        mine = getattr(explicit, f.name)
        values[f.name] = mine if mine != getattr(default, f.name) else getattr(profile, f.name)
    return RtOptions(**values)
