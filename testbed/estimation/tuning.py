"""The rule for the forcing-function weights Q: maximum marginal likelihood on a tuning record.

Q (the spectral densities of the unknown forcing functions, Eq. 9) is not a free knob to
be turned until a scored result looks good. It is the intensity of a model of how the
aircraft and the air mass move, so it is estimated like any other model parameter, from
data that are *not* scored: a tuning maneuver. :func:`tune_forcing` maximizes the
Laplace-approximated marginal likelihood ``p(z | Q)`` (see
:func:`testbed.estimation.smack.negative_log_likelihood`) over ``log q`` of each forcing
group (attitude axes, position axes, winds), with SMACK solved to convergence at every
trial value and the likelihood's exact gradient from the EM identity
(:func:`forcing_score`). The defaults in :data:`testbed.estimation.config.DEFAULT_FORCING` came from
this rule on the tuning record described in docs/estimation.md.
"""
from __future__ import annotations

import re

import numpy as np
from scipy.optimize import minimize

from .config import EstimationConfig
from .init import align_angle_priors, initial_guess
from .problem import build_problem
from .smack import likelihood_with_filter, solve

__all__ = ["tune_forcing", "forcing_score", "ISOTROPIC_GROUPS"]


#: Longest tuning record: :func:`forcing_score` holds its covariances whole (n^2 per sample).
MAX_TUNING_SAMPLES = 20000
#: What an evaluation whose solve does not converge costs, above the start's -log p.
UNSOLVED_PENALTY = 1e4
#: How far (decades) the search may take a weight from its start.
SEARCH_DECADES = 6.0

#: Heads whose weights the rule ties together: the horizontal axes are isotropic (a tuning
#: flight's heading must not set different north and east weights for a flight on another
#: heading); the Euler axes and the vertical are physically different and keep their own.
ISOTROPIC_GROUPS = (("phi",), ("theta",), ("psi",), ("north", "east"), ("h",), ("wind_n", "wind_e"),
                    ("wind_d",))


