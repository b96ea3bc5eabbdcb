"""On-disk state of a sweep: one NetCDF chunk per finished task and method, and the result.

Layout of a sweep directory::

    sweeps/NAME/study.toml       the study file as run (for the record)
    sweeps/NAME/chunks/*.nc      {point_key}.{method}.s{first}-{last}.nc, one per finished batch
    sweeps/NAME/result.nc        the combined result (rewritten at the end of every run)

A chunk is written by the client, to a temporary name then renamed, as soon as its task
comes back, so a chunk file that exists is complete and its presence means "done": a
sweep run again with the same command skips every (point, method, seed) a chunk holds and
loses nothing but the tasks that were running. The point key is a content key (truth,
sensor suite, settings, scored quantities), so an edited study reuses exactly the chunks
that still apply and ignores the others.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import re
import signal
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import xarray as xr

from testbed.io import write_netcdf_atomic

__all__ = ["chunk_name", "parse_chunk_name", "write_chunk", "chunk_dataset", "scan_done", "set_aside_unreadable",
           "combine", "write_result", "interrupts_held", "result_variable_names", "ESTIMATE_VARIABLES", "RESULT_NAME", "CHUNK_DIR", "STATUS_NOT_RUN"]

RESULT_NAME = "result.nc"
CHUNK_DIR = "chunks"
#: ``status`` of a (point, method, seed) that no chunk holds yet.
STATUS_NOT_RUN = -2

#: Per-estimate variables of the result (besides the scored ones of
#: :func:`testbed.study.tasks.scored_names`); a chunk holds all but ``converged``.
ESTIMATE_VARIABLES = ("status", "converged", "iterations", "wall_time_s", "message")


def result_variable_names() -> set[str]:
    """Every data-variable name a result can hold (a study axis may not take one: the
    coordinate and the variable would collide when the result is combined)."""
    from .tasks import scored_names

    return set(ESTIMATE_VARIABLES) | scored_names()


_CHUNK_RE = re.compile(r"^([0-9a-f]+)\.([A-Za-z0-9_\-]+)\.s(\d+)-(\d+)\.nc$")


def chunk_name(point_key: str, method: str, seeds) -> str:
    """File name of the chunk of ``point_key``/``method`` holding the contiguous ``seeds``."""
    seeds = list(seeds)
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise ValueError(f"chunk seeds must be contiguous, got {seeds!r}")
    return f"{point_key}.{method}.s{seeds[0]}-{seeds[-1]}.nc"


def parse_chunk_name(name: str):
    """(point_key, method, range of seeds) of a chunk file name, or None if it is not one."""
    m = _CHUNK_RE.match(name)
    if not m:
        return None
    return m.group(1), m.group(2), range(int(m.group(3)), int(m.group(4)) + 1)


def chunk_dataset(record: dict, point, method: str, study_name: str) -> xr.Dataset:
    """The Dataset of one method's record from :func:`testbed.study.tasks.run_task`."""
    seeds = np.asarray(record["seed"], dtype=np.int64)
    data = {
        "status": ("seed", np.asarray(record["status"], dtype=np.int8)),
        "iterations": ("seed", np.asarray(record["iterations"], dtype=np.int32)),
        "wall_time_s": ("seed", np.asarray(record["wall_time_s"], dtype=float), {"units": "s"}),
        "message": ("seed", np.asarray(record["message"], dtype=object)),
    }
    for name, vals in record["values"].items():
        data[name] = ("seed", np.asarray(vals, dtype=float), {"units": record["units"].get(name, "")})
    attrs = {"point_key": point.key, "method": method, "maneuver": point.maneuver,
             "example": int(point.example), "settings": json.dumps(point.settings), "study": study_name,
             "worker_pid": int(record.get("pid", -1))}
    return xr.Dataset(data, coords={"seed": seeds}, attrs=attrs)


