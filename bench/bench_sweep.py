"""Throughput of ``testbed sweep``: estimates per second of the default record, 1 and 2 workers.

Run: ``PYTHONPATH=. /work/venv/bin/python bench/bench_sweep.py [--seeds 200] [--repeat 3]``.

The default record is the default maneuver (``rising_turn_180``, JSBSim truth from the
cache) seen by the ``example1`` preset (12 channels at 1 Hz, 181 instants), estimated by the
SMACK smoother as paper example 1. Measured:

1. the serial floor: in this process, no dask, one seed at a time: sense + estimate +
   score per estimate, and the part of it inside the smoother's ``solve`` (the floor a
   worker cannot beat, and what of it is not the smoother);
2. ``run_sweep`` on an embedded local cluster of 1 worker and of 2 workers (both started
   first and kept: cluster start-up is not in the rate), ``--repeat`` sweeps of
   ``--seeds`` seeds each, alternating 1, 2, 1, 2 ... so that a change of the machine's
   load hits both alike: estimates per second of the compute phase (first submit to last
   chunk written), its median, and the speed-up 1 -> 2 of the medians;
3. where a worker's time went, per estimate: ``workers x compute wall / estimates`` split
   into the smoother's ``solve`` (measured in the workers) and everything else (problem,
   initial guess, output, sensing, scoring, dask, chunk writes, idle), and the CPU the
   tasks got as a share of that wall time (below ~95 %: other processes took the cores).

The machine is shared: every line carries the load average (1 min) when it was measured,
and the medians are what to quote. The issue's target is 50 estimates/s on 2 cores; the
bench prints whether it is met and, if not, what bounds it.
"""
from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import time
import tomllib
import warnings
from pathlib import Path

from testbed.study.engine import open_client, run_sweep
from testbed.study.spec import expand, parse_study
from testbed.study.tasks import TaskSpec, resolve_truth, run_task

STUDY = """
name = "bench"
examples = [1]
methods = ["smack"]
seeds = {seeds}
first_seed = {first}
"""


def _load() -> float:
    return os.getloadavg()[0]


