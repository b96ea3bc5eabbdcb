"""The ``sweep`` verb: ``testbed sweep STUDY.toml -o sweeps/NAME [--scheduler ADDRESS]``.

Wire it with ``add_parser(subparsers)``; the parser sets ``run`` (returns the exit code):
0 when every estimate of the study is in the result, 1 when tasks failed or methods are
missing (run the same command again to complete it), 2 on a bad study or option (from the
caller's ConfigError handler; nothing is written), 130 when interrupted by Ctrl-C and 143
by SIGTERM (finished chunks kept, a partial result written; rerun to resume).
"""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from pathlib import Path

__all__ = ["add_parser", "run", "main", "Terminated"]


from .store import Terminated  # noqa: E402  (the class the sweep raises for SIGTERM)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (SLURM's and Kubernetes' way to stop a job) raises :class:`Terminated` in the
    main thread, like Ctrl-C's KeyboardInterrupt: the finished chunks stay, a partial
    result is written. Chunk writes hold it until they are done (``store.interrupts_held``).
    Both are also recorded (``store.STOP_REQUESTED``), so that one whose exception was
    swallowed still stops the sweep at the next chunk and sets the exit code."""
    from .store import STOP_REQUESTED, signal_handlers

    def on_term(signum, frame):
        STOP_REQUESTED.append(signum)
        raise Terminated()

    def on_int(signum, frame):
        STOP_REQUESTED.append(signum)
        raise KeyboardInterrupt()

    STOP_REQUESTED.clear()
    try:
        with signal_handlers({signal.SIGTERM: on_term, signal.SIGINT: on_int}):
            yield
    finally:
        STOP_REQUESTED.clear()


def _errors_in(result_path) -> tuple[int, int, str]:
    """(estimates with status -1, estimates run, the first one's message) of a result file."""
    import numpy as np
    import xarray as xr

    try:
        with xr.open_dataset(result_path) as ds:
            status = ds["status"].values
            messages = ds["message"].values
    except (OSError, ValueError, KeyError):
        return 0, 0, ""
    bad = status == -1
    run = int(np.count_nonzero(status != -2))
    first = str(messages[bad].ravel()[0]) if bad.any() else ""
    return int(np.count_nonzero(bad)), run, first


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sweep`` verb to an argparse subparsers object (sets ``run``)."""
    from testbed.cli import positive_int

    p = subparsers.add_parser(
        "sweep", help="run a sensor-error study (grid of settings x seeds x examples x methods) on dask",
        description="Run STUDY.toml: every point of its grid of sensor-error settings, maneuvers and "
                    "examples, estimated by each method for N noise seeds. Results go to "
                    "OUT/result.nc as they finish (per-chunk files under OUT/chunks); running the "
                    "same command again resumes and redoes nothing finished.")
    p.add_argument("study", type=Path, help="study file (TOML; see docs/studies.md)")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="sweep directory (default sweeps/<study name>)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running dask scheduler, tcp://HOST:PORT (default: a local cluster on this "
                        "machine's cores)")
    p.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="workers of the local cluster (default: the number of cores)")
    p.add_argument("--seeds", type=positive_int, default=None, metavar="N", help="override the study's seed count")
    p.add_argument("--seeds-per-task", type=positive_int, default=None, metavar="N",
                   help="seeds per dask task (default: the study's, else automatic)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="truth cache (default $TESTBED_CACHE or ~/.cache/testbed/truth)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    """Run the ``sweep`` verb."""
    from testbed.cli import check_output

    from .engine import run_sweep
    from .spec import load_study
    from .store import check_stop

    study = load_study(args.study)
    out = args.output if args.output is not None else Path("sweeps") / study.name
    check_output(out, directory=True, expected="a sweep directory to create or resume")
    result = out / "result.nc"

    def result_stamp():
        return result.stat().st_mtime_ns if result.is_file() else None

    before = result_stamp()  # an interrupt before the sweep started leaves an earlier result as it was
    try:
        with _sigterm_as_interrupt():
            outcome = run_sweep(study, out, scheduler=args.scheduler, n_workers=args.workers, seeds=args.seeds,
                                seeds_per_task=args.seeds_per_task, cache_dir=args.cache_dir,
                                progress=False if args.no_progress else None)
            if not outcome.complete:
                check_stop()   # swallowed after the last chunk of an incomplete run: interrupted
    except KeyboardInterrupt as exc:
        how, rc = ("terminated (SIGTERM)", 143) if isinstance(exc, Terminated) else ("interrupted", 130)
        if result_stamp() != before:
            print(f"testbed sweep: {how}; finished chunks are kept in {out}/chunks and a partial "
                  f"{out}/result.nc written; run the same command again to resume", file=sys.stderr)
        else:  # stopped before anything was planned
            print(f"testbed sweep: {how} before the sweep started; nothing written", file=sys.stderr)
        return rc
    rate = (f", {outcome.estimates_per_s:.1f} estimates/s on {outcome.workers} workers"
            if outcome.estimates_computed else "")
    print(f"wrote {outcome.result_path}: {outcome.estimates_done} of {outcome.estimates_total} estimates "
          f"({outcome.estimates_computed} computed now in {outcome.wall_time_s:.1f} s{rate})")
    for f in outcome.failures:
        print(f"testbed sweep: task failed: {f}", file=sys.stderr)
    errors, total, example = _errors_in(outcome.result_path)
    if errors:
        # status -1 is a finding of a sweep, not its failure; but a sweep where every estimate
        # raised (a suite that lacks a channel the example fits) exited 0 without a word
        print(f"testbed sweep: {errors} of {total} estimates raised an error (status -1), e.g.: {example}",
              file=sys.stderr)
        if errors == total:
            print("testbed sweep: no estimate of this sweep could be made; fix the study (its sensors, examples or "
                  "axes) and run it again", file=sys.stderr)
            return 1
    if not outcome.complete:
        print("testbed sweep: the result is incomplete; run the same command again to complete it",
              file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    """``python -m testbed.study.cli STUDY.toml -o sweeps/NAME``: ``testbed sweep``."""
    from testbed.cli import verb_main

    return verb_main("sweep", argv)


if __name__ == "__main__":
    raise SystemExit(main())
