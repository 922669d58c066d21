"""Build (once, cached) the ``LD_PRELOAD`` ptrace shim that lets UML 6.1 run on AVX-512/AMX hosts.

The C source ships next to this module (``xstate_shim.c``; its header comment explains the
bug). It is compiled with ``gcc`` on first use into ``$XDG_CACHE_HOME/mrhil`` (default
``~/.cache/mrhil``), named by the SHA-256 of the source and compiler flags, so an edited
source is rebuilt and concurrent builds never see a half-written library (temp file + rename).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from importlib import resources
from pathlib import Path

from bridge.vcan.errors import VcanInitializationError

SHIM_SOURCE = "xstate_shim.c"
CFLAGS = ("-O2", "-Wall", "-Wextra", "-shared", "-fPIC")
LIBS = ("-ldl",)


def cache_dir() -> Path:
    """Directory of built artefacts: ``$XDG_CACHE_HOME/mrhil`` or ``~/.cache/mrhil``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mrhil"


def shim_source() -> bytes:
    """The shim's C source as shipped in the package."""
    return resources.files("bridge.vcan").joinpath(SHIM_SOURCE).read_bytes()


def shim_path() -> Path:
    """Where the shim for the current source lives once built (it may not exist yet)."""
    digest = hashlib.sha256(shim_source() + " ".join(CFLAGS + LIBS).encode()).hexdigest()[:16]
    return cache_dir() / f"uml-xstate-shim-{digest}.so"


def ensure_shim(gcc: str | None = None) -> Path:
    """Return the path of the built shim, compiling it first if needed.

    Raises:
        VcanInitializationError: ``gcc`` is not installed, or the build failed (compiler output
            is in the message).
    """
    target = shim_path()
    if target.is_file():
        return target
    compiler = gcc or shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        raise VcanInitializationError(
            "gcc not found: it is needed once to build the UML ptrace shim "
            f"({SHIM_SOURCE}, which fixes 'ptrace set fp regs failed, errno = 14' on AVX-512/AMX "
            "hosts); install it with `apt-get install gcc`, or pass --no-shim on hosts that do not need it"
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="mrhil-shim-") as tmp:
        src = Path(tmp) / SHIM_SOURCE
        src.write_bytes(shim_source())
        out = Path(tmp) / target.name
        proc = subprocess.run(
            [compiler, *CFLAGS, "-o", str(out), str(src), *LIBS],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            raise VcanInitializationError(
                f"building the UML ptrace shim with {compiler} failed (exit {proc.returncode}):\n"
                f"{proc.stderr.strip()}"
            )
        fd, staged = tempfile.mkstemp(prefix=".shim-", suffix=".so", dir=target.parent)
        os.close(fd)
        shutil.copyfile(out, staged)
        os.chmod(staged, 0o755)
        os.replace(staged, target)
    return target
