"""The discretized estimation problem (paper Eq. 9) built from a measurement record and a config.

``Problem`` is the one definition of the cost that every solver minimizes (SMACK here, the
EKF-RTS alternative and the generic sparse least-squares reference elsewhere)::

    J'(x0, d) = 1/2 (x0 - xbar0)' P0^-1 (x0 - xbar0)                     (a-priori, may be 0)
              + 1/2 sum_k sum_c [(z_kc - y_c(x_k)) / sigma_c]^2           (fitted samples)
              + 1/2 sum_k d_k' Qd_k^-1 d_k                                (forcing functions)

with ``x_{k+1} = Phi_k x_k + E d_k`` (see :mod:`.state_models` for why this is the exact
discretization of Eq. 9) and the sensor model of each fitted channel ``c``::

    y_c(x_k) = (1 + s_c) h_c(Phi(-tau_c) x_k) + b_c

(bias ``b``, scale factor ``s``, delay ``tau`` when they are estimated, else 0); NaN
samples carry no weight.

Delay. The sample of a delayed channel taken at ``t_k`` is the true reading ``tau``
earlier, ``z_c(t_k) = y_c(t_k - tau_c)`` (the sensor models' ``measured(t) = true(t -
delay)``; ``tau > 0`` is a lag, ``tau < 0`` a lead). The model evaluates it at the state
``Phi(-tau) x_k``, the state model run backward from ``x_k`` with no forcing, and at the
known winds (if they are inputs) at ``t_k - tau``, interpolated linearly between samples.
Accuracy: the Euler chains end at the second derivative, so the backward extrapolation is
exact to O(tau^3) for angles and positions, O(tau^2) for rates and velocities (error
``tau^2/2`` times the jerk) and O(tau) for the second derivatives; estimated winds (random
walks, no rate state) are seen at ``t_k``. ``tau`` should stay within a few sample steps:
beyond them the term ``tau^2/2 a_ddot`` lets a delayed channel fit noise.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import xarray as xr

from testbed import frames
from testbed.errors import FlightDataError
from testbed.io.flightdata import convert_to_si, global_number, mask_outside_valid_range, record_summary
from testbed.units import SI_UNITS, parse_unit, to_si

from .config import EstimationConfig, EstimationConfigError
from .measurement import (ANGLE_CHANNELS, CHANNELS, EarthModel, EulerKinematics, Geometry, channel_states,
                          channel_value)
from .state_models import LinearStateModel, WIND_STATES, build_euler_model, euler_chains

__all__ = ["Problem", "RecordProblem", "build_problem", "channel_si", "Linearization", "earth_model_of",
           "earth_model_note"]

#: Samples per block when a whole history is evaluated (memory of the partials).
_BLOCK = 4096


#: Values of a record's ``earth_model`` attribute: "flat" declares its relations flat;
#: "wgs84" (truth files) and "round" say they are the round, rotating Earth's.
EARTH_MODEL_VALUES = ("", "flat", "wgs84", "round")


def earth_model_of(meas: xr.Dataset, choice: str, source: str) -> EarthModel | None:
    """The specific-force Earth model a record and a config choice call for (None: flat).

    "auto" turns the round, rotating Earth on when the record says where its frame sits
    (``origin_lat`` in degrees, ``origin_alt`` in m, as truth and measurement files carry),
    unless the record declares its relations flat: a global attribute ``earth_model =
    "flat"`` (as the analytic generator ``testbed.synthetic`` writes: flat by construction,
    it states a site only for the radar; the sensor models carry the attribute over).
    """
    lat = meas.attrs.get("origin_lat", meas.attrs.get("truth_origin_lat"))
    declared = str(meas.attrs.get("earth_model", "")).strip().lower()
    if declared not in EARTH_MODEL_VALUES:
        raise FlightDataError(f"{source}: global attribute earth_model = {meas.attrs.get('earth_model')!r}; "
                              f"expected one of {sorted(v for v in EARTH_MODEL_VALUES if v)} (or no attribute)")
    if choice == "flat" or (choice == "auto" and (lat is None or declared == "flat")):
        return None
    if lat is None:
        raise FlightDataError(f"{source}: earth_model = 'round' needs the global attribute 'origin_lat' "
                              "(site latitude, degrees); the file has none")
    lat = global_number("origin_lat", lat, source)
    if not -90.0 <= lat <= 90.0:
        raise FlightDataError(f"{source}: attribute origin_lat = {lat!r}; expected degrees in [-90, 90]")
    alt = global_number("origin_alt", meas.attrs.get("origin_alt", meas.attrs.get("truth_origin_alt", 0.0)), source)
    # positions measured from a moved radar site (testbed sense's [site]): the tilt and the
    # height are the aircraft's from the tangent point, where origin_lat / origin_alt are
    offset = tuple(global_number(a, meas.attrs.get(a, 0.0), source)
                   for a in ("radar_site_north", "radar_site_east", "radar_site_up"))
    return EarthModel.at_site(np.radians(lat), alt, offset)


def earth_model_note(meas: xr.Dataset, choice: str, fit, calibration=()) -> str | None:
    """A note when the flat Earth is taken only because the record does not say where it
    is (no ``origin_lat``, no ``earth_model = "flat"``) and accelerometers are fitted: on
    real flight data Earth rotation and the local vertical's tilt then enter the specific
    force as unmodelled errors (on the JSBSim flight, roll and pitch 0.1-0.2 deg off,
    several of their sigmas)."""
    if choice != "auto" or not {"ax", "ay", "az"} & set(fit):
        return None
    if meas.attrs.get("origin_lat", meas.attrs.get("truth_origin_lat")) is not None:
        return None
    if str(meas.attrs.get("earth_model", "")).strip().lower() == "flat":
        return None
    air = [p for p in calibration if p.split("_")[0] in ("tas", "alpha", "beta")]
    also = (f"; the estimated air-data calibration ({', '.join(air)}) takes up these errors and the missing "
            "gravity at altitude (measured on the default flight, example 2 without origin_lat: the tas scale "
            "factor +1.9 to +2.5 %, 5-7 of its sigmas, 'converged')" if air else "")
    return ("flat Earth taken for the accelerometers (the file has no global attribute origin_lat): for real "
            "flight data give the site's latitude in degrees as origin_lat (and origin_alt in m) for the "
            "rotating round-Earth model, or declare earth_model = \"flat\" where the data are flat by construction"
            + also)


#: An interval longer than this many median steps is a gap that :func:`fill_gaps` fills.
GAP_FILL_FACTOR = 3.0


#: :func:`fill_gaps`: channels sampled at least this often are a recorder's; where all of them
#: are silent it is a dropout even if sparser ones (a radar every 4-12 s) go on. [s]
RECORDER_STEP_S = 2.0


def fill_gaps(meas: xr.Dataset, source: str = "<dataset>", factor: float = GAP_FILL_FACTOR, channels=None):
    """The record with rows of no measurement inserted in its dropouts, and a note (or None).

    A recorder dropout leaves no rows, so the estimate would have none exactly where an
    investigator needs it. An interval between two rows is a dropout where every channel
    (``channels``, default every variable on ``time``) is in one of its own: its previous and next samples more
    than ``factor`` of its own median steps apart (channels on clocks of their own, a dense
    channel that stops while others go on, a radar every 10 s: none of these is a dropout);
    or where every channel sampled at least every :data:`RECORDER_STEP_S` is (a recorder's
    dropout while a radar goes on).
    A dropout gets rows at the record's grid step where :func:`_regular_grid` finds one (its
    missing grid points: the whole-sample re-indexing of delays keeps working), else at the
    finest channel's step; at a whole multiple of it if that would more than double the
    record. The smoother carries the state across them under its forcing model, and the
    sigmas there grow. Every variable is NaN on the new rows (a known wind is interpolated
    over them as over any gap). ``time`` must already be valid.

    Returns
    -------
    (xarray.Dataset, str or None)
    """
    raw = np.asarray(meas["time"].values)
    if raw.ndim != 1 or raw.size < 4 or not np.issubdtype(raw.dtype, np.number):
        return meas, None
    raw = raw.astype(float)
    dt = np.diff(raw)
    gap = np.ones(dt.size, bool)
    recorder_gap = np.ones(dt.size, bool)       # the channels sampled every RECORDER_STEP_S or faster
    recorder = False
    steps = []
    for name, var in meas.data_vars.items():
        if "time" not in var.dims or not np.issubdtype(var.dtype, np.number) or (
                channels is not None and name not in channels):
            continue
        ok = np.isfinite(np.asarray(var.values, float))
        if ok.ndim > 1:        # a sample anywhere along the other dims (runs) counts
            ok = np.moveaxis(ok, var.get_axis_num("time"), -1).reshape(-1, raw.size).any(axis=0)
        ts = raw[ok]
        if ts.size < 2:
            continue
        own = float(np.median(np.diff(ts)))
        steps.append(own)
        i_prev = np.searchsorted(ts, raw[:-1], side="right") - 1
        i_next = np.searchsorted(ts, raw[1:], side="left")
        prev = np.where(i_prev >= 0, ts[np.clip(i_prev, 0, ts.size - 1)], -np.inf)
        nxt = np.where(i_next < ts.size, ts[np.clip(i_next, 0, ts.size - 1)], np.inf)
        silent = (nxt - prev) > factor * own
        gap &= silent
        if own < RECORDER_STEP_S:
            recorder_gap &= silent
            recorder = True
    if not steps:
        return meas, None
    if recorder:
        # a recorder's channels all silent is a dropout also while a radar goes on (a user's FDR
        # dropout of 25 s kept only its 2 radar instants): the radar's plots do not veto it
        gap |= recorder_gap
    grid_step, _ = _regular_grid(raw)
    base = grid_step if grid_step is not None else min(steps)
    long = np.nonzero(gap & (dt > factor * base))[0]
    if not long.size:
        return meas, None
    total = float(np.sum(dt[long])) / base
    # coarser by a whole multiple where the fill would more than double the record
    fill = base * max(1, int(np.ceil(total / raw.size)))
    extra = np.concatenate([raw[i] + fill * np.arange(1, int(np.floor(dt[i] / fill - 0.5)) + 1) for i in long])
    if not extra.size:
        return meas, None
    attrs = dict(meas["time"].attrs)
    out = meas.reindex(time=np.sort(np.concatenate([raw, extra])))
    out["time"].attrs.update(attrs)
    widest = long[int(np.argmax(dt[long]))]
    a, b = raw[widest] - raw[0], raw[widest + 1] - raw[0]
    unit = attrs.get("units", "s")
    unit = unit.split(" since ")[0] if " since " in str(unit) else unit
    note = (f"{extra.size} row(s) without measurements inserted in {long.size} dropout(s) of the record (the "
            f"longest {b - a:.3g} {unit}, {a:.6g}-{b:.6g} {unit} into the record), so that the estimate covers "
            "them; its sigmas there come from the forcing model alone, which holds while the flight goes on as it "
            "did around the dropout, not across a maneuver that starts or ends inside it")
    return out, note


#: A horizontal track sampled more sparsely than this, with no horizontal accelerometer, is
#: where the default forcing weights (tuned on a 737 flight with 1 Hz radar and
#: accelerometers) decide the velocities. [s]
SPARSE_TRACK_S = 2.0


def _one_number(value) -> float | None:
    """An attribute that is one finite number (a Python or numpy scalar, a 1-element array),
    as float; None otherwise."""
    if value is None or isinstance(value, (str, bytes, bool, np.bool_)):
        return None
    arr = np.asarray(value)
    if arr.size != 1 or arr.dtype.kind not in "iuf":
        return None
    v = float(arr.reshape(()))
    return v if np.isfinite(v) else None


def _sparse_track_note(t, z, fit, cfg) -> str | None:
    """A note where the horizontal velocity comes mostly from the forcing weights: the track
    (radar or position) sampled every ``SPARSE_TRACK_S`` or more, no ax/ay, and the position
    weights the defaults. Measured (user tests): a C172 seen by ATC radar every 4.7 s had its
    velocities 2.8-3.2 times their sigmas off (RMS), the likelihood preferring a 10x looser
    weight; a 737 FDR with radar every 4-12 s, ve 5.3 sigmas off in its first 10 s."""
    from .config import DEFAULT_FORCING

    track = [c for c in ("range", "bearing", "north", "east") if c in fit]
    if not track or {"ax", "ay"} & set(fit) or {"vn", "ve"} & set(fit):
        return None
    if any(cfg.forcing.get(a) != DEFAULT_FORCING.get(a) for a in ("north", "east")):
        return None                                        # the analyst chose the weights
    sampled = [t[np.isfinite(z[:, fit.index(c)])] for c in track]
    steps = [float(np.median(np.diff(ts))) for ts in sampled if ts.size > 1]
    step = min(steps) if steps else float("inf")
    if not step >= SPARSE_TRACK_S:
        return None
    return (f"the horizontal track is sampled every {step:.3g} s with no horizontal accelerometer, so the "
            "velocities come mostly from the forcing weights, here the defaults (tuned on a 737 with 1 Hz radar "
            "and accelerometers): for another aircraft or flight they may be too stiff and the velocity sigmas "
            "then understated (a C172 radar track: errors 3x its sigmas). Tune the position weights on a flight "
            "like this one (testbed tune RECORD --config EST.toml --heads north east -o TUNED.toml) or loosen "
            "[forcing] north/east")


#: The sensor groups of the measurement model's geometry: one position per group.
SENSOR_GROUPS = {"air_data_position": ("air data", ("tas", "alpha", "beta")),
                 "accelerometer_position": ("accelerometers", ("ax", "ay", "az"))}


#: Sensor positions closer than this are the same place (a float32 attribute of a 20 m lever
#: arm is off by ~2e-6 m). [m]
LOCATION_TOLERANCE_M = 1e-3


def _file_location(meas, c, source):
    """The ``sensor_location`` attribute of variable ``c`` ([x, y, z] body axes from the
    c.g., m), or None if it has none."""
    raw = meas[c].attrs.get("sensor_location")
    if raw is None:
        return None
    arr = np.asarray(raw)
    # numbers only, one vector: not ["8", "0", "0"], [[8, 0, 0]] or [True, False, False]
    numeric = arr.dtype.kind in "iuf" and arr.ndim == 1
    v = arr.astype(float) if numeric else np.array([])
    if v.size != 3 or not np.all(np.isfinite(v)):
        raise FlightDataError(f"{source}: variable {c!r} has sensor_location {raw!r}; expected 3 finite numbers "
                              "[x, y, z] in m, body axes from the c.g. (x forward, y right, z down)")
    return v


def resolve_geometry(meas, cfg, fit, source):
    """``(cfg, notes)``: the configuration with its sensor positions resolved.

    A position the estimation file states is used. One it does not state is taken from the
    measurement file's ``sensor_location`` attributes of the group's fitted channels (what
    ``testbed sense`` writes, and a hand-written file may carry), else the c.g. A stated
    position that differs from the file's gets a note naming both (an aft-positive fuselage
    station typed as x, or a geometry left out, biases alpha and beta by many sigmas with no
    other sign: J' cannot tell). A group whose channels the file places apart is refused
    where the estimation file states no position: the model has one per group."""
    updates, notes = {}, []
    for key, (label, chans) in SENSOR_GROUPS.items():
        stated = getattr(cfg, key)
        located = {c: _file_location(meas, c, source) for c in chans if c in fit}
        located = {c: v for c, v in located.items() if v is not None}
        if stated is None:
            if not located:
                updates[key] = (0.0, 0.0, 0.0)
                continue
            first = next(iter(located.values()))
            apart = [c for c, v in located.items() if np.max(np.abs(v - first)) > LOCATION_TOLERANCE_M]
            if apart:
                where = ", ".join(f"{c} at {list(map(float, v))}" for c, v in located.items())
                raise FlightDataError(f"{source}: the sensor_location attributes place the {label} apart ({where} m); "
                                      f"the estimator models one position for them: state it as [geometry] {key} "
                                      f"in an estimation file ({cfg.source})")
            updates[key] = tuple(float(x) for x in first)
            continue
        differ = {c: v for c, v in located.items() if np.max(np.abs(v - np.asarray(stated))) > LOCATION_TOLERANCE_M}
        if differ:
            by_place = {}
            for c, v in differ.items():
                by_place.setdefault(tuple(float(x) for x in v), []).append(c)
            where = "; ".join(f"{list(v)} m ({', '.join(cs)})" for v, cs in by_place.items())
            notes.append(f"the estimation file ({cfg.source}) places the {label} at {list(stated)} m, but the "
                         f"measurement file's sensor_location says {where}: the estimation file's is used (a "
                         "wrong lever arm biases the estimates with no other sign)")
    unused = [key for key, (_, chans) in SENSOR_GROUPS.items()
              if getattr(cfg, key) is not None and any(getattr(cfg, key)) and not set(chans) & set(fit)]
    if unused:
        notes.append(f"[geometry] {' and '.join(unused)} of the estimation file ({cfg.source}) place(s) sensors "
                     "the fit does not use (no channel of theirs is fitted)")
    grouped = {c for _, chans in SENSOR_GROUPS.values() for c in chans}
    placed = {c: _file_location(meas, c, source) for c in fit if c not in grouped and c in meas}
    elsewhere = [c for c, v in placed.items() if v is not None and np.any(v)]
    if elsewhere:
        notes.append(f"the measurement file places {', '.join(elsewhere)} off the c.g. (sensor_location); the "
                     "estimator models only the air-data and accelerometer positions, so these are taken at the "
                     "c.g. (an error of up to the lever arm)")
    return (cfg.with_(**updates) if updates else cfg), notes


def _notes(meas, cfg, fit, earth, model) -> list:
    """The notes of :attr:`RecordProblem.notes` for a record read with a config."""
    notes = [earth_model_note(meas, cfg.earth_model, fit, cfg.parameter_names)]
    if earth is not None and {"ax", "ay", "az"} & set(fit) and not model.has("north"):
        # measurement.EarthModel: without position states the vertical is the site's
        notes.append("no position is estimated, so the accelerometers' local vertical is the site's: its tilt "
                     "along the track (distance / Earth radius, 0.2 deg at 25 km) is an unmodelled error of roll "
                     "and pitch, larger than their sigmas where the data are dense")
    return [n for n in notes if n]


def channel_si(ds: xr.Dataset, name: str, source: str) -> tuple[np.ndarray, dict]:
    """Values of variable ``name`` in SI and its sigma/bias attributes converted alike.

    Returns
    -------
    values : ndarray, shape (N,)
    attrs : dict
        ``sigma`` (SI, or None), and the raw attrs.
    """
    if name not in ds:
        raise FlightDataError(f"{source}: variable {name!r} is missing; the estimation needs it "
                              f"(present: {sorted(v for v in ds.data_vars)})")
    var = ds[name]
    if var.dims != ("time",):
        raise FlightDataError(f"{source}: variable {name!r} has dims {var.dims}; expected ('time',) "
                              "(estimate one record at a time; a 'run' dim is split by estimate())")
    dim = CHANNELS[name]
    unit = var.attrs.get("units")
    # CF's valid range, in the variable's own units (as read or converted): also for a dataset
    # built in memory, which the file reader has not seen
    masked = mask_outside_valid_range(var)
    outside = int(var.attrs.get("samples_outside_valid_range", 0)) + int(
        np.count_nonzero(np.isfinite(np.asarray(var.values, float))) - np.count_nonzero(np.isfinite(masked)))
    vals = to_si(masked, unit, dimension=dim, name=name, source=source)
    sig = var.attrs.get("sigma")
    if sig is not None:
        arr = np.asarray(sig)
        if arr.size != 1 or not (np.issubdtype(arr.dtype, np.number) and not np.issubdtype(arr.dtype, np.complexfloating)):
            raise FlightDataError(f"{source}: variable {name!r} has sigma {sig!r}; expected one positive number "
                                  f"(the 1-sigma noise of every sample, in the variable's units {unit!r})")
        # a 1-sigma is a difference: convert with the unit's factor only (no offset)
        sig = float(to_si(float(arr.reshape(())), unit, dimension=dim, name=f"{name}.sigma", source=source)
                    - to_si(0.0, unit, dimension=dim, name=name, source=source))
    return vals, {**var.attrs, "sigma": sig, "samples_outside_valid_range": outside}   # the SI sigma


@dataclass
class Linearization:
    """Weighted residuals and Jacobian of the fitted samples over a block of times.

    ``r`` (Nb, m): ``(z - y) / sigma``, 0 where no sample; ``H`` (Nb, m, n): ``dy/dx / sigma``,
    0 where no sample. Then the data cost of the block is ``1/2 |r - H dx|^2`` to first order.
    """

    r: np.ndarray
    H: np.ndarray


#: Window of :meth:`RecordProblem.local_misfit` [s] and the mean squared whitened residual
#: over it above which the fit does not follow a channel there.
LOCAL_WINDOW_S = 10.0
LOCAL_MISFIT_LIMIT = 4.0

#: Times a delayed channel may enter one whole-sample shift within a solve
#: (:meth:`RecordProblem.update_delay_shifts`): a return is allowed, a ping-pong is not.
MAX_SHIFT_VISITS = 2
#: Hysteresis of the whole-sample re-indexing, in steps: a channel is re-indexed once its
#: delay is more than ``1/2 + SHIFT_HYSTERESIS`` steps from its shift (its window).
SHIFT_HYSTERESIS = 0.1
#: A record whose sample times lie within this fraction of a step of a regular grid (clock
#: jitter, float32 or GPS-seconds-of-week rounding; samples may be missing) is re-indexed by
#: whole grid steps: row j's delayed sample is the one of grid index grid[j] + m, the sample
#: nearest t_j + m dt. The model reads it at its own time (``delay_offsets``), so the jitter
#: costs nothing but a longer extrapolation (up to this fraction of a step each way); a
#: quarter step keeps every sample's grid index unambiguous.
GRID_JITTER = 0.25


def wind_rate_term(jac, wdot):
    """``sum_i dy/dw_i * dw_i/dt`` (Nb,): a quantity's rate through the known wind's rate.

    ``jac`` holds the partials with respect to the wind inputs (``input_partials``), ``wdot``
    (Nb, 3) the known wind's rate (:meth:`RecordProblem.wind_input_at`)."""
    out = 0.0
    for i, w in enumerate(WIND_STATES):
        if w in jac:
            out = out + jac[w] * wdot[:, i]
    return out


