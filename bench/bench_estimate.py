"""Benchmark of `testbed estimate` (SMACK, Euler model).

1. Median wall time per estimate of each paper example on the scored JSBSim flight (180 s
   record at 1 Hz, sensors of the example presets, seed 1), over --repeats runs after one
   warm-up (the discretization is cached per model and dt); target < 50 ms. Also the
   solve-only time and the iterations.
2. Time and peak memory per sample for example-1 channels at 180, 1800, 18000, 180000
   samples (the analytic 180 s turn sampled at 1, 10, 100, 1000 Hz): linear scaling (time
   per sample within 1.5x across sizes), under 2 GB. Each size runs in a child process of
   its own: the time is the CPU time of an ``estimate()`` (the median of 9 at 180 samples, of
   3 at 1,800, one at the larger sizes) without any tracing (tracemalloc
   slows the many small allocations of the per-sample steps 2-5x, unevenly across sizes,
   which once made the scaling look non-linear), and the memory is the child's peak
   resident set during it (VmHWM, reset before the call) less its resident set before it.
   ``--attitude quaternion`` runs the scaling part with the quaternion attitude model (its
   passes are chunked like the Euler model's: memory O(CHUNK n^2) plus O(n) per sample).

BLAS threads: the estimator's linear algebra is on 20-30 state matrices, where a threaded
BLAS only adds synchronization (on a loaded 2-core machine a 6x6 expm took 12 ms threaded
vs 0.02 ms single-threaded). ``estimate()`` itself limits BLAS to one thread (threadpoolctl)
for its duration, so the result no longer depends on the environment; --blas-threads
(default 1) still sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS before numpy is imported, for
the code outside ``estimate()`` (run with --blas-threads 2 to see that the limit holds).

    python bench/bench_estimate.py [--repeats 7] [--sizes 180 1800 18000 180000] [--blas-threads 1]
                                   [--examples 1 2 3 4 5] [--attitude euler|quaternion]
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
import json  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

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


def _status_bytes(field: str) -> int:
    """A ``/proc/self/status`` memory field (VmRSS, VmHWM) in bytes."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak_rss() -> None:
    """Reset the kernel's peak-RSS mark (VmHWM) to the current RSS (Linux >= 4.0)."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def _child(n_samples: int, attitude: str) -> int:
    """One scaling point in this (fresh) process: prints a JSON line."""
    cfg = example_config(1, attitude=attitude)
    estimate(_record(180), cfg)                          # imports, discretization cache
    meas = _record(n_samples)
    _reset_peak_rss()          # so building the record does not count as the estimate's peak
    before = _status_bytes("VmRSS")
    t0, c0 = time.perf_counter(), time.process_time()
    res = estimate(meas, cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = _status_bytes("VmHWM")
    # a small record's one estimate (50-500 ms) jitters by 20-40 % on a shared machine: the
    # median of several (about 2 s of estimates in all, at most 9)
    repeats = int(np.clip(3600 // n_samples, 0, 8))
    walls, cpus = [wall], [cpu]
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        estimate(meas, cfg)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    wall, cpu = float(np.median(walls)), float(np.median(cpus))
    print(json.dumps(dict(N=meas.sizes["time"], iterations=int(res.iterations), wall=wall, cpu=cpu, runs=len(cpus),
                          peak_added=max(peak - before, 0), success=bool(res.success), message=res.message)))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--sizes", type=int, nargs="*", default=[180, 1800, 18000, 180000])
    ap.add_argument("--blas-threads", default="1", help="BLAS threads (set before numpy is imported)")
    ap.add_argument("--examples", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    ap.add_argument("--attitude", choices=["euler", "quaternion"], default="euler",
                    help="attitude model of the scaling part (the examples always use the Euler model)")
    ap.add_argument("--child-size", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_size is not None:
        return _child(args.child_size, args.attitude)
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
    print(f"\n{args.attitude} attitude model, example-1 channels of the analytic turn")
    print("samples  iterations  wall [s]  CPU [s]  us/sample (CPU)  peak RSS added [MB]  bytes/sample  "
          "(each size in a child process; no tracing)")
    per_sample = []
    for n in args.sizes:
        out = subprocess.run([sys.executable, __file__, "--child-size", str(n), "--blas-threads", args.blas_threads,
                              "--attitude", args.attitude],
                             capture_output=True, text=True, check=False)
        if out.returncode != 0:
            print(f"{n:7d}  child failed: {out.stderr.strip().splitlines()[-1:] or out.returncode}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        per_sample.append(r["cpu"] / r["N"])
        print(f"{r['N']:7d}  {r['iterations']:10d}  {r['wall']:8.2f}  {r['cpu']:7.2f}  {1e6 * r['cpu'] / r['N']:15.1f}"
              f"  {r['peak_added'] / 2**20:19.1f}  {r['peak_added'] / r['N']:12.0f}"
              f"{'' if r['success'] else '  NOT CONVERGED: ' + r['message']}", flush=True)
    if len(per_sample) > 1:
        print(f"time per sample, largest / smallest across sizes: {max(per_sample) / min(per_sample):.2f}  "
              "(target <= 1.5)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
