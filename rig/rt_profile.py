"""The rig's real-time profile (``mrhil hil --rt``): the settings the controller's loop thread gets.

The profile itself lives with the loop it tunes (``controller.rt.realtime_profile``: SCHED_FIFO 80,
``mlockall``, gc frozen for the run, a PM QoS CPU latency request of 0 us - idle CPUs poll instead of
halting while the run lasts); a deployment gets it by default
where it has the privileges (``controller.rt.service_rt``). Nothing is pinned: on the 2-vCPU machine
this was measured on, pinning the controller to one CPU and the plant, recorder and monitor to the
other gave a higher p99 (1 kHz, 20 s runs: 201 / 249 us pinned against 182 / 178 us unpinned), because
the scheduler can no longer put a woken thread on whichever CPU is free. Users with isolated cores
pin through the controller config's ``[rt] cpu_affinity``.

Settings given explicitly in the controller's ``[rt]`` table win over the profile's (see
:func:`merge_rt`). Each setting that the OS refuses falls back with a warning (``controller.rt``).
"""

from __future__ import annotations

from controller.rt import CONTROLLER_FIFO_PRIORITY, merge_rt, realtime_profile

__all__ = ["CONTROLLER_FIFO_PRIORITY", "merge_rt", "realtime_profile"]
