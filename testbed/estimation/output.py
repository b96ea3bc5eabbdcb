"""The estimate dataset of the file contract, from a solved problem and its covariance.

Every state and derived quantity the model determines is written with ``X_sigma`` (the
1-sigma of the smoothed estimate: ``sqrt(J P_k J')`` with ``J`` the quantity's partials and
``P_k`` the smoothed covariance); estimated constants as scalars with ``_sigma``; residuals
``residual_{channel}`` (measured minus model, SI, NaN where no sample); ``cost`` on an
``iteration`` dimension. Known-input winds are copied with ``_sigma`` NaN (not estimated).
Air data and specific force are the aircraft's, at the c.g. (the contract's quantities),
also where the sensors sit elsewhere (``[geometry]``): the residuals are the sensors' own.

``lean=True`` builds what a sweep scores and nothing else: the values, the constants with
their 1-sigma, ``cost`` and the attributes -- no per-instant ``_sigma`` and no residuals.
The constants' sigma then comes from ``P_0 = (P0^-1 + M_0)^-1`` of one backward information
pass (the smoothed covariance at the first instant, the same numbers to ~1e-13) instead of
the smoothed covariance of every instant, and from nothing when there are no constants.
"""
from __future__ import annotations

import numpy as np
import xarray as xr

from testbed import __version__, frames
from testbed.units import SI_UNITS

from .config import config_to_toml
from .measurement import CHANNELS, channel_states, channel_value, state_unit
from .smack import _robust_inv, smoothed_covariance, solution_information

__all__ = ["OUTPUT_QUANTITIES", "estimate_dataset"]

#: Quantities an estimate file holds when the model determines them.
OUTPUT_QUANTITIES = ("phi", "theta", "psi", "north", "east", "h", "vn", "ve", "vd",
                     "wind_n", "wind_e", "wind_d", "wind_speed", "wind_from", "tas", "alpha", "beta",
                     "p", "q", "r", "ax", "ay", "az", "range", "bearing")

_LONG = {"phi": "roll angle", "theta": "pitch angle", "psi": "yaw angle (heading)",
         "north": "north position", "east": "east position", "h": "altitude",
         "vn": "north velocity", "ve": "east velocity", "vd": "down velocity",
         "wind_n": "wind, north", "wind_e": "wind, east", "wind_d": "wind, down",
         "wind_speed": "horizontal wind speed", "wind_from": "direction the wind blows from",
         "tas": "true airspeed", "alpha": "angle of attack", "beta": "sideslip angle",
         "p": "roll rate", "q": "pitch rate", "r": "yaw rate",
         "ax": "specific force, body x", "ay": "specific force, body y", "az": "specific force, body z",
         "range": "radar slant range", "bearing": "radar bearing"}
_SI = SI_UNITS           # the SI unit of each channel kind (testbed.units)


def _determined(problem, name):
    """Whether the model carries every state quantity ``name`` depends on."""
    winds_state = problem.model.has("wind_n")
    if name.startswith("wind") and not winds_state:
        return problem.wind_input is not None and name in ("wind_n", "wind_e", "wind_d", "wind_speed", "wind_from")
    if name in ("tas", "alpha", "beta") and not winds_state and problem.wind_input is None:
        return False          # air data need the wind, which this record leaves out (no channel sees it)
    from .state_models import euler_chains
    full = [s for ch in euler_chains(winds_state) for s in ch]
    return channel_states(name, full) <= set(problem.names)


def _first_covariance(problem, sol):
    """Smoothed covariance of the first instant alone: ``(P0^-1 + M_0)^-1``.

    At ``k = 0`` the forward information is the prior ``P0^-1`` and the backward one is
    ``M_0`` of every sample, so one backward pass (half the work of
    :func:`~.smack.smoothed_covariance`, no inversion per instant) gives it; the same
    robust inversion keeps an undetermined direction at a huge variance, never 0.
    """
    prof = getattr(sol, "heading_profile", None)
    widen = prof.widen if prof is not None else None
    if getattr(sol, "d", None) is None:  # a method without a forcing history: the general way
        got = {}
        smoothed_covariance(problem, sol.X, widen=widen,
                            consumer=lambda k0, k1, P: got.setdefault("P", P[0]) if k0 == 0 else None)
        return got["P"]
    P = _robust_inv(solution_information(problem, sol))
    if widen is not None and widen[1] > 0:
        P = P + widen[1] * np.outer(widen[0][0], widen[0][0])   # the heading profile (profile.py)
    return P


