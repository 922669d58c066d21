"""Host tests of ``mrhil vcan run`` (exit codes, cwd/env, timeout) and of the MRHIL_REQUIRE_VCAN switch.

The contract tests (exit codes, cwd/env, timeout, 127) run on whichever path ``mrhil vcan run`` takes
here: on a machine without kernel CAN they boot the User-Mode Linux VM (a few seconds each); where
vcan0 exists or can be made they run the command directly. Either way the command must see a real
vcan0. The tests of the VM itself (guest log, no VM left behind, zmm state, numba cache) pass
``--force-uml``, so they run in the VM wherever the UML kernel is installed, a CAN-capable host
included; they skip only where it cannot run (not installed, or inside a UML guest), and
``MRHIL_REQUIRE_UML=1`` makes that a failure (see tests/conftest.py).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import REQUIRE_AVX512_ENV, REQUIRE_GCC_ENV, REQUIRE_UML_ENV, in_uml_guest, require

from bridge.vcan import UmlConfig, plan

ROOT = Path(__file__).resolve().parent.parent
BOOT_AND_RUN_LIMIT_S = 240

# Exits with the code given in argv[1] after proving it can bind a CAN_RAW socket to vcan0.
PROBE = textwrap.dedent(
    """
    import os, socket, sys
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind(("vcan0",))
    s.close()
    print("vcan0 bound; cwd=" + os.getcwd() + "; token=" + os.environ.get("MRHIL_TEST_TOKEN", "<unset>"))
    sys.exit(int(sys.argv[1]))
    """
)


@pytest.fixture(scope="module")
def vcan_path() -> str:
    """The path ``mrhil vcan run`` takes here (existing | native | uml)."""
    chosen = plan()
    require(REQUIRE_UML_ENV, chosen.path != "unavailable", f"no way to provide vcan0 here: {chosen.reason}")
    return chosen.path


@pytest.fixture(scope="module")
def uml() -> str:
    """The UML kernel's version, for the tests that run ``mrhil vcan run --force-uml``."""
    guest = in_uml_guest()
    chosen = plan(UmlConfig(force_uml=True))
    require(REQUIRE_UML_ENV, not guest, "this already is a UML guest: no nested VM")
    require(REQUIRE_UML_ENV, chosen.path == "uml", f"the UML VM cannot run here: {chosen.reason}")
    assert chosen.uml_version is not None
    return chosen.uml_version


def vcan_run(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None,
             timeout: float = BOOT_AND_RUN_LIMIT_S) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bridge", "vcan", "run", *args],
        capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout,
    )


@pytest.mark.parametrize("code", [0, 1])
def test_exit_code_cwd_and_env_pass_through(vcan_path: str, tmp_path: Path, code: int) -> None:
    token = f"tok-{os.getpid()}-{code}"
    env = dict(os.environ, MRHIL_TEST_TOKEN=token)
    proc = vcan_run("--", sys.executable, "-c", PROBE, str(code), env=env, cwd=tmp_path)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert f"vcan0 bound; cwd={tmp_path}; token={token}" in proc.stdout, proc.stdout + proc.stderr


def test_guest_log_shows_kernel_and_interfaces(uml: str) -> None:
    proc = vcan_run("--force-uml", "--", sys.executable, "-c", "print('hello')")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "hello\n"  # only the command's output on stdout, no CR from the tty console
    assert f"mrhil-vcan: guest kernel {uml}" in proc.stderr
    assert "link/can" in proc.stderr and "vcan0" in proc.stderr
    assert "launch to command" in proc.stderr


def test_timeout_kills_the_command_and_exits_124(vcan_path: str) -> None:
    limit_s = 15
    code = "import time; print('started', flush=True); time.sleep(600)"
    t0 = time.monotonic()
    proc = vcan_run("--timeout", str(limit_s), "--", sys.executable, "-c", code)
    took = time.monotonic() - t0
    assert proc.returncode == 124, proc.stdout + proc.stderr
    assert "started" in proc.stdout, proc.stderr  # the command ran: it, not the boot, timed out
    assert f"timed out after {limit_s} s while the command ran" in proc.stderr
    assert took < limit_s + 30


