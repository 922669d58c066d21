"""Output files that never lie: created with the umask's mode, replaced only when complete, and
described as they are on disk.

* :func:`publish_mode`: ``tempfile.mkstemp`` creates its file 0600 whatever the umask, so an output
  written to a temporary file and renamed into place (the recovered MCAP, an export, a saved
  trajectory) would end up readable by its owner only; this gives it ``0o666 & ~umask``.
* :func:`atomic_output`: write a temporary file in the destination's folder, ``fsync`` it, and
  rename it over the destination only once the writer finished without an error (``os.replace``;
  with ``force=False`` an existing destination is never replaced, checked again at the rename).
  The folder is ``fsync``-ed after the rename, so the new name survives a power cut.
* :func:`on_disk`: what a run really left behind, read from the file system at the moment it is
  called (``"left out/x.mcap.part (1234 bytes)"`` or ``"nothing was written"``), for the last line a
  command prints.
"""

from __future__ import annotations

import errno
import os
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["OutputExistsError", "atomic_output", "check_not_exists", "fsync_dir", "on_disk",
           "process_umask", "publish_mode", "recording_state"]

_LOCK = threading.Lock()


class OutputExistsError(FileExistsError):
    """The destination exists and replacing it was not asked for (``force=False``)."""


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


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """``fsync`` the folder ``path`` (a rename in it is durable afterwards); silently a no-op where
    folders cannot be opened (not POSIX)."""
    try:
        fd = os.open(os.fspath(path) or ".", os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_not_exists(path: str | os.PathLike[str], force: bool, what: str = "the output") -> None:
    """Raise :class:`OutputExistsError` when ``path`` exists and ``force`` is False (the message says
    that nothing was written and how to replace it)."""
    dst = os.fspath(path)
    if not force and os.path.lexists(dst):
        raise OutputExistsError(errno.EEXIST, f"{what} {dst!r} exists and was not replaced (--force "
                                f"replaces it); nothing was written", dst)


def _link_into_place(tmp: str, dst: str) -> None:
    """Move ``tmp`` to ``dst`` without replacing an existing ``dst`` (atomically where hard links work)."""
    try:
        os.link(tmp, dst)  # fails with EEXIST if dst appeared meanwhile
    except FileExistsError:
        raise
    except OSError:  # no hard links on this file system: check, then rename (a small race)
        check_not_exists(dst, False)
        os.replace(tmp, dst)
        return
    os.unlink(tmp)


@contextmanager
def atomic_output(path: str | os.PathLike[str], *, force: bool = True, mode: int = 0o666,
                  prefix: str = ".tmp-") -> Iterator[str]:
    """Yield a temporary path next to ``path``; when the block ends without an exception, ``fsync``
    it, give it ``mode & ~umask`` and rename it to ``path``. On an exception the temporary file is
    removed and ``path`` is left as it was.

    ``force=False``: an existing ``path`` is not replaced (:class:`OutputExistsError`, checked before
    the block and again at the rename). Raises OSError (file system errors, naming the path).
    """
    dst = os.fspath(path)
    check_not_exists(dst, force)
    folder = os.path.dirname(os.path.abspath(dst))
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix="-" + os.path.basename(dst), dir=folder)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        publish_mode(tmp, mode)
        if force:
            os.replace(tmp, dst)
        else:
            try:
                _link_into_place(tmp, dst)
            except FileExistsError as err:
                raise OutputExistsError(errno.EEXIST, f"the output {dst!r} appeared while it was being "
                                        "written and was not replaced; nothing was written", dst) from err
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(folder)


def on_disk(*paths: str | os.PathLike[str]) -> str:
    """What is on disk now of ``paths`` (the first that exists, e.g. the final name, then its
    ``.part``): ``"left PATH (N bytes)"``, or ``"nothing was written"`` when none exists."""
    for p in paths:
        name = os.fspath(p)
        try:
            size = os.stat(name).st_size
        except OSError:
            continue
        return f"left {name} ({size} bytes)"
    return "nothing was written"


def recording_state(path: str, part_path: str, completed: bool) -> str:
    """What a recording to ``path`` (written as ``part_path`` until renamed) left on disk now:
    ``"wrote PATH (N bytes)"`` when ``completed``; else ``"left PART (N bytes) (run ... --recover)"``
    or ``"nothing was written"``, and whether an earlier ``PATH`` is still there, unchanged."""
    if completed and os.path.isfile(path):
        return f"wrote {path} ({os.path.getsize(path)} bytes)"
    text = on_disk(part_path)
    if text.startswith("left"):
        text += f" (run `mrhil record --recover {part_path}` on it)"
    if os.path.lexists(path):
        text += f"; {path} (an earlier file) is unchanged"
    return text
