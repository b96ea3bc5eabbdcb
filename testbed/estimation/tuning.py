"""The rule for the forcing-function weights Q: maximum marginal likelihood on a tuning record.

Q (the spectral densities of the unknown forcing functions, Eq. 9) is not a free knob to
be turned until a scored result looks good. It is the intensity of a model of how the
aircraft and the air mass move, so it is estimated like any other model parameter, from
data that are *not* scored: a tuning maneuver. :func:`tune_forcing` maximizes the
Laplace-approximated marginal likelihood ``p(z | Q)`` (see
:func:`testbed.estimation.smack.negative_log_likelihood`) over ``log q`` of each forcing
group (attitude axes, position axes, winds), with SMACK solved to convergence at every
trial value. The defaults in :data:`testbed.estimation.config.DEFAULT_FORCING` came from
this rule on the tuning record described in docs/estimation.md.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from .config import EstimationConfig
from .init import initial_guess
from .problem import build_problem
from .smack import negative_log_likelihood, solve

__all__ = ["tune_forcing"]


#: Heads whose weights the rule ties together: the horizontal axes are isotropic (a tuning
#: flight's heading must not set different north and east weights for a flight on another
#: heading); the Euler axes and the vertical are physically different and keep their own.
ISOTROPIC_GROUPS = (("phi",), ("theta",), ("psi",), ("north", "east"), ("h",), ("wind_n", "wind_e"),
                    ("wind_d",))


def tune_forcing(meas, config: EstimationConfig, *, heads=None, groups=None, max_evaluations=300):
    """Forcing weights that maximize the marginal likelihood of a tuning record.

    Parameters
    ----------
    meas : xarray.Dataset or list of xarray.Dataset
        Tuning measurement record(s) (each one record on ``time``), never a scored one; with
        several (e.g. noise seeds) the negative log-likelihoods add (independent records).
    config : EstimationConfig
        Channels and parameters; its ``forcing`` is the starting point.
    heads : list of str, optional
        Chain heads whose weight is tuned (default: every head in the model); the others
        keep their configured value.
    groups : sequence of tuple of str, optional
        Heads tuned as one weight (e.g. :data:`ISOTROPIC_GROUPS`); default: each head alone.
    max_evaluations : int

    Returns
    -------
    dict
        ``{"forcing": {...}, "nll": float, "evaluations": int}``.
    """
    records = list(meas) if isinstance(meas, (list, tuple)) else [meas]
    pb0 = build_problem(records[0], config)
    all_heads = [h for h in config.forcing if any(nm == h or nm.startswith(h + "_") for nm in pb0.names[:pb0.nd])]
    heads = list(heads or all_heads)
    if groups is None:
        groups = [(h,) for h in heads]
    else:
        groups = [tuple(h for h in g if h in heads) for g in groups]
        groups = [g for g in groups if g]
        missing = set(heads) - {h for g in groups for h in g}
        groups += [(h,) for h in sorted(missing)]
    # a group starts at the geometric mean of its members' weights
    start = np.array([np.mean(np.log10([config.forcing[h] for h in g])) for g in groups])

    def expand(v):
        return {h: float(10.0 ** x) for g, x in zip(groups, v) for h in g}
    cache = {}

    def nll(v):
        key = tuple(np.round(v, 6))
        if key in cache:
            return cache[key]
        f = dict(config.forcing)
        f.update(expand(v))
        cfg = config.with_(forcing=f)
        val = 0.0
        for rec in records:
            pb = build_problem(rec, cfg)
            x0, d, _ = initial_guess(pb)
            sol = solve(pb, x0, d, max_iterations=cfg.max_iterations, rel_tol=1e-10)
            val += negative_log_likelihood(pb, sol) if sol.converged else np.inf
        cache[key] = val
        return val

    res = minimize(nll, start, method="Nelder-Mead",
                   options={"maxfev": max_evaluations, "xatol": 0.02, "fatol": 0.01, "initial_simplex":
                            np.vstack([start] + [start + np.eye(len(start))[i] for i in range(len(start))])})
    forcing = dict(config.forcing)
    forcing.update(expand(res.x))
    return {"forcing": forcing, "nll": float(res.fun), "evaluations": len(cache),
            "converged": bool(res.success), "groups": [list(g) for g in groups]}
