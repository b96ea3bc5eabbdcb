"""The work of a sweep: small picklable task specs, and the function a dask worker runs.

A task is one grid point and a batch of seeds: the worker senses each seed once and
estimates it with every method of the task, then scores the estimates against the truth.
What crosses the network is small: a :class:`TaskSpec` (the point's sensor suite, a few
kB) out, and per method a dict of per-seed numbers (:func:`run_task`) back. The truth
itself never travels: each worker process reads it once from the truth cache (or flies it
there, if the worker cannot see the client's cache) and keeps it for the following tasks.
"""
from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from testbed.metrics import QUANTITIES, aligned_times, error_series, sigma_name

__all__ = ["TruthRef", "TaskSpec", "resolve_truth", "load_truth", "run_task", "score_estimate",
           "warm_up", "tune_process", "STATUS_CONVERGED", "STATUS_NOT_CONVERGED", "STATUS_ERROR", "PARAMETER_KINDS",
           "ERROR_STATS", "PARAMETER_SCORES", "scored_names"]

#: ``status`` of one estimate in the result.
STATUS_CONVERGED, STATUS_NOT_CONVERGED, STATUS_ERROR = 1, 0, -1

#: Estimated constants of an estimate file, ``{channel}_{kind}``, and the sensor attribute
#: holding the value the sensor models applied.
PARAMETER_KINDS = {"bias": "sensor_bias", "scale_factor": "sensor_scale_factor", "delay": "sensor_delay"}
#: Statistics of a quantity's error (``{q}_error_{stat}``) and scores of an estimated
#: constant (``{channel}_{kind}_{score}``) that :func:`score_estimate` writes.
ERROR_STATS = ("mean", "dev", "max", "rms")
PARAMETER_SCORES = ("error", "sigma", "true")


def scored_names(quantities=None) -> set[str]:
    """Every variable name :func:`score_estimate` can write: for each quantity (default: all
    of :data:`testbed.metrics.QUANTITIES`) its error statistics and ``_nees``, and for each
    channel of the flight-data contract and each of :data:`PARAMETER_KINDS` the scores of
    that constant. (Which constants appear depends on the estimator; all are listed.)"""
    from testbed.sensors.suite import CHANNEL_NAMES

    names = set()
    for q in (QUANTITIES if quantities is None else quantities):
        names.update(f"{q}_error_{stat}" for stat in ERROR_STATS)
        names.add(f"{q}_nees")
    for channel in CHANNEL_NAMES:
        for kind in PARAMETER_KINDS:
            names.update(f"{channel}_{kind}_{score}" for score in PARAMETER_SCORES)
    return names


@dataclass(frozen=True)
class TruthRef:
    """Where a worker finds the truth of one maneuver.

    Attributes
    ----------
    label : str
        The ``maneuver`` coordinate.
    kind : {"maneuver", "file"}
        A maneuver flown through :func:`testbed.sim.fly.fly_cached`, or a truth file.
    key : str
        Content key (maneuver cache key, or SHA-256 of the truth file).
    path : str
        The truth file (the cache entry, for a maneuver).
    maneuver : Maneuver or None
        The parsed maneuver (a few kB), so that a worker that cannot see ``path`` flies it.
    cache_dir : str or None
        Truth cache the client used.
    attitude : str or None
        The attitude model the maneuver's ``[estimation]`` table asks for (``testbed run``'s
        default for it, and the sweep's), None for the Euler default.
    forcing : tuple of (str, float)
        The ``[estimation.forcing]`` overrides of the example's forcing weights.
    """

    label: str
    kind: str
    key: str
    path: str
    maneuver: object = None
    cache_dir: str | None = None
    attitude: str | None = None
    forcing: tuple = ()


@dataclass(frozen=True)
class TaskSpec:
    """One task: a point of the grid and a batch of seeds, for some methods.

    Attributes
    ----------
    point_key : str
    truth : TruthRef
    suite : SensorSuite
        The point's sensor suite (the base suite with the point's settings applied).
    example : int
    methods : tuple of str
    seeds : tuple of int
    quantities : tuple of str
        Table-2 quantities scored.
    score_sigmas : bool
        Also score the estimators' per-instant 1-sigmas (``*_nees``): the full estimate
        output (the smoothed covariance of every instant) instead of the lean one.
    attitude : str or None
        The study's ``attitude`` (overrides the maneuver's ``[estimation]`` one).
    """

    point_key: str
    truth: TruthRef
    suite: object
    example: int
    methods: tuple
    seeds: tuple
    quantities: tuple
    score_sigmas: bool = False
    attitude: str | None = None