def time_coordinate(problem) -> tuple:
    """The estimate's ``time`` coordinate: the record's times in s, and the reference time of
    a file whose time units were ``seconds since <epoch>`` (attribute ``time_origin``)."""
    attrs = {"units": "s", "standard_name": "time",
             "long_name": "time from the start of the record" if problem.t[0] == 0 else "time"}
    origin = problem.raw.get("time", {}).get("time_origin")
    if origin:
        attrs.update(time_origin=origin, long_name=f"time since {origin}")
    return ("time", problem.t, attrs)


def estimate_dataset(problem, sol, *, method="smack", attitude="euler", covariance=None,
                     extra_attrs=None, lean=False) -> xr.Dataset:
    """Estimate dataset of a solution (see module docstring).

    Parameters
    ----------
    problem : Problem
    sol : object with ``X`` (N, n), ``cost_history``, ``converged``, ``message``, ``iterations``
        (and ``d`` (N-1, nd), the discrete forcing, for ``lean``)
    covariance : ndarray (N, n, n), optional
        Smoothed covariances; computed by :func:`~.smack.smoothed_covariance` when absent.
    lean : bool
        Only what a sweep scores (module docstring): values, constants with their sigma,
        cost, attributes.
    """
    N, n = problem.N, problem.n
    X = sol.X
    quantities = [q for q in OUTPUT_QUANTITIES if _determined(problem, q)]
    if lean:
        return _lean_dataset(problem, sol, quantities, covariance, method, attitude, extra_attrs)
    vals = {q: np.empty(N) for q in quantities}
    sig = {q: np.full(N, np.nan) for q in quantities}
    idx = {s: i for i, s in enumerate(problem.names)}
    P0 = {}

    at_cg = problem.geometry.at_cg()

    def consume(k0, k1, P):
        k = problem.kinematics(X[k0:k1], slice(k0, k1))
        rows = []                                        # quantities with partials: one batched J P J'
        J = np.zeros((k1 - k0, len(quantities), n))
        for iq, q in enumerate(quantities):
            qv = channel_value(q, k, at_cg)
            vals[q][k0:k1] = qv.val
            if qv.jac:
                for s, dd in qv.jac.items():
                    J[:, iq, idx[s]] = dd
                rows.append(iq)
        if rows:
            Jr = J[:, rows, :]
            var = np.sum((Jr @ P) * Jr, axis=2)          # diag(J P J') per instant, (k1-k0, len(rows))
            for col, iq in enumerate(rows):
                sig[quantities[iq]][k0:k1] = np.sqrt(np.maximum(var[:, col], 0.0))
        if k0 == 0:
            P0["P"] = P[0]

    if covariance is None:
        prof = getattr(sol, "heading_profile", None)
        smoothed_covariance(problem, X, consumer=consume, widen=prof.widen if prof is not None else None,
                            backward=getattr(sol, "backward_info", None))
    else:
        for k0 in range(0, N, 4096):
            consume(k0, min(N, k0 + 4096), covariance[k0:k0 + 4096])
    coords = {"time": time_coordinate(problem)}
    data = {}
    for q in quantities:
        v = vals[q]
        if q in ("psi", "bearing", "wind_from", "phi"):
            v = frames.wrap_angle(v)
        unit = _SI[CHANNELS[q]]
        known = q.startswith("wind") and not problem.model.has("wind_n")
        attrs = quantity_attrs(q, unit, ("estimated " if not known else "known input: ") + _LONG[q])
        data[q] = (("time",), v, attrs)
        data[f"{q}_sigma"] = sigma_variable(q, sig[q], unit, known)
    data.update(_constants(problem, X, P0.get("P")))
    data.update(residual_variables(problem, problem.predict(X)[0]))
    return _with_cost(data, coords, problem, sol, method, attitude, extra_attrs)


