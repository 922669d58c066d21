"""Unit tests of bridge.vcan's parts that need no VM: console splitting, guest exec, shim build, config."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REQUIRE_GCC_ENV, require

from bridge.vcan import UmlConfig, VcanInitializationError
from bridge.vcan import shim as shim_mod
from bridge.vcan.launcher import _Console

GUEST_EXEC = Path(__file__).resolve().parent.parent / "bridge" / "vcan" / "guest_exec.py"


def feed(lines: list[bytes], verbose: bool = False) -> tuple[bytes, str, _Console]:
    out, log = io.BytesIO(), io.StringIO()
    console = _Console(out, log, verbose, t_launch=0.0)
    for line in lines:
        console.feed(line)
    return out.getvalue(), log.getvalue(), console


def test_console_splits_boot_log_guest_info_and_command_output() -> None:
    out, log, console = feed([
        b"Linux version 6.1.176\r\n",
        b"@@mrhil-vcan:guest-ready@@\r\n",
        b"mrhil-vcan: guest kernel 6.1.176\r\n",
        b"@@mrhil-vcan:exec@@ 123\n",
        b"line one\r\n",
        b"\x1b[1mbytes \xff kept\x1b[0m\n",
        b"no newline at end@@mrhil-vcan:done@@ 0\n",
        b"sysrq: Power Off\n",
    ])
    assert out == b"line one\n\x1b[1mbytes \xff kept\x1b[0m\nno newline at end"
    assert "mrhil-vcan: guest kernel 6.1.176" in log
    assert "Linux version" not in log and "sysrq" not in log  # kernel chatter only with verbose
    assert console.launch_to_command_s is not None
    assert console.tail[0] == "Linux version 6.1.176"


def test_console_verbose_shows_kernel_log_and_records_guest_errors() -> None:
    out, log, console = feed([
        b"Linux version 6.1.176\n",
        b"@@mrhil-vcan:guest-ready@@\n",
        b"@@mrhil-vcan:guest-error@@ modprobe -d /run/x vcan failed\n",
    ], verbose=True)
    assert out == b""
    assert "[uml] Linux version 6.1.176" in log
    assert console.guest_error == "modprobe -d /run/x vcan failed"
    assert console.launch_to_command_s is None


def run_guest_exec(tmp_path: Path, argv: list[str]) -> tuple[int, str]:
    (tmp_path / "spec.json").write_text(json.dumps({"argv": argv, "env": {"PATH": "/usr/bin:/bin",
                                                                         "TOKEN": "t-42"},
                                                    "cwd": str(tmp_path)}))
    proc = subprocess.run([sys.executable, "-I", "-S", str(GUEST_EXEC), str(tmp_path)],
                          capture_output=True, text=True, timeout=60)
    rc_file = int((tmp_path / "rc").read_text())
    assert proc.returncode == rc_file
    assert f"@@mrhil-vcan:done@@ {rc_file}" in proc.stdout
    return rc_file, proc.stdout


@pytest.mark.parametrize(("argv", "want"), [
    (["sh", "-c", 'test "$TOKEN" = t-42 && test "$PWD" = "$(pwd)" && exit 0; exit 9'], 0),
    (["sh", "-c", "exit 3"], 3),
    (["sh", "-c", "kill -TERM $$"], 128 + 15),
    (["/nonexistent/program-xyz"], 127),
])
def test_guest_exec_reports_the_exit_status_through_the_rc_file(tmp_path: Path, argv: list[str],
                                                                 want: int) -> None:
    rc, _ = run_guest_exec(tmp_path, argv)
    assert rc == want


def test_guest_exec_runs_in_the_given_cwd(tmp_path: Path) -> None:
    rc, stdout = run_guest_exec(tmp_path, ["sh", "-c", "pwd"])
    assert rc == 0
    assert str(tmp_path) in stdout.splitlines()


def require_gcc() -> None:
    require(REQUIRE_GCC_ENV, shutil.which("gcc") is not None, "gcc is not installed (apt-get install gcc)")


def test_shim_builds_once_per_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    require_gcc()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    path = shim_mod.ensure_shim()
    assert path.parent == tmp_path / "mrhil" and path.is_file()
    mtime = path.stat().st_mtime_ns
    assert shim_mod.ensure_shim() == path and path.stat().st_mtime_ns == mtime  # cached, not rebuilt
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(path)], capture_output=True, text=True)
    if symbols.returncode == 0:
        assert " T ptrace" in symbols.stdout
    monkeypatch.setattr(shim_mod, "shim_source", lambda: b"/* edited */\n" + (
        Path(shim_mod.__file__).with_name(shim_mod.SHIM_SOURCE).read_bytes()))
    assert shim_mod.ensure_shim() != path  # an edited source gets its own build


def test_missing_gcc_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(shim_mod.shutil, "which", lambda name: None)
    with pytest.raises(VcanInitializationError, match="gcc not found"):
        shim_mod.ensure_shim()


def test_shim_compile_errors_are_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    require_gcc()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(shim_mod, "shim_source", lambda: b"this is not C\n")
    with pytest.raises(VcanInitializationError, match="building the UML ptrace shim"):
        shim_mod.ensure_shim()
    assert not list((tmp_path / "mrhil").glob("*.so"))  # nothing half-built left behind


@pytest.mark.parametrize(
    "kwargs", [{"memory": "lots"}, {"memory": "0M"}, {"timeout_s": 0}, {"timeout_s": -1.0}]
)
def test_config_rejects_bad_values_naming_them(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=repr(next(iter(kwargs.values())))):
        UmlConfig(**kwargs)  # type: ignore[arg-type]


def test_small_dev_shm_moves_the_guest_ram_file(monkeypatch: pytest.MonkeyPatch) -> None:
    from bridge.vcan import launcher

    class Small:
        f_bavail, f_frsize = 16384, 4096  # 64 MiB free, as in Docker's default /dev/shm

    monkeypatch.setattr(launcher.os, "statvfs", lambda path: Small())
    assert launcher._memory_file_dir({}, "2048M") == launcher.tempfile.gettempdir()
    assert launcher._memory_file_dir({}, "32M") is None
    assert launcher._memory_file_dir({"TMPDIR": "/somewhere"}, "2048M") is None  # the caller's choice wins


def test_direct_path_passes_exit_codes_and_times_out(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # Where vcan0 exists the command runs directly: same exit-code and timeout contract as the VM.
    from bridge.vcan import VcanTimeoutError, launcher

    monkeypatch.setattr(launcher, "vcan_exists", lambda channel="vcan0": (True, ""))
    assert launcher.plan().path == "existing"
    log = io.StringIO()
    assert launcher.run(["sh", "-c", "exit 5"], log=log, cwd=str(tmp_path)) == 5
    assert "running the command directly" in log.getvalue()
    assert launcher.run(["sh", "-c", "kill -KILL $$"], log=log) == 128 + 9
    with pytest.raises(VcanTimeoutError, match=r"timed out after 0\.5 s"):
        launcher.run(["sleep", "30"], UmlConfig(timeout_s=0.5), log=log)
    assert launcher.run(["/nonexistent-program-xyz"], log=log) == 127  # as in the VM
    assert "cannot run '/nonexistent-program-xyz'" in log.getvalue()
