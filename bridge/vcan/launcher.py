"""Run a command with a real SocketCAN ``vcan0``: directly, or inside a User-Mode Linux guest.

:func:`plan` decides which path applies; :func:`run` takes it. The UML path boots the Debian
``user-mode-linux`` kernel with ``rootfstype=hostfs rootflags=/`` (the host's root is the
guest's root, so the host's Python and ``.venv`` run unchanged), runs ``guest_init.sh`` as
PID 1 (mounts, ``modprobe -d``, ``vcan0`` up), then the command in the caller's working
directory and environment. The exit status comes back through a file in a private run
directory; the console carries the output. See ``docs/ci-vcan.md``.
"""

from __future__ import annotations

import collections
import itertools
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import BinaryIO, TextIO

from bridge.vcan.errors import (
    VcanInitializationError,
    VcanOperationError,
    VcanTimeoutError,
)
from bridge.vcan.shim import ensure_shim, shim_path

CHANNEL = "vcan0"
TIMEOUT_EXIT_CODE = 124
UML_BINARIES = ("linux.uml", "linux")
MODULE_ROOTS = ("/usr/lib/uml/modules",)
VCAN_MODULE = "kernel/drivers/net/can/vcan.ko"
GUEST_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"  # as in guest_init.sh
GUEST_TOOLS = {"modprobe": "kmod", "ip": "iproute2", "mount": "mount", "stty": "coreutils"}
_MEMORY_RE = re.compile(r"^[1-9][0-9]*[KMG]$")
_READY = b"@@mrhil-vcan:guest-ready@@"
_EXEC = b"@@mrhil-vcan:exec@@"
_DONE = b"@@mrhil-vcan:done@@"
_GUEST_ERROR = b"@@mrhil-vcan:guest-error@@"
_umid_counter = itertools.count()


@dataclass(frozen=True)
class UmlConfig:
    """How to run the command.

    Attributes:
        memory: guest RAM for UML's ``mem=`` (``512M``, ``2G``); backed lazily by a host temp file.
        timeout_s: wall-clock limit for boot + command, seconds; ``None`` for no limit.
        uml_binary: the UML kernel; default: ``linux.uml`` or ``linux`` on ``PATH``.
        module_root: directory holding ``<kernel version>/kernel/...``; default ``/usr/lib/uml/modules``.
        use_shim: preload the ptrace xstate shim (harmless where not needed; needs gcc once).
        verbose: also copy the guest kernel's boot and shutdown log to the log stream.
        force_uml: use the VM even where a native vcan0 is possible (to test the VM path).
    """

    memory: str = "1024M"
    timeout_s: float | None = None
    uml_binary: str | None = None
    module_root: str | None = None
    use_shim: bool = True
    verbose: bool = False
    force_uml: bool = False

    def __post_init__(self) -> None:
        if not _MEMORY_RE.match(self.memory):
            raise ValueError(f"memory must look like 512M or 2G, got {self.memory!r}")
        if self.timeout_s is not None and not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s!r}")


@dataclass(frozen=True)
class Plan:
    """Which path :func:`run` would take and why. ``path``: existing | native | uml | unavailable."""

    path: str
    reason: str
    uml_binary: str | None = None
    uml_version: str | None = None
    module_dir: str | None = None


def vcan_exists(channel: str = CHANNEL) -> tuple[bool, str]:
    """Return (True, "") if a CAN_RAW socket can bind ``channel`` here, else (False, why)."""
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return False, "this Python has no socket.AF_CAN"
    try:
        sock = socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as err:
        return False, f"socket(AF_CAN) failed: {err}"
    try:
        sock.bind((channel,))
    except OSError as err:
        return False, f"cannot bind {channel}: {err}"
    finally:
        sock.close()
    return True, ""


def _kernel_has_can() -> bool:
    ok, why = vcan_exists("lo")  # binding a non-CAN device fails, but socket() tells us about AF_CAN
    return ok or "socket(AF_CAN)" not in why


