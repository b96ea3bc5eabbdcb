"""Running a study on dask.distributed: plan, submit, collect chunks as they finish, combine.

The client (this process) flies each maneuver once (``fly_cached``: the workers read the
truth file), expands the grid, works out what no chunk holds yet, and submits one task per
(point, batch of seeds) with ``retries=2`` (a task whose worker dies is re-run elsewhere by
the scheduler; an exception in the task is retried twice). Chunks are written by the client
as futures complete, so the sweep directory always holds complete chunks only.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from testbed.config import ConfigError

from . import store
from .spec import Study, expand, maneuver_label
from .tasks import TaskSpec, resolve_truth, run_task, warm_up

__all__ = ["SweepOutcome", "plan", "pending_tasks", "run_sweep", "open_client", "available_methods",
           "MAX_SEEDS_PER_TASK", "LOCAL_CLUSTER_CONFIG"]

#: Upper bound of the automatic batch: a worker that dies loses at most this many seeds
#: (~0.7 s of work for the default record).
MAX_SEEDS_PER_TASK = 20


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    out_dir, result_path : Path
    estimates_total : int
        Estimates of the study (points x methods x seeds).
    estimates_done : int
        Estimates the result holds (from this run and earlier ones).
    estimates_computed : int
        Estimates computed by this run.
    tasks : int
        Tasks submitted by this run.
    failures : list of str
        Tasks that failed after their retries (their chunks are missing; run again).
    wall_time_s : float
        Wall time of the compute phase (submit to last chunk).
    workers : int
        Workers of the cluster when the sweep started.
    missing_methods : tuple of str
        Methods of the study this testbed does not have (left as status -2).
    worker_pids : set of int
        Processes that computed this run's chunks.
    busy_time_s, busy_cpu_s, estimator_time_s, smoother_time_s : float
        Summed over this run's tasks: the workers' wall time inside tasks (sensing,
        estimating, scoring) and the CPU time those tasks got (less than the wall time when
        other processes take the cores), wall time inside
        :func:`~testbed.estimation.api.estimate`, and inside the method's own iteration
        (``solve``). With ``workers x wall_time_s`` they tell where the compute phase went
        (``bench/bench_sweep.py``).
    """

    out_dir: Path
    result_path: Path
    estimates_total: int = 0
    estimates_done: int = 0
    estimates_computed: int = 0
    tasks: int = 0
    failures: list = field(default_factory=list)
    wall_time_s: float = 0.0
    workers: int = 0
    missing_methods: tuple = ()
    worker_pids: set = field(default_factory=set)
    busy_time_s: float = 0.0
    busy_cpu_s: float = 0.0
    estimator_time_s: float = 0.0
    smoother_time_s: float = 0.0

    @property
    def estimates_per_s(self) -> float:
        return self.estimates_computed / self.wall_time_s if self.wall_time_s > 0 else float("nan")

    @property
    def complete(self) -> bool:
        return self.estimates_done == self.estimates_total


def available_methods() -> tuple[str, ...]:
    """Estimation methods this testbed registers (``testbed.estimation.api.METHODS``)."""
    from testbed.estimation.api import METHODS

    return tuple(METHODS)


def plan(study: Study, cache_dir: Path | None = None):
    """(points, truth refs by label): fly or validate every maneuver once, expand the grid."""
    from testbed.sim.fly import CacheError

    truths = {}
    for spec in study.maneuvers:
        label = maneuver_label(spec)
        path = spec
        if spec.endswith((".toml", ".nc")) and not Path(spec).is_absolute() and (study.base_dir / spec).is_file():
            path = str(study.base_dir / spec)
        try:
            truths[label] = resolve_truth(path, label, cache_dir)
        except CacheError:
            raise  # the cache's fault (--cache-dir), not the study's
        except ConfigError as exc:
            raise ConfigError(study.source, "maneuvers", str(exc)) from None
    # the truth's key, and how its maneuver asks to be estimated (its [estimation] table is
    # not part of the flight's cache key)
    points = expand(study, {k: t.key if t.attitude is None and not t.forcing else f"{t.key}|{t.attitude}|{t.forcing}"
                            for k, t in truths.items()})
    _check_rates(study, points, truths)
    return points, truths


