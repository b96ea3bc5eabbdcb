"""What the testbed installs on the workers of the embedded cluster (imported by those only,
so that importing the study engine does not import dask.distributed)."""
from __future__ import annotations

from distributed import WorkerPlugin

__all__ = ["IgnoreTerminalInterrupt"]


class IgnoreTerminalInterrupt(WorkerPlugin):
    """On an embedded cluster's workers: ignore SIGINT. A Ctrl-C in a terminal reaches every
    process of the foreground group, and each worker then tore itself down with 4-100 lines
    of CancelledError tracebacks while the sweep command was closing the cluster in order
    anyway (the command alone handles the interrupt). A plugin, so that a worker its nanny
    restarts ignores it too. Not on the workers of a ``--scheduler``: those are the user's
    own processes."""

    def setup(self, worker):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
