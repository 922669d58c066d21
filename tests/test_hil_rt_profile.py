"""``mrhil hil --rt``: the profile's settings, the merge with a config, and a run that applies them."""

from __future__ import annotations

import contextlib
import gc
import io
import json
import os
import threading
import uuid
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import pytest
from conftest import (
    cpu_latency_target_us,
    munlockall,
    profile_resume_paths,
    qos_fds_open,
    rt_caps,
    vm_locked_kib,
)

from bridge.cli import main
from controller.config import RtOptions
from controller.rt import profile_cpu
from rig.rt_profile import CONTROLLER_FIFO_PRIORITY, merge_rt, realtime_profile


def test_profile_settings() -> None:
    p = realtime_profile({0, 1, 2, 3})
    assert p.sched_fifo_priority == CONTROLLER_FIFO_PRIORITY and p.cpu_resume_latency_us == 0
    assert p.mlockall and p.gc_freeze and p.cpu_affinity == (3,)  # the highest CPU: 0 does the chores
    assert p.cpu_dma_latency_us is None  # not every idle CPU polling: only the loop's
    assert realtime_profile({2, 5}).cpu_affinity == (5,)
    one = realtime_profile({0})  # a single CPU: nothing to pin, its resume latency still held
    assert one.cpu_affinity is None and one.cpu_resume_latency_us == 0
    assert profile_cpu({7}) is None and profile_cpu({0, 1}) == 1
    assert realtime_profile() == realtime_profile(os.sched_getaffinity(0))


def test_explicit_settings_win_over_the_profile() -> None:
    p = realtime_profile({0, 1})
    merged = merge_rt(RtOptions(sched_fifo_priority=10, cpu_affinity=(0,), switch_interval_s=1e-4), p)
    assert merged.sched_fifo_priority == 10 and merged.cpu_affinity == (0,)
    assert merged.switch_interval_s == pytest.approx(1e-4)
    assert merged.cpu_resume_latency_us == 0 and merged.mlockall
    assert merge_rt(RtOptions(), p) == p


class Sampler:
    """Reads, every 10 ms while a run lasts, what the real-time profile put into effect in this process:
    the scheduling policy and priority of each thread (``/proc/self/task``, by native thread id),
    ``VmLck``, ``gc.get_freeze_count()``, the descriptors held on ``/dev/cpu_dma_latency``, the PM QoS
    CPU latency target, the FIFO threads' CPUs and the profile CPUs' resume latency."""

    def __init__(self, resume_paths: list[str]) -> None:
        self.resume_paths = resume_paths
        self.resume_values: set[str] = set()
        self.fifo_affinities: set[frozenset[int]] = set()
        self.fifo_priorities: set[int] = set()
        self.locked_kib = 0
        self.freeze_count = 0
        self.qos_targets: set[int | None] = set()
        self.qos_fds = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10.0)
        assert not self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            for entry in Path("/proc/self/task").iterdir():
                try:
                    if os.sched_getscheduler(int(entry.name)) == os.SCHED_FIFO:
                        self.fifo_priorities.add(os.sched_getparam(int(entry.name)).sched_priority)
                        self.fifo_affinities.add(frozenset(os.sched_getaffinity(int(entry.name))))
                except ProcessLookupError:  # the thread ended between listing and reading
                    continue
            self.locked_kib = max(self.locked_kib, vm_locked_kib())
            self.freeze_count = max(self.freeze_count, gc.get_freeze_count())
            self.qos_fds = max(self.qos_fds, qos_fds_open())  # before our own read opens one
            self.qos_targets.add(cpu_latency_target_us())
            for path in self.resume_paths:
                with contextlib.suppress(OSError):
                    self.resume_values.add(Path(path).read_text().strip())


def _setting(s: dict[str, Any], *needles: str) -> tuple[bool, list[str]]:
    """(applied, warnings) of the summary's ``rt`` block for the setting named by ``needles``;
    exactly one of "applied" and "reported as refused" must hold."""
    applied = any(n in a for a in s["rt"]["applied"] for n in needles)
    warned = [w for w in s["rt"]["warnings"] if any(n in w for n in needles)]
    assert applied != bool(warned), (needles, s["rt"])
    return applied, warned


def test_hil_rt_run_applies_or_reports_every_setting_and_leaves_this_thread_alone(tmp_path: Path) -> None:
    caps = rt_caps(CONTROLLER_FIFO_PRIORITY)
    policy = os.sched_getscheduler(0)
    affinity = os.sched_getaffinity(0)
    munlockall()
    assert vm_locked_kib() == 0  # baseline: nothing locked before the run
    frozen_before = gc.get_freeze_count()
    assert qos_fds_open() == 0
    paths = profile_resume_paths()
    resume_before = [Path(p).read_text().strip() if os.path.exists(p) else None for p in paths]
    buf = io.StringIO()
    try:
        with Sampler(paths) as seen, redirect_stdout(buf):
            rc = main(["hil", "--rt", "--mode", "realtime", "--bus", f"virtual:{uuid.uuid4().hex}",
                       "--before", "0", "--duration", "2", "--transient", "0.5", "--sensor-rate", "200",
                       "--record", str(tmp_path / "rt.mcap"), "--rerun", "none", "--json"])
    finally:
        munlockall()  # the profile's mlockall outlives the run (process-wide); do not keep it
    assert rc == 0
    s = json.loads(buf.getvalue())
    assert s["latency"]["samples"] > 0

    fifo, _ = _setting(s, "SCHED_FIFO")
    assert fifo == caps.fifo, (caps, s["rt"])
    cpu = profile_cpu()
    if fifo:  # the controller's loop thread, and only it, ran at SCHED_FIFO 80, on the profile's CPU
        assert f"SCHED_FIFO:{CONTROLLER_FIFO_PRIORITY}" in s["rt"]["applied"]
        assert seen.fifo_priorities == {CONTROLLER_FIFO_PRIORITY}, seen.fifo_priorities
        pinned = frozenset({cpu} if cpu is not None else affinity)
        assert seen.fifo_affinities == {pinned}, seen.fifo_affinities
    else:
        assert not seen.fifo_priorities
    if cpu is not None:
        assert f"affinity=[{cpu}]" in s["rt"]["applied"], s["rt"]
    mlock, _ = _setting(s, "mlockall")
    if caps.mlock:
        assert mlock, (caps, s["rt"])
    assert (seen.locked_kib > 0) == mlock, (seen.locked_kib, s["rt"])
    frozen, _ = _setting(s, "gc frozen")
    assert frozen and seen.freeze_count > frozen_before  # always permitted
    resume, refused = _setting(s, "cpu_resume_latency", "resume latency")
    assert resume == caps.resume, (caps, s["rt"])
    if resume:  # the loop's CPU polled (0 us, "n/a" in sysfs) during the run ...
        assert "n/a" in seen.resume_values, seen.resume_values
    else:  # e.g. not root, or no such file; the summary names it
        assert paths[0] in refused[0], refused
    # ... and got its old value back; the system-wide request is not the profile's any more
    assert [Path(p).read_text().strip() if os.path.exists(p) else None for p in paths] == resume_before
    assert seen.qos_fds == 0 and qos_fds_open() == 0
    assert gc.get_freeze_count() == frozen_before and gc.isenabled()
    assert os.sched_getscheduler(0) == policy  # FIFO was the controller thread's only
    assert os.sched_getaffinity(0) == affinity
