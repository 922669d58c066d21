"""``mrhil hil --rt``: the profile's settings, the merge with a config, and a run that applies them."""

from __future__ import annotations

import io
import json
import os
import uuid
from contextlib import redirect_stdout
from pathlib import Path

import pytest

from bridge.cli import main
from controller.config import RtOptions
from rig.rt_profile import CONTROLLER_FIFO_PRIORITY, merge_rt, realtime_profile


def test_profile_settings() -> None:
    p = realtime_profile()
    assert p.sched_fifo_priority == CONTROLLER_FIFO_PRIORITY and p.cpu_dma_latency_us == 0
    assert p.mlockall and p.gc_freeze and p.cpu_affinity is None


def test_explicit_settings_win_over_the_profile() -> None:
    p = realtime_profile()
    merged = merge_rt(RtOptions(sched_fifo_priority=10, cpu_affinity=(0,), switch_interval_s=1e-4), p)
    assert merged.sched_fifo_priority == 10 and merged.cpu_affinity == (0,)
    assert merged.switch_interval_s == pytest.approx(1e-4)
    assert merged.cpu_dma_latency_us == 0 and merged.mlockall
    assert merge_rt(RtOptions(), p) == p


def test_hil_rt_run_applies_or_reports_every_setting_and_leaves_this_thread_alone(tmp_path: Path) -> None:
    policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["hil", "--rt", "--mode", "realtime", "--bus", f"virtual:{uuid.uuid4().hex}",
                   "--before", "0", "--duration", "2", "--transient", "0.5", "--sensor-rate", "200",
                   "--record", str(tmp_path / "rt.mcap"), "--rerun", "none", "--json"])
    assert rc == 0
    s = json.loads(buf.getvalue())
    done = s["rt"]["applied"] + s["rt"]["warnings"]
    for needles in (("SCHED_FIFO",), ("mlockall",), ("gc frozen",), ("cpu_dma_latency", "CPU latency")):
        assert [t for t in done if any(n in t for n in needles)], (needles, s["rt"])  # applied, or why not
    assert s["latency"]["samples"] > 0
    if policy is not None:
        assert os.sched_getscheduler(0) == policy  # FIFO was the controller thread's only