def _check_rates(study: Study, points, truths) -> None:
    """ConfigError naming the axis (or the sensors) when a point samples a channel faster
    than its maneuver's truth, or delays it by the whole record: the sensor models refuse
    both, and found only when the sweep runs it was a permanent failed case (status -1) of
    a sweep that exits 0."""
    import xarray as xr

    from testbed.sensors.sense import rate_above_truth, truth_rate

    rates, durations = {}, {}
    for label, ref in truths.items():
        with xr.open_dataset(ref.path, decode_times=False) as tr:
            time = tr["time"].values
            rates[label] = truth_rate(time, ref.path)
            durations[label] = float(time[-1] - time[0])

    def key_of(field, name):
        axis = next((a for a in study.axes if a.kind == "field" and a.field == field
                     and (a.channels is None or name in a.channels)), None)
        return f"{axis.key}.values" if axis is not None else "sensors"

    for p in points:
        for ch in p.suite.channels:
            if rate_above_truth(ch.rate, rates[p.maneuver]):
                raise ConfigError(study.source, key_of("rate", ch.name),
                                  f"{ch.name} at {ch.rate:g} Hz (point {p.settings}, example {p.example}) is above "
                                  f"the truth rate {rates[p.maneuver]:g} Hz of maneuver {p.maneuver!r}; expected "
                                  "rates a sensor can sample from that truth")
            if ch.delay >= durations[p.maneuver]:
                raise ConfigError(study.source, key_of("delay", ch.name),
                                  f"{ch.name} delayed by {ch.delay:g} s (point {p.settings}, example {p.example}) is "
                                  f"not shorter than the {durations[p.maneuver]:g}-s record of maneuver "
                                  f"{p.maneuver!r}; expected delays shorter than the record")


def _contiguous_batches(seeds, size):
    """Split sorted seeds into runs of consecutive numbers, then into pieces of ``size``."""
    runs, cur = [], []
    for s in sorted(seeds):
        if cur and (s != cur[-1] + 1 or len(cur) == size):
            runs.append(cur)
            cur = []
        cur.append(s)
    if cur:
        runs.append(cur)
    return runs


def pending_tasks(study: Study, points, truths, done: dict, methods, seeds_per_task: int, *, taper: int = 0):
    """Tasks for every (point, method, seed) no chunk holds; methods of a point share a task
    when they miss the same seeds (the measurements are then sensed once for both).

    Each task holds consecutive seeds of one point, at most ``seeds_per_task`` of them. With
    ``taper`` (the number of workers), the last tasks get smaller: no task is more than
    ``1 / (2 taper)`` of the estimates not yet handed out, so that the workers run out of
    work together instead of one finishing a full batch while the others idle (up to one
    task's time at the end, which in a short sweep is several per cent of it).
    """
    wanted = study.seed_values
    groups = []
    for p in points:
        missing = {m: tuple(s for s in wanted if s not in done.get((p.key, m), ())) for m in methods}
        by_seeds: dict = {}
        for m, seeds in missing.items():
            if seeds:
                by_seeds.setdefault(seeds, []).append(m)
        groups += [(p, tuple(ms), seeds) for seeds, ms in by_seeds.items()]
    left = sum(len(seeds) * len(ms) for _, ms, seeds in groups)  # estimates not handed out yet
    tasks = []
    for p, ms, seeds in groups:
        for run in _contiguous_batches(seeds, len(seeds)):  # runs of consecutive seeds
            i = 0
            while i < len(run):
                size = seeds_per_task
                if taper:
                    size = max(1, min(size, math.ceil(left / (2 * taper * len(ms)))))
                batch = tuple(run[i:i + size])
                tasks.append(TaskSpec(point_key=p.key, truth=truths[p.maneuver], suite=p.suite,
                                      example=p.example, methods=ms, seeds=batch, quantities=study.quantities,
                                      score_sigmas=study.score_sigmas, attitude=study.attitude))
                left -= len(batch) * len(ms)
                i += len(batch)
    return tasks


def tasks_needed(study, points, truths, done, methods) -> bool:
    """True if some (point, method, seed) of the study has no chunk yet."""
    wanted = set(study.seed_values)
    return any(not wanted <= done.get((p.key, m), set()) for p in points for m in methods)


