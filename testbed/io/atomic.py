"""Atomic file replacement: a reader sees the old file or the complete new one, never half.

Every writer of a result (NetCDF files, the run manifest, HTML and PDF reports) goes through
:func:`atomic_path`, so an interrupted run leaves nothing half-written as if complete.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "public_mode"]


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
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, public_mode())
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
