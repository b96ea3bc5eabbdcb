"""Benchmark of `testbed estimate` (SMACK, Euler model).

1. Median wall time per estimate of each paper example (180 s record at 1 Hz, sensors of
   the example presets), over --repeats runs; target < 50 ms.
2. Time and peak memory per sample for example-1 channels at 180, 1800, 18000, 180000
   samples (the 180 s turn sampled at 1, 10, 100, 1000 Hz), to show linear scaling.

    python bench/bench_estimate.py [--repeats 5] [--sizes 180 1800 18000 180000]
"""
from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np

from testbed.estimation import estimate
from testbed.estimation.measurement import CHANNELS
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth

_SIGMA = {"angle": 0.1 * np.pi / 180, "acceleration": 0.098, "velocity": 0.5, "length": 5.0}


def _record(n_samples: int, seed: int = 0):
    rate = n_samples / 180.0
    tr = kinematic_truth(duration=180.0 - 1.0 / rate, rate=rate) if rate > 1 else kinematic_truth(
        duration=180.0 - 1.0, rate=1.0)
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
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="*", default=[180, 1800, 18000, 180000])
    args = ap.parse_args(argv)
    truth = kinematic_truth()
    print("example  iterations  median wall time per estimate [ms]  (solve only [ms])")
    for ex in range(1, 6):
        meas = sense(truth, load_suite(f"example{ex}"), seed=1)
        walls, solves, its = [], [], None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = estimate(meas, example=ex)
            walls.append(time.perf_counter() - t0)
            solves.append(res.solution.wall_time_s)
            its = res.iterations
        print(f"{ex:7d}  {its:10d}  {1e3 * np.median(walls):10.1f}  ({1e3 * np.median(solves):.1f})"
              f"{'' if res.success else '  NOT CONVERGED: ' + res.message}")
    print("\nsamples  iterations  wall [s]  us/sample  peak memory [MB]  bytes/sample")
    for n in args.sizes:
        meas = _record(n)
        tracemalloc.start()
        t0 = time.perf_counter()
        res = estimate(meas, _config())
        wall = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        N = meas.sizes["time"]
        print(f"{N:7d}  {res.iterations:10d}  {wall:8.2f}  {1e6 * wall / N:9.1f}  {peak / 2**20:16.1f}  "
              f"{peak / N:12.0f}{'' if res.success else '  NOT CONVERGED'}")
    return 0


def _config():
    from testbed.estimation import example_config
    return example_config(1)


if __name__ == "__main__":
    raise SystemExit(main())