def _try_native_setup(channel: str) -> tuple[bool, str]:
    """Try ``modprobe vcan`` + ``ip link add``; returns (worked, what happened)."""
    modprobe, ip = shutil.which("modprobe", path=GUEST_PATH), shutil.which("ip", path=GUEST_PATH)
    if modprobe is None or ip is None:
        return False, "modprobe or ip is not installed"
    if not _kernel_has_can():
        return False, "the host kernel has no AF_CAN support"
    steps = [
        [modprobe, "vcan"],
        [modprobe, "can-raw"],
        [ip, "link", "add", "dev", channel, "type", "vcan"],
        [ip, "link", "set", "up", channel],
    ]
    for step in steps:
        proc = subprocess.run(step, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            return False, f"`{' '.join(step)}` failed: {(proc.stderr or proc.stdout).strip()}"
    ok, why = vcan_exists(channel)
    return ok, "created with modprobe vcan + ip link add" if ok else why


def _find_uml(config: UmlConfig) -> tuple[str | None, str]:
    if config.uml_binary:
        path = shutil.which(config.uml_binary)
        return (path, "") if path else (None, f"UML binary {config.uml_binary!r} not found")
    for name in UML_BINARIES:
        path = shutil.which(name)
        if path:
            return path, ""
    return None, "User-Mode Linux is not installed (apt-get install user-mode-linux)"


def _uml_version(binary: str) -> str | None:
    try:
        proc = subprocess.run([binary, "--version"], capture_output=True, text=True, timeout=20, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    words = proc.stdout.split()
    return words[-1] if proc.returncode == 0 and words else None


def _find_module_dir(config: UmlConfig, version: str | None) -> tuple[str | None, str]:
    roots = (config.module_root,) if config.module_root else MODULE_ROOTS
    for root in roots:
        candidates = [Path(root) / version] if version else sorted(Path(root).glob("*"))
        for cand in candidates:
            if (cand / VCAN_MODULE).is_file():
                return str(cand), ""
    return None, f"no UML kernel modules with vcan.ko for {version or 'any version'} under {', '.join(roots)}"


def plan(config: UmlConfig | None = None, *, try_native: bool = False) -> Plan:
    """Decide how :func:`run` would provide ``vcan0``.

    With ``try_native`` the native setup (``modprobe vcan``, ``ip link add``) is attempted, which
    changes the host; without it a feasible native setup is only reported. Never raises.
    """
    config = config or UmlConfig()
    if not config.force_uml:
        ok, why = vcan_exists(CHANNEL)
        if ok:
            return Plan("existing", f"{CHANNEL} already exists on this machine")
        if try_native:
            ok, what = _try_native_setup(CHANNEL)
            if ok:
                return Plan("native", what)
            why = f"{why}; {what}"
        elif _kernel_has_can() and all(shutil.which(t, path=GUEST_PATH) for t in ("modprobe", "ip")):
            what = "the kernel has AF_CAN, so `modprobe vcan` + `ip link add` will be tried"
            return Plan("native", f"{why}; {what}")
    else:
        why = "forced"
    binary, missing = _find_uml(config)
    if binary is None:
        return Plan("unavailable", f"{why}; {missing}")
    lacking = [tool for tool in GUEST_TOOLS if shutil.which(tool, path=GUEST_PATH) is None]
    if lacking:  # the guest runs the host's own binaries (hostfs root)
        pkgs = " ".join(sorted({GUEST_TOOLS[t] for t in lacking}))
        return Plan("unavailable", f"{why}; the guest needs {', '.join(lacking)}: apt-get install {pkgs}",
                    binary)
    version = _uml_version(binary)
    module_dir, missing = _find_module_dir(config, version)
    if module_dir is None:
        return Plan("unavailable", f"{why}; {missing}", binary, version)
    return Plan("uml", f"{why}; using User-Mode Linux", binary, version, module_dir)


def shim_needed() -> bool:
    """True where the host CPU has AVX-512 or AMX (UML 6.1's 832-byte xstate is then too small)."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return True
    return "avx512f" in flags or "amx_tile" in flags


def shim_state() -> str:
    """One line on the ptrace shim, for ``mrhil vcan status``."""
    need = "needed (AVX-512/AMX host)" if shim_needed() else "not needed here (it passes calls through)"
    path = shim_path()
    if path.is_file():
        return f"{need}; built at {path}"
    gcc = shutil.which("gcc") or shutil.which("cc")
    return f"{need}; not built yet, " + (f"will be compiled with {gcc}" if gcc else "and gcc is MISSING")


def run(
    argv: Sequence[str],
    config: UmlConfig | None = None,
    *,
    env: Mapping[str, str] | None = None,
    cwd: str | None = None,
    out: BinaryIO | None = None,
    log: TextIO | None = None,
) -> int:
    """Run ``argv`` with a working ``vcan0`` and return its exit status (128 + N if killed by signal N).

    ``env`` (default: this process's environment) and ``cwd`` (default: the current directory)
    are passed to the command, inside the VM too. The command's output goes to ``out``
    (default stdout); in the VM its stderr is merged into it (one console). Progress lines,
    the guest's kernel version and interface list go to ``log`` (default stderr).

    Raises:
        VcanInitializationError: no path to a vcan0 (names what is missing), or gcc is missing.
        VcanTimeoutError: ``config.timeout_s`` elapsed; the command or VM was killed.
        VcanOperationError: the VM failed before reporting an exit status (console tail included).
    """
    if not argv:
        raise ValueError("argv must name a command")
    config = config or UmlConfig()
    out = out or sys.stdout.buffer
    log = log or sys.stderr
    env = dict(os.environ if env is None else env)
    cwd = os.path.abspath(cwd or os.getcwd())
    chosen = plan(config, try_native=True)
    if chosen.path in ("existing", "native"):
        print(f"mrhil vcan: {chosen.reason}; running the command directly", file=log, flush=True)
        return _run_direct(argv, env, cwd, config.timeout_s, log)
    if chosen.path != "uml":
        raise VcanInitializationError(f"no way to provide {CHANNEL}: {chosen.reason}")
    return _run_uml(argv, env, cwd, config, chosen, out, log)


def _die_with_parent() -> None:
    """In the child before exec: have the kernel SIGKILL it if we die (even by SIGKILL)."""
    import ctypes

    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux/glibc: the timeout/finally paths still kill it
        pass


# Watchdog: blocks on stdin; when it closes (we finished, or died even by SIGKILL) it kills the
# VM's process group (UML's helper processes survive their parent otherwise) and removes the run dir.
_WATCHDOG = """
import os, shutil, signal, sys
sys.stdin.buffer.read()
try:
    os.killpg(int(sys.argv[1]), signal.SIGKILL)
except OSError:
    pass
shutil.rmtree(sys.argv[2], ignore_errors=True)
"""


def _start_watchdog(pgid: int, run_dir: str) -> subprocess.Popen[bytes] | None:
    try:
        return subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", _WATCHDOG, str(pgid), run_dir],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError:
        return None


def _stop_watchdog(watchdog: subprocess.Popen[bytes] | None) -> None:
    if watchdog is not None and watchdog.stdin is not None:
        watchdog.stdin.close()
        try:
            watchdog.wait(timeout=10)
        except subprocess.TimeoutExpired:
            watchdog.kill()


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def _run_direct(
    argv: Sequence[str], env: dict[str, str], cwd: str, timeout_s: float | None, log: TextIO
) -> int:
    try:
        proc = subprocess.Popen(list(argv), env=env, cwd=cwd, start_new_session=True)
    except OSError as err:  # same statuses as a shell, and as the VM path (guest_exec.py)
        print(f"mrhil vcan: cannot run {argv[0]!r}: {err}", file=log, flush=True)
        return 127 if isinstance(err, FileNotFoundError) else 126
    try:
        rc = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired as err:
        _kill_group(proc)
        raise VcanTimeoutError(f"command timed out after {timeout_s:g} s and was killed") from err
    except BaseException:
        _kill_group(proc)
        raise
    return rc if rc >= 0 else 128 - rc


class _Console:
    """Splits the UML console stream into boot log, guest info (to log) and command output (to out)."""

    def __init__(self, out: BinaryIO, log: TextIO, verbose: bool, t_launch: float) -> None:
        self.out, self.log, self.verbose, self.t_launch = out, log, verbose, t_launch
        self.phase = "boot"
        self.tail: collections.deque[str] = collections.deque(maxlen=60)
        self.guest_error: str | None = None
        self.launch_to_command_s: float | None = None

    def _text(self, line: bytes) -> str:
        return line.decode("utf-8", "replace").rstrip("\r\n")

    def feed(self, line: bytes) -> None:
        line = line.replace(b"\r\n", b"\n")
        if self.phase == "cmd":
            idx = line.find(_DONE)
            if idx < 0:
                self.out.write(line)
                self.out.flush()
                return
            if idx:
                self.out.write(line[:idx])
                self.out.flush()
            self.phase = "after"
            return
        text = self._text(line)
        self.tail.append(text)
        if self.phase == "boot" and text.startswith(_READY.decode()):
            self.phase = "guest"
        elif self.phase == "guest" and text.startswith(_EXEC.decode()):
            self.launch_to_command_s = time.monotonic() - self.t_launch
            self.phase = "cmd"
            took = f"{self.launch_to_command_s:.2f} s"
            print(f"mrhil vcan: launch to command {took}", file=self.log, flush=True)
        elif text.startswith(_GUEST_ERROR.decode()):
            self.guest_error = text[len(_GUEST_ERROR) :].strip()
        elif self.phase == "guest":
            print(text, file=self.log, flush=True)
        elif self.verbose:
            print(f"[uml] {text}", file=self.log, flush=True)

    def pump(self, stream: BinaryIO) -> None:
        for line in iter(stream.readline, b""):
            self.feed(line)


def _memory_bytes(memory: str) -> int:
    return int(memory[:-1]) << {"K": 10, "M": 20, "G": 30}[memory[-1]]


def _memory_file_dir(uml_env: dict[str, str], memory: str) -> str | None:
    """Where UML should put its guest-RAM file, if not its default.

    UML uses $TMPDIR, else /dev/shm (when it is tmpfs), else /tmp. A small /dev/shm (64 MiB in
    Docker) would crash a bigger guest with SIGBUS, so then point TMPDIR at the temp directory.
    """
    if uml_env.get("TMPDIR") or uml_env.get("TMP") or uml_env.get("TEMP"):
        return None
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return None
    if st.f_bavail * st.f_frsize >= _memory_bytes(memory):
        return None
    return tempfile.gettempdir()


def _prepare_run_dir(argv: Sequence[str], env: dict[str, str], cwd: str, module_root: str) -> str:
    run_dir = tempfile.mkdtemp(prefix="mrhil-vcan-")
    if any(ch.isspace() for ch in run_dir):
        shutil.rmtree(run_dir, ignore_errors=True)
        raise VcanInitializationError(f"temporary directory {run_dir!r} contains whitespace; set TMPDIR")
    pkg = resources.files("bridge.vcan")
    init = Path(run_dir) / "init.sh"
    init.write_bytes(pkg.joinpath("guest_init.sh").read_bytes())
    init.chmod(0o755)
    (Path(run_dir) / "exec.py").write_bytes(pkg.joinpath("guest_exec.py").read_bytes())
    (Path(run_dir) / "python").write_text(sys.executable + "\n")
    (Path(run_dir) / "moddir").write_text(module_root + "\n")
    spec = {"argv": list(argv), "env": env, "cwd": cwd}
    (Path(run_dir) / "spec.json").write_text(json.dumps(spec))
    return run_dir


def _run_uml(
    argv: Sequence[str],
    env: dict[str, str],
    cwd: str,
    config: UmlConfig,
    chosen: Plan,
    out: BinaryIO,
    log: TextIO,
) -> int:
    assert chosen.uml_binary and chosen.module_dir
    uml_env = dict(os.environ)
    shim = None
    if config.use_shim:
        shim = str(ensure_shim())
        uml_env["LD_PRELOAD"] = " ".join(p for p in (shim, uml_env.get("LD_PRELOAD", "")) if p)
    ram_dir = _memory_file_dir(uml_env, config.memory)
    if ram_dir is not None:
        uml_env["TMPDIR"] = ram_dir
        print(f"mrhil vcan: /dev/shm has less than {config.memory} free; guest RAM file goes to {ram_dir}",
              file=log, flush=True)
    module_root = str(Path(chosen.module_dir).parent)
    run_dir = _prepare_run_dir(argv, env, cwd, module_root)
    cmdline = [
        chosen.uml_binary,
        f"mem={config.memory}",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        "quiet",
        "con=null",
        "con0=null,fd:1",
        "ssl=null",
        f"umid=mrhil-{os.getpid()}-{next(_umid_counter)}",
        f"uml_dir={run_dir}",
        f"init={run_dir}/init.sh",
        "--",
        run_dir,
    ]
    print(
        f"mrhil vcan: booting User-Mode Linux {chosen.uml_version or '?'} ({chosen.uml_binary}, "
        f"mem={config.memory}, shim={'on' if shim else 'off'}) for: {' '.join(argv)}",
        file=log,
        flush=True,
    )
    t_launch = time.monotonic()
    try:
        proc = subprocess.Popen(
            cmdline,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=uml_env,
            cwd=run_dir,
            start_new_session=True,
            preexec_fn=_die_with_parent,  # no VM outlives us, even if we are SIGKILLed
        )
    except OSError as err:
        shutil.rmtree(run_dir, ignore_errors=True)
        raise VcanInitializationError(f"cannot start {chosen.uml_binary}: {err}") from err
    watchdog = _start_watchdog(proc.pid, run_dir)
    console = _Console(out, log, config.verbose, t_launch)
    assert proc.stdout is not None
    reader = threading.Thread(target=console.pump, args=(proc.stdout,), daemon=True)
    reader.start()
    try:
        try:
            status = proc.wait(timeout=config.timeout_s)
        except subprocess.TimeoutExpired as err:
            _kill_group(proc)
            reader.join(timeout=5)
            where = "while booting" if console.launch_to_command_s is None else "while the command ran"
            raise VcanTimeoutError(
                f"timed out after {config.timeout_s:g} s {where}; killed the UML VM (pid {proc.pid})"
            ) from err
        except BaseException:
            _kill_group(proc)
            raise
        _kill_group(proc)  # reap helper processes UML may leave behind
        reader.join(timeout=10)
        return _read_rc(run_dir, status, console)
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
        _stop_watchdog(watchdog)


def _read_rc(run_dir: str, status: int, console: _Console) -> int:
    try:
        return int(Path(run_dir, "rc").read_text().strip())
    except (OSError, ValueError):
        pass
    tail = "\n".join(console.tail)
    if console.guest_error:
        raise VcanOperationError(f"guest setup failed: {console.guest_error}\n--- console tail ---\n{tail}")
    hint = ""
    if "ptrace set fp regs failed" in tail:
        hint = " (the AVX-512/AMX xstate bug: run without --no-shim)"
    raise VcanOperationError(
        f"UML exited with status {status} without reporting the command's exit code{hint}\n"
        f"--- console tail ---\n{tail}"
    )