def _regular_grid(t) -> tuple:
    """``(step, grid)`` of sample times on a regular grid: ``t_k ~ a + grid_k step`` with
    integer, increasing ``grid_k`` and every sample within :data:`GRID_JITTER` of a step of
    its grid point; ``(None, arange(N))`` otherwise.

    The step starts as the mean of the intervals of about one step and is fitted by least
    squares on a prefix that doubles until it spans the record (a jittered clock's mean
    interval is off by ~0.1 %, which over thousands of samples would put the grid indices
    off by whole steps)."""
    t = np.asarray(t, float)
    N = len(t)
    plain = np.arange(N)
    if N < 3:
        return None, plain
    d = np.diff(t)
    # Only the median interval's grid. Channels at rates of their own (20 Hz with 8 Hz) do
    # share a finer grid (40 Hz) -- but on it a delayed channel re-indexed by one fine step
    # lands where it has no samples (review: alpha kept 480 of 2401 samples, "converged"), and
    # a single late timestamp made a 30 Hz grid of a 10 Hz record (alpha: 0 of 1201 samples).
    # Re-indexing each channel by steps of its own clock is not built, so such a record stays
    # off-grid (its delays are extrapolated, smack.check_unindexed_delays).
    step = float(np.median(d))
    if not step > 0:
        return None, plain
    # the mean of the single steps: a median is biased by missing samples (their 2 or 3 step
    # intervals) and by a clock quantized coarser than the jitter (float32 times)
    one = d[(d > 0.5 * step) & (d < 1.5 * step)]
    step = float(np.mean(one)) if len(one) else step
    # a least-squares slope over k points jittered by a fifth of a step is good to
    # ~0.4 k^-1.5, so from 64 points on each doubling of the prefix stays within the grid
    k = min(N, 64)
    while True:
        g = np.round((t[:k] - t[0]) / step)
        if np.any(np.diff(g) < 1):
            return None, plain
        gm, tm = g.mean(), t[:k].mean()
        step = float(np.sum((g - gm) * (t[:k] - tm)) / np.sum((g - gm) ** 2))
        a = tm - gm * step
        if k == N:
            break
        k = min(N, 2 * k)
    grid = np.round((t - a) / step).astype(np.int64)
    if np.any(np.diff(grid) < 1) or np.max(np.abs(t - a - grid * step)) > GRID_JITTER * step:
        return None, plain
    return step, grid - grid[0]