def tune_forcing(meas, config: EstimationConfig, *, heads=None, groups=None, max_evaluations=100):
    """Forcing weights that maximize the marginal likelihood of a tuning record.

    Quasi-Newton (L-BFGS-B) over ``log10 q`` of each group, with the exact gradient of the
    Laplace ``-log p`` from the EM identity (:func:`forcing_score`); every evaluation solves
    SMACK to convergence, warm-started from the previous evaluation's solution.

    Parameters
    ----------
    meas : xarray.Dataset or list of xarray.Dataset
        Tuning measurement record(s) (each one record on ``time``), never a scored one; with
        several (e.g. noise seeds) the negative log-likelihoods add (independent records).
    config : EstimationConfig
        Channels and parameters (Euler attitude model); its ``forcing`` is the starting point.
    heads : list of str, optional
        Chain heads whose weight is tuned (default: every head in the model); the others
        keep their configured value.
    groups : sequence of tuple of str, optional
        Heads tuned as one weight (e.g. :data:`ISOTROPIC_GROUPS`); default: each head alone.
    max_evaluations : int
        Most evaluations (solves of every record) of the likelihood.

    Returns
    -------
    dict
        ``{"forcing": {...}, "nll": float, "nll_start": float, "evaluations": int,
        "converged": bool, "message": str, "groups": [[head, ...], ...]}``.
    """
    records = list(meas) if isinstance(meas, (list, tuple)) else [meas]
    for rec in records:
        if rec.sizes.get("time", 0) > MAX_TUNING_SAMPLES:
            # forcing_score holds the whole record's covariances (~20 kB a sample at 25 states)
            raise ValueError(f"tune_forcing: a tuning record of {rec.sizes['time']} samples; expected at most "
                             f"{MAX_TUNING_SAMPLES} (tune on a stretch of the flight, or on several short ones)")
    if config.attitude != "euler":
        raise ValueError("tune_forcing: the rule tunes the Euler model's weights (attitude='euler'), "
                         f"got attitude={config.attitude!r}")
    sources = [str(rec.encoding.get("source", rec.attrs.get("title", f"record {i}"))) for i, rec in enumerate(records)]
    pb0 = build_problem(records[0], config, sources[0])
    all_heads = [h for h in config.forcing if any(nm == h or nm.startswith(h + "_") for nm in pb0.names[:pb0.nd])]
    strange = [h for h in (heads or []) if h not in all_heads]
    if strange:
        # a head the model does not have would "tune" to its start in one evaluation
        raise ValueError(f"tune_forcing: the model of these channels has no chain {strange}; its chains are "
                         f"{all_heads}")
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
    warm = [None] * len(records)

    def nll(v):
        key = tuple(np.round(v, 9))
        if key in cache:
            return cache[key]
        f = dict(config.forcing)
        f.update(expand(v))
        cfg = config.with_(forcing=f)
        val, grad = 0.0, np.zeros(len(groups))
        for i, rec in enumerate(records):
            pb = build_problem(rec, cfg, sources[i])
            sol = None
            if warm[i] is not None:
                align_angle_priors(pb, warm[i][0])       # as initial_guess does: the same J' every time
                sol = solve(pb, *warm[i], max_iterations=cfg.max_iterations, rel_tol=1e-10)
            if sol is None or not sol.converged:
                x0, d, _ = initial_guess(pb)
                sol = solve(pb, x0, d, max_iterations=cfg.max_iterations, rel_tol=1e-10)
            if not sol.converged:
                # a finite wall, not inf (L-BFGS-B stopped "converged" at its first inf, the start
                # unchanged): its line search backs off from a weight the smoother cannot solve at
                unsolved.add(key)
                cache[key] = (UNSOLVED_PENALTY + (cache[start_key][0] if start_key in cache else 0.0),
                              np.zeros(len(groups)))
                return cache[key]
            warm[i] = (sol.x0, sol.d)
            nll_k, back = likelihood_with_filter(pb, sol)       # one sweep for both
            val += nll_k
            score = forcing_score(pb, sol, backward=back)
            grad += [np.log(10.0) * sum(score[h]["grad_ln_q"] for h in g if h in score) for g in groups]
        cache[key] = (val, grad)
        return cache[key]

    start_key = tuple(np.round(start, 9))
    unsolved = set()
    nll_start = nll(start)[0]
    if start_key in unsolved or not np.isfinite(nll_start):
        raise ValueError("tune_forcing: SMACK does not converge on the tuning record(s) at the starting "
                         "weights; fix the estimation of the record first (testbed estimate)")
    res = minimize(nll, start, jac=True, method="L-BFGS-B",
                   bounds=[(x - SEARCH_DECADES, x + SEARCH_DECADES) for x in start],
                   # 0.01 of -log p per decade of q: far below what moves an estimate
                   options={"maxfun": max_evaluations, "gtol": 1e-2, "ftol": 1e-12})
    forcing = dict(config.forcing)
    forcing.update(expand(res.x))
    solved = tuple(np.round(res.x, 9)) not in unsolved
    return {"forcing": forcing, "nll": float(res.fun), "nll_start": float(nll_start),
            "evaluations": len(cache), "converged": bool(res.success and solved),
            "message": str(res.message), "groups": [list(g) for g in groups]}


def _head_blocks(problem):
    """``{head: positions in the discrete forcing d_k}`` of every chain the model drives (the
    chain's states among ``model.dyn``; ``Qd_k`` is block diagonal over chains, and a chain's
    block is its head's weight times a matrix of the interval alone). The head is the
    configuration's name (``north``), also where the model dropped the chain's first states
    (no position channel: the chain begins at ``north_dot``), as the forcing's name says."""
    model = problem.model
    dyn = list(model.dyn)
    out = {}
    for j in range(model.G.shape[1]):
        driven = np.nonzero(model.G[:, j])[0]
        block = next(b for b in model._blocks() if driven[0] in b)
        head = re.sub(r"_d+ot$", "", model.forcing_names[j])     # "north_dddot" -> "north"
        out[head] = np.array([dyn.index(int(s)) for s in block])
    return out


