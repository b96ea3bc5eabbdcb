"""The ``testbed`` command: one verb per stage of the pipeline.

    testbed fly [MANEUVER] -o truth.nc              JSBSim flies a maneuver, truth per the contract
    testbed sense truth.nc --sensors S -o meas.nc   measurement records from truth
    testbed estimate meas.nc --example N -o est.nc  the SMACK smoother (or --method ekf-rts); -o optional
    testbed run [MANEUVER] [-o reports/NAME]        fly, sense the five examples, estimate, report
    testbed report RUN_DIR                          rebuild a run's (or a sweep's) report from its files
    testbed sweep STUDY.toml -o sweeps/NAME         a sensor-error study on dask.distributed
    testbed tune meas.nc --example N -o tuned.toml  the forcing weights (Q) by maximum likelihood
    testbed report est.nc [--measurements meas.nc]  the report of one estimate (real flight data)
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from testbed import __version__
from testbed.config import ConfigError
from testbed.errors import FlightDataError


def nonnegative_int(text: str) -> int:
    """argparse type of a count or seed: an integer >= 0, else a usage error (exit 2)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type of an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:      # one message for 0, -1 and "x" alike
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _add_fly(sub) -> None:
    p = sub.add_parser("fly", help="fly a maneuver in JSBSim and write its truth file",
                       description="Fly MANEUVER (a maneuver file, or the name of a shipped one; default "
                                   "rising_turn_180) under the testbed's pilot and write the truth file.")
    p.add_argument("maneuver", nargs="?", default=None, help="maneuver TOML file or shipped name")
    p.add_argument("-o", "--output", type=Path, default=Path("truth.nc"), help="truth file to write (NetCDF)")
    p.add_argument("--no-cache", action="store_true", help="fly even if the truth cache has this maneuver")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="truth cache (default $TESTBED_CACHE or ~/.cache/testbed/truth)")
    p.set_defaults(run=_run_fly)


def check_output(path, option: str = "-o", *, directory: bool = False, expected: str | None = None,
                 source: str = "<command line>", inputs=()) -> None:
    """ConfigError naming ``option`` when ``path`` cannot be written: checked before any work.
    ``expected`` says what the path should be (default: a file or directory this process can
    write). ``inputs``: files the command reads, which ``path`` must not be (writing the
    estimate over its measurement file would lose the record)."""
    import os

    from testbed.io.atomic import output_problem

    problem = output_problem(path, directory=directory)
    for src in inputs:
        if src is not None and os.path.exists(src) and os.path.exists(path) and os.path.samefile(src, path):
            problem = f"{path} is the input file {src}; writing there would replace it"
            expected = expected or "another file name than the input's"
    if problem:
        expected = expected or (f"{'a directory' if directory else 'a file'} this process can write "
                                "(missing parent directories are created)")
        raise ConfigError(source, option, f"{problem}; expected {expected}")


def _run_fly(args) -> int:
    from testbed.io import write_flight_data
    from testbed.sim.fly import fly, fly_cached

    check_output(args.output)  # before a flight of up to a minute

    if args.no_cache:
        ds = fly(args.maneuver, progress=True)
    else:
        ds = fly_cached(args.maneuver, cache_dir=args.cache_dir, progress=True)
    path = write_flight_data(ds, args.output)
    print(f"wrote {path}: {ds.attrs['aircraft']}, {ds.sizes['time']} samples over "
          f"{float(ds['time'][-1]):.0f} s at {ds.attrs['output_rate_hz']:g} Hz")
    if ds.attrs.get("pilot_notes"):
        # flown, but not as the file asked: say so (the file's pilot_notes attribute keeps it)
        print(f"testbed fly: note: the flight is not quite the one the maneuver file asks for: "
              f"{ds.attrs['pilot_notes']}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="testbed", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"testbed {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_fly(sub)
    from testbed.estimation.api import add_parser as add_estimate
    from testbed.sensors.sense import add_parser as add_sense

    from testbed.pipeline import add_parser as add_run
    from testbed.report import add_parser as add_report
    from testbed.estimation.tuning import add_parser as add_tune
    from testbed.study.cli import add_parser as add_sweep

    add_sense(sub)
    add_estimate(sub)
    add_tune(sub)
    add_run(sub)
    add_report(sub)
    add_sweep(sub)
    return parser


def verb_main(verb: str, argv=None) -> int:
    """``python -m <module> ARGS`` of one verb: ``testbed VERB ARGS``, the same parsing and errors."""
    return main([verb, *(sys.argv[1:] if argv is None else argv)])


def main(argv=None) -> int:
    """Entry point of the ``testbed`` command; returns the exit code."""
    try:
        # the verbs' imports (numpy, xarray, scipy, dask) take a second or two: a Ctrl-C in them
        # printed a bare KeyboardInterrupt traceback (exit -2)
        from testbed.sim.fly import FlightError

        parser = build_parser()
    except KeyboardInterrupt:
        print("testbed: interrupted", file=sys.stderr)
        return 130
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except BrokenPipeError:  # e.g. `testbed estimate ... --check | head`: the reader left
        sys.stdout = open(os.devnull, "w")
        return 0
    # bad input, and a file that cannot be read or written (an OSError names itself)
    except (ConfigError, FlightDataError, FlightError, OSError) as exc:
        print(f"testbed {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"testbed {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