def misfit_window(ts, window_s: float = LOCAL_WINDOW_S, min_samples: int = 10) -> float:
    """Width of the misfit windows of a channel sampled at ``ts``: ``window_s``, or
    ``min_samples`` sample intervals of a sparser channel (an ATC radar every 10 s: 100 s). [s]"""
    return max(window_s, min_samples * float(np.median(np.diff(ts))))


@dataclass
class RecordProblem:
    """The data and sizes every attitude model's problem shares (the Euler :class:`Problem`,
    :class:`~.quaternion.QuaternionProblem`).

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times. [s]
    model : LinearStateModel
        State model (names of every state index in ``model.names``).
    channels : list of str, length m
        Fitted channels.
    z : ndarray, shape (N, m)
        Measurements in SI, NaN where no sample.
    sigma : ndarray, shape (m,)
        1-sigma of each channel (R = diag(sigma^2)). [SI]
    wind_input : ndarray, shape (N, 3) or None
        Known winds when they are inputs. [m s-1]
    geometry : Geometry
    P0_inv : ndarray, shape (n, n)
    x0_prior : ndarray, shape (n,)
    config : EstimationConfig
    dropped : list of str
        States of the full model that no fitted channel sees (left out, unobservable).
    source : str
    notes : list of str
        Notes for the estimate's message and attributes (:func:`earth_model_note`).
    """

    t: np.ndarray
    model: LinearStateModel
    channels: list
    z: np.ndarray
    sigma: np.ndarray
    wind_input: np.ndarray | None
    geometry: Geometry
    P0_inv: np.ndarray
    x0_prior: np.ndarray
    config: EstimationConfig
    dropped: list = field(default_factory=list)
    source: str = "<dataset>"
    raw: dict = field(default_factory=dict)
    #: What the estimate should tell its user about how the record was read (e.g. a flat
    #: Earth taken because the file does not say where it is); set by :func:`build_problem`.
    notes: list = field(default_factory=list)
    #: :func:`testbed.io.record_summary` of the fitted channels as read (before rows are added in
    #: dropouts): the estimate file records it, and a report checks it against its measurements.
    record_summary: str = ""
    #: Multiplier of each interval's forcing covariance per discrete forcing component
    #: (N-1, nd), constant over a chain's block, or None (every interval's Qd as Q and dt give
    #: it). Set by the heavy-tailed forcing model (:mod:`.robust`); every pass reads it through
    #: ``smack._intervals`` and :meth:`Problem.forcing_whitened`.
    forcing_scale: np.ndarray | None = None
    #: Fitted channels that look frozen (:func:`frozen_stretch`), one sentence each: the
    #: verdict fails such an estimate.
    frozen: list = field(default_factory=list)
    #: Repeated-value stretches of quantized channels (``sensor_quantization``, or values on a
    #: recording step coarser than half the sigma), which repeat by rounding and so are not
    #: judged before the fit: ``(channel, t_first, t_last, value, step)`` each
    #: (:func:`repeated_stretches`). The verdict judges them against the fit
    #: (``api._stuck_quantized``).
    repeated: list = field(default_factory=list)

    def __post_init__(self):
        """What both attitude models derive from the data: intervals, sample mask, angle
        channels, the delayed channels' re-indexing state."""
        self.dts = np.diff(self.t)
        self.mask = np.isfinite(self.z)
        self._angle = np.array([c in ANGLE_CHANNELS for c in self.channels])
        self._init_delays()

    @property
    def N(self) -> int:
        return len(self.t)

    @property
    def n(self) -> int:
        return self.model.n

    @property
    def nd(self) -> int:
        return self.model.nd

    @property
    def names(self) -> list:
        return self.model.names

    def _init_delays(self):
        """State of the whole-sample re-indexing of delayed channels (:meth:`update_delay_shifts`):
        the raw measurements, the shift of each channel, the grid step (None if the record is
        not on a regular grid) and each row's grid index."""
        self._delay = {c: (self.model.index(f"{c}_delay") if self.model.has(f"{c}_delay") else None)
                       for c in self.channels}
        # Delayed channels are re-indexed by whole grid steps: z's column of such a channel
        # holds at row i the sample of grid index grid[i] + m (NaN where there is none).
        self._z_raw = self.z.copy()
        self._shift = {c: 0 for c in self.channels}
        self._shift_time = {c: np.zeros(len(self.t)) for c in self.channels}
        self._visits = {c: {0: 1} for c in self.channels}
        #: True: update_delay_shifts never re-indexes (pinned profile solves keep the indexing
        #: their J' is compared under)
        self.freeze_delay_shifts = False
        self._dt_uniform, self._grid = _regular_grid(self.t)

    @property
    def heading_seen_by_wind_only(self) -> bool:
        """Whether only the wind's variation along the flight determines the heading: the
        horizontal velocity is a state, and neither a position state nor a heading (whose
        bias is not estimated) or inertial-velocity channel pins it (the inertial velocity is then seen only as the air
        data rotated by the attitude, plus the wind; docs/estimation.md, "Example 2: what
        determines the heading")."""
        names = set(self.names)
        # a psi channel whose bias is estimated does not pin it (heading_references)
        return ({"north_dot", "east_dot"} <= names and "north" not in names
                and not {"psi", "vn", "ve"} & self.heading_references)

    #: Horizontal (north, east) state pairs that a rotation of the whole solution about the
    #: vertical turns (positions about the site, velocities, accelerations, winds).
    HORIZONTAL_PAIRS = (("north", "east"), ("north_dot", "east_dot"), ("north_ddot", "east_ddot"),
                        ("wind_n", "wind_e"))

    def _rotate_horizontal(self, X, angle, air_relative=False):
        """A copy of the history ``X`` (N, n) turned by ``angle`` about the vertical (NED:
        north to east positive) [rad]: every horizontal state pair (positions about the site,
        velocities, accelerations, wind states); with ``air_relative``, the velocity relative
        to the wind instead (wind states or known winds stay: the valley of example 2)."""
        names = list(self.names)
        out = np.array(X, float, copy=True)
        c, s = np.cos(angle), np.sin(angle)
        wind = np.zeros((len(X), 2))           # what the velocity is turned relative to
        if air_relative and "wind_n" in names:
            wind = X[:, [names.index("wind_n"), names.index("wind_e")]]
        elif air_relative and self.wind_input is not None:
            wind = self.wind_input[:, :2]
        for a, b in self.HORIZONTAL_PAIRS:
            if a not in names or b not in names or (air_relative and a == "wind_n"):
                continue
            i, j = names.index(a), names.index(b)
            w = wind if a == "north_dot" else np.zeros((len(X), 2))
            va, vb = X[:, i] - w[:, 0], X[:, j] - w[:, 1]
            out[:, i] = c * va - s * vb + w[:, 0]
            out[:, j] = s * va + c * vb + w[:, 1]
        return out

    def _turn_heading_biases(self, X, angle):
        """``X`` with the estimated psi and bearing biases taking up a turn of the solution by
        ``angle`` (``bias - (1 + scale factor) angle``): a measured heading or bearing whose
        bias is estimated does not see the turn, so it does not pin the heading."""
        for c in ("psi", "bearing"):
            if self.model.has(f"{c}_bias"):
                s = X[:, self.model.index(f"{c}_scale_factor")] if self.model.has(f"{c}_scale_factor") else 0.0
                X[:, self.model.index(f"{c}_bias")] -= (1.0 + s) * angle
        return X

    @property
    def heading_references(self) -> set:
        """The fitted channels that pin the heading outright: psi and bearing unless their
        bias is estimated, measured positions and horizontal velocities."""
        refs = {"psi", "bearing", "north", "east", "vn", "ve"} & set(self.channels)
        return {c for c in refs if not (c in ("psi", "bearing") and self.model.has(f"{c}_bias"))}

    def heading_rotation_rise(self, sol, angles) -> float:
        """How much ``J'`` rises when the solution is turned about the vertical by ``angles``
        (one or several, [rad]; the largest rise over them): at each, the smaller over two
        paths, the whole solution turned rigidly and the air-relative velocity turned with
        the winds kept (the data, known winds and constants stay). Each is an upper bound of
        the heading's profile-likelihood rise at that angle (the other states are not
        re-optimized), so a rise below 1/2 at +-angle means the data do not determine the
        heading to within that angle. Exactly 0 where nothing sees it."""
        J = self.cost_of(sol)
        return float(max(min(self.rotated_cost(sol, a, air) for air in (False, True))
                         for a in np.atleast_1d(angles)) - J)

    def forcing_of(self, X) -> np.ndarray:
        """The forcing ``d`` (N-1, nd) whose propagation from ``X[0]`` is the history ``X``
        (constants must be constant in ``X``)."""
        d = np.empty((self.N - 1, self.nd))
        for dc, sel in self.interval_groups():
            d[sel] = (X[sel + 1] - X[sel] @ dc[0].T)[:, :self.nd]
        return d

    def interval_discretizations(self) -> tuple:
        """``(disc, inv)``: the ``model.discretize`` tuple of each distinct interval length and
        each interval's index into them (N-1,); cached for the problem's clock and model
        (replaced, never changed in place: a jittered clock has a length per interval)."""
        cached = self.__dict__.get("_interval_disc")
        if cached is not None and cached[0] is self.dts and cached[1] is self.model:
            return cached[2]
        uniq, inv = np.unique(np.round(self.dts, 12), return_inverse=True)
        out = (self.model.discretize_many(uniq), np.asarray(inv).ravel())
        self.__dict__["_interval_disc"] = (self.dts, self.model, out)
        return out

    def interval_groups(self) -> list:
        """``[(discretization, intervals)]``: each distinct interval length's
        ``model.discretize`` tuple and the indices (into ``dts``) of its intervals, grouped by
        one sort (a mask per length made the per-interval loops O(N^2) on a jittered clock);
        cached with :meth:`interval_discretizations`."""
        disc, inv = self.interval_discretizations()
        cached = self.__dict__.get("_interval_groups")
        if cached is not None and cached[0] is disc:
            return cached[1]
        order = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[order], np.arange(len(disc) + 1))
        groups = [(dc, order[bounds[i]:bounds[i + 1]]) for i, dc in enumerate(disc)]
        self.__dict__["_interval_groups"] = (disc, groups)
        return groups

    @property
    def delayed(self) -> list:
        """``[(channel, index of its delay state)]`` of the delayed channels."""
        return [(c, i) for c, i in self._delay.items() if i is not None]

    @property
    def uniform_step(self) -> float | None:
        """The step of the record's regular grid (:func:`_regular_grid`), else None (no
        re-indexing). [s]"""
        return self._dt_uniform

    def delay_offsets(self, channel, tau, sl=slice(None)) -> np.ndarray:
        """``delta_j = t_src(j) - t_j - tau`` (rows ``sl``): the delayed channel's model instant
        relative to row ``j``'s, ``src(j)`` the sample re-indexed to row ``j``
        (:meth:`set_delay_shift`; ``m dt - tau`` on a uniform grid; ``-tau`` where the row holds
        no sample). [s]"""
        return self._shift_time[channel][sl] - tau

    def unsettled_delays(self, x0) -> list:
        """``[(channel, tau, m)]`` of the delays of ``x0`` outside their indexing's window
        (``|tau / dt - m| > 1/2 + SHIFT_HYSTERESIS``); none on irregular records."""
        if self._dt_uniform is None:
            return []
        return [(c, float(x0[i]), self._shift[c]) for c, i in self.delayed
                if abs(x0[i] / self._dt_uniform - self._shift[c]) > 0.5 + SHIFT_HYSTERESIS]

    def update_delay_shifts(self, X, hysteresis=SHIFT_HYSTERESIS) -> bool:
        """Re-index each delayed channel by whole samples at the delays ``X[0, delay]``.

        A delayed sample ``z(t_k) = y(t_k - tau)`` is modelled from the state of the sample
        nearest ``t_k - tau``, ``t_j = t_k - m dt`` with ``m = round(tau / dt)``:
        ``h(Phi(m dt - tau) x_j)``, an extrapolation of at most about half a step, instead
        of ``h(Phi(-tau) x_k)``, which for ``tau`` of several steps weights the second
        derivatives by ``tau^2 / 2`` and lets the channel fit noise through them. The
        channel's column of ``z`` then holds at row ``j`` the sample of ``t_{j+m}`` (NaN
        where none); ``m`` changes only once ``|tau / dt - m| > 1/2 + hysteresis`` (no
        flip-flop at a half step). Records on a regular grid only (:func:`_regular_grid`:
        samples may be missing, times may jitter by :data:`GRID_JITTER` of a step; else
        ``m = 0``), re-indexed by grid steps. A shift is
        entered at most :data:`MAX_SHIFT_VISITS` times since :meth:`reset_delay_history`: a
        weakly determined delay whose best value under each of two indexings lies in the
        other's window would cycle between them forever; a return after an early overshoot
        is still allowed. The iteration then converges under the current indexing and
        :func:`~.smack.refine_delay_shifts` settles it.

        Returns
        -------
        bool
            Whether a shift changed (``cost`` then differs at the same ``(x0, d)``).
        """
        if self._dt_uniform is None or self.freeze_delay_shifts:
            return False
        changed = False
        N = self.N
        for j, c in enumerate(self.channels):
            idl = self._delay[c]
            if idl is None:
                continue
            r = float(X[0, idl]) / self._dt_uniform
            m = self._shift[c]
            if abs(r - m) <= 0.5 + hysteresis:
                continue
            m_new = int(np.clip(np.round(r), -(N - 2), N - 2))
            if self._visits[c].get(m_new, 0) >= MAX_SHIFT_VISITS:
                continue
            self.set_delay_shift(c, m_new)
            changed = True
        return changed

    def reset_delay_history(self) -> None:
        """Forget the shifts entered so far (a solve starts here): only the current ones
        count, once, for :meth:`update_delay_shifts`."""
        self._visits = {c: {m: 1} for c, m in self._shift.items()}

    def local_misfit(self, r, *, window_s=LOCAL_WINDOW_S, limit=LOCAL_MISFIT_LIMIT, min_samples=10) -> list:
        """Stretches of the record where the fit does not follow a channel.

        The global fit check (2 J' per sample) averages over the record; a model too stiff
        for one part of the maneuver (the default flight's climb onset at 10-20 s: pitch rate
        at 14-18 times its variance there, with the global 1.2) hides in it, and the
        estimates there are biased beyond their sigmas. Over windows of ``window_s``, or of
        ``min_samples`` sample intervals of a channel sampled more sparsely (a radar every
        10 s: 100 s), overlapping by half and covering the record to its last sample, the
        mean squared whitened residual of each channel; above ``limit`` with at least
        ``min_samples`` samples the window is a misfit (for a consistent fit the mean of 10
        squared unit normals exceeds 4 with probability 1e-5; maneuver transients the
        forcing does not follow, a roll-in or a pitch-up, are what it finds).

        Parameters
        ----------
        r : ndarray, shape (N, m)
            Whitened residuals, 0 where no sample.

        Returns
        -------
        list of (float, str, float, float, int)
            ``(mean r^2, channel, t_start, t_end, samples)``, the worst window of each
            channel that has one, worst first.
        """
        t = self.t
        out = []
        for j, c in enumerate(self.channels):
            m = self.mask[:, j]
            ts = t[m]
            if len(ts) < min_samples:
                continue
            width = misfit_window(ts, window_s, min_samples)
            if ts[-1] - ts[0] <= width:
                starts = np.array([ts[0]])
            else:
                starts = np.arange(ts[0], ts[-1] - width, 0.5 * width)
                starts = np.append(starts, ts[-1] - width)       # the last window ends at the last sample
            i0 = np.searchsorted(t, starts, side="left")
            i1 = np.searchsorted(t, starts + width, side="right")
            cs_n = np.concatenate([[0], np.cumsum(m)])
            cs_r = np.concatenate([[0.0], np.cumsum(np.where(m, r[:, j] ** 2, 0.0))])
            n = cs_n[i1] - cs_n[i0]
            mean = np.where(n >= min_samples, (cs_r[i1] - cs_r[i0]) / np.maximum(n, 1), 0.0)
            k = int(np.argmax(mean))
            if mean[k] > limit:
                out.append((float(mean[k]), c, float(starts[k]), float(min(starts[k] + width, t[-1])), int(n[k])))
        return sorted(out, reverse=True)

    def delay_shift(self, channel) -> int:
        """Samples by which a delayed channel is re-indexed (:meth:`update_delay_shifts`)."""
        return self._shift[channel]

    def _rows_shifted(self, m: int):
        """``(rows, sources)``: the rows ``j`` whose grid index ``grid[j] + m`` is a sample,
        and that sample's row."""
        target = self._grid + m
        pos = np.clip(np.searchsorted(self._grid, target), 0, self.N - 1)
        ok = self._grid[pos] == target
        return np.nonzero(ok)[0], pos[ok]

    def set_delay_shift(self, channel, m: int) -> None:
        """Re-index delayed ``channel`` by ``m`` whole grid steps: its column of ``z`` holds
        at row ``j`` the sample of grid index ``grid[j] + m`` (``t_{j+m}`` on a record with
        no sample missing; NaN where none), and ``delay_offsets`` that sample's time."""
        N, j = self.N, self.channels.index(channel)
        col = np.full(N, np.nan)
        rows, src = self._rows_shifted(int(m))
        col[rows] = self._z_raw[src, j]
        self.z[:, j] = col
        shift_time = np.zeros(N)
        shift_time[rows] = self.t[src] - self.t[rows]
        self._shift_time[channel] = shift_time
        self._shift[channel] = int(m)
        visits = self._visits.setdefault(channel, {})
        visits[int(m)] = visits.get(int(m), 0) + 1
        self.mask = np.isfinite(self.z)

    def on_sample_times(self, j, col):
        """A per-row series of channel ``j`` (e.g. its residual) back on the times of its
        samples (undoes the channel's re-indexing; NaN where no row maps)."""
        m = self._shift[self.channels[j]]
        if m == 0:
            return col
        out = np.full(self.N, np.nan)
        rows, src = self._rows_shifted(int(m))
        out[src] = col[rows]
        return out

    def wind_input_at(self, tq):
        """Known winds at arbitrary instants, and their rates there.

        The known wind is defined on the record's samples (``wind_input``); between them it
        is the straight line (as gaps of an exact input are filled, and as the random-walk
        smoother of a noisy measured wind interpolates), before the first and after the last
        sample it holds the end value.

        Parameters
        ----------
        tq : ndarray, shape (Nb,)
            Instants. [s]

        Returns
        -------
        w : ndarray, shape (Nb, 3)
            ``[wind_n, wind_e, wind_d]`` at ``tq``. [m s-1]
        w_dot : ndarray, shape (Nb, 3)
            Their time derivative (slope of the segment holding ``tq``; 0 outside the
            record). [m s-2]
        """
        t, W = self.t, self.wind_input
        tq = np.asarray(tq, float)
        i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
        slope = (W[i + 1] - W[i]) / (t[i + 1] - t[i])[:, None]
        inside = (tq >= t[0]) & (tq <= t[-1])
        w = np.where(inside[:, None], W[i] + slope * (tq - t[i])[:, None],
                     np.where((tq < t[0])[:, None], W[0], W[-1]))
        return w, np.where(inside[:, None], slope, 0.0)

    def prior_whitened(self, x0) -> np.ndarray:
        """``P0^-1/2 (x0 - xbar0)`` over the states with a-priori information."""
        sel = np.diag(self.P0_inv) > 0
        return (np.asarray(x0, float) - self.x0_prior)[sel] * np.sqrt(np.diag(self.P0_inv)[sel])