def quantity_attrs(q: str, unit: str, long_name: str) -> dict:
    """Attributes of an estimated quantity: its units, long name and, where the contract's
    variable has one, its CF ``standard_name`` (as the measurement files carry)."""
    from testbed.io import VARIABLES

    attrs = {"units": unit, "long_name": long_name}
    spec = VARIABLES.get(q)
    if spec is not None and spec.standard_name:
        attrs["standard_name"] = spec.standard_name
    return attrs


def sigma_variable(q: str, sigma, unit: str, known: bool) -> tuple:
    """The ``{q}_sigma`` variable of an output quantity (both attitude models). A wind
    direction's sigma is at most pi: linearized it is sigma_speed / speed (28.9 rad at a
    calm), and beyond pi any direction fits."""
    sigma = np.asarray(sigma, float)
    note = ""
    if q == "wind_from":
        sigma = np.minimum(sigma, np.pi)
        note = " (at most pi: where the wind is within its sigma of calm, any direction)"
    return (("time",), sigma, {"units": unit, "long_name": f"1-sigma of {q}" + (
        " (known input, not estimated)" if known else " from the smoothed covariance") + note})


def residual_variables(problem, y) -> dict:
    """``residual_{channel}`` of every fitted channel (measured minus the model ``y`` (N, m),
    SI, angles wrapped, NaN where no sample), on the times of its samples."""
    out = {}
    for j, c in enumerate(problem.channels):
        e = problem.z[:, j] - y[:, j]
        if CHANNELS[c] == "angle":
            e = frames.wrap_angle(e)
        e = problem.on_sample_times(j, np.where(problem.mask[:, j], e, np.nan))   # a re-indexed delayed channel
        out[f"residual_{c}"] = (("time",), e,
                                {"units": _SI[CHANNELS[c]], "long_name": f"residual of {c}, measured minus model",
                                 "sigma": float(problem.sigma[j])})
    return out


def cost_variable(sol) -> tuple:
    """The ``cost`` variable: J' per iteration of a solution."""
    searched = (" (where the heading was found by the search along its profile, heading_search: during the "
                "search, the best profile value J'_p found so far after each pinned iteration)"
                if getattr(sol, "heading_search", 0) else "")
    return (("iteration",), np.asarray(sol.cost_history, float), {
        "units": "1", "long_name": "J' of the nominal solution: before the first iteration, after each accepted one "
        "and after each re-indexing of a delayed channel (after a whole-sample delay search: the first solve's, "
        "then each kept re-solve's)" + searched})


def _values(problem, X, quantities):
    """{quantity: values over time} (angles wrapped as in the full dataset), no sigmas."""
    k = problem.kinematics(X, slice(0, problem.N))
    out = {}
    at_cg = problem.geometry.at_cg()
    for q in quantities:
        v = channel_value(q, k, at_cg).val
        out[q] = frames.wrap_angle(v) if q in ("psi", "bearing", "wind_from", "phi") else np.asarray(v, float)
    return out


def _lean_dataset(problem, sol, quantities, covariance, method, attitude, extra_attrs):
    """``estimate_dataset(..., lean=True)``: see the module docstring."""
    coords = {"time": time_coordinate(problem)}
    data = {}
    for q, v in _values(problem, sol.X, quantities).items():
        known = q.startswith("wind") and not problem.model.has("wind_n")
        data[q] = (("time",), v, quantity_attrs(q, _SI[CHANNELS[q]],
                                                ("estimated " if not known else "known input: ") + _LONG[q]))
    P0 = None
    if len(problem.model.const):
        P0 = covariance[0] if covariance is not None else _first_covariance(problem, sol)
    data.update(_constants(problem, sol.X, P0))
    return _with_cost(data, coords, problem, sol, method, attitude, dict(extra_attrs or {}, lean=1))


