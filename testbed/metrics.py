"""Errors of an estimate against truth: the paper's Table 2 quantities, NEES, parameters.

Pure functions of Datasets that follow the contract: each variable is read through its
``units`` attribute (SI inside, a truth in knots and degrees reads the same as one in SI);
the report units of Table 2 (knots, degrees, m/s) appear only in the returned tables.
Angles are wrapped before differencing; truth is interpolated to the estimate's instants,
which it must cover.
"""
from __future__ import annotations

import numpy as np
import xarray as xr

from testbed import frames
from testbed.io import time_seconds, variable_spec
from testbed.units import KNOT, to_si

DEG = np.pi / 180.0

#: The paper's Table 2 (Bach & Wingrove 1985): quantity -> {example: (mean, dev)}, report units.
PAPER_TABLE2 = {
    "wind_speed": {1: (0.026, 0.115)},
    "wind_from": {1: (-0.836, 1.450)},
    "wind_up": {1: (-0.014, 0.032)},
    "phi": {2: (-0.050, 0.103), 5: (0.004, 0.071)},
    "theta": {2: (0.025, 0.035), 5: (-0.035, 0.088)},
    "psi": {2: (-0.746, 0.881), 5: (0.238, 0.285)},
    "tas": {3: (0.082, 0.442), 4: (0.021, 0.054), 5: (-0.047, 0.156)},
    "alpha": {3: (0.021, 0.109), 4: (0.013, 0.045), 5: (-0.001, 0.070)},
    "beta": {3: (0.036, 0.161), 4: (-0.015, 0.056), 5: (-0.224, 0.276)},
}

#: Table 2's estimated quantities per example, in the paper's row order.
TABLE2_ROWS = {
    1: ("wind_speed", "wind_from", "wind_up"),
    2: ("phi", "theta", "psi"),
    3: ("tas", "alpha", "beta"),
    4: ("tas", "alpha", "beta"),
    5: ("phi", "theta", "psi", "tas", "alpha", "beta"),
}

#: quantity -> (label, report unit, factor from SI to the report unit, is a wrapped angle)
QUANTITIES = {
    "wind_speed": ("wind horizontal magnitude", "kt", 1.0 / KNOT, False),
    "wind_from": ("wind horizontal heading", "deg", 1.0 / DEG, True),
    "wind_up": ("wind vertical", "m/s", 1.0, False),
    "phi": ("roll", "deg", 1.0 / DEG, True),
    "theta": ("pitch", "deg", 1.0 / DEG, False),
    "psi": ("yaw", "deg", 1.0 / DEG, True),
    "tas": ("airspeed", "kt", 1.0 / KNOT, False),
    "alpha": ("angle of attack", "deg", 1.0 / DEG, False),
    "beta": ("sideslip", "deg", 1.0 / DEG, False),
}


def sigma_name(quantity: str) -> str:
    """The estimate variable holding the 1-sigma of a Table-2 quantity (``wind_up`` is
    ``-wind_d``: the same sigma)."""
    return "wind_d_sigma" if quantity == "wind_up" else f"{quantity}_sigma"


def _source(ds: xr.Dataset) -> str:
    return str(ds.encoding.get("source", ds.attrs.get("title", "<dataset>")))


def _variable_si(ds: xr.Dataset, name: str) -> np.ndarray:
    """A contract variable of ``ds`` in SI, through its ``units`` attribute."""
    var = ds[name]
    return to_si(var.values, var.attrs.get("units"), dimension=variable_spec(name).dimension, name=name,
                 source=_source(ds))


def quantity_si(ds: xr.Dataset, name: str) -> np.ndarray:
    """A Table-2 quantity of a truth or estimate Dataset in SI (derived from the winds)."""
    if name in ("wind_speed", "wind_from"):
        speed, direction = frames.wind_speed_direction(_variable_si(ds, "wind_n"), _variable_si(ds, "wind_e"),
                                                       convention="from")
        return speed if name == "wind_speed" else direction
    if name == "wind_up":
        return -_variable_si(ds, "wind_d")
    return _variable_si(ds, name)


#: Estimate instants may lie this far outside the truth's span (rounding of a time axis). [s]
TIME_COVER_TOLERANCE_S = 1e-6


def time_origin(ds: xr.Dataset) -> str | None:
    """The instant a dataset's ``time`` counts from (``seconds since X``, datetime64, or its
    ``time_origin`` attribute), or None where it counts from its own start."""
    return time_seconds(ds["time"], _source(ds))[1] or ds["time"].attrs.get("time_origin")