#: Signals (SIGINT, SIGTERM) the sweep command has received: its handlers record them as well
#: as raising, so that an interrupt whose exception was swallowed (raised inside a ``__del__``
#: or a callback, where Python prints "Exception ignored" and goes on; seen once: Ctrl-C, a
#: traceback, exit 0) still stops the sweep at the next chunk (:func:`check_stop`).
STOP_REQUESTED: list = []


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where a Ctrl-C would be, so that the sweep stops the same way."""


def check_stop() -> None:
    """Raise the interrupt (:class:`Terminated` for SIGTERM) of a recorded signal, if any."""
    if STOP_REQUESTED:
        raise Terminated() if signal.SIGTERM in STOP_REQUESTED else KeyboardInterrupt()


@contextlib.contextmanager
def signal_handlers(handlers: dict):
    """Install ``{signal: handler}`` for the block and restore the handlers in place before.
    Main thread only (the only one Python delivers signals to); elsewhere the block just
    runs. Yields the handlers that were in place (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    old = {s: signal.signal(s, h) for s, h in handlers.items()}
    try:
        yield old
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def interrupts_held():
    """Hold a Ctrl-C (SIGINT) or a SIGTERM that arrives in the block until the block is done.

    A KeyboardInterrupt raised inside xarray's NetCDF writer can leave one of its file locks
    taken, and the writer's own clean-up then waits for that lock forever (seen: a sweep
    interrupted mid-chunk hung after Ctrl-C). Deferred to the end of the write, the
    interrupt arrives between chunks, where the engine handles it. SIGTERM (how SLURM and
    Kubernetes stop a job) is held the same way: ``testbed sweep`` handles it like a Ctrl-C.
    Main thread only (:func:`signal_handlers`); elsewhere the block just runs.
    """
    got = []
    old = None
    try:
        with signal_handlers({s: lambda signum, frame: got.append(signum)
                              for s in (signal.SIGINT, signal.SIGTERM)}) as old:
            yield
    finally:
        for s in dict.fromkeys(got):  # deliver it now, the way the handler in place would have
            if callable(old[s]):
                old[s](s, None)
            elif old[s] == signal.SIG_DFL:
                os.kill(os.getpid(), s)


def _write(ds: xr.Dataset, path: Path) -> Path:
    """``write_netcdf_atomic`` with process-local file locks, not interrupted by Ctrl-C.

    While a dask.distributed client is current, xarray guards every variable it writes with
    a *distributed* lock: a round trip to the scheduler per variable. Measured in a profiled
    sweep: 190 ms per chunk instead of 45 ms, and 10-14 instead of 4-5 ms of the client's
    CPU per estimate, taken from the workers on a 2-core machine. Only this process writes
    these files, so a local lock is enough.
    """
    import dask

    with interrupts_held(), dask.config.set(scheduler="synchronous"):
        return write_netcdf_atomic(ds, path)


def write_chunk(out_dir: Path, ds: xr.Dataset) -> Path:
    """Write a chunk atomically into ``out_dir/chunks``; returns its path."""
    d = Path(out_dir) / CHUNK_DIR
    d.mkdir(parents=True, exist_ok=True)
    name = chunk_name(ds.attrs["point_key"], ds.attrs["method"], ds["seed"].values.tolist())
    return _write(ds, d / name)


def set_aside_unreadable(out_dir: Path, keys) -> list:
    """Rename the chunks of point ``keys`` that cannot be read (a file cut short by a crash,
    or emptied) to ``NAME.unreadable``, and those whose contents are not what their name says
    (their ``point_key`` / ``method`` attributes or seeds: a chunk copied over another's name
    was merged as that point's, wind errors 0.30 kt off) to ``NAME.mismatched``, so that their
    estimates are computed again instead of blocking or corrupting every resume; returns the
    names set aside."""
    import netCDF4

    bad = []
    d = Path(out_dir) / CHUNK_DIR
    if not d.is_dir():
        return bad
    for p in sorted(d.iterdir()):
        parsed = parse_chunk_name(p.name)
        if not parsed or parsed[0] not in keys:
            continue
        key, method, seeds = parsed
        suffix = None
        try:
            with netCDF4.Dataset(p) as nc:
                if not ("seed" in nc.variables and "status" in nc.variables):
                    suffix = ".unreadable"
                else:
                    attrs = {a: nc.getncattr(a) for a in nc.ncattrs()}
                    held = [int(x) for x in np.asarray(nc.variables["seed"][:]).ravel()]
                    if (str(attrs.get("point_key")) != key or str(attrs.get("method")) != method
                            or held != list(seeds)):
                        suffix = ".mismatched"
        except (OSError, RuntimeError, ValueError):
            suffix = ".unreadable"
        if suffix:
            os.replace(p, p.with_name(p.name + suffix))
            bad.append(p.name)
    return bad


def scan_done(out_dir: Path) -> dict:
    """{(point_key, method): set of seeds} held by the chunks of a sweep directory."""
    done: dict = defaultdict(set)
    d = Path(out_dir) / CHUNK_DIR
    if d.is_dir():
        for p in d.iterdir():
            parsed = parse_chunk_name(p.name)
            if parsed:
                key, method, seeds = parsed
                done[(key, method)].update(seeds)
    return done


def combine(study, points, out_dir: Path, *, missing_methods=()) -> xr.Dataset:
    """The result Dataset of ``study`` from the chunks in ``out_dir`` (NaN / status -2 where none).

    Dimensions: ``maneuver``, one per axis, ``example``, ``method``, ``seed``.
    """
    dims = study.dims
    seeds = np.asarray(study.seed_values, dtype=np.int64)
    seed_pos = {int(s): i for i, s in enumerate(seeds)}
    methods = list(study.methods)
    shape = (len(study.maneuvers), *(len(a.values) for a in study.axes), len(study.examples),
             len(methods), len(seeds))
    by_key = {p.key: p for p in points}
    arrays: dict = {}
    units: dict = {}
    status = np.full(shape, STATUS_NOT_RUN, dtype=np.int8)
    iterations = np.full(shape, -1, dtype=np.int32)
    wall = np.full(shape, np.nan)
    message = np.full(shape, "", dtype=object)
    d = Path(out_dir) / CHUNK_DIR
    files = sorted(d.iterdir()) if d.is_dir() else []
    for path in files:
        parsed = parse_chunk_name(path.name)
        if not parsed or parsed[0] not in by_key or parsed[1] not in methods:
            continue
        point = by_key[parsed[0]]
        with xr.open_dataset(path, engine="netcdf4") as ch:
            ch = ch.load()
        keep = [i for i, s in enumerate(ch["seed"].values.tolist()) if int(s) in seed_pos]
        if not keep:
            continue
        cols = [seed_pos[int(ch["seed"].values[i])] for i in keep]
        where = (*point.index, methods.index(parsed[1]), cols)
        status[where] = ch["status"].values[keep]
        iterations[where] = ch["iterations"].values[keep]
        wall[where] = ch["wall_time_s"].values[keep]
        message[where] = np.asarray(ch["message"].values[keep], dtype=object)
        for name in ch.data_vars:
            if name in ESTIMATE_VARIABLES:
                continue
            if name not in arrays:
                arrays[name] = np.full(shape, np.nan)
                units[name] = ch[name].attrs.get("units", "")
            arrays[name][where] = ch[name].values[keep]
    coords = {"maneuver": ("maneuver", np.asarray(_labels(study), dtype=object))}
    for a in study.axes:
        vals = np.asarray(a.values, dtype=object if a.kind == "sets" else float)
        attrs = {"long_name": a.describe(), "units": a.cf_units or "", "sweep_field": a.field or "channels_off",
                 "sweep_mode": a.mode if a.kind == "field" else "off"}
        if a.kind == "field" and a.cf_units is None:  # see Axis.cf_units: no single unit to state
            del attrs["units"]
            attrs["comment"] = ("values in the SI unit of each channel (flight-data contract), which differ "
                                "between the channels of this axis: no single unit")
        coords[a.name] = (a.name, vals, attrs)
    coords["example"] = ("example", np.asarray(study.examples, dtype=np.int32))
    coords["method"] = ("method", np.asarray(methods, dtype=object))
    coords["seed"] = ("seed", seeds, {"long_name": "master seed of the sensor models"})
    data = {
        "status": (dims, status, {"long_name": "outcome of the estimate", "flag_values": np.array([-2, -1, 0, 1], dtype=np.int8),
                                  "flag_meanings": "not_run error not_converged converged"}),
        "converged": (dims, (status == 1).astype(np.int8), {"long_name": "estimate converged (0/1)"}),
        "iterations": (dims, iterations, {"long_name": "iterations of the estimator (-1: not run)"}),
        "wall_time_s": (dims, wall, {"units": "s", "long_name": "wall time of the estimate"}),
        "message": (dims, message, {"long_name": "estimator's message"}),
    }
    for name in sorted(arrays):
        data[name] = (dims, arrays[name], {"units": units[name], "long_name": _long_name(name)})
    n_total = status.size
    n_done = int(np.count_nonzero(status != STATUS_NOT_RUN))
    attrs = {
        "title": f"sensor-error sweep {study.name}",
        "kind": "sweep",
        "study": study.name,
        "description": study.description,
        "study_source": study.source,
        "study_config": study.text,
        "quantities": " ".join(study.quantities),
        "axes": " ".join(a.name for a in study.axes),
        "estimates_total": n_total,
        "estimates_done": n_done,
        "complete": int(n_done == n_total),
        "methods_unavailable": " ".join(missing_methods),
        "history": f"{_dt.datetime.now(_dt.timezone.utc):%Y-%m-%dT%H:%M:%SZ} testbed sweep",
        "Conventions": "CF-1.8",
        **_versions(),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _versions() -> dict:
    """Software versions of the process that combines the chunks (for the report's provenance)."""
    import dask
    import distributed
    import jsbsim
    import numpy
    import scipy

    import testbed

    return {"testbed_version": testbed.__version__, "jsbsim_version": jsbsim.__version__,
            "numpy_version": numpy.__version__, "scipy_version": scipy.__version__,
            "xarray_version": xr.__version__, "dask_version": dask.__version__,
            "distributed_version": distributed.__version__}


def _labels(study):
    from .spec import maneuver_label

    return [maneuver_label(m) for m in study.maneuvers]


def _long_name(name: str) -> str:
    for suffix, text in (("_nees", "mean over the record of (error / estimator's 1-sigma)^2"),
                         ("_error_mean", "mean error"), ("_error_dev", "standard deviation of the error"),
                         ("_error_max", "largest absolute error"), ("_error_rms", "RMS error over the record"),
                         ("_error", "estimate minus applied value"),
                         ("_sigma", "estimator's 1-sigma"), ("_true", "value applied by the sensor models")):
        if name.endswith(suffix):
            return f"{name[: -len(suffix)]}: {text}"
    return name


def write_result(ds: xr.Dataset, out_dir: Path) -> Path:
    """Write the combined result atomically to ``out_dir/result.nc``."""
    return _write(ds, Path(out_dir) / RESULT_NAME)
