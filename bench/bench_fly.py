"""Benchmark: flight speed of the truth generator (issue 2).

Prints, for the default maneuver (or the one named on the command line):
* end-to-end speed of `fly` (load, trim, fly under the pilot, record, convert to the flat
  frame) as simulated seconds per wall second, the median of several runs;
* the flight loop alone (pilot + recorder + JSBSim);
* bare JSBSim stepping the same aircraft, same step, no pilot and no recording;
* the ratio of the two (the pilot's and the recorder's cost);
* peak resident memory of a fresh process that flies once (JSBSim's C++ heap included).

Run by hand:  python bench/bench_fly.py [MANEUVER] [--repeat N]
Targets: >= 300x real time, < 300 MB peak.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time


def _bare_jsbsim(m, seconds: float) -> float:
    from testbed.sim import jsbsim_adapter as jsb
    from testbed.sim.fly import _model_for, initial_position

    fm = _model_for(m)
    lat, lon, alt = initial_position(m)
    fm.initialise_trimmed(jsb.InitialCondition(lat=lat, lon=lon, alt=alt, tas=m.tas, heading=m.heading))
    n = round(seconds * m.integration_rate)
    run = fm.fdm.run
    t0 = time.perf_counter()
    for _ in range(n):
        run()
    return seconds / (time.perf_counter() - t0)


def _peak_memory(maneuver: str | None) -> float:
    code = ("import resource, sys; from testbed.sim.fly import fly; fly(sys.argv[1] if len(sys.argv) > 1 else None);"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    args = [sys.executable, "-c", code] + ([maneuver] if maneuver else [])
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout.split()
    return int(out[-1]) / 1024.0  # ru_maxrss is in KiB on Linux


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("maneuver", nargs="?", default=None)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    from testbed.sim.fly import fly_raw, truth_dataset
    from testbed.sim.maneuver import load_maneuver

    m = load_maneuver(args.maneuver)
    end_to_end, loop = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        raw = fly_raw(m)
        truth_dataset(m, raw)
        end_to_end.append(m.duration / (time.perf_counter() - t0))
        loop.append(m.duration / raw.wall_time)
    bare = statistics.median(_bare_jsbsim(m, m.duration) for _ in range(args.repeat))
    e2e, lp = statistics.median(end_to_end), statistics.median(loop)
    peak = _peak_memory(args.maneuver)
    result = {"maneuver": m.name, "aircraft": m.aircraft, "simulated_s": m.duration,
              "fly_end_to_end_x_realtime": round(e2e, 1), "flight_loop_x_realtime": round(lp, 1),
              "bare_jsbsim_x_realtime": round(bare, 1), "bare_over_loop_ratio": round(bare / lp, 2),
              "peak_rss_MB": round(peak, 1)}
    print(f"maneuver {m.name} ({m.aircraft}, {m.duration:g} s simulated, median of {args.repeat})")
    print(f"  fly end to end (load, trim, pilot, record, flat frame): {e2e:8.1f} x real time   target >= 300")
    print(f"  flight loop (JSBSim + pilot + recorder):                {lp:8.1f} x real time")
    print(f"  bare JSBSim stepping, no pilot, no recording:           {bare:8.1f} x real time")
    print(f"  bare / loop (cost of the pilot and the recorder):       {bare / lp:8.2f}")
    print(f"  peak resident memory of one flight (fresh process):     {peak:8.1f} MB         target < 300")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
