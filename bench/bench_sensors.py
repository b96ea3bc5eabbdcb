"""Throughput of ``testbed sense``: realizations per second for the default record.

Run: ``/work/venv/bin/python bench/bench_sensors.py [--runs 1000] [--repeat 5] [--sensors example1]``.

The record is the default truth, :func:`testbed.synthetic.kinematic_truth` (180 s at
20 Hz); each realization is the full measurement set of the preset at 1 Hz. The target
(issue 3) is 1000 realizations in under 1 s. Reported: best and median wall time over the
repeats, realizations per second from the best, and the peak memory traced by
``tracemalloc`` during one call (NumPy reports its array allocations to it), plus the
process's peak resident set size.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
import tracemalloc

from testbed.sensors import PRESETS, load_suite, sense
from testbed.synthetic import kinematic_truth


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1000, help="realizations per call (default 1000)")
    p.add_argument("--repeat", type=int, default=5, help="timed calls (default 5)")
    p.add_argument("--sensors", default="example1", help=f"preset or sensors file (default example1; {', '.join(PRESETS)})")
    p.add_argument("--target", type=float, default=1.0, help="wall-time budget for one call [s] (default 1)")
    args = p.parse_args(argv)

    truth = kinematic_truth(duration=180.0, rate=20.0)
    suite = load_suite(args.sensors)
    sense(truth, suite, seed=0, runs=args.runs)  # warm-up: imports, caches
    times = []
    for i in range(args.repeat):
        t0 = time.perf_counter()
        meas = sense(truth, suite, seed=i, runs=args.runs)
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    sense(truth, suite, seed=0, runs=args.runs)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux

    best, median = min(times), statistics.median(times)
    cells = meas.sizes["run"] * meas.sizes["time"] * len(meas.data_vars)
    print(f"sense: {suite.name} ({len(suite.channels)} channels) on kinematic_truth 180 s @ 20 Hz "
          f"({truth.sizes['time']} instants) -> {meas.sizes['time']} instants x {args.runs} runs "
          f"({cells / 1e6:.2f} M values)")
    print(f"  wall time per call: best {best * 1e3:.1f} ms, median {median * 1e3:.1f} ms over {args.repeat}")
    print(f"  throughput: {args.runs / best:,.0f} realizations/s (best), {args.runs / median:,.0f} (median)")
    print(f"  peak traced memory per call: {peak / 2**20:.1f} MiB; process peak RSS {rss_kib / 1024:.0f} MiB")
    ok = best < args.target
    print(f"  target: {args.runs} realizations in < {args.target:g} s: {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
