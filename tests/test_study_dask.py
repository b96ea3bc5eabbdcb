"""Sweeps on real dask clusters: a worker killed mid-study, an interrupted study resumed.

Both run a small example-1 study on the default maneuver (JSBSim truth flown into a
temporary cache, ~1 s) and compare every stored number with the same tasks computed in this
process. Every process started here is on 127.0.0.1, has a bounded lifetime and is killed
in teardown; every wait has a timeout.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest
import xarray as xr

from testbed.config import ConfigError
from testbed.study import store
from testbed.study.engine import plan, run_sweep
from testbed.study.spec import parse_study
from testbed.study.tasks import TaskSpec, run_task

PY = sys.executable

STUDY = """
name = "small"
examples = [1]
methods = ["smack"]
seeds = 3
seeds_per_task = 1

[[axis]]
name = "radar_rate"
channels = ["range", "bearing"]
field = "rate"
values = [1.0, 0.2]
"""

# The same code on the same inputs in another process: only the reduction order of a
# threaded BLAS may differ, which moves these error statistics by ~1e-12 relative at most.
RTOL = 1e-8


def _study(tmp_path, text=STUDY):
    path = tmp_path / "small.toml"
    path.write_text(text)
    return parse_study(tomllib.loads(text), text=text, source=str(path))


def _check_against_serial(study, result: xr.Dataset, cache):
    """Every (point, seed) of the result equals run_task computed here."""
    points, truths = plan(study, cache)
    for p in points:
        ref = run_task(TaskSpec(p.key, truths[p.maneuver], p.suite, p.example, ("smack",),
                                study.seed_values, study.quantities))["methods"]["smack"]
        sel = dict(zip(("maneuver", *(a.name for a in study.axes), "example"), p.index))
        got = result.isel(sel).sel({"method": "smack"})
        np.testing.assert_array_equal(got["status"].values, ref["status"])
        assert list(got["status"].values) == [1] * study.seeds
        for name, vals in ref["values"].items():
            np.testing.assert_allclose(got[name].values, vals, rtol=RTOL, err_msg=name)


def _spawn(args, log):
    return subprocess.Popen([PY, "-m", *args], stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore"))


def _kill(proc):
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=20)


@pytest.fixture
def cluster(tmp_path):
    """A dask scheduler and two single-threaded workers, separate processes on loopback."""
    sched_file = tmp_path / "scheduler.json"
    log = open(tmp_path / "cluster.log", "w")
    procs = {}
    # --idle-timeout bounds the scheduler's life should teardown never run.
    procs["scheduler"] = _spawn(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                                 "--no-dashboard", "--scheduler-file", str(sched_file),
                                 "--idle-timeout", "300"], log)
    deadline = time.monotonic() + 60
    while not sched_file.is_file():
        assert time.monotonic() < deadline, "scheduler did not start in 60 s"
        assert procs["scheduler"].poll() is None, (tmp_path / "cluster.log").read_text()
        time.sleep(0.1)
    for i in range(2):
        procs[f"worker{i}"] = _spawn(["distributed.cli.dask_worker", "--scheduler-file", str(sched_file),
                                      "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                                      "--death-timeout", "60", "--name", f"w{i}"], log)
    try:
        yield sched_file, procs
    finally:
        for p in procs.values():
            _kill(p)
        log.close()


@pytest.mark.slow
def test_worker_killed_mid_study_gives_complete_results(tmp_path, cluster):
    from distributed import Client

    sched_file, procs = cluster
    import json

    address = json.loads(sched_file.read_text())["address"]
    with Client(address, timeout="30s") as probe:
        probe.wait_for_workers(2, timeout=60)
        pid_of = probe.run(os.getpid)  # worker address -> process id
    assert len(pid_of) == 2
    proc_of_pid = {p.pid: name for name, p in procs.items()}
    killed = {}

    def kill_a_busy_worker(outcome, client):
        if killed:
            return
        busy = [w for w, keys in client.processing().items() if keys]
        if not busy:
            return
        victim = pid_of[busy[0]]
        os.kill(victim, signal.SIGKILL)  # the worker process dies mid-task
        killed["pid"], killed["at_chunk"] = victim, outcome.estimates_computed

    # 24 one-estimate tasks (~50 ms each) for 2 workers: when the first chunk arrives the
    # workers still hold queued or running tasks, so there is always a busy one to kill
    study = _study(tmp_path, STUDY.replace("seeds = 3", "seeds = 12"))
    out = run_sweep(study, tmp_path / "sweep", scheduler=address, cache_dir=tmp_path / "cache",
                    progress=False, on_chunk=kill_a_busy_worker, timeout=150)
    assert killed, ("no worker was busy after a chunk: the test did not kill anything", out.failures[:2])
    assert proc_of_pid[killed["pid"]].startswith("worker")
    assert procs[proc_of_pid[killed["pid"]]].wait(timeout=20) != 0
    assert killed["at_chunk"] < out.estimates_total  # killed before the end
    assert out.complete and not out.failures, (out.failures, out.estimates_computed)
    assert out.estimates_computed == out.estimates_total == 2 * 12
    assert out.worker_pids <= set(pid_of.values())
    result = xr.open_dataset(out.result_path).load()
    assert result.attrs["complete"] == 1
    _check_against_serial(study, result, tmp_path / "cache")


@pytest.mark.slow
def test_interrupted_study_resumes_without_redoing(tmp_path):
    study = _study(tmp_path, STUDY.replace("seeds = 3", "seeds = 4"))
    sweep = tmp_path / "sweep"
    cache = tmp_path / "cache"
    first_key = _first_key(study, cache)  # flies the truth here, so the subprocess only reads it
    log = open(tmp_path / "sweep.log", "w")
    # -X faulthandler: should it hang, SIGABRT makes it print every thread's stack to the log
    proc = subprocess.Popen([PY, "-X", "faulthandler", "-m", "testbed.study.cli", str(tmp_path / "small.toml"),
                             "-o", str(sweep), "--workers", "1", "--cache-dir", str(cache), "--no-progress"],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(store.scan_done(sweep).get((first_key, "smack"), ())) < 2:
            assert time.monotonic() < deadline, "no chunks in 120 s"
            assert proc.poll() is None, (tmp_path / "sweep.log").read_text()
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: a terminal signals the whole process group
        try:
            rc = proc.wait(timeout=300)  # stopping a local cluster after Ctrl-C took up to 130 s on a loaded machine
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            time.sleep(5)
            pytest.fail("no exit 300 s after Ctrl-C; its threads:\n" + (tmp_path / "sweep.log").read_text()[-20000:])
    finally:
        _kill(proc)
        log.close()
    text = (tmp_path / "sweep.log").read_text()
    assert rc == 130, text
    # the workers ignore the terminal's SIGINT and dask's close-down records are off: the one
    # message is the sweep's (each worker printed CancelledError tracebacks before)
    assert "Traceback" not in text and "distributed." not in text, text
    assert "interrupted; finished chunks are kept" in text, text
    chunks = {p.name: p.stat().st_mtime_ns for p in (sweep / "chunks").glob("*.nc")}
    assert 2 <= len(chunks) < 8, text
    partial = xr.open_dataset(sweep / "result.nc").load()
    assert partial.attrs["complete"] == 0 and partial.attrs["estimates_done"] == len(chunks)

    out = run_sweep(study, sweep, n_workers=1, cache_dir=cache, progress=False, timeout=150)
    assert out.complete and out.estimates_computed == 8 - len(chunks)  # nothing finished is redone
    for name, mtime in chunks.items():  # and nothing finished is lost or rewritten
        assert (sweep / "chunks" / name).stat().st_mtime_ns == mtime
    result = xr.open_dataset(out.result_path).load()
    _check_against_serial(study, result, cache)

    again = run_sweep(study, sweep, progress=False, cache_dir=cache)  # all done: no cluster, no work
    assert again.estimates_computed == 0 and again.tasks == 0 and again.complete
    # nothing to connect to, yet a --scheduler that is not an address is still refused
    with pytest.raises(ConfigError, match=r"--scheduler: 'foo' is not a dask scheduler's address"):
        run_sweep(study, sweep, progress=False, cache_dir=cache, scheduler="foo")


def _first_key(study, cache):
    points, _ = plan(study, cache)
    return points[0].key


@pytest.mark.slow
def test_a_swallowed_interrupt_still_stops_the_sweep(tmp_path):
    """A Ctrl-C whose KeyboardInterrupt something swallowed (raised inside a ``__del__``:
    Python prints "Exception ignored" and goes on; seen once, exit 0) is recorded by the
    sweep command's handler: the sweep stops at the next chunk, as for a Ctrl-C."""
    study = _study(tmp_path, STUDY.replace("seeds = 3", "seeds = 4"))
    seen = []

    def swallowed_ctrl_c(outcome, client):
        if not seen:
            seen.append(outcome.estimates_computed)
            store.STOP_REQUESTED.append(signal.SIGINT)   # the handler ran; its exception was lost

    try:
        with pytest.raises(KeyboardInterrupt):
            run_sweep(study, tmp_path / "sweep", n_workers=1, cache_dir=tmp_path / "cache", progress=False,
                      on_chunk=swallowed_ctrl_c, timeout=150)
    finally:
        store.STOP_REQUESTED.clear()
    partial = xr.open_dataset(tmp_path / "sweep" / "result.nc").load()
    assert partial.attrs["complete"] == 0 and partial.attrs["estimates_done"] == seen[0] < 8
