"""Throughput of ``testbed sweep``: estimates per second of the default record, 1 and 2 workers.

Run: ``/work/venv/bin/python bench/bench_sweep.py [--seeds 40] [--workers 1 2]``.

The default record is the default maneuver (``rising_turn_180``, JSBSim truth from the
cache) seen by the ``example1`` preset (12 channels at 1 Hz, 181 instants), estimated by the
SMACK smoother as paper example 1. Three measurements:

1. in-process, no dask: sense + estimate + score of one seed, serially (the floor a worker
   cannot beat: the per-estimate cost of the smoother itself);
2. ``run_sweep`` on an embedded local cluster of 1 worker, then 2 workers, over ``--seeds``
   seeds of that one point: estimates per second over the compute phase (first submit to
   last chunk written; cluster start-up is reported apart), and the speed-up 1 -> 2.

The issue's target is 50 estimates/s on this 2-core machine; the bench prints whether it is
met and, if not, the per-estimate floor of step 1 that bounds it (2 cores / floor).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import xarray as xr

from testbed.study.engine import run_sweep
from testbed.study.spec import expand, parse_study
from testbed.study.tasks import TaskSpec, resolve_truth, run_task

STUDY = """
name = "bench"
examples = [1]
methods = ["smack"]
seeds = {seeds}
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=40, help="estimates per cluster run (default 40)")
    p.add_argument("--serial", type=int, default=5, help="in-process estimates timed (default 5)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="cluster sizes (default 1 2)")
    p.add_argument("--target", type=float, default=50.0, help="target estimates/s (default 50)")
    args = p.parse_args(argv)

    study = parse_study(__import__("tomllib").loads(STUDY.format(seeds=args.seeds)), source="<bench>")
    truth = resolve_truth("rising_turn_180", "rising_turn_180", None)
    point = expand(study, {"rising_turn_180": truth.key})[0]
    # 1. serial floor: one task of one seed at a time, in this process (truth memoized).
    run_task(TaskSpec(point.key, truth, point.suite, 1, ("smack",), (0,), study.quantities))  # warm-up
    times = []
    for s in range(args.serial):
        t0 = time.perf_counter()
        run_task(TaskSpec(point.key, truth, point.suite, 1, ("smack",), (1000 + s,), study.quantities))
        times.append(time.perf_counter() - t0)
    floor = statistics.median(times)
    print(f"default record: {point.maneuver}, example1 preset ({len(point.suite.channels)} channels, 1 Hz), "
          f"smack, example 1; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start "
          "(other processes on the machine share the cores: rerun when the load is ~0)")
    print(f"  in-process, serial: {floor * 1e3:.0f} ms per estimate (median of {args.serial}; sense + "
          f"estimate + score) = {1 / floor:.1f} estimates/s per core")

    rates = {}
    for n in args.workers:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            out = run_sweep(study, Path(tmp) / "bench", n_workers=n, progress=False)
            total = time.perf_counter() - t0
            with xr.open_dataset(out.result_path) as res:
                busy = float(res["wall_time_s"].sum())  # time the estimator itself ran, all workers
        rates[n] = out.estimates_per_s
        print(f"  {n} worker(s): {out.estimates_computed} estimates in {out.wall_time_s:.2f} s = "
              f"{out.estimates_per_s:.2f} estimates/s ({out.tasks} tasks; {total - out.wall_time_s:.1f} s "
              f"cluster start, truth and result outside the compute phase); inside the estimator "
              f"{busy / (n * out.wall_time_s):.0%} of the workers' time ({busy / out.estimates_computed * 1e3:.0f} "
              f"ms per estimate there)")
    if 1 in rates and 2 in rates:
        print(f"  speed-up 1 -> 2 workers: {rates[2] / rates[1]:.2f}x (ideal 2x; per-estimate efficiency "
              f"{rates[2] / (2 / floor):.0%} of 2 / serial floor)")
    best = max(rates.values())
    ok = best >= args.target
    print(f"  target {args.target:g} estimates/s: {'met' if ok else 'MISSED'}"
          + ("" if ok else f" -- bounded by the estimator: {os.cpu_count()} cores / {floor * 1e3:.0f} ms = "
                           f"{(os.cpu_count() or 1) / floor:.1f} estimates/s at best; the target needs "
                           f"< {(os.cpu_count() or 1) / args.target * 1e3:.0f} ms per estimate"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