def _file_key(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def resolve_truth(spec: str, label: str, cache_dir: Path | None) -> TruthRef:
    """Client side: make sure the truth of maneuver entry ``spec`` exists; return its ref.

    A maneuver (shipped name or ``.toml``) is flown once here through ``fly_cached`` (a
    content-keyed cache: later runs and every worker read the file); a ``.nc`` entry is a
    truth file, validated here.
    """
    from testbed.io import read_flight_data
    from testbed.sim.fly import cache_key, default_cache_dir, fly_cached
    from testbed.sim.maneuver import load_maneuver

    if spec.endswith(".nc"):
        from testbed.pipeline import _maneuver_of_truth

        path = Path(spec).resolve()
        m = _maneuver_of_truth(read_flight_data(path, kind="truth"))     # the file's own maneuver, if it says
        return TruthRef(label=label, kind="file", key=_file_key(path), path=str(path), **_estimation_of(m))
    m = load_maneuver(spec)
    cache = Path(cache_dir if cache_dir is not None else default_cache_dir()).resolve()
    fly_cached(m, cache_dir=cache)
    key = cache_key(m)
    return TruthRef(label=label, kind="maneuver", key=key, path=str(cache / f"{m.name}-{key[:24]}.nc"),
                    maneuver=m, cache_dir=str(cache), **_estimation_of(m))


def _estimation_of(m) -> dict:
    """The ``attitude`` and ``forcing`` of a maneuver's ``[estimation]`` table (as ``testbed
    run`` estimates it: ``f16_loop`` asks for the quaternion model and its own weights)."""
    if m is None:
        return {}
    return {"attitude": m.estimation_attitude, "forcing": tuple(sorted(dict(m.estimation_forcing).items()))}


# Truth per worker process, by content key: read once, reused by every later task (a truth
# is ~1 MB; a worker holds the few maneuvers of a study).
_TRUTH_MEMO: dict = {}


def load_truth(ref: TruthRef):
    """The truth Dataset of ``ref`` (memoized per process)."""
    ds = _TRUTH_MEMO.get(ref.key)
    if ds is not None:
        return ds
    from testbed.io import read_flight_data

    if ref.kind == "file" or Path(ref.path).is_file():
        ds = read_flight_data(ref.path, kind="truth")
    else:  # a worker on another machine: fly into its own cache (once per machine)
        from testbed.sim.fly import fly_cached

        ds = fly_cached(ref.maneuver, cache_dir=ref.cache_dir if ref.cache_dir and
                        Path(ref.cache_dir).is_dir() else None)
    ds.load()
    _TRUTH_MEMO[ref.key] = ds
    return ds


#: glibc ``mallopt`` parameters and the values :func:`tune_process` gives them. [bytes]
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20
_TUNED = {"done": False}


def tune_process() -> bool:
    """Make this process's allocator keep the estimator's arrays (once; True if it did).

    A dask nanny starts its worker with ``MALLOC_TRIM_THRESHOLD_=65536``, and a fixed trim
    threshold also freezes glibc's mmap threshold at 128 kB: every covariance-sized array
    (181 x 20 x 20 doubles = 580 kB) of every iteration is then a fresh ``mmap`` and its
    page faults -- measured +35 % per estimate (40 -> 55 ms, example 1). Raising both
    thresholds lets such arrays come from the heap, as in a plain process. Only the malloc
    thresholds change; on a non-glibc system this does nothing.
    """
    if _TUNED["done"]:
        return False
    _TUNED["done"] = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) and libc.mallopt(_M_TRIM_THRESHOLD, 2 * MMAP_THRESHOLD)
        return bool(ok)
    except (OSError, AttributeError):  # not glibc
        return False


