"""The rig's real-time profile (``mrhil hil --rt``): the settings the controller's loop thread gets.

The profile itself lives with the loop it tunes (``controller.rt.realtime_profile``: SCHED_FIFO 80,
``mlockall``, gc frozen for the run, the loop pinned to the highest CPU and that CPU's PM QoS resume
latency 0 us: it polls when idle, the other CPUs may halt); a deployment gets it by default where it
has the privileges (``controller.rt.service_rt``). The former profile held the system-wide
``/dev/cpu_dma_latency`` at 0 us, unpinned: on this project's 2-vCPU guest both idle vCPUs then
polled and the host took them away in ~10 ms slices (1 kHz, one corner: p99 163 us, 6 misses in
15 s, 120 ms steal; the per-CPU profile 106 us, 1 miss, 10 ms steal; four corners with the
recorder process: 0.23-1.1 % misses against 0-0.28 %, ``benchmarks/loop.py``).

Settings given explicitly in the controller's ``[rt]`` table win over the profile's (see
:func:`merge_rt`; an explicit ``cpu_affinity`` moves the polling CPU with the loop). Each setting
that the OS refuses falls back with a warning (``controller.rt``).
"""

from __future__ import annotations

from controller.rt import CONTROLLER_FIFO_PRIORITY, merge_rt, realtime_profile

__all__ = ["CONTROLLER_FIFO_PRIORITY", "merge_rt", "realtime_profile"]
