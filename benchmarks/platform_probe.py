"""A cyclictest-style probe of the platform, run beside a loop benchmark case.

A process that does nothing but wake every ``period_s`` (absolute schedule, ``time.sleep`` to the
next tick) at SCHED_FIFO 99 where permitted, and records how late each wake-up is. What it sees is
the floor the machine sets for any loop in it: a hypervisor that takes the vCPU away (steal), an
interrupt storm or a non-preemptible kernel section delays the probe as much as the controller. A
controller deadline miss in a period the probe was also more than one period late is the
platform's, not the controller's; the benchmark reports both counts.

    probe = PlatformProbe(1e-3); probe.start(); ...; result = probe.stop()
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["PlatformProbe", "ProbeResult"]

_PROBE_PRIORITY = 99


@dataclass(frozen=True)
class ProbeResult:
    """Wake-up lateness of the probe (us) and the periods it lost; ``policy`` what it ran at."""

    policy: str
    ticks: int
    late_p50_us: float
    late_p99_us: float
    late_max_us: float
    over_period: int  # wake-ups more than one period late
    span_s: float  # wall time the probe ran
    stall_windows_ns: list[tuple[int, int]]  # (start, end) wall ns of every such wake-up's delay

    def as_dict(self) -> dict[str, Any]:
        return {"policy": self.policy, "ticks": self.ticks, "late_p50_us": self.late_p50_us,
                "late_p99_us": self.late_p99_us, "late_max_us": self.late_max_us,
                "over_period": self.over_period, "stall_ms": self.stall_ms(), "span_s": self.span_s}

    def stall_ms(self) -> float:
        """Wall time covered by the probe's over-period delays, ms."""
        return sum(b - a for a, b in self.stall_windows_ns) / 1e6


def _probe_main(period_s: float, conn: Any, fifo: bool = True, cpus: tuple[int, ...] | None = None) -> None:
    policy = "SCHED_OTHER"
    if cpus:
        os.sched_setaffinity(0, set(cpus))
    if fifo:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(_PROBE_PRIORITY))
            policy = f"SCHED_FIFO:{_PROBE_PRIORITY}"
    if cpus:
        policy += f" cpus {sorted(os.sched_getaffinity(0))}"
    cap = 1 << 20
    late = np.zeros(cap, dtype=np.int64)
    due_wall = np.zeros(cap, dtype=np.int64)
    period_ns = int(period_s * 1e9)
    conn.send(("ready", policy))
    conn.recv()
    n = 0
    t0 = time.perf_counter_ns()
    wall0 = time.time_ns() - t0
    while not conn.poll() and n < cap:
        due = t0 + (n + 1) * period_ns
        delay = due - time.perf_counter_ns()
        if delay > 0:
            time.sleep(delay / 1e9)
        now = time.perf_counter_ns()
        late[n] = now - due
        due_wall[n] = wall0 + due
        n += 1
        if now - due > period_ns:  # skip the ticks that passed: one lateness per stall, as cyclictest
            t0 += ((now - due) // period_ns) * period_ns
    conn.send((policy, late[:n], due_wall[:n]))


class PlatformProbe:
    """The probe in its own process (see the module docstring); ``fifo=False`` keeps it at the
    default policy (a nice-0 task's wake-ups), ``cpus`` pins it."""

    def __init__(self, period_s: float, fifo: bool = True, cpus: tuple[int, ...] | None = None) -> None:
        self.period_s = float(period_s)
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_probe_main, args=(self.period_s, child, fifo, cpus), daemon=True)
        self.policy = ""

    def start(self) -> None:
        self._proc.start()
        if not self._conn.poll(60.0):
            raise RuntimeError("the platform probe did not start")
        self.policy = self._conn.recv()[1]
        self._conn.send("go")

    def kill(self) -> None:
        """End the probe process now (after :meth:`stop`, or instead of it when a case failed)."""
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join(5.0)

    def stop(self) -> ProbeResult:
        self._conn.send("stop")
        if not self._conn.poll(30.0):
            self._proc.kill()
            raise RuntimeError("the platform probe did not report")
        policy, late, due_wall = self._conn.recv()
        self._proc.join(5.0)
        period_ns = int(self.period_s * 1e9)
        over = late > period_ns
        windows = [(int(d), int(d + x)) for d, x in zip(due_wall[over], late[over], strict=True)]
        pct = np.percentile(late, [50.0, 99.0]) / 1e3 if late.size else [np.nan, np.nan]
        span = float(due_wall[-1] + late[-1] - due_wall[0]) / 1e9 + self.period_s if late.size else 0.0
        return ProbeResult(policy, int(late.size), float(pct[0]), float(pct[1]),
                           float(late.max()) / 1e3 if late.size else np.nan, int(over.sum()), span, windows)
