"""Wall time per estimate of SMACK, EKF-RTS and the generic sparse least-squares reference.

Run: ``/work/venv/bin/python bench/bench_methods.py [--repeat 5] [--examples 1 2 3 4 5]
[--truth kinematic|jsbsim] [--seed 1]``.

The record is the default 180 s maneuver sensed at 1 Hz with each paper example's preset
(``testbed.sensors`` ``exampleN``): the truth is :func:`testbed.synthetic.kinematic_truth`
(180 s at 20 Hz) or, with ``--truth jsbsim``, the cached JSBSim flight
(:func:`testbed.sim.fly.fly_cached`). Timed per method, from the same problem and initial
guess (building the problem and the guess is common to all and not timed):

* ``smack``: :func:`testbed.estimation.smack.solve` (config's max_iterations / rel_tol);
* ``ekf-rts``: :func:`testbed.estimation.ekf_rts.solve`, iterated, same stopping rule,
  including its smoothed covariance (SMACK's covariance is a separate pass, timed as
  ``smack+cov`` for a like-for-like figure);
* ``reference``: :func:`testbed.estimation.reference.solve_reference` (sparse direct
  Levenberg-Marquardt at this size), timed ``--ref-repeat`` times.

Printed: the median wall time of each, J' reached, and the ratios smack/ekf-rts and
smack/reference (below 1: SMACK is faster).
"""
from __future__ import annotations

import argparse
import statistics
import time

from testbed.estimation import build_problem, ekf_rts, example_config, smack
from testbed.estimation.init import initial_guess
from testbed.estimation.reference import solve_reference
from testbed.sensors import load_suite, sense


def _median_time(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5, help="timed runs of smack / ekf-rts (default 5)")
    p.add_argument("--ref-repeat", type=int, default=1, help="timed runs of the reference (default 1)")
    p.add_argument("--examples", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    p.add_argument("--truth", choices=["kinematic", "jsbsim"], default="kinematic")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)

    if args.truth == "jsbsim":
        from testbed.sim.fly import fly_cached
        truth = fly_cached()
    else:
        from testbed.synthetic import kinematic_truth
        truth = kinematic_truth(duration=180.0, rate=20.0)
    print(f"truth: {args.truth} ({truth.sizes['time']} instants), 1 Hz records, seed {args.seed}; "
          f"median of {args.repeat} (reference: {args.ref_repeat})")
    print(f"{'ex':>2} {'N':>4} {'n':>3}  {'smack s':>8} {'+cov s':>8} {'ekf-rts s':>9} {'ref s':>8}  "
          f"{'it S/E':>7}  {'J smack':>12} {'J ekf-rts':>12} {'J ref':>12}  {'S/E':>5} {'S+c/E':>5} {'S/ref':>6}")
    for ex in args.examples:
        meas = sense(truth, load_suite(f"example{ex}"), seed=args.seed)
        cfg = example_config(ex)
        pb = build_problem(meas, cfg, f"example {ex}")
        x0, d, _ = initial_guess(pb)
        kw = dict(max_iterations=cfg.max_iterations, rel_tol=cfg.rel_tol)
        t_s, s = _median_time(lambda: smack.solve(pb, x0, d, **kw), args.repeat)
        t_c, _ = _median_time(lambda: smack.smoothed_covariance(pb, s.X), args.repeat)
        t_e, e = _median_time(lambda: ekf_rts.solve(pb, x0, d, **kw), args.repeat)
        t_r, r = _median_time(lambda: solve_reference(pb, x0, d), args.ref_repeat)
        flag = "" if (s.converged and e.converged) else "  (not converged: " + \
            ", ".join(n for n, o in (("smack", s), ("ekf-rts", e)) if not o.converged) + ")"
        print(f"{ex:>2} {pb.N:>4} {pb.n:>3}  {t_s:8.3f} {t_s + t_c:8.3f} {t_e:9.3f} {t_r:8.3f}  "
              f"{s.iterations:>3}/{e.iterations:<3}  {s.cost_history[-1]:12.6f} {e.cost_history[-1]:12.6f} "
              f"{r[2]:12.6f}  {t_s / t_e:5.2f} {(t_s + t_c) / t_e:5.2f} {t_s / t_r:6.2f}{flag}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