def warm_up(refs, probe=None) -> int:
    """Prepare a worker process: allocator, imports, truths, and one estimate (discarded).

    Run on every worker before the first task (``Client.run``), so that the compute phase
    does not pay the imports, truth reads and first-call costs (lazy imports, caches) one
    worker after the other; returns the process id.

    Parameters
    ----------
    refs : list of TruthRef
    probe : TaskSpec, optional
        A task run once and thrown away (one seed of the first point).
    """
    tune_process()
    import testbed.estimation.api  # noqa: F401  (heavy import, done once here)
    import testbed.sensors  # noqa: F401

    for ref in refs:
        load_truth(ref)
    if probe is not None:
        run_task(probe)
    return os.getpid()


def _parameter_factor(channel: str, kind: str) -> tuple[float, str]:
    """Factor from SI to the report unit of an estimated constant, and that unit."""
    from testbed.io import VARIABLES

    if kind == "bias":
        if channel in QUANTITIES:
            _, unit, factor, _ = QUANTITIES[channel]
            return factor, unit
        return 1.0, VARIABLES[channel].units
    return (1.0, "1") if kind == "scale_factor" else (1.0, "s")


def score_estimate(est, meas, truth, quantities) -> tuple[dict, dict]:
    """Error summary of one estimate: ({name: value}, {name: units}).

    For each quantity ``q`` (Table-2 report units): ``q_error_mean``, ``q_error_dev``
    (standard deviation over the record) and ``q_error_max`` (largest absolute error); when
    the estimate holds the quantity's 1-sigma ``q_sigma`` (a full estimate file, not a lean
    one), also ``q_nees``, the mean over the record of ``(error / sigma)^2`` (the normalized
    error squared of that one component: 1 on average if the sigmas are honest; instants
    without a finite, positive sigma are left out). For each estimated constant ``p``
    (``alpha_bias`` ...): ``p_error`` (estimate minus the value the sensor models applied),
    ``p_sigma`` (the estimator's 1-sigma) and ``p_true``, in the report unit of the channel.
    """
    values, units = {}, {}
    times = aligned_times(est, truth)                             # once per estimate, not per quantity
    for q in quantities:
        _, unit, factor, _ = QUANTITIES[q]
        try:
            err = error_series(est, truth, q, times)              # SI
        except KeyError:  # the estimate does not hold what this quantity needs
            err = None
        d = np.array([]) if err is None else err * factor
        d = d[np.isfinite(d)]
        # rms = sqrt(mean^2 + dev^2): what a bias sweep moves (dev alone hides a constant offset)
        stats = (np.mean(d), np.std(d), np.max(np.abs(d)), np.sqrt(np.mean(d * d))) if d.size else (np.nan,) * 4
        for suffix, v in zip(ERROR_STATS, stats):
            values[f"{q}_error_{suffix}"] = float(v)
            units[f"{q}_error_{suffix}"] = unit
        if sigma_name(q) in est:
            values[f"{q}_nees"] = _nees(err, est[sigma_name(q)].values)
            units[f"{q}_nees"] = "1"
    for name in est.data_vars:
        name = str(name)
        for kind, attr in PARAMETER_KINDS.items():
            channel = name[: -len(kind) - 1]
            if name.endswith("_" + kind) and channel in meas.data_vars and est[name].ndim == 0:
                factor, unit = _parameter_factor(channel, kind)
                true = float(meas[channel].attrs.get(attr, 0.0))
                value = float(est[name].values)
                sig = float(est[f"{name}_sigma"].values) if f"{name}_sigma" in est else np.nan
                values[f"{name}_error"] = (value - true) * factor
                values[f"{name}_sigma"] = sig * factor
                values[f"{name}_true"] = true * factor
                for s in PARAMETER_SCORES:
                    units[f"{name}_{s}"] = unit
    return values, units


def _nees(d, sigma) -> float:
    """Mean over the record of ``(d / sigma)^2``, error ``d`` and 1-sigma in the same units
    (NaN if there is no error series or no instant with a finite, positive sigma)."""
    if d is None:
        return float("nan")
    s = np.broadcast_to(sigma, d.shape)
    ok = np.isfinite(d) & np.isfinite(s) & (s > 0)
    return float(np.mean((d[ok] / s[ok]) ** 2)) if ok.any() else float("nan")