def _machine_busy_s() -> float:
    """CPU seconds the whole machine has spent busy (all processes, all cores), Linux."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except OSError:
        return float("nan")
    idle = v[3] + (v[4] if len(v) > 4 else 0)  # idle + iowait
    return (sum(v[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s(client) -> float:
    """CPU seconds of this process and of every worker process of ``client``."""
    t = os.times()
    return t.user + t.system + sum(client.run(lambda: sum(os.times()[:2])).values())


def serial_floor(n: int):
    """(median ms per estimate, median ms in solve, cores busy with other processes) of
    ``n`` in-process one-seed tasks."""
    study = parse_study(tomllib.loads(STUDY.format(seeds=1, first=0)), source="<bench>")
    truth = resolve_truth("rising_turn_180", "rising_turn_180", None)
    point = expand(study, {"rising_turn_180": truth.key})[0]

    def one(seed):
        return run_task(TaskSpec(point.key, truth, point.suite, 1, ("smack",), (seed,), study.quantities))

    one(0)  # warm-up: imports, truth read, first-call costs
    busy0, own0, start = _machine_busy_s(), sum(os.times()[:2]), time.perf_counter()
    total, solve = [], []
    for s in range(n):
        t0 = time.perf_counter()
        res = one(1000 + s)
        total.append(time.perf_counter() - t0)
        solve.append(res["methods"]["smack"]["solve_time_s"][0])
    others = max(0.0, (_machine_busy_s() - busy0) - (sum(os.times()[:2]) - own0)) / (time.perf_counter() - start)
    return statistics.median(total) * 1e3, statistics.median(solve) * 1e3, others


def sweep_once(client, n_workers: int, seeds: int, first: int) -> dict:
    """One sweep of ``seeds`` new seeds on ``client``: rate and where the time went."""
    study = parse_study(tomllib.loads(STUDY.format(seeds=seeds, first=first)), source="<bench>")
    load0 = _load()
    busy0, own0, t0 = _machine_busy_s(), _own_cpu_s(client), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = run_sweep(study, Path(tmp) / "bench", client=client, progress=False)
    busy1, own1, t1 = _machine_busy_s(), _own_cpu_s(client), time.perf_counter()
    n_est = out.estimates_computed
    worker_ms = n_workers * out.wall_time_s / n_est * 1e3  # per estimate, all of a worker's time
    smoother_ms = out.smoother_time_s / n_est * 1e3
    return {"rate": out.estimates_per_s, "tasks": out.tasks, "worker_ms": worker_ms, "smoother_ms": smoother_ms,
            "outside": 1.0 - smoother_ms / worker_ms, "cpu_share": out.busy_cpu_s / (n_workers * out.wall_time_s),
            "load": max(load0, _load()), "estimates": n_est,
            # cores the machine's other processes kept busy meanwhile (what the load average,
            # which counts this bench's own workers, cannot tell)
            "others": max(0.0, (busy1 - busy0) - (own1 - own0)) / (t1 - t0)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=200, help="estimates per sweep (default 200)")
    p.add_argument("--repeat", type=int, default=3, help="sweeps per cluster size (default 3; medians)")
    p.add_argument("--serial", type=int, default=20, help="in-process estimates timed (default 20)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="cluster sizes (default 1 2)")
    p.add_argument("--target", type=float, default=50.0, help="target estimates/s (default 50)")
    args = p.parse_args(argv)
    cores = os.cpu_count() or 1
    # two embedded clusters at once: the second's scheduler takes another HTTP port, and
    # closing the first would restore distributed's INFO logging while the second still runs
    warnings.filterwarnings("ignore", message="Port .* is already in use")
    logging.getLogger("distributed").setLevel(logging.ERROR)

    load0 = _load()
    floor_ms, solve_ms, others = serial_floor(args.serial)
    print(f"default record: rising_turn_180, example1 preset (12 channels, 1 Hz, 181 instants), smack, example 1; "
          f"{cores} cores")
    print(f"serial floor (in-process, median of {args.serial}; load {max(load0, _load()):.2f}, other processes "
          f"{others:.2f} cores): {floor_ms:.1f} ms "
          f"per estimate = {1e3 / floor_ms:.1f} estimates/s per core; smoother solve {solve_ms:.1f} ms, outside "
          f"it {floor_ms - solve_ms:.1f} ms ({1 - solve_ms / floor_ms:.0%}: problem, initial guess, output, "
          "sensing, scoring)")

    clients = {}
    try:
        for n in args.workers:
            t0 = time.perf_counter()
            clients[n] = open_client(None, n)
            print(f"  cluster of {n} worker(s) started in {time.perf_counter() - t0:.1f} s (not in the rates)")
        runs = {n: [] for n in args.workers}
        first = 10_000
        for r in range(args.repeat):
            for n in args.workers:
                res = sweep_once(clients[n][0], n, args.seeds, first)
                first += args.seeds  # fresh seeds: nothing is reused between sweeps
                runs[n].append(res)
                print(f"  {n} worker(s), sweep {r + 1}: {res['rate']:.1f} estimates/s ({res['estimates']} in "
                      f"{res['tasks']} tasks; load {res['load']:.2f}); per estimate {res['worker_ms']:.1f} ms of a "
                      f"worker, {res['smoother_ms']:.1f} in the smoother, {res['outside']:.0%} outside it; tasks "
                      f"got {res['cpu_share']:.0%} CPU, other processes {res['others']:.2f} cores", flush=True)
    finally:
        for client, cluster in reversed(clients.values()):  # last opened first: see above
            client.close()
            if cluster is not None:
                cluster.close()

    med = {n: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for n, rs in runs.items()}
    print("medians:")
    for n, m in med.items():
        print(f"  {n} worker(s): {m['rate']:.1f} estimates/s; per estimate {m['worker_ms']:.1f} ms of a worker, "
              f"{m['smoother_ms']:.1f} ms smoother, {m['outside']:.0%} of it outside the smoother; tasks got "
              f"{m['cpu_share']:.0%} CPU (load {m['load']:.2f}, other processes {m['others']:.2f} cores)")
    if 1 in med and 2 in med:
        print(f"  speed-up 1 -> 2 workers: {med[2]['rate'] / med[1]['rate']:.2f}x (ideal 2x)")
    best = max(m["rate"] for m in med.values())
    ok = best >= args.target
    bound = cores / (floor_ms * 1e-3)
    print(f"target {args.target:g} estimates/s: {'met' if ok else 'MISSED'} (best median {best:.1f}/s); "
          f"{cores} cores / serial floor {floor_ms:.1f} ms = {bound:.1f}/s at most, {cores} cores / smoother "
          f"alone {solve_ms:.1f} ms = {cores / (solve_ms * 1e-3):.1f}/s; the target needs <= "
          f"{cores / args.target * 1e3:.0f} ms per estimate per core")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