def forcing_score(problem, sol, backward=None):
    """How the marginal likelihood of a converged SMACK solution changes with each forcing weight.

    For the linear-Gaussian (linearized) problem the gradient of ``-log p(z | Q)`` of
    :func:`~testbed.estimation.smack.negative_log_likelihood` with respect to ``ln q_h`` of a
    chain head ``h`` is the expectation-maximization identity::

        d(-log p)/d ln q_h = (m_h / 2) (1 - rho_h),
        rho_h = (1 / m_h) sum_k [ d_k,h' Qd_k,hh^-1 d_k,h + tr(Qd_k,hh^-1 C_k,hh) ],

    with ``m_h`` the interval count times the chain's length, ``d_k`` the smoothed discrete
    forcing and ``C_k = S_k^-1 + K_k Phi_k P_k Phi_k' K_k'`` its smoothed covariance (the
    forcing given ``x_k`` has covariance ``S_k^-1``; ``x_k`` has ``P_k``). ``rho_h`` is the EM
    update's factor, ``q_h -> rho_h q_h``: above 1 the data ask for a looser weight. One
    backward sweep and the forward covariance at ``sol.X`` (the linearization point is held:
    the gradient leaves out its own dependence on ``q``, a second-order effect at a
    converged solution).

    Parameters
    ----------
    problem : Problem
        An Euler-model problem (:func:`~testbed.estimation.problem.build_problem`).
    sol : SmackSolution
        Its converged solution (with forcing).
    backward : tuple (Y, M, S, K), optional
        The backward filter at ``sol.X`` (:func:`~testbed.estimation.smack.likelihood_with_filter`'s),
        instead of one more sweep.

    Returns
    -------
    dict
        ``{head: {"rho": float, "grad_ln_q": float, "count": int}}`` for every chain head
        with a forcing function.
    """
    N = problem.N
    if N < 2:
        return {}
    m = N - 1
    disc, inv, C = smoothed_forcing_covariance(problem, sol, backward=backward)
    d = np.asarray(sol.d, float)
    out = {}
    for head, pos in _head_blocks(problem).items():
        ix = np.ix_(pos, pos)
        W = np.stack([np.linalg.inv(dc[1][ix]) for dc in disc])[inv[:m]]   # Qd_k,hh^-1 (m, b, b)
        dh = d[:m][:, pos]
        energy = np.einsum("ki,kij,kj->", dh, W, dh) + np.einsum("kij,kji->", W, C[:, pos][:, :, pos])
        count = m * len(pos)
        rho = float(energy / count)
        out[head] = {"rho": rho, "grad_ln_q": 0.5 * count * (1.0 - rho), "count": count}
    return out


def smoothed_forcing_covariance(problem, sol, backward=None):
    """``(disc, inv, C)``: the record's discretizations (``smack._intervals``) and the
    smoothed covariance of each interval's discrete forcing, ``C_k = S_k^-1 + K_k Phi_k P_k
    Phi_k' K_k'`` (N-1, nd, nd), at a converged solution (see :func:`forcing_score`).
    ``backward``: the solver's kept backward filter ``(Y, M, S, K)`` at (nearly) ``sol.X``,
    which saves the sweep; else one is run at ``sol.X``."""
    from . import smack

    N, n, nd = problem.N, problem.n, problem.nd
    m = N - 1
    disc, inv = smack._intervals(problem)
    if backward is not None and len(backward) == 4 and len(backward[1]) == N:
        Y, M_rec, S_rec, K = backward
    else:
        info = smack._info_blocks(problem, sol.X, 0, N)
        Y = info[0]
        K = np.zeros((N, nd, n))
        kappa = np.zeros((N, nd))
        M_rec = np.empty((N, n, n))
        S_rec = np.empty((N, nd, nd))
        smack._sweep_back(problem, sol.X, sol.d, disc, inv, 0, N, None, None, K=K, kappa=kappa, info=info,
                          record_M=M_rec, record_S=S_rec)
    P = smack._forward_covariance(problem, disc, inv, Y, M_rec, S_rec, K)
    if P is None:
        P = smack.smoothed_covariance(problem, sol.X)
    KPhi = K[:m] @ smack._transitions(disc, inv, 0, m)              # (m, nd, n)
    C = np.linalg.inv(S_rec[:m]) + KPhi @ P[:m] @ np.swapaxes(KPhi, 1, 2)
    return disc, inv, C