def _one_estimate(meas, truth, example, method, quantities, score_sigmas=False, attitude=None, forcing=()):
    from testbed.estimation.api import estimate
    from testbed.estimation.examples import example_config

    t0 = time.perf_counter()
    try:
        cfg = example_config(example, method=method)
        if forcing:
            cfg = cfg.with_(forcing={**cfg.forcing, **dict(forcing)})
        # lean unless the sigmas are scored: the scorer then reads values and the constants'
        # sigmas only, so the per-instant sigmas (the smoothed covariance of every instant)
        # and residuals are not built
        res = estimate(meas, cfg, attitude=attitude, lean=not score_sigmas)
    except Exception as exc:  # a failed estimate is a result of the study, not a crash of it
        return {}, {}, STATUS_ERROR, 0, time.perf_counter() - t0, f"{type(exc).__name__}: {exc}", 0.0
    values, units = ({}, {}) if res.dataset is None else score_estimate(res.dataset, meas, truth, quantities)
    status = STATUS_CONVERGED if res.success else STATUS_NOT_CONVERGED
    iters = res.iterations if isinstance(res.iterations, int) else int(np.max(res.iterations))
    solve = res.extra.get("solve_time_s")
    if solve is None:  # a multi-run record: its runs' solves
        solve = sum(r.extra.get("solve_time_s", 0.0) for r in res.extra.get("results", []))
    return (values, units, status, iters, float(res.wall_time_s or time.perf_counter() - t0), str(res.message),
            float(solve))


def run_task(spec: TaskSpec) -> dict:
    """Sense and estimate every seed of ``spec``; the worker's entry point.

    Returns
    -------
    dict
        ``{"point_key", "pid", "methods": {method: {"seed": [...], "status": [...],
        "iterations": [...], "wall_time_s": [...], "message": [...], "solve_time_s": [...],
        "values": {name: [...]}, "units": {name: unit}}}, "busy_s": task wall time, "cpu_s":
        CPU time of the task's thread, "code": the worker's :func:`~.spec.code_fingerprint`}``, lists
        over ``spec.seeds``; a value an estimate did not produce is NaN. ``solve_time_s`` is
        the method's own part of ``wall_time_s`` (for the throughput bench, not stored).
    """
    from testbed.sensors import sense

    t0, c0 = time.perf_counter(), time.thread_time()
    tune_process()
    truth = load_truth(spec.truth)
    out = {m: {"seed": [], "status": [], "iterations": [], "wall_time_s": [], "message": [],
               "solve_time_s": [], "rows": [], "units": {}} for m in spec.methods}
    for seed in spec.seeds:
        try:
            meas = sense(truth, spec.suite, seed=int(seed), truth_source=spec.truth.label)
        except Exception as exc:  # the same for every seed and method: record it as the result
            meas, failure = None, f"sensing failed: {type(exc).__name__}: {exc}"
        for m in spec.methods:
            if meas is None:
                row = ({}, {}, STATUS_ERROR, 0, np.nan, failure, 0.0)
            else:
                row = _one_estimate(meas, truth, spec.example, m, spec.quantities, spec.score_sigmas,
                                    spec.attitude or spec.truth.attitude, spec.truth.forcing)
            rec = out[m]
            values, units, status, iters, wall, msg, solve = row
            rec["seed"].append(int(seed))
            rec["status"].append(status)
            rec["iterations"].append(iters)
            rec["wall_time_s"].append(wall)
            rec["message"].append(msg)
            rec["solve_time_s"].append(solve)
            rec["rows"].append(values)
            rec["units"].update(units)
    for rec in out.values():
        names = list(dict.fromkeys(k for row in rec["rows"] for k in row))
        rows = rec.pop("rows")
        rec["values"] = {k: [r.get(k, np.nan) for r in rows] for k in names}
    from .spec import code_fingerprint

    return {"point_key": spec.point_key, "pid": os.getpid(), "methods": out, "busy_s": time.perf_counter() - t0,
            "cpu_s": time.thread_time() - c0, "code": code_fingerprint()}
