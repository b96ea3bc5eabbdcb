"""``testbed run``: fly a maneuver, make the five measurement sets, estimate, report.

    run_pipeline()                                   # the paper's rising 180-deg turn
    run_pipeline("f16_loop", out_dir="reports/loop", methods=("smack",))

The run directory (see ``docs/report.md``)::

    RUN_DIR/truth.nc                          truth of the maneuver (flight-data contract)
    RUN_DIR/measurements/example{N}.nc        the paper's measurement set N (sensor preset N)
    RUN_DIR/estimates/example{N}_{method}.nc  estimate of set N by one method
    RUN_DIR/run.json                          manifest: what ran, with what, how it ended
    RUN_DIR/report.html, RUN_DIR/report.pdf   the report, built from the files above only

Each file is written atomically when its stage finishes and ``run.json`` is rewritten
(atomically) after every stage, so an interrupted run keeps everything it finished and
its manifest says how far it got. A rerun into the same directory redoes every stage
(the truth comes from the flight cache when the maneuver is unchanged) and overwrites the
files; stale files of methods or examples no longer run are ignored by the report, which
follows the manifest.

A method that is not registered in :data:`testbed.estimation.api.METHODS` is recorded as
``unavailable`` (``testbed run --method`` refuses such a name as bad input); an estimator
that raises is recorded as ``error`` with its message; a solution that did not converge is
written and recorded as ``not converged``. None of those stops the run; the report says so
on its first page. Bad input and a flight that fails are found before the run directory is
touched; a stage that fails later leaves the manifest ``failed`` with its message.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import shlex
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import xarray as xr

import testbed
from testbed.io.atomic import atomic_path

__all__ = ["EXAMPLES", "DEFAULT_METHODS", "MANIFEST", "run_pipeline", "default_out_dir", "software_versions",
           "read_manifest", "write_json_atomic", "measurement_path", "estimate_path", "add_parser", "run",
           "main"]

#: The paper's five examples (Table 1); measurement set N uses sensor preset ``exampleN``.
EXAMPLES = (1, 2, 3, 4, 5)
#: Methods run on each measurement set.
DEFAULT_METHODS = ("smack", "ekf-rts")
#: Manifest file name inside a run directory.
MANIFEST = "run.json"
#: Version of the manifest's layout (bump when keys change meaning).
MANIFEST_VERSION = 1


def measurement_path(run_dir: Path, example: int) -> Path:
    """``RUN_DIR/measurements/example{N}.nc``."""
    return Path(run_dir) / "measurements" / f"example{int(example)}.nc"


def estimate_path(run_dir: Path, example: int, method: str) -> Path:
    """``RUN_DIR/estimates/example{N}_{method}.nc``."""
    return Path(run_dir) / "estimates" / f"example{int(example)}_{method}.nc"


def default_out_dir(maneuver_name: str) -> Path:
    """``reports/<maneuver-name>`` (relative to the working directory)."""
    return Path("reports") / maneuver_name


def software_versions() -> dict:
    """Versions of Python, the platform and every package the pipeline and report use."""
    import importlib.metadata as md

    out = {"python": platform.python_version(), "platform": platform.platform(), "testbed": testbed.__version__}
    for pkg in ("jsbsim", "numpy", "scipy", "xarray", "netCDF4", "matplotlib"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def write_json_atomic(obj, path: Path) -> Path:
    """Write ``obj`` as JSON to ``path`` via a temporary file in the same directory."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=2, sort_keys=False, default=_json_default)
        fh.write("\n")
    return path


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def read_manifest(run_dir: Path) -> dict | None:
    """The run's manifest, or None when the directory has none."""
    p = Path(run_dir) / MANIFEST
    if not p.is_file():
        return None
    with open(p, encoding="utf-8") as fh:
        return json.load(fh)


