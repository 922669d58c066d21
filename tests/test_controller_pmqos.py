"""The per-CPU PM QoS resume latency the real-time profile holds on the loop's CPU (``controller.pmqos``).

The sysfs files are stood in for by files in a temporary folder (``path_template``), except in the
last test, which holds the real one of the profile's CPU where this process may write it and
otherwise checks that the refusal is reported, naming the file.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest
from conftest import profile_resume_paths, rt_caps

import controller.rt as rt
from controller.config import RtOptions, load_config
from controller.errors import ConfigError
from controller.pmqos import ResumeLatencyHold, sysfs_value
from controller.rt import RtGuard

ROOT = Path(__file__).resolve().parent.parent


def _files(tmp_path: Path, cpus: list[int], value: str = "0") -> str:
    template = str(tmp_path / "cpu{cpu}_resume")
    for cpu in cpus:
        Path(template.format(cpu=cpu)).write_text(value)
    return template


def _read(template: str, cpu: int) -> str:
    return Path(template.format(cpu=cpu)).read_text()


def test_zero_is_written_as_no_latency_and_the_old_values_come_back(tmp_path: Path) -> None:
    template = _files(tmp_path, [0, 1, 2])
    Path(template.format(cpu=2)).write_text("50")  # another limit already set there
    hold = ResumeLatencyHold([1, 2], 0, template).apply()
    try:
        assert hold.applied == "cpu_resume_latency=0us cpus [1, 2]" and hold.warnings == []
        assert (_read(template, 0), _read(template, 1), _read(template, 2)) == ("0", "n/a", "n/a")
        assert hold.guardian_pid is not None
    finally:
        hold.restore()
    assert (_read(template, 0), _read(template, 1), _read(template, 2)) == ("0", "0", "50")
    assert hold.guardian_pid is None


def test_a_limit_is_written_as_its_number() -> None:
    assert sysfs_value(0) == "n/a" and sysfs_value(20) == "20"


def test_a_cpu_without_the_file_is_a_warning_naming_it_and_the_others_are_held(tmp_path: Path) -> None:
    template = _files(tmp_path, [0])
    hold = ResumeLatencyHold([0, 5], 0, template).apply()
    try:
        assert hold.applied == "cpu_resume_latency=0us cpus [0]"
        assert len(hold.warnings) == 1 and "CPU 5" in hold.warnings[0]
        assert template.format(cpu=5) in hold.warnings[0]
    finally:
        hold.restore()
    assert _read(template, 0) == "0"
    nothing = ResumeLatencyHold([7], 0, template).apply()
    assert nothing.applied == "" and nothing.guardian_pid is None and len(nothing.warnings) == 1
    nothing.restore()


def test_a_value_read_but_refused_holds_nothing_and_lets_the_guardian_go() -> None:
    hold = ResumeLatencyHold([0], 0, "/proc/self/stat").apply()  # readable, never writable
    assert hold.applied == "" and hold.guardian_pid is None
    assert len(hold.warnings) == 1 and "/proc/self/stat" in hold.warnings[0]


def test_a_killed_holder_leaves_no_cpu_polling(tmp_path: Path) -> None:
    """A sysfs value outlives its writer: the guardian writes the old one back once the holder is
    gone, however it ended (here SIGKILL, which runs no handler)."""
    template = _files(tmp_path, [0, 1], value="0")
    code = textwrap.dedent(f"""
        import os, signal
        from controller.pmqos import ResumeLatencyHold
        hold = ResumeLatencyHold([0, 1], 0, {template!r}).apply()
        print(hold.guardian_pid, flush=True)
        input()  # until the test has seen the value held
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdin is not None
    guardian = int(proc.stdout.readline())
    assert _read(template, 0) == "n/a" and _read(template, 1) == "n/a"
    proc.stdin.write("\n")
    proc.stdin.flush()
    assert proc.wait(30) == -signal.SIGKILL
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and (_read(template, 0), _read(template, 1)) != ("0", "0"):
        time.sleep(0.02)
    assert (_read(template, 0), _read(template, 1)) == ("0", "0")
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and Path(f"/proc/{guardian}").exists():
        time.sleep(0.02)
    assert not Path(f"/proc/{guardian}").exists()  # and it is gone too


def test_the_guard_holds_it_on_the_loops_cpus_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cpus = sorted(os.sched_getaffinity(0))
    template = _files(tmp_path, cpus)
    monkeypatch.setattr(rt, "CPU_RESUME_LATENCY_PATH", template)
    before = os.sched_getaffinity(0)
    g = RtGuard(RtOptions(cpu_affinity=(cpus[-1],), cpu_resume_latency_us=0)).apply()
    try:
        assert f"cpu_resume_latency=0us cpus [{cpus[-1]}]" in g.applied and g.warnings == []
        assert [_read(template, c) for c in cpus] == ["0"] * (len(cpus) - 1) + ["n/a"]
    finally:
        g.restore()
    assert [_read(template, c) for c in cpus] == ["0"] * len(cpus) and os.sched_getaffinity(0) == before
    g = RtGuard(RtOptions(cpu_resume_latency_us=30)).apply()  # not pinned: every CPU it may run on
    try:
        assert [_read(template, c) for c in cpus] == ["30"] * len(cpus)
    finally:
        g.restore()
    assert [_read(template, c) for c in cpus] == ["0"] * len(cpus)


def test_a_refused_file_is_a_warning_and_the_rest_of_the_guard_goes_on(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rt, "CPU_RESUME_LATENCY_PATH", str(tmp_path / "none" / "cpu{cpu}"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = RtGuard(RtOptions(cpu_resume_latency_us=0, gc_freeze=True)).apply()
    g.restore()
    assert "gc frozen+disabled" in g.applied and not any("resume" in a for a in g.applied)
    assert g.warnings and all(str(tmp_path / "none") in w for w in g.warnings)
    assert any(issubclass(c.category, rt.RtWarning) for c in caught)


def test_the_option_is_validated_and_read_from_toml(tmp_path: Path) -> None:
    for bad in (-1, True, 2_000_000_001, 1.5):
        with pytest.raises(ConfigError, match="cpu_resume_latency_us"):
            RtOptions(cpu_resume_latency_us=bad)  # type: ignore[arg-type]
    path = tmp_path / "c.toml"
    path.write_text("[rt]\ncpu_resume_latency_us = 0\ncpu_affinity = [1]\n")
    cfg = load_config(path)
    assert cfg.rt.cpu_resume_latency_us == 0 and cfg.rt.cpu_affinity == (1,)


def test_the_real_file_of_the_profiles_cpu_is_held_then_restored_or_the_refusal_named() -> None:
    caps = rt_caps(rt.CONTROLLER_FIFO_PRIORITY)
    paths = profile_resume_paths()
    before = [Path(p).read_text().strip() if os.path.exists(p) else None for p in paths]
    cpu = rt.profile_cpu()
    opts = RtOptions(cpu_affinity=None if cpu is None else (cpu,), cpu_resume_latency_us=0)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        g = RtGuard(opts).apply()
    try:
        held = [a for a in g.applied if a.startswith("cpu_resume_latency=")]
        assert bool(held) == caps.resume, (caps, g.applied, g.warnings)
        if held:
            assert [Path(p).read_text().strip() for p in paths] == ["n/a"] * len(paths)
        else:
            assert g.warnings and paths[0] in g.warnings[0], g.warnings
    finally:
        g.restore()
    assert [Path(p).read_text().strip() if os.path.exists(p) else None for p in paths] == before