def _auto_batch(study: Study, n_points: int, n_workers: int) -> int:
    # Enough tasks for ~8 per worker (load balance, little lost on a worker's death), each
    # as large as that allows: per-task overhead (a scheduler round trip, one chunk written
    # by the client: ~10-25 ms of the client's CPU, which on a small machine is the
    # workers' CPU) is then small against ~35 ms per estimate; the tail is tapered
    # (pending_tasks).
    per = math.ceil(n_points * study.seeds / max(1, 8 * n_workers))
    return max(1, min(study.seeds, MAX_SEEDS_PER_TASK, per))


def _probe(spec: TaskSpec) -> TaskSpec:
    """The first seed of ``spec`` alone: the warm-up estimate (its result is thrown away;
    the task computes that seed again)."""
    from dataclasses import replace

    return replace(spec, seeds=(spec.seeds[0],))


#: Dask settings of the embedded cluster, each measured on the 2-core machine.
#:
#: * The worker's statistical profiler samples the running task's stack every 10 ms, under
#:   the GIL the task needs (one run each: 28 -> 32 estimates/s on 2 workers without it).
#: * The nanny's ``MALLOC_TRIM_THRESHOLD_`` slows every estimate by a third
#:   (:func:`~.tasks.tune_process`, which undoes it on any worker) and is also written into
#:   this process's environment, so it is not set at all here.
#: * Periodic housekeeping nobody reads here -- the event-loop latency probe (every 20 ms),
#:   the system monitor, the workers' memory monitor (every 100 ms), the cluster repr, the
#:   active memory manager -- cost an idle cluster of 2 workers 65-80 ms of CPU per second
#:   (3-4 % of the machine, taken from the workers); ~15 ms/s with these intervals.
#:   Work stealing stays on: it rebalances when there are fewer tasks than would be queued.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.deploy.cluster-repr-interval": "10s",
    "distributed.scheduler.active-memory-manager.start": False,
}

#: How long closing the client and the local cluster may take. [s]
CLOSE_TIMEOUT_S = 10


def check_scheduler_address(address: str) -> None:
    """ConfigError (``--scheduler``) unless ``address`` is a dask address (``tcp://HOST:PORT``,
    or another of dask's schemes); nothing is contacted."""
    from distributed.comm import get_address_host_port

    try:
        get_address_host_port(address)
    except ValueError as exc:
        raise ConfigError("<command line>", "--scheduler", f"{address!r} is not a dask scheduler's address ({exc}); "
                          "expected tcp://HOST:PORT") from None