def aligned_times(est: xr.Dataset, truth: xr.Dataset) -> tuple[np.ndarray, np.ndarray]:
    """``(t_est, t_truth)`` in seconds on the truth's clock, checked: both on an absolute clock
    (aligned by their origins) or neither, and the truth covering every estimate instant.

    Raises
    ------
    ValueError
        One clock absolute and the other not (where the two start relative to each other is
        unknown: an estimate from 10 s into the truth was compared at its own 0, psi 14 deg
        off), or a truth that does not cover the estimate (``np.interp`` would hold its end
        values: a 90-s truth scored a 180-s estimate with a 29 deg heading error).
    FlightDataError
        A bad ``time``.
    """
    te, _ = time_seconds(est["time"], _source(est))
    tt, _ = time_seconds(truth["time"], _source(truth))
    origin_e, origin_t = time_origin(est), time_origin(truth)
    if bool(origin_e) != bool(origin_t):
        which, other = (est, truth) if origin_e else (truth, est)
        raise ValueError(f"the time of {_source(which)} counts from {origin_e or origin_t} and the time of "
                         f"{_source(other)} from its own start; expected both on one clock (give both a time "
                         "origin, or neither)")
    if origin_e and origin_t and origin_e != origin_t:
        te = te + _seconds_between(origin_t, origin_e, est, truth)
    if te.size and tt.size and (te[0] < tt[0] - TIME_COVER_TOLERANCE_S or te[-1] > tt[-1] + TIME_COVER_TOLERANCE_S):
        raise ValueError(f"the truth {_source(truth)} covers {tt[0]:.6g}-{tt[-1]:.6g} s and the estimate "
                         f"{_source(est)} {te[0]:.6g}-{te[-1]:.6g} s; expected a truth that covers every instant "
                         "of the estimate (the same flight, on the same time axis)")
    return te, tt


def error_series(est: xr.Dataset, truth: xr.Dataset, name: str, times=None) -> np.ndarray:
    """Estimate minus truth of quantity ``name`` at the estimate's instants, SI (angles wrapped).

    est : Dataset with ``time`` (and optionally ``run`` in front).
    truth : Dataset with ``time``; interpolated linearly (angles through their unwrapped form).
    times : ``aligned_times(est, truth)``, optional (computed here if not given; a caller scoring
        several quantities of one pair passes it once).
    Returns ndarray shaped like ``est[...]`` along (run, time).

    Raises
    ------
    ValueError, FlightDataError
        As :func:`aligned_times`; a variable without a ``units`` attribute of its dimension.
    """
    te, tt = aligned_times(est, truth) if times is None else times
    wrapped = QUANTITIES[name][3]
    tr = quantity_si(truth, name)
    if wrapped:
        tr = np.unwrap(tr)
    tr_at = np.interp(te, tt, tr)
    e = quantity_si(est, name)
    d = e - tr_at
    return frames.wrap_angle(d) if wrapped else d


def _seconds_between(earlier: str, later: str, est, truth) -> float:
    """``later - earlier`` in seconds, two ISO 8601 instants (time origins)."""
    import warnings

    try:
        with warnings.catch_warnings():      # an offset (+01:00) is applied; numpy warns it keeps no zone
            warnings.simplefilter("ignore")
            a, b = (np.datetime64(str(o).strip().replace(" ", "T").rstrip("Z"), "ns") for o in (earlier, later))
    except ValueError:
        raise ValueError(f"the time origins {earlier!r} ({_source(truth)}) and {later!r} ({_source(est)}) are not "
                         "both ISO 8601 instants; expected times on one clock") from None
    return float((b - a) / np.timedelta64(1, "ns")) * 1e-9


def _rows(example) -> tuple:
    if isinstance(example, bool) or example not in TABLE2_ROWS:
        raise ValueError(f"example must be a paper example 1..5 (Table 2), got {example!r}")
    return TABLE2_ROWS[example]


def table2(est: xr.Dataset, truth: xr.Dataset, example: int) -> dict:
    """{quantity: (mean, dev)} of estimate minus truth, Table-2 report units.

    The statistics run over every estimate instant (and every run, when ``est`` has one).
    """
    out = {}
    times = aligned_times(est, truth)
    for name in _rows(example):
        d = error_series(est, truth, name, times) * QUANTITIES[name][2]
        d = d[np.isfinite(d)]
        out[name] = (float(np.mean(d)), float(np.std(d)))
    return out


def normalized_errors(est: xr.Dataset, truth: xr.Dataset, name: str) -> np.ndarray:
    """(estimate - truth) / estimate's 1-sigma for quantity ``name``: unit variance if honest."""
    return error_series(est, truth, name) / _variable_si(est, sigma_name(name))


def table2_over_seeds(estimates, truths, example: int) -> dict:
    """Table-2 statistics over noise seeds, comparable with the paper's single record.

    Parameters
    ----------
    estimates : list of xarray.Dataset
        One estimate per seed (each on ``time`` alone).
    truths : list of xarray.Dataset or xarray.Dataset
        The truth of each estimate, or one shared truth.
    example : int
        Paper example 1..5 (selects the rows, :data:`TABLE2_ROWS`).

    Returns
    -------
    dict
        ``{quantity: {"mean": m, "dev": s, "mean_spread": sm, "dev_spread": sd, "per_seed": [(mean, dev), ...]}}``
        in report units: per seed the time-mean and time-deviation of the error (the paper's
        "mean (dev)" of one record); ``mean``/``dev`` their averages over seeds and
        ``*_spread`` their standard deviations over seeds.
    """
    if not isinstance(truths, (list, tuple)):
        truths = [truths] * len(estimates)
    pair_times = [aligned_times(est, tr) for est, tr in zip(estimates, truths)]
    out = {}
    for name in _rows(example):
        per = []
        for est, tr, times in zip(estimates, truths, pair_times):
            d = error_series(est, tr, name, times) * QUANTITIES[name][2]
            d = d[np.isfinite(d)]
            per.append((float(np.mean(d)), float(np.std(d))))
        arr = np.array(per)
        out[name] = {"mean": float(arr[:, 0].mean()), "dev": float(arr[:, 1].mean()),
                     "mean_spread": float(arr[:, 0].std()), "dev_spread": float(arr[:, 1].std()),
                     "per_seed": per}
    return out