class _Progress:
    """One line per stage on stderr, only when stderr is a terminal."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.k = total, 0
        self.enabled = bool(enabled) and sys.stderr.isatty()

    def start(self, what: str):
        self.k += 1
        if self.enabled:
            print(f"[{self.k}/{self.total}] {what} ...", end="", file=sys.stderr, flush=True)
        return time.perf_counter()

    def done(self, t0: float, note: str = ""):
        if self.enabled:
            print(f" {time.perf_counter() - t0:.1f} s{(' ' + note) if note else ''}", file=sys.stderr, flush=True)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _estimate_one(meas: xr.Dataset, example: int, method: str, max_iterations: int | None, source: str,
                  attitude: str | None = None, forcing: dict | None = None):
    """(status, message, iterations, dataset or None, wall) of one estimate; never raises.
    ``forcing`` overrides the example's forcing weights (the maneuver's ``[estimation]``)."""
    from testbed.estimation.api import METHODS, estimate
    from testbed.estimation.examples import example_config

    t0 = time.perf_counter()
    if method not in METHODS:
        return ("unavailable", f"method {method!r} is not registered in testbed.estimation.api.METHODS "
                f"(available: {', '.join(sorted(METHODS))})", 0, None, 0.0)
    cfg = example_config(example, method=method)
    if forcing:
        cfg = cfg.with_(forcing={**cfg.forcing, **forcing})
    if max_iterations is not None:
        cfg = cfg.with_(max_iterations=int(max_iterations))
    try:
        res = estimate(meas, cfg, source=source, attitude=attitude)
    except Exception as exc:  # an estimator bug must not lose the rest of the run
        tb = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return "error", tb, 0, None, time.perf_counter() - t0
    wall = time.perf_counter() - t0
    iterations = res.iterations if isinstance(res.iterations, int) else str(res.iterations)
    if res.dataset is None:
        return "error", f"no estimate: {res.message}", iterations, None, wall
    status = "converged" if res.success else "not converged"
    return status, str(res.message), iterations, res.dataset, wall


def run_pipeline(maneuver=None, out_dir=None, seed: int = 0, methods=DEFAULT_METHODS, progress: bool = True,
                 *, examples=EXAMPLES, truth: xr.Dataset | None = None, max_iterations: int | None = None,
                 cache_dir=None, report: bool = True, command_line: str | None = None,
                 attitude: str | None = None) -> Path:
    """Fly, sense the paper's five measurement sets, estimate each with each method, report.

    Parameters
    ----------
    maneuver : str or Path, optional
        Maneuver file or shipped name (default ``rising_turn_180``). Ignored when ``truth``
        is given.
    out_dir : str or Path, optional
        Run directory (created); default ``reports/<maneuver name>``.
    seed : int
        Seed of the sensor noise; measurement set N uses ``seed`` (every set its own
        streams, see :func:`testbed.sensors.sense`).
    methods : sequence of str
        Estimation methods; one not registered is recorded as ``unavailable``.
    progress : bool
        Stage lines (and the flight's progress bar) on stderr when it is a terminal.
    examples : sequence of int
        Paper examples to run (1..5).
    truth : xarray.Dataset, optional
        Truth to use instead of flying (e.g. a truth file, or synthetic truth in tests).
    max_iterations : int, optional
        Overrides the examples' iteration limit (a debugging aid; 1 forces non-convergence).
    cache_dir : Path, optional
        Flight cache (default ``$TESTBED_CACHE`` or ``~/.cache/testbed/truth``).
    report : bool
        Build ``report.html`` and ``report.pdf`` at the end.
    command_line : str, optional
        Recorded in the manifest (the CLI passes its argv).
    attitude : {"euler", "quaternion"}, optional
        Attitude model of every estimate (default: the examples', Euler angles). A method
        the model refuses (the quaternion model takes ``smack`` and ``ekf-rts``) is recorded
        as ``error`` with the estimator's message.

    Returns
    -------
    pathlib.Path
        The run directory.

    Raises
    ------
    ConfigError, FlightError, FlightDataError
        Bad input (a maneuver, settings, an output directory that cannot be written) or a
        flight that cannot be completed: raised before the run directory is touched, so a
        refused rerun leaves the earlier run as it was.
    RunFailed
        A later stage that cannot finish: the manifest is left with ``status: failed`` and
        ``error: {stage, message}`` (the report says so); the stage's exception is the cause.
        The files of the stages before it are kept (``testbed run`` exits 1, not 2: it is
        not refused input, something was written).
    """
    from testbed.config import ConfigError
    from testbed.estimation.config import ATTITUDE_MODELS
    from testbed.io import read_flight_data, write_flight_data
    from testbed.cli import check_output
    from testbed.sensors import load_suite, sense

    # Everything that can be checked is checked before the run directory is touched: a
    # refused rerun must leave the previous run's manifest and report as they were.
    examples = tuple(int(n) for n in examples)
    methods = tuple(dict.fromkeys(methods))
    bad = [n for n in examples if n not in EXAMPLES]
    if bad or not examples:
        raise ConfigError("<run_pipeline>", "examples", f"expected paper examples among {list(EXAMPLES)}, "
                                                        f"got {list(examples)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError("<run_pipeline>", "seed", f"expected a non-negative integer, got {seed!r}")
    if max_iterations is not None and (isinstance(max_iterations, bool) or int(max_iterations) != max_iterations
                                       or max_iterations < 1):
        raise ConfigError("<run_pipeline>", "max_iterations",
                          f"expected a positive integer, got {max_iterations!r}")
    if attitude is not None and attitude not in ATTITUDE_MODELS:
        raise ConfigError("<run_pipeline>", "attitude", f"expected one of {list(ATTITUDE_MODELS)}, got {attitude!r}")
    suites = {n: load_suite(f"example{n}") for n in examples}
    if truth is None:
        from testbed.sim.maneuver import load_maneuver

        m = load_maneuver(maneuver)
        name = m.name
    else:
        m = None
        name = str(truth.attrs.get("maneuver", "truth"))
    # how this maneuver's examples are estimated (its [estimation] table; a truth file made
    # by `testbed fly` carries its maneuver's text)
    est = m if m is not None else _maneuver_of_truth(truth)
    est_forcing = dict(est.estimation_forcing) if est is not None else {}
    if attitude is None and est is not None:
        attitude = est.estimation_attitude
    run_dir = Path(out_dir) if out_dir is not None else default_out_dir(name)
    check_output(run_dir, "out_dir (-o)", directory=True, expected="a run directory to create or write into",
                 source="<run_pipeline>")
    bar = _Progress(2 + len(examples) * (1 + len(methods)) + int(report), progress)

    # 1. truth: flown before the directory is touched (a trim that fails, a stall or the
    # ground end the flight with a FlightError and leave an earlier run in place)
    t_run = time.perf_counter()
    t0 = bar.start(f"fly {name}")
    if truth is None:
        from testbed.sim.fly import fly_cached

        try:
            truth_ds = fly_cached(m, cache_dir=cache_dir, progress=progress)
        except BaseException:
            if bar.enabled:  # end the stage line before the error message
                print(file=sys.stderr)
            raise
    else:
        truth_ds = truth

    (run_dir / "measurements").mkdir(parents=True, exist_ok=True)
    (run_dir / "estimates").mkdir(parents=True, exist_ok=True)
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "status": "running",
        "started": _now(),
        "finished": None,
        "command_line": command_line if command_line is not None else " ".join(shlex.quote(a) for a in sys.argv),
        "maneuver": name,
        "maneuver_source": (str(m.source) if m is not None else "truth given to run_pipeline"),
        "seed": int(seed),
        "examples": list(examples),
        "methods": list(methods),
        "max_iterations_override": max_iterations,
        "attitude": attitude,
        "forcing_overrides": est_forcing,
        "versions": software_versions(),
        "stages": [],
        "truth": None,
        "measurements": {},
        "estimates": {},
    }
    mpath = run_dir / MANIFEST

    def stage(name_, t0):
        manifest["stages"].append({"stage": name_, "wall_time_s": time.perf_counter() - t0})
        write_json_atomic(manifest, mpath)

    # The new manifest first: from here on the report follows it, never the old files.
    write_json_atomic(manifest, mpath)
    # Old reports must not outlive the data they describe.
    for stale in ("report.html", "report.pdf"):
        (run_dir / stale).unlink(missing_ok=True)

    current = "truth"
    try:
        write_flight_data(truth_ds, run_dir / "truth.nc")
        manifest["truth"] = {"file": "truth.nc", "flight_wall_time_s": truth_ds.attrs.get("wall_time_s"),
                             "samples": int(truth_ds.sizes["time"])}
        bar.done(t0)
        stage("truth", t0)

        # the estimator's compiled kernels first (about 10 s on first use, then numba's cache):
        # each estimate's wall time is then its own
        current = "load the estimator's compiled kernels"
        t0 = bar.start(current)
        from .estimation.kernels import warm_up
        warm_up()
        bar.done(t0)
        stage("kernels", t0)

        # 2-3. measurements, estimates
        for n in examples:
            current = f"sense example{n}"
            t0 = bar.start(current)
            meas = sense(truth_ds, suites[n], seed=seed)
            mp = measurement_path(run_dir, n)
            write_flight_data(meas, mp)
            manifest["measurements"][str(n)] = {"file": str(mp.relative_to(run_dir)), "preset": f"example{n}",
                                                "seed": int(seed)}
            bar.done(t0)
            stage(current, t0)
            meas = read_flight_data(mp, kind="measurements")  # estimate exactly what the file holds
            for method in methods:
                current = f"estimate example{n} {method}"
                t0 = bar.start(current)
                status, message, iters, ds, wall = _estimate_one(meas, n, method, max_iterations, str(mp),
                                                                 attitude, est_forcing)
                ep = estimate_path(run_dir, n, method)
                entry = {"example": n, "method": method, "status": status, "message": message,
                         "iterations": iters, "wall_time_s": wall, "file": None}
                if ds is not None:
                    write_flight_data(ds, ep)
                    entry["file"] = str(ep.relative_to(run_dir))
                else:
                    ep.unlink(missing_ok=True)
                manifest["estimates"][f"example{n}_{method}"] = entry
                bar.done(t0, status)
                stage(current, t0)
    except Exception as exc:
        raise _failed(manifest, mpath, run_dir, current, exc, bar) from exc

    manifest["status"] = "complete"
    manifest["finished"] = _now()
    manifest["wall_time_s"] = time.perf_counter() - t_run
    write_json_atomic(manifest, mpath)
    if report:
        from testbed.report import build_report

        t0 = bar.start("report")
        try:
            build_report(run_dir)
        except Exception as exc:
            raise _failed(manifest, mpath, run_dir, "report", exc, bar) from exc
        bar.done(t0)
        manifest["stages"].append({"stage": "report", "wall_time_s": time.perf_counter() - t0})
        manifest["wall_time_s"] = time.perf_counter() - t_run
        write_json_atomic(manifest, mpath)
    return run_dir


def _failed(manifest, mpath, run_dir, stage_name, exc, bar) -> "RunFailed":
    """Mark the manifest failed at ``stage_name`` (if the disk still lets it be written) and
    return the :class:`RunFailed` that says what happened."""
    # A stage that cannot finish (a file that cannot be written, a sensor model that refuses
    # the truth, a report that cannot be built) ends the run; the manifest says where and
    # why, so that what finished is marked failed rather than passed off as complete.
    if bar.enabled:
        print(file=sys.stderr)
    manifest["status"] = "failed"
    manifest["finished"] = _now()
    manifest["error"] = {"stage": stage_name,
                         "message": traceback.format_exception_only(type(exc), exc)[-1].strip()}
    try:
        write_json_atomic(manifest, mpath)
        recorded = f"{MANIFEST} says so"
    except OSError as werr:       # the disk that refused the stage may refuse this too
        recorded = f"{MANIFEST} could not be updated ({werr.strerror or werr}) and may still say 'running'"
    return RunFailed(f"{run_dir}: the run failed at stage {stage_name!r} ({manifest['error']['message']}); the "
                     f"files of the stages before it are kept and {recorded}")


class RunFailed(RuntimeError):
    """A stage of :func:`run_pipeline` failed after the run directory was written."""


def _maneuver_of_truth(truth: xr.Dataset):
    """The maneuver a truth file was flown from (its ``maneuver_text`` attribute), or None
    when the file does not carry one or it no longer parses."""
    from testbed.config import ConfigError
    from testbed.sim.maneuver import parse_maneuver

    text = truth.attrs.get("maneuver_text")
    if not text:
        return None
    import tomllib

    try:
        return parse_maneuver(tomllib.loads(str(text)), text=str(text), source="<truth maneuver_text>")
    except (tomllib.TOMLDecodeError, ConfigError):
        return None


#: The testbed's own method: a run fails when one of its estimates does not succeed.
PRIMARY_METHOD = "smack"


def run_status(run_dir: Path) -> int:
    """The exit code of a run: 1 if an estimate of the testbed's own method (SMACK) did not
    converge or failed its verdict, if any estimator raised, or, in a run without SMACK, if
    any estimate did not succeed; else 0.

    A comparison method's estimate that does not succeed (the one-pass EKF-RTS of example 5
    on the default run fails the fit check: heading 18 deg off) is a finding of the run, not
    a failure of it: the report's first page shows it in red, and the exit code stays 0."""
    man = read_manifest(run_dir) or {}
    estimates = list(man.get("estimates", {}).values())
    with_primary = any(e.get("method") == PRIMARY_METHOD for e in estimates)

    def fails(e):
        if e["status"] == "error":
            return True
        return e["status"] == "not converged" and (e.get("method") == PRIMARY_METHOD or not with_primary)

    return 1 if any(fails(e) for e in estimates) else 0


# -- CLI ----------------------------------------------------------------------------------
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``run`` verb to an argparse subparsers object (sets ``run``)."""
    from testbed.cli import nonnegative_int, positive_int
    from testbed.estimation.config import ATTITUDE_MODELS

    p = subparsers.add_parser(
        "run", help="fly a maneuver, make the five measurement sets, estimate with both methods, report",
        description="Fly MANEUVER (default: the paper's rising 180-deg turn), make the paper's five measurement "
                    "sets, estimate each with every method, and write the datasets and report.html / report.pdf "
                    "to the run directory. Exit code 0: every SMACK estimate succeeded (a comparison method's "
                    "failure is shown in the report); 1: a SMACK estimate did not converge or failed its "
                    "verdict, or an estimator raised (the report says so); 2: bad input.")
    p.add_argument("maneuver", nargs="?", default=None, help="maneuver TOML file or shipped name")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="RUN_DIR",
                   help="run directory (default reports/<maneuver name>)")
    p.add_argument("--truth", type=Path, default=None, metavar="TRUTH.nc",
                   help="use this truth file instead of flying")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the sensor noise (default 0)")
    p.add_argument("--method", action="append", dest="methods", default=None, metavar="METHOD",
                   help="estimation method, one of testbed.estimation.api.METHODS (repeatable; default: smack "
                        "and ekf-rts)")
    p.add_argument("--example", action="append", type=int, dest="examples", default=None, metavar="N",
                   choices=EXAMPLES, help="paper example to run (repeatable; default all five)")
    p.add_argument("--attitude", choices=ATTITUDE_MODELS, default=None,
                   help="attitude model of every estimate (default: Euler angles, the paper's; quaternion "
                        "for flight through the vertical, e.g. f16_loop)")
    p.add_argument("--max-iterations", type=positive_int, default=None, help="override the iteration limit")
    p.add_argument("--cache-dir", type=Path, default=None, help="flight cache directory")
    p.add_argument("--no-report", action="store_true", help="write the datasets only")
    p.set_defaults(run=run)
    return p


def _command_line(args) -> str:
    """The ``testbed run`` command equivalent to parsed ``args`` (for the manifest)."""
    parts = ["testbed", "run"]
    if args.maneuver is not None:
        parts.append(str(args.maneuver))
    for flag, value in (("-o", args.output), ("--truth", args.truth), ("--seed", args.seed),
                        ("--attitude", args.attitude), ("--max-iterations", args.max_iterations),
                        ("--cache-dir", args.cache_dir)):
        if value is not None:
            parts += [flag, str(value)]
    for m in args.methods or ():
        parts += ["--method", m]
    for n in args.examples or ():
        parts += ["--example", str(n)]
    if args.no_report:
        parts.append("--no-report")
    return " ".join(shlex.quote(p) for p in parts)


def run(args) -> int:
    """Run the ``run`` verb; see :func:`add_parser` for the exit codes."""
    from testbed.config import ConfigError
    from testbed.io import read_flight_data

    from testbed.estimation.api import METHODS

    if args.truth is not None and args.maneuver is not None:
        raise ConfigError("<command line>", "--truth", f"give a maneuver ({args.maneuver}) or --truth, not both")
    # A method name the registry does not know is a typo on the command line, refused here;
    # run_pipeline itself (the Python API) records such a method as "unavailable".
    for m in args.methods or ():
        if m not in METHODS:
            raise ConfigError("<command line>", "--method", f"unknown method {m!r}; expected one of "
                                                            f"{', '.join(METHODS)}")
    truth = read_flight_data(args.truth, kind="truth") if args.truth is not None else None
    try:
        run_dir = run_pipeline(args.maneuver, args.output, seed=args.seed,
                               methods=tuple(args.methods or DEFAULT_METHODS), progress=True,
                               examples=tuple(args.examples or EXAMPLES), truth=truth,
                               max_iterations=args.max_iterations, cache_dir=args.cache_dir,
                               report=not args.no_report, command_line=_command_line(args),
                               attitude=args.attitude)
    except RunFailed as exc:
        print(f"testbed run: error: {exc}", file=sys.stderr)
        return 1
    man = read_manifest(run_dir)
    notes = read_flight_data(run_dir / "truth.nc", kind="truth").attrs.get("pilot_notes")
    if notes:           # as `testbed fly` says it (the report's maneuver page has it too)
        print(f"testbed run: note: the flight is not quite the one the maneuver file asks for: {notes}",
              file=sys.stderr)
    for key, e in man["estimates"].items():
        print(f"{key}: {e['status']}" + (f" ({e['iterations']} iterations, {e['wall_time_s']:.1f} s)"
                                          if e["status"] in ("converged", "not converged") else
                                          f": {e['message']}"))
    if not args.no_report:
        print(f"wrote {run_dir / 'report.html'} and {run_dir / 'report.pdf'} ({man['wall_time_s']:.1f} s)")
    else:
        print(f"wrote the datasets to {run_dir} ({man['wall_time_s']:.1f} s)")
    return run_status(run_dir)


def main(argv=None) -> int:
    """``python -m testbed.pipeline [MANEUVER] [-o RUN_DIR]``: ``testbed run``."""
    from testbed.cli import verb_main

    return verb_main("run", argv)


if __name__ == "__main__":
    raise SystemExit(main())