def _probe_scheduler(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast where nothing listens at a ``tcp://HOST:PORT`` address: dask's client would
    retry a refused connection for its whole 30 s timeout. Raises OSError (connection
    refused, unknown host). A connection that is neither accepted nor refused within
    ``timeout_s`` (a slow or busy host) is left to dask's own timeout, as are other protocols."""
    import socket
    from urllib.parse import urlsplit

    if "://" in address and not address.startswith("tcp://"):
        return
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:           # a port that is not a number: dask's own message
        return
    if not host or port is None:
        return
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except TimeoutError:
        return


#: How long connecting to a ``--scheduler`` may take, handshake included. [s]
CONNECT_TIMEOUT_S = 30.0


def _connect(client_class, address: str, timeout_s: float):
    """``client_class(address)`` within ``timeout_s`` seconds, or TimeoutError.

    dask's ``timeout`` bounds the TCP connection but not the handshake after it: a server that
    accepts and never answers (a plain TCP or HTTP server on that port) blocks ``Client.start``
    forever. So the client is made on a daemon thread and waited for with a deadline. A client
    that is made after the deadline is closed by that thread; one that never is leaves only
    the daemon thread (and its socket), which does not keep the process alive. The wait is
    interruptible (Ctrl-C)."""
    import threading

    lock = threading.Lock()
    box: dict = {}

    def connect():
        try:
            client = client_class(address, timeout=timeout_s)
        except BaseException as exc:  # noqa: BLE001 -- handed to the waiting thread
            box["error"] = exc
            return
        with lock:
            if box.get("abandoned"):
                client.close(timeout=CLOSE_TIMEOUT_S)
            else:
                box["client"] = client

    thread = threading.Thread(target=connect, name="testbed-scheduler-connect", daemon=True)
    thread.start()
    try:
        # a little over dask's own timeout, so that its message wins where it has one
        thread.join(timeout_s + 1.0)
    finally:
        with lock:
            if "client" not in box:
                box["abandoned"] = True
    if "client" in box:
        return box["client"]
    if "error" in box:
        raise box["error"]
    raise TimeoutError(f"no answer as a dask scheduler within {timeout_s:g} s (something accepted the "
                       "connection but did not speak dask's protocol)")


def open_client(scheduler=None, n_workers=None, connect_timeout_s: float | None = None):
    """(client, cluster or None): a client of the scheduler at ``scheduler`` (connected within
    ``connect_timeout_s`` seconds, default :data:`CONNECT_TIMEOUT_S`, else ConfigError), else of a new embedded local cluster of
    ``n_workers`` single-threaded worker processes (default: one per core) with
    :data:`LOCAL_CLUSTER_CONFIG`. The caller closes both."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            _probe_scheduler(scheduler)
            timeout_s = CONNECT_TIMEOUT_S if connect_timeout_s is None else connect_timeout_s
            return _connect(Client, scheduler, timeout_s), None
        except Exception as exc:  # noqa: BLE001 -- not an address; nobody answered (after the timeout);
            # or something that is not a dask scheduler answered (seen: its bytes read as a 3 EiB
            # message length, MemoryError)
            raise ConfigError("<command line>", "--scheduler",
                              f"cannot connect to a dask scheduler at {scheduler!r}: {exc}; expected the "
                              "address of a running scheduler, tcp://HOST:PORT") from None
    import dask

    n = n_workers or max(1, min(os.cpu_count() or 1, 64))
    # One single-threaded process per core: the estimator is Python + small NumPy calls (GIL).
    with dask.config.set(LOCAL_CLUSTER_CONFIG):
        # dashboard on a free port: None means dask's default 8787, and a second cluster on the
        # machine (another sweep, a notebook) then draws a "port in use" warning
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    client = Client(cluster)
    try:
        # a plugin, not a one-off call: a worker its nanny restarts ignores Ctrl-C too
        from .worker import IgnoreTerminalInterrupt

        client.register_plugin(IgnoreTerminalInterrupt(), name="testbed-ignore-sigint")
    except BaseException:
        client.close()
        cluster.close()
        raise
    return client, cluster




def check_sweep_directory(study: Study, out_dir: str | Path, option: str = "-o") -> None:
    """ConfigError naming ``option`` when ``out_dir`` holds something other than a sweep of
    ``study``: a ``testbed run`` directory (``run.json``, or its ``truth.nc``), or the sweep
    of a study of another name (its ``study.toml``; where that has no ``name``, the ``study``
    attribute of its ``result.nc``). Resuming there would mix the results (or overwrite the
    other study's ``result.nc``). A new or empty directory, or one of the same study -- also
    after its axes were edited, which reuses the chunks that still apply -- is fine."""
    import tomllib

    import xarray as xr

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return
    expected = f"a new or empty directory, or the sweep directory of study {study.name!r} to resume"
    for marker in ("run.json", "truth.nc"):
        if (out_dir / marker).exists():
            raise ConfigError("<command line>", option,
                              f"{out_dir} holds a `testbed run` ({marker}), not a sweep; expected {expected}")
    other = None
    toml_path = out_dir / "study.toml"
    if toml_path.exists():
        try:
            other = tomllib.loads(toml_path.read_text(encoding="utf-8")).get("name")
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError("<command line>", option,
                              f"{out_dir} holds a study.toml that cannot be read as a study ({exc}); "
                              f"expected {expected}") from None
    if not isinstance(other, str) and (out_dir / store.RESULT_NAME).is_file():
        try:  # the study was named after its file: the result says which
            with xr.open_dataset(out_dir / store.RESULT_NAME, engine="netcdf4") as ds:
                other = ds.attrs.get("study")
        except Exception:  # noqa: BLE001 -- unreadable: rewritten from the chunks at the end
            other = None
    if isinstance(other, str) and other != study.name:
        raise ConfigError("<command line>", option,
                          f"{out_dir} holds the sweep of another study, {other!r} (this one is {study.name!r}); "
                          f"its results would be mixed with this study's; expected {expected}")


@contextlib.contextmanager
def sweep_lock(out_dir: Path, option: str = "-o"):
    """Hold the lock of sweep directory ``out_dir`` for this process, or refuse
    (:class:`ConfigError`) when another sweep holds it: two sweeps into one directory would
    both compute every estimate. The lock is an ``flock`` on a file in the temporary
    directory named by the directory's absolute path (nothing is written beside the sweep;
    the operating system releases it when the process ends, however it ends)."""
    import fcntl
    import hashlib
    import tempfile

    where = str(Path(out_dir).resolve())
    path = Path(tempfile.gettempdir()) / f"testbed-sweep-{hashlib.sha1(where.encode()).hexdigest()[:16]}.lock"
    while True:
        try:
            # readable and writable by everyone: another user's sweep into a shared directory must
            # be able to take the lock later (an flock needs no write access)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            with contextlib.suppress(OSError):
                os.fchmod(fd, 0o666)
            f = os.fdopen(fd, "r+")
        except PermissionError:
            try:
                f = open(path)           # another user's file without write access: lock read-only
            except FileNotFoundError:    # removed by its holder in between: create our own
                continue
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise ConfigError("<command line>", option,
                              f"another `testbed sweep` (pid {holder}) is running into {where}; expected no other "
                              "sweep there at once (both would compute every estimate): wait for it, or stop it "
                              "and run this command again to resume") from None
        # the holder before us removes the file as it releases it (490 were left in /tmp): a lock
        # taken on a file no longer at the path is no lock; take the one there now
        try:
            same = os.fstat(f.fileno()).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        f.close()
    try:
        if f.writable():
            f.seek(0)
            f.truncate()
            f.write(str(os.getpid()))
            f.flush()
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)              # while still held: no one else holds a lock on this file
        f.close()


def run_sweep(study: Study, out_dir: str | Path, *, scheduler: str | None = None, client=None,
              n_workers: int | None = None, seeds: int | None = None, seeds_per_task: int | None = None,
              cache_dir: str | Path | None = None, progress: bool | None = None, on_chunk=None,
              log=None, timeout: float | None = None) -> SweepOutcome:
    """Run (or resume) ``study`` into ``out_dir``.

    Parameters
    ----------
    study : Study
    out_dir : path
        Sweep directory (created once the study is known good): ``chunks/``, ``study.toml``,
        ``result.nc``.
    scheduler : str, optional
        Address of a running dask scheduler (``tcp://HOST:PORT``); default: an embedded
        local cluster of ``n_workers`` single-threaded worker processes.
    client : distributed.Client, optional
        An open client to use instead (not closed here).
    n_workers : int, optional
        Workers of the embedded cluster (default: the machine's cores).
    seeds : int, optional
        Overrides the study's seed count (``--seeds``).
    seeds_per_task : int, optional
        Seeds per task (default: the study's ``seeds_per_task``, else automatic).
    cache_dir : path, optional
        Truth cache (default ``$TESTBED_CACHE`` or ``~/.cache/testbed/truth``).
    progress : bool, optional
        Show a progress bar on stderr (default: when stderr is a terminal).
    on_chunk : callable, optional
        ``on_chunk(outcome, client)`` after each chunk is written (tests use it to kill a
        worker mid-study).
    log : file, optional
        Where notes go (default stderr).
    timeout : float, optional
        Give up waiting for tasks after this many seconds of the compute phase
        (TimeoutError; finished chunks are kept). Default: wait as long as it takes.

    Returns
    -------
    SweepOutcome

    Raises
    ------
    ConfigError
        A bad study (names the file and key), an ``out_dir`` that holds a run or another
        study's sweep (:func:`check_sweep_directory`), a truth cache that cannot be written or
        a scheduler that cannot be reached: found before ``out_dir`` is written.
    KeyboardInterrupt
        After the finished chunks are kept and a partial ``result.nc`` written (also a
        subclass of it, as ``testbed sweep`` raises for SIGTERM); an interrupt while
        connecting to ``scheduler``, before the sweep started, writes nothing.
    """
    log = log or sys.stderr
    if seeds is not None:
        study = study.with_seeds(seeds)
    out_dir = Path(out_dir)
    check_sweep_directory(study, out_dir)
    with sweep_lock(out_dir):
        return _run_sweep_locked(study, out_dir, scheduler, client, n_workers, seeds_per_task, cache_dir,
                                 progress, on_chunk, log, timeout)


def _run_sweep_locked(study, out_dir, scheduler, client, n_workers, seeds_per_task, cache_dir, progress,
                      on_chunk, log, timeout):
    # Everything that can be refused (the maneuvers, the sensors, every point's settings, the
    # scheduler) is refused before the sweep directory is written: a bad study leaves nothing.
    points, truths = plan(study, Path(cache_dir) if cache_dir is not None else None)
    have = available_methods()
    missing_methods = tuple(m for m in study.methods if m not in have)
    if missing_methods:
        print(f"testbed sweep: note: method(s) {', '.join(missing_methods)} not available in this testbed "
              f"(available: {', '.join(have)}); their entries stay status -2 (not run) and are computed "
              "when the sweep is run again with a testbed that has them", file=log)
    methods = [m for m in study.methods if m in have]
    outcome = SweepOutcome(out_dir=out_dir, result_path=out_dir / store.RESULT_NAME,
                           missing_methods=missing_methods)
    keys = {p.key for p in points}
    bad = store.set_aside_unreadable(out_dir, keys)
    if bad:
        print(f"testbed sweep: note: {len(bad)} chunk file(s) in {out_dir / store.CHUNK_DIR} cannot be read (cut "
              "short by a crash?) or hold another point's estimates than their name says (copied over?), e.g. "
              f"{bad[0]}: renamed to *.unreadable / *.mismatched; their estimates are computed again", file=log)
    done = store.scan_done(out_dir)  # reads only: no directory yet is no chunk yet
    foreign = sum(1 for (k, _m) in done if k not in keys)
    if foreign:
        print(f"testbed sweep: note: {foreign} chunk group(s) in {out_dir / store.CHUNK_DIR} belong to no point of "
              "this study (made for other settings, or by other testbed code): not reused, left on disk", file=log)

    own_client = cluster = None
    # A Ctrl-C (or SIGTERM) while the embedded cluster starts or warms up is held until the
    # cluster is up and idle (a few seconds): a cluster interrupted half-way through its start
    # cannot be closed (dask's exit hook then fails with "AssertionError: Status.init"), and a
    # worker closed inside the warm-up misses its heartbeats and logs errors. Not with a
    # scheduler of the caller's, whose connection may take its whole timeout.
    embedded = client is None and not scheduler
    finished = interrupted = prepared = False
    try:
        with store.interrupts_held() if embedded else contextlib.nullcontext():
            if client is None and methods:
                if tasks_needed(study, points, truths, done, methods):
                    own_client, cluster = open_client(scheduler, n_workers)
                    client = own_client
                elif scheduler:
                    # nothing left to compute, so nothing to connect to; the address is still
                    # checked (a typo was taken without a word when the sweep was complete)
                    check_scheduler_address(scheduler)
            _prepare(study, out_dir)
            prepared = True
            if client is not None:
                outcome.workers = len(client.scheduler_info().get("workers", {}))
            fixed = seeds_per_task or study.seeds_per_task  # a size asked for is kept for every task
            batch = fixed or _auto_batch(study, len(points), max(1, outcome.workers))
            tasks = (pending_tasks(study, points, truths, done, methods, batch,
                                   taper=0 if fixed else max(1, outcome.workers)) if methods else [])
            if client is not None and tasks:
                # imports, truth reads and one throwaway estimate on every worker at once,
                # outside the compute phase
                client.run(warm_up, list(truths.values()), _probe(tasks[0]))
        _compute(study, points, tasks, client, outcome, out_dir, progress, on_chunk, log, timeout)
        finished = True
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (the CLI raises it as a subclass)
        interrupted = True
        raise
    finally:
        # A (further) interrupt while the cluster closes and the result is written is held to
        # the end: it would leave a half-closed cluster and, after the last chunk, no result.
        with store.interrupts_held(), (_quiet_distributed() if interrupted else contextlib.nullcontext()):
            # bounded: after a Ctrl-C the event loop may be half-way through a call, and an
            # unbounded close can wait forever on workers that are being torn down
            for closable in (own_client, cluster):
                if closable is not None:
                    try:
                        closable.close(timeout=CLOSE_TIMEOUT_S)
                    except Exception:  # closing is best effort: the chunks are already on disk
                        pass
            # The complete result, or the partial one. An interrupt before the directory was
            # prepared (while connecting to a --scheduler) came before the sweep started: nothing
            # is written (a directory of an earlier run keeps its own result.nc).
            if prepared and (finished or interrupted):
                _finish(study, points, out_dir, outcome, missing_methods)
    return outcome


@contextlib.contextmanager
def _quiet_distributed():
    """dask's own log records off while an interrupted sweep closes its cluster: closing the
    nannies half-way through a call logs CancelledError tracebacks ("distributed.nanny -
    ERROR") that say nothing about the sweep, whose message follows."""
    logger = logging.getLogger("distributed")
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        logger.setLevel(level)


def _prepare(study, out_dir):
    """The sweep directory and its ``study.toml`` (atomically), once the study is known good."""
    from testbed.io.atomic import atomic_path

    out_dir.mkdir(parents=True, exist_ok=True)
    if study.text:
        with atomic_path(out_dir / "study.toml") as tmp:
            tmp.write_text(study.text, encoding="utf-8")


def _finish(study, points, out_dir, outcome, missing_methods):
    ds = store.combine(study, points, out_dir, missing_methods=missing_methods)
    store.write_result(ds, out_dir)
    # a report of an earlier result (an "INCOMPLETE SWEEP" one, say) no longer describes this
    # one: removed, as `testbed run` does; `testbed report DIR` makes the new one
    for stale in ("report.html", "report.pdf"):
        (out_dir / stale).unlink(missing_ok=True)
    outcome.estimates_total = int(ds.attrs["estimates_total"])
    outcome.estimates_done = int(ds.attrs["estimates_done"])


def _compute(study, points, tasks, client, outcome, out_dir, progress, on_chunk, log, timeout):
    if not tasks:
        return
    from distributed import as_completed

    from .spec import code_fingerprint

    code = code_fingerprint()
    by_key = {p.key: p for p in points}
    n_methods = len([m for m in study.methods if m not in outcome.missing_methods])
    total = len(points) * n_methods * study.seeds  # what this run can reach
    todo = sum(len(t.seeds) * len(t.methods) for t in tasks)
    bar = None
    if progress is None:
        progress = log.isatty() if hasattr(log, "isatty") else False
    if progress:
        from tqdm import tqdm

        # initial = estimates earlier runs finished; the rate and time left count this run's.
        bar = tqdm(total=total, initial=total - todo, unit="est", desc=f"sweep {study.name}", file=log,
                   dynamic_ncols=True, smoothing=0.05)
    outcome.tasks = len(tasks)
    t0 = time.perf_counter()
    futures = {}
    for spec in tasks:
        fut = client.submit(run_task, spec, pure=False, retries=2)
        futures[fut] = spec
    try:
        for fut in as_completed(list(futures), timeout=timeout):
            spec = futures.pop(fut)
            try:
                # a result held by a worker that died before it reached us is "lost": the
                # scheduler recomputes it, and result() waits for that
                res = fut.result(timeout=timeout)
            except Exception as exc:
                outcome.failures.append(f"point {spec.point_key} seeds {spec.seeds[0]}-{spec.seeds[-1]} "
                                        f"({', '.join(spec.methods)}): {type(exc).__name__}: {exc}")
                store.check_stop()
                continue
            if res.get("code") != code:
                # an external cluster's worker with other testbed code: its numbers would mix
                # two codes in one result under one point key
                outcome.failures.append(f"point {spec.point_key} seeds {spec.seeds[0]}-{spec.seeds[-1]}: the worker "
                                        f"(pid {res.get('pid')}) runs other testbed code than this client (code "
                                        f"{res.get('code')} against {code}): its results are not kept; install the "
                                        "same testbed on the workers")
                store.check_stop()
                continue
            point = by_key[spec.point_key]
            for method, rec in res["methods"].items():
                rec = dict(rec, pid=res["pid"])
                store.write_chunk(out_dir, store.chunk_dataset(rec, point, method, study.name))
                outcome.estimates_computed += len(rec["seed"])
                outcome.estimator_time_s += float(np.nansum(rec["wall_time_s"]))
                outcome.smoother_time_s += float(np.nansum(rec.get("solve_time_s", [])))
                if bar is not None:
                    bar.update(len(rec["seed"]))
            outcome.worker_pids.add(res["pid"])
            outcome.busy_time_s += res.get("busy_s", 0.0)
            outcome.busy_cpu_s += res.get("cpu_s", 0.0)
            outcome.wall_time_s = time.perf_counter() - t0
            if on_chunk is not None:
                on_chunk(outcome, client)
            store.check_stop()      # an interrupt whose exception something swallowed
    except BaseException:
        if futures:  # one request for all (a closed client's tasks would be released anyway)
            client.cancel(list(futures))
        raise
    finally:
        outcome.wall_time_s = time.perf_counter() - t0
        if bar is not None:
            bar.close()