# -- CLI ----------------------------------------------------------------------------------
def add_parser(subparsers):
    """Add the ``tune`` verb to an argparse subparsers object (sets ``run``)."""
    from pathlib import Path

    p = subparsers.add_parser(
        "tune", help="the forcing weights (Q) that maximize the likelihood of records like yours",
        description="Tune the forcing-function weights (Q) by the rule of docs/estimation.md (maximum marginal "
                    "likelihood, the horizontal axes tied) on one or more measurement records, and write an "
                    "estimation file with them. Tune on a flight like the one to be analysed (the same aircraft "
                    "and sensors), not on a record whose errors are then scored.")
    p.add_argument("measurements", type=Path, nargs="+", help="tuning record(s) (contract NetCDF; a 'run' "
                   "dimension counts as that many records)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--example", type=int, choices=range(1, 6), metavar="N", help="paper example N's channels")
    g.add_argument("--config", type=Path, metavar="EST.toml", help="estimation file: its channels, parameters "
                   "and starting weights")
    p.add_argument("-o", "--output", type=Path, required=True, help="estimation file to write (TOML)")
    p.add_argument("--each", action="store_true",
                   help="tune every chain's weight alone (default: north = east and wind_n = wind_e tied)")
    p.add_argument("--heads", nargs="+", default=None, metavar="HEAD",
                   help="tune only these chains' weights (phi theta psi north east h wind_n wind_e wind_d; "
                        "default: every chain the model has); the others keep the file's")
    from testbed.cli import positive_int

    p.add_argument("--max-evaluations", type=positive_int, default=100, metavar="N",
                   help="most likelihood evaluations (each solves every record; default 100)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    """Run the ``tune`` verb: 0 written, 1 the search did not converge (nothing written)."""
    import datetime
    import sys
    from pathlib import Path

    from testbed.cli import check_output
    from testbed.io import read_flight_data
    from testbed.io.atomic import atomic_path

    from .api import resolve_config
    from .config import config_to_toml

    check_output(args.output, inputs=list(args.measurements) + ([args.config] if args.config else []))
    cfg = resolve_config(args.config, example=args.example)
    records, names = [], []
    for path in args.measurements:
        ds = read_flight_data(path, kind=None)
        if "run" in ds.dims:
            records += [ds.isel(run=i) for i in range(ds.sizes["run"])]
            names += [f"{Path(path).resolve()} [run {i}]" for i in range(ds.sizes["run"])]
        else:
            records.append(ds)
            names.append(str(Path(path).resolve()))
    if args.heads:
        unknown = [h for h in args.heads if h not in cfg.forcing]
        if unknown:
            from testbed.config import ConfigError

            raise ConfigError("<command line>", "--heads", f"{unknown} are not chain heads; expected some of "
                              f"{list(cfg.forcing)}")
    try:
        res = tune_forcing(records, cfg, heads=args.heads, groups=None if args.each else ISOTROPIC_GROUPS,
                           max_evaluations=args.max_evaluations)
    except ValueError as exc:       # too long a record, one SMACK does not solve, a head the model lacks
        from testbed.config import ConfigError

        raise ConfigError("<command line>", "--heads" if "has no chain" in str(exc) else "measurements",
                          str(exc)) from None
    rows = [f"  {h:8s} {cfg.forcing[h]:10.3g} -> {res['forcing'][h]:10.3g}" for g in res["groups"] for h in g]
    print(f"-log p: {res['nll_start']:.6g} -> {res['nll']:.6g} in {res['evaluations']} evaluations "
          f"({len(records)} record(s))\n  head     weight before -> after\n" + "\n".join(rows))
    if not res["converged"]:
        print(f"testbed tune: the search did not converge ({res['message']}); nothing written: raise "
              "--max-evaluations, or check the records estimate with these channels", file=sys.stderr)
        return 1
    tuned = cfg.with_(forcing=res["forcing"])
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    tuned_groups = " ".join("=".join(g) for g in res["groups"])
    start = f"the starting weights of {args.config.resolve()}" if args.config else f"example {args.example}'s weights"
    header = [f"# forcing weights (Q) tuned by `testbed tune` {stamp}: maximum marginal likelihood of",
              f"# {tuned_groups} (the others kept) from {start}; -log p {res['nll_start']:.6g} -> {res['nll']:.6g} in "
              f"{res['evaluations']} evaluations, on:"] + [f"#   {n}" for n in names]
    if cfg.forcing_dof is not None:
        # the rule's likelihood is the Gaussian forcing's; the file keeps its [forcing_model]
        header.append("# (tuned under the Gaussian forcing: the Student-t forcing of [forcing_model] takes these "
                      "weights as the scale it multiplies per interval)")
        print("testbed tune: note: the weights are tuned under the Gaussian forcing; the file's Student-t forcing "
              "takes them as its scale", file=sys.stderr)
    with atomic_path(args.output) as tmp:
        tmp.write_text("\n".join(header) + "\n" + config_to_toml(tuned), encoding="utf-8")
    print(f"wrote {args.output}")
    return 0