@dataclass
class Problem(RecordProblem):
    """One discretized estimation problem with the Euler attitude model; see the module
    docstring for the cost, :class:`RecordProblem` for the data."""

    def __post_init__(self):
        super().__post_init__()
        self._par = {c: tuple(self.model.index(f"{c}_{kind}") if self.model.has(f"{c}_{kind}") else None
                              for kind in ("bias", "scale_factor", "delay")) for c in self.channels}

    # -- model ----------------------------------------------------------------------------
    def kinematics(self, X, sl=slice(None), partials=True):
        wi = None if self.wind_input is None else self.wind_input[sl]
        return EulerKinematics(X, self.names, wind_input=wi, partials=partials)

    def with_prior(self, P0_inv, x0_prior) -> "Problem":
        """The same problem with other a-priori information (e.g. a pinned state), keeping
        the delayed channels' current re-indexing."""
        out = dataclasses.replace(self, P0_inv=P0_inv, x0_prior=x0_prior, z=self._z_raw.copy())
        out.z, out.mask, out._shift = self.z.copy(), self.mask.copy(), dict(self._shift)
        out._shift_time = {c: v.copy() for c, v in self._shift_time.items()}
        out._visits = {c: dict(v) for c, v in self._visits.items()}
        out.freeze_delay_shifts = self.freeze_delay_shifts
        return out

    def predict(self, X, sl=slice(None), jacobian=False):
        """Model of every fitted channel over the block ``sl`` of an (N, n) state history.

        Returns
        -------
        y : ndarray, shape (Nb, m)
        H : ndarray, shape (Nb, m, n) or None
            ``dy/dx``.
        """
        Xs = X[sl]
        Nb = Xs.shape[0]
        m = len(self.channels)
        if not jacobian and Nb > _BLOCK:
            # bound the memory of the intermediate arrays by blocks
            idx = np.arange(self.N)[sl]
            y = np.empty((Nb, m))
            for b0 in range(0, Nb, _BLOCK):
                b1 = min(Nb, b0 + _BLOCK)
                y[b0:b1] = self.predict(X, slice(idx[b0], idx[b1 - 1] + 1))[0]
            return y, None
        y = np.empty((Nb, m))
        H = np.zeros((Nb, m, self.n)) if jacobian else None
        base = self.kinematics(Xs, sl, partials=jacobian)
        idx = {s: i for i, s in enumerate(self.names)}
        for j, c in enumerate(self.channels):
            ib, isc, idl = self._par[c]
            wdot = None
            if idl is not None:
                # row i holds the sample of t_src(i) (t_{i+m} on a uniform grid): the model is
                # h(Phi(t_src - t_i - tau) x_i)
                tau = float(Xs[0, idl])
                offset = self.delay_offsets(c, tau, sl)
                Pm = self.model.transitions_at(offset)
                Xd = np.einsum("nij,nj->ni", Pm, Xs)
                if self.wind_input is None:
                    k = self.kinematics(Xd, sl, partials=jacobian)
                else:
                    # a known wind is a function of time: the delayed channel sees it at t - tau
                    wi, wdot = self.wind_input_at(self.t[sl] + offset)
                    k = EulerKinematics(Xd, self.names, wind_input=wi, partials=jacobian, input_partials=True)
            else:
                k = base
            qv = channel_value(c, k, self.geometry)
            s = Xs[:, isc] if isc is not None else 0.0
            b = Xs[:, ib] if ib is not None else 0.0
            y[:, j] = (1.0 + s) * qv.val + b
            if jacobian:
                row = np.zeros((Nb, self.n))
                for st, d in qv.jac.items():
                    if st in idx:
                        row[:, idx[st]] = d
                if idl is not None:
                    dtau = -np.einsum("ni,ni->n", row, Xd @ self.model.F.T)  # d/dtau of h(Phi(m dt - tau) x)
                    if wdot is not None:  # ... and of h(., w(t - tau)): the known wind's rate
                        dtau = dtau - wind_rate_term(qv.jac, wdot)
                    row = np.einsum("ni,nij->nj", row, Pm)
                    row[:, idl] = dtau
                row *= (1.0 + s) if np.ndim(s) == 0 else (1.0 + s)[:, None]
                if isc is not None:
                    row[:, isc] += qv.val
                if ib is not None:
                    row[:, ib] += 1.0
                H[:, j, :] = row
        return y, H

    def residuals(self, X, sl=slice(None)) -> np.ndarray:
        """Weighted residuals ``(z - y) / sigma`` (angles wrapped), 0 where no sample. (Nb, m)"""
        y, _ = self.predict(X, sl)
        return self._weight(y, sl)

    def whitened_residuals(self, sol) -> np.ndarray:
        """Whitened residuals (N, m) of a solution (its state history ``X``)."""
        return self.residuals(sol.X)

    def _weight(self, y, sl):
        e = self.z[sl] - y
        if self._angle.any():
            e[:, self._angle] = frames.wrap_angle(e[:, self._angle])
        e = np.where(self.mask[sl], e, 0.0)
        return e / self.sigma

    def linearize(self, X, sl=slice(None)) -> Linearization:
        y, H = self.predict(X, sl, jacobian=True)
        r = self._weight(y, sl)
        H = H * (self.mask[sl] / self.sigma)[:, :, None]
        return Linearization(r=r, H=H)

    # -- curvilinear update --------------------------------------------------------------
    @property
    def has_heading_retraction(self) -> bool:
        """Whether :meth:`retract` acts: the Euler model's heading and horizontal
        acceleration are states and :attr:`heading_seen_by_wind_only`."""
        return self.heading_seen_by_wind_only and {"psi", "north_ddot", "east_ddot"} <= set(self.names)

    def retract(self, X, Xc) -> np.ndarray:
        """A candidate state history ``Xc`` near the nominal ``X``, bent along the heading.

        A Gauss-Newton step changes the heading by ``dpsi`` and the horizontal velocity by
        ``dv`` to first order; the true valley of J' rotates the air-relative horizontal
        velocity (and the acceleration) by ``dpsi``, whose second-order length change the
        straight step leaves as a large airspeed residual (so step halving crawls along the
        valley). The retraction keeps the step's first-order part and replaces the
        rotation's linear part by the rotation::

            va' = R(dpsi) va + (dva - dpsi J va),   J va = [-va_e, va_n]

        It agrees with ``Xc`` to first order in the step, so the iteration's direction and
        its fixed points are unchanged; only the path of the line search bends.
        """
        if not self.has_heading_retraction:
            return Xc
        ix = {s: i for i, s in enumerate(self.names)}
        out = Xc.copy()
        dpsi = Xc[:, ix["psi"]] - X[:, ix["psi"]]
        c, s = np.cos(dpsi), np.sin(dpsi)
        if self.model.has("wind_n"):
            w0 = X[:, [ix["wind_n"], ix["wind_e"]]]
            wc = Xc[:, [ix["wind_n"], ix["wind_e"]]]
        else:
            w0 = wc = self.wind_input[:, :2]
        for (i_n, i_e), (b0, bc) in (((ix["north_dot"], ix["east_dot"]), (w0, wc)),
                                     ((ix["north_ddot"], ix["east_ddot"]), (0.0, 0.0))):
            va = X[:, [i_n, i_e]] - b0
            dva = Xc[:, [i_n, i_e]] - bc - va
            rot = np.stack([c * va[:, 0] - s * va[:, 1], s * va[:, 0] + c * va[:, 1]], 1)
            lin = dpsi[:, None] * np.stack([-va[:, 1], va[:, 0]], 1)
            new = rot + dva - lin + bc
            out[:, i_n], out[:, i_e] = new[:, 0], new[:, 1]
        return out

    # -- cost -----------------------------------------------------------------------------
    def propagate(self, x0, d) -> np.ndarray:
        """State history (N, n) of initial state ``x0`` (n,) and forcing ``d`` (N-1, nd)."""
        return self.model.propagate(np.asarray(x0, float), np.asarray(d, float), self.dts)

    def forcing_whitened(self, d) -> np.ndarray:
        """``C_k^-1 d_k`` (N-1, nd), so that the forcing cost is half its squared norm."""
        d = np.asarray(d, float)
        if self.forcing_scale is not None:
            d = d / np.sqrt(self.forcing_scale)          # Qd_k = D^1/2 Qd D^1/2: C_k^-1 = C^-1 D^-1/2
        out = np.empty_like(d)
        for dc, sel in self.interval_groups():
            out[sel] = d[sel] @ dc[3].T
        return out

    def weighted_residuals(self, x0, d) -> np.ndarray:
        """The whitened residual vector whose half squared norm is ``cost(x0, d)``.

        Order: a-priori terms, then fitted samples (time-major, only where sampled), then
        the whitened forcing of every interval.
        """
        X = self.propagate(x0, d)
        r = self.residuals(X)
        return np.concatenate([self.prior_whitened(x0), r[self.mask], self.forcing_whitened(d).ravel()])

    def cost(self, x0, d) -> float:
        """J' of Eq. 9, discretized exactly: see the module docstring.

        Parameters
        ----------
        x0 : ndarray, shape (n,)
            Initial state (``model.names`` order).
        d : ndarray, shape (N-1, nd)
            Discrete forcing of each interval on the dynamic states ``model.dyn``.
        """
        v = self.weighted_residuals(x0, d)
        return 0.5 * float(v @ v)

    def cost_of(self, sol) -> float:
        """``J'`` of a solution, recomputed from its history."""
        return self.cost_at(sol.X, sol.x0, sol.d)

    def rotated_cost(self, sol, angle, air_relative=False) -> float:
        """``J'`` of the solution turned about the vertical by ``angle`` (see
        :meth:`heading_rotation_rise`): heading ``+ angle``, horizontal pairs rotated."""
        X = self._turn_heading_biases(self._rotate_horizontal(sol.X, angle, air_relative), angle)
        if self.model.has("psi"):
            X[:, self.model.index("psi")] += angle
        x0 = X[0].copy()
        return self.cost_at(X, x0, self.forcing_of(X))

    def cost_at(self, X, x0, d) -> float:
        """J' of ``(x0, d)`` whose state history ``X = propagate(x0, d)`` is already known."""
        return float(sum(self.cost_terms(X, x0, d).values()))

    def cost_terms(self, X, x0, d) -> dict:
        """The three terms of J' at a state history (already propagated)."""
        r = self.residuals(X)
        pw = self.prior_whitened(x0)
        fw = self.forcing_whitened(d)
        return {"prior": 0.5 * float(pw @ pw), "measurements": 0.5 * float(np.sum(r * r)),
                "forcing": 0.5 * float(np.sum(fw * fw))}


