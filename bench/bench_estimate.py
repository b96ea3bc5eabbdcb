"""Benchmark of `testbed estimate` (SMACK, Euler model).

1. Median wall time per estimate of each paper example on the scored JSBSim flight (180 s
   record at 1 Hz, sensors of the example presets, seed 1), over --repeats runs after one
   warm-up (the discretization is cached per model and dt); target < 50 ms. Also the
   solve-only time and the iterations.
2. Time and peak traced memory per sample for example-1 channels at 180, 1800, 18000,
   180000 samples (the analytic 180 s turn sampled at 1, 10, 100, 1000 Hz): linear scaling.

BLAS threads: the estimator's linear algebra is on 20-30 state matrices, where a threaded
BLAS only adds synchronization (on a loaded 2-core machine a 6x6 expm took 12 ms threaded
vs 0.02 ms single-threaded). ``estimate()`` itself limits BLAS to one thread (threadpoolctl)
for its duration, so the result no longer depends on the environment; --blas-threads
(default 1) still sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS before numpy is imported, for
the code outside ``estimate()`` (run with --blas-threads 2 to see that the limit holds).

    python bench/bench_estimate.py [--repeats 7] [--sizes 180 1800 18000 180000] [--blas-threads 1]
"""
from __future__ import annotations

import os
import sys


def _blas_threads(argv):
    n = "1"
    if "--blas-threads" in argv:
        n = argv[argv.index("--blas-threads") + 1]
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, n)


_blas_threads(sys.argv[1:])

import argparse  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402

from testbed.estimation import estimate, example_config  # noqa: E402
from testbed.estimation.measurement import CHANNELS  # noqa: E402
from testbed.sensors import load_suite, sense  # noqa: E402
from testbed.synthetic import kinematic_truth  # noqa: E402

_SIGMA = {"angle": 0.1 * np.pi / 180, "acceleration": 0.098, "velocity": 0.5, "length": 5.0}


def _record(n_samples: int, seed: int = 0):
    rate = n_samples / 180.0
    tr = kinematic_truth(duration=180.0 - 1.0 / rate, rate=rate)
    chans = ["ax", "ay", "az", "phi", "theta", "psi", "tas", "alpha", "beta", "range", "bearing", "h"]
    ds = tr[chans]
    rng = np.random.default_rng(seed)
    for c in chans:
        s = _SIGMA[CHANNELS[c]] if c != "bearing" else 0.01 * np.pi / 180
        ds[c] = ds[c] + rng.normal(0.0, s, ds.sizes["time"])
        ds[c].attrs.update(units=tr[c].attrs["units"], sigma=s)
    return ds


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--sizes", type=int, nargs="*", default=[180, 1800, 18000, 180000])
    ap.add_argument("--blas-threads", default="1", help="BLAS threads (set before numpy is imported)")
    ap.add_argument("--examples", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    args = ap.parse_args(argv)
    from threadpoolctl import threadpool_info
    outside = sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
    print(f"BLAS threads: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')} (outside estimate: "
          f"{outside}; inside estimate: 1, threadpoolctl); load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    from testbed.sim.fly import fly_cached
    truth = fly_cached()
    print("example  iterations  median wall per estimate [ms]  (solve only)  median CPU [ms]   target < 50 ms")
    for ex in args.examples:
        meas = sense(truth, load_suite(f"example{ex}"), seed=1)
        res = estimate(meas, example=ex)  # warm-up: discretization cache, imports
        walls, solves, cpus = [], [], []
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            res = estimate(meas, example=ex)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            solves.append(res.solution.wall_time_s)
        print(f"{ex:7d}  {res.iterations:10d}  {1e3 * np.median(walls):10.1f}  ({1e3 * np.median(solves):.1f})"
              f"  {1e3 * np.median(cpus):10.1f}"
              f"{'' if res.success else '  NOT CONVERGED: ' + res.message}")
    print("\nsamples  iterations  wall [s]  CPU [s]  us/sample (CPU)  peak traced memory [MB]  bytes/sample")
    for n in args.sizes:
        meas = _record(n)
        cfg = example_config(1)
        tracemalloc.start()
        t0, c0 = time.perf_counter(), time.process_time()
        res = estimate(meas, cfg)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        N = meas.sizes["time"]
        print(f"{N:7d}  {res.iterations:10d}  {wall:8.2f}  {cpu:7.2f}  {1e6 * cpu / N:15.1f}  {peak / 2**20:16.1f}  "
              f"{peak / N:12.0f}{'' if res.success else '  NOT CONVERGED: ' + res.message}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
