"""Real-time options: applied where permitted, a warning (never an exception) where not, undone after.

Each test asserts what actually took effect, read back from the kernel or the interpreter: the
thread's scheduling policy and priority (by its native thread id), its CPU affinity, ``VmLck`` in
``/proc/self/status`` (mlockall), ``gc.get_freeze_count()``, and the PM QoS target read from
``/dev/cpu_dma_latency`` while the request is held. What is permitted comes from
:func:`conftest.rt_caps`: a permitted setting must be applied, a refused one must be reported (one
warning naming it) and must not have taken effect. ``MRHIL_REQUIRE_RT=1`` turns "not privileged" into
a failure (CI runs as root).
"""

from __future__ import annotations

import gc
import os
import sys
import threading
import warnings
from collections.abc import Iterator

import pytest
from conftest import cpu_latency_target_us, munlockall, qos_fds_open, rt_caps, vm_locked_kib

from controller.config import RtOptions
from controller.rt import RtGuard, RtWarning

FIFO_PRIORITY = 10


@pytest.fixture
def unlocked() -> Iterator[None]:
    """No mlockall in force before the test (a baseline of VmLck = 0) nor after it."""
    munlockall()
    assert vm_locked_kib() == 0
    yield
    munlockall()


def test_gc_and_switch_interval_applied_and_restored() -> None:
    old = sys.getswitchinterval()
    was = gc.isenabled()
    frozen_before = gc.get_freeze_count()
    g = RtGuard(RtOptions(gc_freeze=True, switch_interval_s=1e-4)).apply()
    try:
        assert not gc.isenabled() and sys.getswitchinterval() == pytest.approx(1e-4)
        assert "gc frozen+disabled" in g.applied and not g.warnings
        assert gc.get_freeze_count() > 0  # the objects alive at apply() sit in the permanent generation
    finally:
        g.restore()
    assert gc.isenabled() == was and sys.getswitchinterval() == pytest.approx(old)
    assert gc.get_freeze_count() == frozen_before  # unfrozen again


def _one(g: RtGuard, needle: str) -> tuple[bool, bool]:
    """(applied, warned) for the setting named ``needle``; exactly one of them must hold."""
    applied = any(needle.lower() in a.lower() for a in g.applied)
    warned = [w for w in g.warnings if needle.lower() in w.lower()]
    assert applied != bool(warned), (needle, g.applied, g.warnings)
    assert len(warned) <= 1, warned
    return applied, bool(warned)


def test_sched_fifo_affinity_mlockall_applied_when_permitted_reported_when_not(unlocked: None) -> None:
    caps = rt_caps(FIFO_PRIORITY)
    cpu = min(os.sched_getaffinity(0))
    applied_evt, checked_evt = threading.Event(), threading.Event()
    result: dict[str, object] = {}

    def body() -> None:  # in its own thread, as the loop does: policy/affinity are per thread
        try:
            result["tid"] = threading.get_native_id()
            result["before"] = (os.sched_getscheduler(0), os.sched_getaffinity(0))
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                g = RtGuard(RtOptions(sched_fifo_priority=FIFO_PRIORITY, cpu_affinity=(cpu,),
                                      mlockall=True)).apply()
            result["g"], result["caught"] = g, caught
            applied_evt.set()
            checked_evt.wait(30.0)  # the main thread reads this thread's settings by its native id
            g.restore()
            result["after"] = (os.sched_getscheduler(0), os.sched_getaffinity(0))
        except BaseException as exc:  # an error in a thread must reach the test
            result["error"] = exc
            applied_evt.set()

    th = threading.Thread(target=body)
    th.start()
    try:
        assert applied_evt.wait(30.0)
        if "error" in result:
            raise result["error"]  # type: ignore[misc]
        g, tid = result["g"], result["tid"]
        assert isinstance(g, RtGuard) and isinstance(tid, int)
        seen = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority, os.sched_getaffinity(tid))
        locked_kib = vm_locked_kib()
    finally:
        checked_evt.set()
        th.join(30.0)
    assert not th.is_alive()
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    caught = result["caught"]
    assert isinstance(caught, list)
    assert len([c for c in caught if issubclass(c.category, RtWarning)]) == len(g.warnings)

    fifo_applied, _ = _one(g, "SCHED_FIFO")
    assert fifo_applied == caps.fifo, (caps, g.applied, g.warnings)
    if fifo_applied:
        assert f"SCHED_FIFO:{FIFO_PRIORITY}" in g.applied
        assert seen[:2] == (os.SCHED_FIFO, FIFO_PRIORITY)  # the loop thread really runs FIFO 10
    else:
        assert seen[0] != os.SCHED_FIFO
    affinity_applied, _ = _one(g, "affinity")
    assert affinity_applied  # a thread may always narrow itself to a CPU it is allowed on
    assert seen[2] == {cpu}
    mlock_applied, _ = _one(g, "mlockall")
    if caps.mlock:
        assert mlock_applied, (caps, g.warnings)
    assert (locked_kib > 0) == mlock_applied, (locked_kib, g.applied, g.warnings)

    assert result["after"] == result["before"]  # restore() put policy and affinity back
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the test's own thread is untouched


def test_bad_rt_options_named() -> None:
    from controller.errors import ConfigError

    with pytest.raises(ConfigError, match="sched_fifo_priority"):
        RtOptions(sched_fifo_priority=0)
    with pytest.raises(ConfigError, match="cpu_affinity"):
        RtOptions(cpu_affinity=())
    with pytest.raises(ConfigError, match="switch_interval_s"):
        RtOptions(switch_interval_s=5.0)


def test_cpu_latency_request_is_held_for_the_run_then_withdrawn() -> None:
    caps = rt_caps(FIFO_PRIORITY)
    before = cpu_latency_target_us()
    assert qos_fds_open() == 0
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        g = RtGuard(RtOptions(cpu_dma_latency_us=1234)).apply()
    try:
        applied, _ = _one(g, "CPU latency") if g.warnings else _one(g, "cpu_dma_latency")
        assert applied == caps.qos, (caps, g.applied, g.warnings)
        if applied:
            assert g.applied == ["cpu_dma_latency=1234us"]
            assert before is not None and qos_fds_open() == 1  # this process holds the request ...
            target = cpu_latency_target_us()  # ... and it is in force: the aggregate target is the
            assert target is not None and target <= 1234  # minimum over every process's requests
        else:
            assert "/dev/cpu_dma_latency" in g.warnings[0]  # refused, naming the device
            assert qos_fds_open() == 0
    finally:
        g.restore()
    assert qos_fds_open() == 0  # withdrawn by restore() (its descriptor closed)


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


def test_rt_probe_fails_loudly_on_an_unexpected_error_and_require_rt_fails_unprivileged(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    def invalid(*args: object) -> None:
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(os, "sched_setscheduler", invalid)
    with pytest.raises(RuntimeError, match="unexpected error probing SCHED_FIFO"):
        rt_caps(FIFO_PRIORITY)

    def refused(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    monkeypatch.delenv("MRHIL_REQUIRE_RT", raising=False)
    caps = rt_caps(FIFO_PRIORITY)  # an expected refusal: reported, not raised
    assert not caps.fifo and not caps.privileged and "SCHED_FIFO 10 refused" in caps.why_not
    monkeypatch.setenv("MRHIL_REQUIRE_RT", "1")
    with pytest.raises(pytest.fail.Exception, match="MRHIL_REQUIRE_RT=1 but this process is not privileged"):
        rt_caps(FIFO_PRIORITY)
