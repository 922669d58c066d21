"""Host tests of ``mrhil vcan run`` (exit codes, cwd/env, timeout) and of the MRHIL_REQUIRE_VCAN switch.

On a machine without kernel CAN these boot the User-Mode Linux VM (a few seconds each); where
vcan0 exists they run the command directly. Either way the command must see a real vcan0.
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

from bridge.vcan import plan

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
    chosen = plan()
    if chosen.path == "unavailable":
        pytest.skip(f"no way to provide vcan0 here: {chosen.reason}")
    return chosen.path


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


def test_guest_log_shows_kernel_and_interfaces(vcan_path: str) -> None:
    if vcan_path != "uml":
        pytest.skip(f"vcan0 is provided natively here ({vcan_path}): no guest log to check")
    proc = vcan_run("--", sys.executable, "-c", "print('hello')")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "hello\n"  # only the command's output on stdout, no CR from the tty console
    kernel = plan().uml_version
    assert f"mrhil-vcan: guest kernel {kernel}" in proc.stderr
    assert "link/can" in proc.stderr and "vcan0" in proc.stderr
    assert "launch to command" in proc.stderr


def test_timeout_kills_the_command_and_exits_124(vcan_path: str) -> None:
    limit_s = 25
    code = "import time; print('started', flush=True); time.sleep(600)"
    t0 = time.monotonic()
    proc = vcan_run("--timeout", str(limit_s), "--", sys.executable, "-c", code)
    took = time.monotonic() - t0
    assert proc.returncode == 124, proc.stdout + proc.stderr
    assert "started" in proc.stdout, proc.stderr  # the command ran: it, not the boot, timed out
    assert f"timed out after {limit_s} s while the command ran" in proc.stderr
    assert took < limit_s + 30


def test_missing_command_in_guest_is_127(vcan_path: str) -> None:
    proc = vcan_run("--", "/nonexistent/mrhil-no-such-program")
    assert proc.returncode == 127, proc.stdout + proc.stderr


def _run_tiny_vcan_suite(tmp_path: Path, require: bool) -> subprocess.CompletedProcess[str]:
    """Run pytest on a one-test vcan-marked suite under the project's real conftest.py."""
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    vcan: needs vcan0\n")
    (tmp_path / "test_tiny.py").write_text(
        "import pytest\n\n@pytest.mark.vcan\ndef test_needs_vcan():\n    assert True\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MRHIL_REQUIRE_VCAN"}
    env["MRHIL_VCAN_CHANNEL"] = "nonexistent0"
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
