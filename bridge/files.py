"""Output files created the way ``open()`` would create them: mode ``0o666 & ~umask`` (0644 typically).

``tempfile.mkstemp`` creates its file 0600 whatever the umask, so an output written to a temporary
file and renamed into place (the recovered MCAP, an export, a saved trajectory) would end up
readable by its owner only. :func:`publish_mode` gives such a file the mode the process umask
allows before the rename.
"""

from __future__ import annotations

import os
import threading

__all__ = ["process_umask", "publish_mode"]

_LOCK = threading.Lock()


def process_umask() -> int:
    """The process umask, read without changing it where Linux reports it (``/proc/self/status``);
    else by setting and restoring it (under a lock)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def publish_mode(path: str | os.PathLike[str], mode: int = 0o666) -> int:
    """``chmod(path, mode & ~umask)``; returns the mode set. Raises OSError naming ``path``."""
    final = mode & ~process_umask()
    os.chmod(path, final)
    return final