def _constants(problem, X, P0):
    """Data variables of the estimated constants and their 1-sigma (from ``P0``, the
    smoothed covariance of the first instant)."""
    data = {}
    for i in problem.model.const:
        nm = problem.names[i]
        unit = state_unit(nm)
        data[nm] = ((), float(X[0, i]), {"units": unit, "long_name": f"estimated {nm.replace('_', ' ')}"})
        data[f"{nm}_sigma"] = ((), float(np.sqrt(max(P0[i, i], 0.0))),
                               {"units": unit, "long_name": f"1-sigma of the estimated {nm.replace('_', ' ')}"})
    return data


def _with_cost(data, coords, problem, sol, method, attitude, extra_attrs):
    """The Dataset of ``data`` with ``cost`` per iteration and the file's attributes."""
    data["cost"] = cost_variable(sol)
    coords["iteration"] = ("iteration", np.arange(len(sol.cost_history)),
                           {"long_name": "iteration of the estimator (0: the initial guess)"})
    cfg = problem.config
    attrs = {
        "Conventions": "CF-1.8", "featureType": "trajectory",
        "title": f"estimate ({method}, {attitude}) of: {problem.source}",
        "history": f"testbed.estimation {method}", "source": f"testbed {__version__} testbed.estimation",
        "kind": "estimate", "method": method, "attitude": attitude, "example": int(cfg.example),
        "converged": int(bool(sol.converged)), "iterations": int(sol.iterations), "message": str(sol.message),
        "config": config_to_toml(cfg), "fitted_channels": " ".join(problem.channels),
        "unobserved_states": " ".join(problem.dropped),
        "weakly_determined": "; ".join(getattr(sol, "unresolved", []) or []),
        "wall_time_s": float(getattr(sol, "wall_time_s", 0.0)),
        "gravity": float(problem.geometry.gravity),
        "earth_model": "flat" if problem.geometry.earth is None else "round",
        "measurements_summary": str(getattr(problem, "record_summary", "")),
    }
    prof = getattr(sol, "heading_profile", None)
    if prof is not None:
        # the sigmas above include the widening along the heading's profile (profile.py)
        attrs["heading_profile_sigma_deg"] = float(np.degrees(prof.sigma))
        if getattr(prof, "note", ""):
            attrs["heading_profile_note"] = prof.note
        attrs["heading_gauss_newton_sigma_deg"] = float(np.degrees(prof.sigma_gn))
        attrs["heading_profile_rise"] = " ".join(f"{r:.4g}" for r in prof.rise)
        for name, var in data.items():
            # psi's sigma is the profile's, not the smoothed covariance's (3.1 against 14 deg)
            va = var[2] if isinstance(var, tuple) and len(var) > 2 else None
            if name.endswith("_sigma") and va and va.get("long_name", "").endswith("from the smoothed covariance"):
                va["long_name"] += (", widened along the heading's profile likelihood (rank one: psi's variance is "
                                    "heading_profile_sigma_deg squared)")
    if getattr(sol, "heading_search", None):
        attrs["heading_search"] = (f"{sol.heading_search} pinned solves along the heading's profile "
                                   "(profile.heading_search), then SMACK from the best of them")
    elif getattr(sol, "heading_search_note", ""):
        attrs["heading_search"] = sol.heading_search_note
    robust = getattr(sol, "forcing_model", None)
    if robust is not None:
        # the heavy-tailed forcing (robust.py): its degrees of freedom and each interval's scale
        attrs["forcing_model"] = (f"student-t, {float(cfg.forcing_dof):g} degrees of freedom" if robust.get("applied")
                                  else "gaussian (Eq. 9): the Student-t asked for was not applied")
        attrs["forcing_em"] = str(robust.get("message", ""))
    if robust is not None and robust.get("applied") and problem.forcing_scale is not None:
        for head, pos in robust["heads"].items():
            v = np.full(problem.N, np.nan)
            v[:-1] = problem.forcing_scale[:, pos[0]]
            data[f"forcing_scale_{head}"] = ("time", v, {
                "long_name": f"multiplier of the {head} chain's forcing covariance Q over the interval from "
                             "this instant (Student-t forcing: above 1 where the forcing bursts)", "units": "1"})
    if extra_attrs:
        attrs.update(extra_attrs)
    return xr.Dataset(data, coords=coords, attrs=attrs)
