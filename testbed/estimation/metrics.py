"""Errors of an estimate against truth: the paper's Table 2 statistics and normalized errors.

Table-2 quantities in report units (as the paper and ../shared/tools/flightdata_check.py):
wind speed [kt], wind heading FROM [deg], vertical wind UP [m/s], roll/pitch/yaw [deg],
airspeed [kt], alpha/beta [deg]. Heading-like angles are wrapped before differencing.
"""
from __future__ import annotations

import numpy as np

from testbed import frames
from testbed.units import DEG, KNOT

__all__ = ["TABLE2_QUANTITIES", "PAPER_TABLE2", "quantity", "errors", "table2", "normalized_errors"]

#: name -> (unit label, wrapped angle?)
TABLE2_QUANTITIES = {
    "wind_speed": ("kt", False), "wind_from": ("deg", True), "wind_vertical": ("m/s", False),
    "phi": ("deg", True), "theta": ("deg", False), "psi": ("deg", True),
    "tas": ("kt", False), "alpha": ("deg", False), "beta": ("deg", False),
}
#: The paper's Table 2: quantity -> {example: (mean, dev)}.
PAPER_TABLE2 = {
    "wind_speed": {1: (0.026, 0.115)}, "wind_from": {1: (-0.836, 1.450)}, "wind_vertical": {1: (-0.014, 0.032)},
    "phi": {2: (-0.050, 0.103), 5: (0.004, 0.071)}, "theta": {2: (0.025, 0.035), 5: (-0.035, 0.088)},
    "psi": {2: (-0.746, 0.881), 5: (0.238, 0.285)},
    "tas": {3: (0.082, 0.442), 4: (0.021, 0.054), 5: (-0.047, 0.156)},
    "alpha": {3: (0.021, 0.109), 4: (0.013, 0.045), 5: (-0.001, 0.070)},
    "beta": {3: (0.036, 0.161), 4: (-0.015, 0.056), 5: (-0.224, 0.276)},
}


def quantity(ds, name):
    """A Table-2 quantity of a truth or estimate dataset (SI variables), in report units."""
    if name == "wind_speed":
        return np.hypot(ds["wind_n"].values, ds["wind_e"].values) / KNOT
    if name == "wind_from":
        return frames.wind_speed_direction(ds["wind_n"].values, ds["wind_e"].values)[1] / DEG
    if name == "wind_vertical":
        return -ds["wind_d"].values
    if name == "tas":
        return ds["tas"].values / KNOT
    return ds[name].values / DEG


def errors(estimate, truth, name):
    """Estimate minus truth of one quantity at the estimate's times (truth interpolated)."""
    te = np.asarray(estimate["time"].values, float)
    tt = np.asarray(truth["time"].values, float)
    e = quantity(estimate, name)
    tr = quantity(truth, name)
    if TABLE2_QUANTITIES[name][1]:
        tr = np.degrees(np.interp(te, tt, np.unwrap(np.radians(tr))))
        return np.degrees(frames.wrap_angle(np.radians(e - tr)))
    return e - np.interp(te, tt, tr)


def table2(estimates, truths, quantities):
    """Table-2 statistics over seeds.

    Parameters
    ----------
    estimates : list of xarray.Dataset
        One estimate per seed.
    truths : list of xarray.Dataset or xarray.Dataset
        The truth of each (or one shared truth).
    quantities : iterable of str
        Keys of :data:`TABLE2_QUANTITIES` (e.g. ``ESTIMATED_QUANTITIES[n]``).

    Returns
    -------
    dict
        ``{quantity: {"mean": m, "dev": s, "per_seed": [(mean, dev), ...]}}``: per seed the
        time-mean and time-standard-deviation of the error (the paper's "mean (dev)");
        ``mean``/``dev`` the averages of these over seeds.
    """
    if not isinstance(truths, (list, tuple)):
        truths = [truths] * len(estimates)
    out = {}
    for q in quantities:
        per = []
        for est, tr in zip(estimates, truths):
            e = errors(est, tr, q)
            e = e[np.isfinite(e)]
            per.append((float(np.mean(e)), float(np.std(e))))
        arr = np.array(per)
        out[q] = {"mean": float(arr[:, 0].mean()), "dev": float(arr[:, 1].mean()), "per_seed": per}
    return out


def normalized_errors(estimate, truth, name):
    """``(estimate - truth) / sigma`` of a contract variable (unit variance if sigmas are honest)."""
    te = np.asarray(estimate["time"].values, float)
    tt = np.asarray(truth["time"].values, float)
    tr = truth[name].values
    if name in ("psi", "phi", "bearing", "wind_from"):
        e = frames.wrap_angle(estimate[name].values - np.interp(te, tt, np.unwrap(tr)))
    else:
        e = estimate[name].values - np.interp(te, tt, tr)
    return e / estimate[f"{name}_sigma"].values
