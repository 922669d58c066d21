"""Real-time options: applied where permitted, a warning (never an exception) where not, undone after."""

from __future__ import annotations

import gc
import os
import sys
import threading
import warnings

import pytest

from controller.config import RtOptions
from controller.rt import RtGuard, RtWarning


def test_gc_and_switch_interval_applied_and_restored() -> None:
    old = sys.getswitchinterval()
    was = gc.isenabled()
    g = RtGuard(RtOptions(gc_freeze=True, switch_interval_s=1e-4)).apply()
    try:
        assert not gc.isenabled() and sys.getswitchinterval() == pytest.approx(1e-4)
        assert "gc frozen+disabled" in g.applied
    finally:
        g.restore()
    assert gc.isenabled() == was and sys.getswitchinterval() == pytest.approx(old)


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling API")
def test_sched_fifo_affinity_mlockall_fall_back_with_a_warning() -> None:
    result: dict[str, object] = {}

    def body() -> None:
        try:
            check()
        except BaseException as exc:  # an assertion in a thread must reach the test
            result["error"] = exc

    def check() -> None:  # in its own thread, as the loop does: policy/affinity are per thread
        cpu = min(os.sched_getaffinity(0))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            g = RtGuard(RtOptions(sched_fifo_priority=10, cpu_affinity=(cpu,), mlockall=True)).apply()
        try:
            # each setting either took effect or produced exactly one warning naming it
            for needle in ("SCHED_FIFO", "affinity", "mlockall"):
                applied = any(needle.lower() in a.lower() for a in g.applied)
                warned = any(needle.lower() in w.lower() for w in g.warnings)
                assert applied != warned, (needle, g.applied, g.warnings)
            assert len([c for c in caught if issubclass(c.category, RtWarning)]) == len(g.warnings)
            if any("SCHED_FIFO" in a for a in g.applied):
                assert os.sched_getscheduler(0) == os.SCHED_FIFO
        finally:
            g.restore()
            result["g"] = g

    th = threading.Thread(target=body)
    th.start()
    th.join()
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    assert "g" in result
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the test's own thread is untouched


def test_bad_rt_options_named() -> None:
    from controller.errors import ConfigError

    with pytest.raises(ConfigError, match="sched_fifo_priority"):
        RtOptions(sched_fifo_priority=0)
    with pytest.raises(ConfigError, match="cpu_affinity"):
        RtOptions(cpu_affinity=())
    with pytest.raises(ConfigError, match="switch_interval_s"):
        RtOptions(switch_interval_s=5.0)