#: A fitted channel whose finite samples repeat one value exactly over at least this many
#: samples and this many seconds is taken as frozen (:func:`frozen_stretch`): noise of its
#: stated sigma makes two equal readings in a row improbable and ten impossible. Measured: a
#: heading frozen for the last 60 s of a turn, an altimeter stuck at one value and alpha stuck
#: at 2.0 deg all "converged" (psi 8.6 deg off, h 314 m, wind_d 6.8 sigmas).
FROZEN_MIN_SAMPLES = 10
FROZEN_MIN_SECONDS = 10.0


def _runs(values):
    """Runs of equal consecutive finite samples: ``(idx, v, starts, ends)``, ``v`` the finite
    samples (at indices ``idx``), run k ``v[starts[k]:ends[k]]`` (NaN between samples does not
    break a run)."""
    idx = np.flatnonzero(np.isfinite(values))
    v = values[idx]
    change = np.flatnonzero(v[1:] != v[:-1]) + 1
    return idx, v, np.r_[0, change], np.r_[change, v.size]          # ends exclusive


def repeated_stretches(t, values):
    """Every run of equal consecutive finite samples of at least :data:`FROZEN_MIN_SAMPLES`
    samples over at least :data:`FROZEN_MIN_SECONDS`, as ``(count, t_first, t_last, value)``
    (NaN between them does not break a run)."""
    if np.count_nonzero(np.isfinite(values)) < FROZEN_MIN_SAMPLES:
        return []
    idx, v, starts, ends = _runs(values)
    out = []
    for a, b in zip(starts, ends):
        ta, tb = float(t[idx[a]]), float(t[idx[b - 1]])
        if b - a >= FROZEN_MIN_SAMPLES and tb - ta >= FROZEN_MIN_SECONDS:
            out.append((int(b - a), ta, tb, float(v[a])))
    return out


