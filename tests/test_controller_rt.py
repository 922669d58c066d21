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


def _current_cpu_latency_us() -> int | None:
    """The kernel's aggregate PM QoS CPU latency target, or None if it cannot be read here."""
    import struct

    from controller.rt import CPU_DMA_LATENCY_PATH

    try:
        fd = os.open(CPU_DMA_LATENCY_PATH, os.O_RDONLY)
    except OSError:
        return None
    try:
        return struct.unpack("=i", os.read(fd, 4))[0]
    finally:
        os.close(fd)


def test_cpu_latency_request_is_held_for_the_run_then_withdrawn() -> None:
    before = _current_cpu_latency_us()
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        g = RtGuard(RtOptions(cpu_dma_latency_us=1234)).apply()
    try:
        applied = "cpu_dma_latency=1234us" in g.applied
        warned = any("cpu_dma_latency" in w or "CPU latency" in w for w in g.warnings)
        assert applied != warned, (g.applied, g.warnings)
        if applied and before is not None:
            assert _current_cpu_latency_us() == min(before, 1234)  # in force while held
    finally:
        g.restore()
    if applied and before is not None:
        assert _current_cpu_latency_us() == before  # withdrawn by restore()


def test_cpu_latency_request_unavailable_is_a_warning_naming_the_file(tmp_path, monkeypatch) -> None:
    import controller.rt as rt

    missing = tmp_path / "no-such-qos-device"
    monkeypatch.setattr(rt, "CPU_DMA_LATENCY_PATH", str(missing))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = RtGuard(RtOptions(cpu_dma_latency_us=0)).apply()
    g.restore()
    assert not any("cpu_dma_latency" in a for a in g.applied)
    assert len(g.warnings) == 1 and str(missing) in g.warnings[0]
    assert any(issubclass(c.category, RtWarning) for c in caught)


def test_cpu_latency_option_validated_and_read_from_toml(tmp_path) -> None:
    from controller.config import load_config
    from controller.errors import ConfigError

    with pytest.raises(ConfigError, match="cpu_dma_latency_us"):
        RtOptions(cpu_dma_latency_us=-1)
    with pytest.raises(ConfigError, match="cpu_dma_latency_us"):
        RtOptions(cpu_dma_latency_us=True)  # type: ignore[arg-type]
    path = tmp_path / "c.toml"
    path.write_text("[rt]\ncpu_dma_latency_us = 0\n")
    assert load_config(path).rt.cpu_dma_latency_us == 0