def _processes_with(text: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text.encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def test_killing_mrhil_leaves_no_vm_behind(uml: str) -> None:
    code = "import time; print('started', flush=True); time.sleep(600)"
    proc = subprocess.Popen([sys.executable, "-m", "bridge", "vcan", "run", "--force-uml", "--",
                             sys.executable, "-c", code],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    try:
        assert proc.stdout.readline().strip() == "started"
        umid = f"umid=mrhil-{proc.pid}-"
        assert _processes_with(umid), "the VM should be running now"
    finally:
        proc.kill()  # SIGKILL: no cleanup code of ours runs
        proc.wait()
    deadline = time.monotonic() + 20
    while _processes_with(umid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_with(umid) == [], "UML processes outlived the killed mrhil"


def test_missing_command_in_guest_is_127(vcan_path: str) -> None:
    proc = vcan_run("--", "/nonexistent/mrhil-no-such-program")
    assert proc.returncode == 127, proc.stdout + proc.stderr


# Three threads of one guest process each hold a pattern in zmm16 and zmm1 (AVX-512 state) across
# 50 sched_yield syscalls; the guest switches threads inside one host process, so the shim must
# write back each thread's own registers (UML's prefix), not the last thread's.
ZMM_PROGRAM = r"""
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
static int check(uint64_t seed) {
    uint64_t in[8], hi16[8], lo[8];
    for (int k = 0; k < 8; k++) in[k] = seed * 0x9E3779B97F4A7C15ull + (uint64_t)k;
    __asm__ volatile(
        "vmovdqu64 (%[in]), %%zmm16\n\t" "vmovdqu64 (%[in]), %%zmm1\n\t"
        "mov $50, %%r12d\n" "1:\n\t" "mov $24, %%eax\n\t" "syscall\n\t"
        "mov $200000, %%r13d\n" "2:\n\t" "dec %%r13d\n\t" "jnz 2b\n\t" "dec %%r12d\n\t" "jnz 1b\n\t"
        "vmovdqu64 %%zmm16, (%[hi16])\n\t" "vmovdqu64 %%zmm1, (%[lo])\n\t"
        : : [in] "r"(in), [hi16] "r"(hi16), [lo] "r"(lo)
        : "rax", "rcx", "r11", "r12", "r13", "xmm1", "xmm16", "memory");
    return memcmp(in, hi16, sizeof in) != 0 || memcmp(in, lo, sizeof in) != 0;
}
static void *worker(void *arg) {
    long bad = 0;
    for (int i = 0; i < 20; i++) bad += check((uint64_t)(uintptr_t)arg);
    return (void *)bad;
}
int main(void) {
    pthread_t t[3];
    long total = 0;
    for (uintptr_t i = 0; i < 3; i++) pthread_create(&t[i], NULL, worker, (void *)(i + 1));
    for (int i = 0; i < 3; i++) { void *r; pthread_join(t[i], &r); total += (long)r; }
    printf("zmm mismatches: %ld of 60\n", total);
    return total != 0;
}
"""


def _cpu_flags() -> list[str]:
    return Path("/proc/cpuinfo").read_text().split()


def test_avx512_state_survives_guest_thread_switches(uml: str, tmp_path: Path) -> None:
    # only meaningful on an AVX-512 host: elsewhere the shim passes every call through
    require(REQUIRE_AVX512_ENV, "avx512f" in _cpu_flags(), "this CPU has no AVX-512 (avx512f)")
    gcc = shutil.which("gcc")
    require(REQUIRE_GCC_ENV, gcc is not None, "gcc is not installed (apt-get install gcc)")
    assert gcc is not None
    (tmp_path / "zmm.c").write_text(ZMM_PROGRAM)
    exe = tmp_path / "zmm"
    subprocess.run([gcc, "-O2", "-mavx512f", "-pthread", "-o", str(exe), str(tmp_path / "zmm.c")],
                   check=True, capture_output=True)
    native = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert native.stdout.strip() == "zmm mismatches: 0 of 60", native.stdout  # the program itself is sound
    proc = vcan_run("--force-uml", "--", str(exe))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.strip() == "zmm mismatches: 0 of 60"


def test_numba_cache_written_in_guest_is_reused(uml: str, tmp_path: Path) -> None:
    # The VM lane's tests use numba cache=True: the guest (root over hostfs) must write the cache
    # next to the source, and a later run must load it rather than recompile.
    script = tmp_path / "kernel.py"
    script.write_text(
        "import numba\n\n@numba.njit(cache=True)\ndef f(x):\n    return 3 * x + 1\n\nprint('f(4) =', f(4))\n"
    )
    first = vcan_run("--force-uml", "--", sys.executable, str(script), cwd=tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    assert "f(4) = 13" in first.stdout
    cached = sorted(p.suffix for p in (tmp_path / "__pycache__").iterdir())
    assert ".nbi" in cached and ".nbc" in cached, cached
    env = dict(os.environ, NUMBA_DEBUG_CACHE="1")
    second = vcan_run("--force-uml", "--", sys.executable, str(script), cwd=tmp_path, env=env)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "[cache] data loaded from" in second.stdout, second.stdout


def _run_tiny_vcan_suite(tmp_path: Path, require: bool) -> subprocess.CompletedProcess[str]:
    """Run pytest on a one-test vcan-marked suite under the project's real conftest.py."""
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    vcan: needs vcan0\n")
    (tmp_path / "test_tiny.py").write_text(
        "import pytest\n\n@pytest.mark.vcan\ndef test_needs_vcan():\n    assert True\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MRHIL_REQUIRE_VCAN"}
    env["MRHIL_VCAN_CHANNEL"] = "nonexistent0"
    env["PYTHONPATH"] = str(ROOT / "tests")  # the plugins conftest.py names (pytest_plugins)
    if require:
        env["MRHIL_REQUIRE_VCAN"] = "1"
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--color=no", "-rA", str(tmp_path)],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120,
    )


def test_require_flag_turns_missing_vcan_into_a_failure(tmp_path: Path) -> None:
    proc = _run_tiny_vcan_suite(tmp_path, require=True)
    assert proc.returncode == 1, proc.stdout
    assert "MRHIL_REQUIRE_VCAN=1 but vcan0 is not available" in proc.stdout
    assert "1 error" in proc.stdout or "1 failed" in proc.stdout


def test_without_the_flag_missing_vcan_skips(tmp_path: Path) -> None:
    proc = _run_tiny_vcan_suite(tmp_path, require=False)
    assert proc.returncode == 0, proc.stdout
    assert "1 skipped" in proc.stdout
    assert "vcan0 not available" in proc.stdout


def test_require_switch_turns_an_environment_skip_into_a_failure(tmp_path: Path) -> None:
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_tiny.py").write_text(
        "from conftest import require\n\n"
        "def test_needs_a_tool():\n    require('MRHIL_REQUIRE_TINY', False, 'the tiny tool is missing')\n"
    )
    runs = {}
    for value in (None, "1"):
        env = {k: v for k, v in os.environ.items() if k != "MRHIL_REQUIRE_TINY"}
        env["PYTHONPATH"] = str(ROOT / "tests")
        if value is not None:
            env["MRHIL_REQUIRE_TINY"] = value
        runs[value] = subprocess.run(
            [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--color=no", "-rA", str(tmp_path)],
            capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert runs[None].returncode == 0 and "1 skipped" in runs[None].stdout, runs[None].stdout
    assert "the tiny tool is missing (set MRHIL_REQUIRE_TINY=1 to make this a failure)" in runs[None].stdout
    assert runs["1"].returncode == 1 and "1 failed" in runs["1"].stdout, runs["1"].stdout
    assert "MRHIL_REQUIRE_TINY=1 but the tiny tool is missing" in runs["1"].stdout


def test_an_unexpected_vcan_probe_error_raises_instead_of_skipping(monkeypatch: pytest.MonkeyPatch) -> None:
    import socket

    from conftest import vcan_available

    def refused(*args: object) -> socket.socket:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(socket, "socket", refused)
    with pytest.raises(RuntimeError, match="unexpected error probing vcan0"):
        vcan_available("vcan0")
    absent = OSError(97, "Address family not supported by protocol")

    def no_af_can(*args: object) -> socket.socket:
        raise absent

    monkeypatch.setattr(socket, "socket", no_af_can)
    ok, reason = vcan_available("vcan0")  # an expected absence: (False, why)
    assert not ok and "Address family not supported" in reason