def frozen_stretch(t, values):
    """The longest run of equal consecutive finite samples of a channel, as ``(count, t_first,
    t_last, value)`` if it holds at least :data:`FROZEN_MIN_SAMPLES` samples over at least
    :data:`FROZEN_MIN_SECONDS`, else None. NaN (no sample) between them does not break a run."""
    if np.count_nonzero(np.isfinite(values)) < FROZEN_MIN_SAMPLES:
        return None
    idx, v, starts, ends = _runs(values)
    k = int(np.argmax(ends - starts))
    count = int(ends[k] - starts[k])
    ta, tb = float(t[idx[starts[k]]]), float(t[idx[ends[k] - 1]])
    if count < FROZEN_MIN_SAMPLES or tb - ta < FROZEN_MIN_SECONDS:
        return None
    return count, ta, tb, float(v[starts[k]])


#: Values loggers write for "no sample" (as written in the file, any unit).
SENTINELS = (-9999.0, -999.0, -99999.0, 9999.0, 99999.0, -32768.0, 32767.0, 65535.0)
#: Below the smallest sentinel's magnitude (999) less its rounding tolerance: no sentinel.
_SENTINEL_FLOOR = 998.0


def _sentinel_note(meas, fit) -> str | None:
    """A note naming fitted channels that hold a logger's "no sample" value as data (a raw
    -9999 in tas ended as a bare Gauss-Newton failure): declare it as the variable's
    ``_FillValue`` / ``missing_value``, or a ``valid_min`` / ``valid_max``."""
    hits = []
    for c in fit:
        if c not in meas.data_vars:
            continue
        v = np.asarray(meas[c].values, float)
        written = meas[c].attrs.get("units_in_file")
        unit = parse_unit(written) if isinstance(written, str) else None
        if unit is not None and unit.factor:
            v = (v - unit.offset) / unit.factor          # as the file wrote them (read_flight_data made them SI)
        v = v[np.abs(v) > _SENTINEL_FLOOR]               # the candidates (usually none) for the eight tests
        for s in SENTINELS:
            n = int(np.count_nonzero(np.abs(v - s) <= 1e-9 * abs(s)))     # (to rounding, after the unit's round trip)
            if n:
                hits.append(f"{c} holds {s:g} in {n} sample(s)")
    if not hits:
        return None
    return ("; ".join(hits) + ": a logger's no-sample value read as data? declare it as the variable's _FillValue or "
            "missing_value (or bound it with valid_min / valid_max), or set those samples to NaN")


def recorded_step(values) -> float:
    """The step a channel's values are recorded in: the smallest difference between its
    distinct finite values (0 where fewer than two). A logger's resolution shows as the values
    lying on such steps; noise of any size leaves differences far below its sigma."""
    v = np.unique(values[np.isfinite(values)])
    if v.size < 2:
        return 0.0
    return float(np.min(np.diff(v)))


#: Shortest time step ``estimate`` takes (a record's instants closer than this are one instant
#: written twice). [s]
MIN_TIME_STEP_S = 1e-6


