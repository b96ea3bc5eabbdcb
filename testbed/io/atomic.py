"""Atomic file replacement: a reader sees the old file or the complete new one, never half.

Every writer of a result (NetCDF files, the run manifest, HTML and PDF reports) goes through
:func:`atomic_path`, so an interrupted run leaves nothing half-written as if complete. The
commands check where they will write with :func:`output_problem` before they compute
anything, so that a bad output path costs nothing and writes nothing.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "public_mode", "output_problem"]


def public_mode() -> int:
    """File mode of an ordinary new file under the current umask (mkstemp makes 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success it replaces ``path``
    (``os.replace``), on any exception (Ctrl-C included) it is removed.

    Parameters
    ----------
    path : str or Path
        The file to write.

    Yields
    ------
    Path
        Where the caller writes the complete file (already created, mode of an ordinary file).

    Notes
    -----
    Missing parent directories are created (every command creates the directories of its
    outputs, as ``testbed run -o a/b`` does), here rather than when the command starts, so
    that a command refused for bad input leaves no empty directory behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, public_mode())
        yield Path(tmp)
        # on disk before it takes the name: after a crash the name holds the whole file or
        # the old one, never an empty or truncated file that looks finished
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def output_problem(path, *, directory: bool = False) -> str | None:
    """Why ``path`` cannot be written, or None: checked before any work is done.

    Parameters
    ----------
    path : str or Path
        A file to write, or with ``directory=True`` a directory to create or write into.
        Missing parent directories are fine (they are created when the file is written).
    directory : bool
        ``path`` is a directory.

    Returns
    -------
    str or None
        What is wrong (``"afile is a file, not a directory"``), to go into the caller's
        error message after the option's name; None when ``path`` can be written.

    Notes
    -----
    Permission bits do not tell (root may write anywhere but a read-only or virtual file
    system such as ``/proc``), so a temporary file is created in the nearest existing
    directory on the way and removed at once.
    """
    path = Path(path)
    if directory:
        if path.exists() and not path.is_dir():
            return f"{path} exists and is not a directory"
        target = path
    else:
        if path.is_dir():
            return f"{path} is a directory"
        target = path.parent
    existing = target
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is a file, not a directory, so {path} cannot be made"
    try:
        fd, probe = tempfile.mkstemp(prefix=".testbed-probe.", suffix=".tmp", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"cannot write in {existing} ({exc.strerror or exc})"
    return None