def smooth_random_walk(t, z, sigma, q):
    """Fixed-interval (RTS) smoothing of a scalar random walk ``x' = w`` (intensity ``q``)
    measured as ``z = x + v`` (1-sigma ``sigma``), NaN where no sample.

    Returns
    -------
    ndarray, shape (N,)
        Smoothed values at ``t``.
    """
    N = len(t)
    xf = np.empty(N)
    pf = np.empty(N)
    xp = np.empty(N)
    pp = np.empty(N)
    r = sigma * sigma
    ok = np.isfinite(z)
    x, p = (float(z[ok][0]), r) if ok.any() else (0.0, 1e12)
    tl = t.tolist()
    zl = z.tolist()
    for k in range(N):
        if k > 0:
            p = p + q * (tl[k] - tl[k - 1])
        xp[k], pp[k] = x, p
        if ok[k]:
            g = p / (p + r)
            x = x + g * (zl[k] - x)
            p = (1.0 - g) * p
        xf[k], pf[k] = x, p
    xs = xf.copy()
    for k in range(N - 2, -1, -1):
        c = pf[k] / pp[k + 1]
        xs[k] = xf[k] + c * (xs[k + 1] - xp[k + 1])
    return xs


def _closure(names_needed: set, include_winds: bool) -> set:
    keep = set(names_needed)
    for chain in euler_chains(include_winds):
        for i, s in enumerate(chain):
            if s in keep:
                keep.update(chain[i:])
    return keep


def build_problem(meas: xr.Dataset, config: EstimationConfig, source: str | None = None) -> Problem:
    """Build the :class:`Problem` of one measurement record (no ``run`` dim) and a config.

    Raises
    ------
    FlightDataError
        A fitted channel or known input is missing, has no usable samples or no sigma,
        times are not strictly increasing, or values are not finite where sampled.
    EstimationConfigError
        The configuration cannot define an estimable problem (e.g. winds estimated
        without any air-data channel).
    """
    source = source or str(meas.attrs.get("title", "<dataset>"))
    # the contract's checks and units at the front door, for a dataset built in memory too
    # (a datetime64 time, a time in ms, a truth in knots: each went its own way before)
    as_given = meas                                  # for messages in the file's own units
    absent = [c for c in config.fit if c not in meas.data_vars]
    if absent:
        # named with everything the file holds (the list was of the variables the estimate reads)
        raise FlightDataError(f"{source}: variable {absent[0]!r} is missing; the estimation needs it "
                              f"(fitted: {list(config.fit)}; the file has: {sorted(str(v) for v in meas.data_vars)})")
    # only what the estimate reads: a variable it does not use is ignored, whatever is wrong
    # with it (an unfitted tas without units refused an example-4 record)
    used = set(config.fit) | set(config.known_inputs) | set(WIND_STATES) | {"h"}
    meas = convert_to_si(meas[[v for v in meas.data_vars if v in used]], source)
    t = np.asarray(meas["time"].values, float)
    if t.ndim != 1 or len(t) < 4:
        raise FlightDataError(f"{source}: 'time' must be 1-D with at least 4 samples, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise FlightDataError(f"{source}: 'time' has non-finite values")
    if not np.all(np.diff(t) > 0):
        k = int(np.argmin(np.diff(t)))
        raise FlightDataError(f"{source}: 'time' must be strictly increasing; t[{k}]={float(t[k]):.10g} >= "
                              f"t[{k+1}]={float(t[k+1]):.10g}")
    if np.min(np.diff(t)) < MIN_TIME_STEP_S:
        # clocks merged by np.unique left steps of 4e-15 s; the forcing's discretization over
        # such a step is not positive definite (a LinAlgError deep in the initial guess)
        k = int(np.argmin(np.diff(t)))
        raise FlightDataError(f"{source}: variable 'time': samples {float(t[k + 1] - t[k]):.6g} s apart at index "
                              f"{k + 1} (t = {float(t[k]):.10g} s); expected steps of at "
                              f"least {MIN_TIME_STEP_S:g} s: merge the samples of one instant into one row (NaN in "
                              "the channels a sensor did not sample there)")
    stated_g = meas.attrs.get("gravity")
    gravity = global_number("gravity", frames.G0 if stated_g is None else stated_g, source)
    earth = earth_model_of(meas, config.earth_model, source)
    gravity_note = None
    if stated_g is None and earth is not None:
        # round Earth and no stated g: a model without a height state takes normal gravity
        # at the record's mean altitude, not the flat relation's 9.80665 (0.2-0.4 % more at
        # altitude, which an airspeed scale factor took up: +0.94 +- 0.16 % on a user's
        # example-2 record)
        h_mean = 0.0
        if "h" in meas.data_vars:
            h_vals = channel_si(meas, "h", source)[0]
            fin = np.isfinite(h_vals)            # an infinite sample is refused below, by name
            h_mean = float(np.mean(h_vals[fin])) if fin.any() else 0.0
        else:
            gravity_note = ("the record states no 'gravity' and has no altitude 'h': normal gravity at the site's "
                            "origin_alt is taken for the accelerometers, less by 3.1e-6 m/s^2 per m of the flight's "
                            "height above it (0.06 % per 2000 m; an estimated airspeed scale factor takes up about 3 "
                            "times that: +0.8 to +1.5 % on the default flight at 6 km, 2-4 of its sigmas): state "
                            "'gravity' or give 'h'")
        gravity = float(earth.gravity(h_mean)[0])

    cfg = config
    if cfg.attitude != "euler":
        raise EstimationConfigError(cfg.source, "attitude", "build_problem builds the Euler model; "
                                    "use testbed.estimation.quaternion for 'quaternion'")
    # Measured winds with a 1-sigma are fitted as measurements of the wind states (the
    # model's random walk), jointly with the rest: their uncertainty then enters the
    # smoothed covariance of everything they feed (air data, attitude). Winds without a
    # sigma are exact known inputs.
    wind_fit = ()
    if cfg.winds_known:
        with_sigma = [w for w in WIND_STATES
                      if w in meas and (meas[w].attrs.get("sigma") is not None or w in cfg.measurement_sigma)]
        if with_sigma and len(with_sigma) < len(WIND_STATES) and all(w in meas for w in WIND_STATES):
            # half of each would be a silent wrong answer: the ones with a sigma taken as exact
            lacking = [w for w in WIND_STATES if w not in with_sigma]
            raise FlightDataError(
                f"{source}: of the known winds, {', '.join(with_sigma)} {'has' if len(with_sigma) == 1 else 'have'} "
                f"a sigma (a 'sigma' attribute or [measurement_sigma] in the estimation file) and "
                f"{', '.join(lacking)} {'has' if len(lacking) == 1 else 'have'} none; known winds are either all "
                "fitted as measurements (each with a sigma) or all exact inputs (none with a sigma): give every "
                "wind channel a sigma or none")
        if with_sigma:
            wind_fit = WIND_STATES
    fit = tuple(cfg.fit) + wind_fit
    summary = record_summary(meas, [c for c in fit if c in meas.data_vars])
    gap_note = None
    if cfg.method == "smack":
        # rows in recorder dropouts, judged by the channels the estimate uses (a sparse event
        # marker in the file must not veto them). Not for the EKF-RTS comparison methods:
        # their filter crosses a long dropout with an attitude uncertainty beyond +-180 deg,
        # and the rows then carried a barrel roll (Euler) or a forcing blow-up (quaternion)
        meas, gap_note = fill_gaps(meas, source, channels=fit + tuple(w for w in cfg.known_inputs if w in meas))
        if gap_note:
            t = np.asarray(meas["time"].values, float)
    winds_est = not cfg.winds_known or bool(wind_fit)
    air = {"tas", "alpha", "beta"} & set(cfg.fit)
    wind_names = {"wind_n", "wind_e", "wind_d", "wind_speed", "wind_from"}
    winds_unseen = winds_est and not air and not (wind_names & set(fit))
    # asked for: the winds, or air data (the velocity relative to the air needs the wind;
    # review: an example-4-like file without winds output tas 22.6 m/s off, "converged")
    if winds_unseen and (wind_names | {"tas", "alpha", "beta"}) & set(cfg.estimated):
        raise EstimationConfigError(cfg.source, "channels.known_inputs",
                                    "winds are estimated but no air-data channel (tas, alpha, beta) or wind "
                                    "channel is fitted: winds would be unobservable; list the measured winds "
                                    "as known_inputs or fit air data")
    # otherwise (a radar track alone, say) no channel sees the winds: they are left out of the
    # model like any state no fitted channel sees (``dropped``), and the estimate says so
    # A constant parameter of a channel that is not fitted has nothing to determine it (the
    # estimation file's parser refuses it; a config built in Python is checked here)
    for kind in ("bias", "scale_factor", "delay"):
        orphans = [c for c in getattr(cfg, kind) if c not in fit]
        if orphans:
            raise EstimationConfigError(cfg.source, f"parameters.{kind}",
                                        f"{orphans} not fitted: a {kind.replace('_', ' ')} is estimated only for a "
                                        f"fitted channel (fitted: {list(fit)})")
    # An airspeed or sideslip delay with the horizontal wind estimated and not measured: the
    # wind's history absorbs the delayed channel's shift, and J' does not determine the delay
    # (a user's 0.25 s came back 1.3-2.7 s with 1-sigma 0.12-0.46 s, "converged"). Refused
    # unless the estimation file gives the delay an a-priori sigma (a known delay, fixed).
    horizontal_wind_seen = not winds_est or bool({"wind_n", "wind_e", "wind_speed", "wind_from"} & set(fit))
    def _tenth(c):
        """A tenth of channel ``c``'s median sample interval (NaN without two samples). [s]"""
        ts = t[np.isfinite(np.asarray(meas[c].values, float))] if c in meas else t[:0]
        return 0.1 * float(np.median(np.diff(ts))) if ts.size > 1 else float("nan")

    def _fixed(c):
        """Whether the prior pins the delay of ``c`` to a tenth of its sample interval."""
        sg = cfg.prior_sigma.get(f"{c}_delay")
        return sg is not None and sg <= _tenth(c)

    loose = [c for c in cfg.delay if c in ("tas", "beta") and not _fixed(c)]
    if loose and not horizontal_wind_seen:
        raise EstimationConfigError(cfg.source, "parameters.delay",
                                    f"the delay of {' and '.join(loose)} cannot be estimated with the winds estimated "
                                    "and no horizontal wind channel fitted: the wind's history absorbs the delayed "
                                    "channel's shift, so J' does not determine the delay (seen: 0.25 s estimated as "
                                    "1.3-2.7 s, 10 sigmas off, 'converged'). Give the measured winds as known_inputs "
                                    "or fit a wind channel (wind_n/wind_e or wind_speed/wind_from), or fix the delay "
                                    "with an a-priori sigma of at most a tenth of its sample interval ([prior] sigma = "
                                    f"{{ {loose[0]}_delay = {_tenth(loose[0]):.2g} }})")
    # Which states does the fit see? (full model names, then closure along the chains)
    full = [s for ch in euler_chains(winds_est) for s in ch]
    needed = set()
    for c in fit:
        if c in WIND_STATES + ("wind_speed", "wind_from") and not winds_est:
            raise EstimationConfigError(cfg.source, "channels.fit", f"{c!r} is fitted but winds are known inputs")
        needed |= channel_states(c, full)
    # (The tilt of the vertical makes the specific force depend on position, but without a
    # position channel position is not added: a position offset is, to the accelerometers,
    # a rotation of the whole problem, which the other channels barely see -- carried as
    # states it wanders by 1000 km and drags the attitude with it.)
    keep = _closure(needed, winds_est)
    dropped = [s for s in full if s not in keep]

    model = build_euler_model(keep, cfg.parameter_names, cfg.forcing)
    z = np.full((len(t), len(fit)), np.nan)
    sigma = np.empty(len(fit))
    raw = {"time": dict(meas["time"].attrs)}
    quantized = {}
    frozen = []
    repeated = []
    for j, c in enumerate(fit):
        vals, attrs = channel_si(meas, c, source)
        if np.any(np.isinf(vals)):
            raise FlightDataError(f"{source}: variable {c!r} has infinite values")
        if not np.any(np.isfinite(vals)):
            raise FlightDataError(f"{source}: variable {c!r} has no finite sample (all NaN)")
        # the estimation file's [measurement_sigma] is the analyst's statement: it overrides the file's
        s = cfg.measurement_sigma.get(c, attrs["sigma"])
        if s is None:
            how = (f"give the variable a 'sigma' attribute (its 1-sigma in its units), or estimate with an "
                   f"estimation file (--config EST.toml: a paper example's channels with [measurement_sigma] {c})"
                   if str(cfg.source).startswith("--example") else
                   f"give the variable a 'sigma' attribute or [measurement_sigma] {c} in {cfg.source}")
            raise FlightDataError(f"{source}: variable {c!r} has no 'sigma' attribute and the estimation "
                                  f"config ({cfg.source}) gives no [measurement_sigma] {c}; the fit needs "
                                  f"a 1-sigma weight for every fitted channel: {how}")
        step = _one_number(attrs.get("sensor_quantization"))
        if c not in cfg.measurement_sigma and s == 0 and step is not None and step > 0:
            # no white noise, but rounding to the recorded step: step^2/12 of variance is its
            # weight (a Mode C altitude written by a noiseless sensor model was refused)
            s = 0.0
        elif not (np.isfinite(s) and s > 0):
            if c in cfg.measurement_sigma:
                raise EstimationConfigError(cfg.source, f"measurement_sigma.{c}",
                                            f"{float(s):.6g} {SI_UNITS[CHANNELS[c]]}; expected a positive number")
            exact = (" (a known wind without noise is an exact input: remove its 'sigma' attribute, from every "
                     "wind channel)" if c in wind_fit else "")
            given = as_given[c].attrs if c in as_given else meas[c].attrs
            unit = str(given.get("units", ""))
            si = f" ({float(s):.6g} {SI_UNITS[CHANNELS[c]]})" if unit != SI_UNITS[CHANNELS[c]] else ""
            raw_sigma = given.get("sigma")
            shown = repr(float(raw_sigma)) if isinstance(raw_sigma, (int, float, np.number)) else repr(raw_sigma)
            zero = ("" if exact or s != 0 else
                    " (sigma 0 says the record has no error, which the fit cannot weight: state the channel's "
                    f"1-sigma, its accuracy or resolution, as [measurement_sigma] {c} in an estimation file, or its "
                    "recording step as the variable's sensor_quantization)")
            raise FlightDataError(f"{source}: variable {c!r} has sigma {shown} {unit}{si}; "
                                  f"expected a positive number{exact}{zero}")
        if c not in cfg.measurement_sigma and step is not None and step > 0:
            # the file's sigma is the white noise the sensor models applied; rounding to the
            # recorded step adds step^2/12 of variance (a Mode C altitude in 100-ft steps:
            # sigma 3.05 m, error 9.1 m, and h 2.8 sigmas off, "converged")
            quantized[c] = (s, float(np.hypot(s, step / np.sqrt(12.0))), step)
            s = quantized[c][1]
        z[:, j] = vals
        sigma[j] = s
        raw[c] = attrs
        held = _one_number(attrs.get("sensor_hold"))
        rounded = step is not None and step > 0
        if not held and not c.startswith("wind"):
            # a forecast wind may be constant by design, a held (sensor_hold) channel repeats its
            # values; an instrument's noisy reading does not, and a quantized one by rounding
            hit = None if rounded else frozen_stretch(t, vals)
            grid = step if rounded else (recorded_step(vals) if hit is not None else 0.0)
            if rounded or (hit is not None and grid > 0.5 * s):
                # repeats by rounding (declared, or values on steps coarser than half the sigma: an
                # FDR alpha in 0.35 deg steps, sigma 0.1 deg): judged after the fit, against what
                # the other channels say
                repeated.extend((c, ta, tb, value, float(grid)) for _, ta, tb, value in repeated_stretches(t, vals))
            elif hit is not None:
                count, ta, tb, value = hit
                unit = SI_UNITS[CHANNELS[c]]
                frozen.append(f"{c} repeats one value ({value + 0.0:.6g} {unit}) exactly over {count} "
                              f"samples, {ta - t[0]:.6g}-{tb - t[0]:.6g} s into the record, while its sigma says "
                              f"{float(s):.3g} {unit}: a frozen sensor or a held value (set those samples to NaN), or "
                              "a recorder's resolution (state it as the variable's sensor_quantization)")
    wind_input = None
    if cfg.winds_known and not wind_fit:
        cols = []
        for w in WIND_STATES:
            vals, attrs = channel_si(meas, w, source)
            if np.any(np.isinf(vals)):
                raise FlightDataError(f"{source}: known input {w!r} has infinite values")
            ok = np.isfinite(vals)
            if not ok.any():
                raise FlightDataError(f"{source}: known input {w!r} has no finite sample (all NaN)")
            sg = cfg.measurement_sigma.get(w, attrs["sigma"])        # the estimation file wins, as above
            if sg:
                # A noisy measured wind is smoothed under the state model's own wind model
                # (random walk of intensity q) before it is used as a known input.
                cols.append(smooth_random_walk(t, vals, float(sg), cfg.forcing[w]))
            else:
                cols.append(np.interp(t, t[ok], vals[ok]))  # exact input: gaps interpolated
        wind_input = np.stack(cols, axis=1)

    n = model.n
    P0_inv = np.zeros((n, n))
    x0_prior = np.zeros(n)
    for s, sg in cfg.prior_sigma.items():
        if model.has(s):
            P0_inv[model.index(s), model.index(s)] = 1.0 / sg ** 2
    for s, mu in cfg.prior_mean.items():
        if model.has(s):
            x0_prior[model.index(s)] = mu
    cfg, geometry_notes = resolve_geometry(meas, cfg, fit, source)
    sentinel = _sentinel_note(as_given, fit)
    if sentinel:
        geometry_notes.append(sentinel)
    if "az" in fit:
        az = z[:, list(fit).index("az")]
        if np.isfinite(az).any() and np.nanmedian(az) > 0.5 * frames.G0:
            # the contract's specific force is about -g in level flight (body z down): a logger's
            # +1 g failed the fit (2J'/m 5450) without a hint
            geometry_notes.append(f"az is {np.nanmedian(az):+.3g} m s-2 on its median: the contract's specific force "
                                  "is about -9.8 m s-2 in level flight (body z axis down; what an accelerometer "
                                  "reads is f = a - g): is its sign flipped?")
    sparse = _sparse_track_note(t, z, fit, cfg)
    if sparse:
        geometry_notes.append(sparse)
    if quantized:
        geometry_notes.append("the weights include the quantization the file records (sensor_quantization, "
                              "step^2/12 of variance on the white noise of 'sigma'): " + ", ".join(
                                  f"{c} {a:.3g} -> {b:.3g} {SI_UNITS[CHANNELS[c]]} (step {q:.3g})"
                                  for c, (a, b, q) in quantized.items()))
    outside = {c: raw[c]["samples_outside_valid_range"] for c in fit if raw.get(c, {}).get("samples_outside_valid_range")}
    if outside:
        geometry_notes.append("samples outside their variable's valid range (valid_min, valid_max, valid_range) are "
                              "taken as missing: " + ", ".join(f"{n} of {c}" for c, n in outside.items()))
    if winds_unseen:
        geometry_notes.append("no air-data or wind channel is fitted, so nothing sees the winds: they are not "
                              "estimated, nor the air data (the track and its velocities are over the ground)")
    geometry = Geometry(r_air=np.array(cfg.air_data_position, float),
                        r_acc=np.array(cfg.accelerometer_position, float), gravity=gravity, earth=earth)
    return Problem(t=t, model=model, channels=list(fit), z=z, sigma=sigma, wind_input=wind_input,
                   geometry=geometry, P0_inv=P0_inv, x0_prior=x0_prior, config=cfg, dropped=dropped,
                   source=source, raw=raw, record_summary=summary, frozen=frozen, repeated=repeated,
                   notes=_notes(meas, cfg, fit, earth, model) + geometry_notes
                   + ([gap_note] if gap_note else [])
                   + ([gravity_note] if gravity_note and not model.has("h") and {"ax", "ay", "az"} & set(fit) else []))
