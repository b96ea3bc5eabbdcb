"""Heavy-tailed forcing functions: Student-t forcing by expectation-maximization.

The Gaussian forcing of Eq. 9 has one intensity Q per chain for the whole flight. A piloted
maneuver's forcing is not like that: it is small in the steady stretches and comes in bursts
at control inputs (the climb's onset of the default flight steps the pitch acceleration within
one 1-s interval). Under one Q the smoother spreads such a burst over several seconds on either
side, and its sigmas there stay as narrow as in the smooth stretches: on the default flight,
example 1's pitch rate was 57 sigmas off at the onset and 5.3 sigmas RMS over the flight.

The heavy-tailed model gives each interval ``k`` and chain ``h`` its own scale of the forcing
covariance, ``d_kh | lam_kh ~ N(0, Qd_kh / lam_kh)`` with ``lam_kh ~ Gamma(nu/2, nu/2)``: a
multivariate Student-t forcing with ``nu`` degrees of freedom (``nu -> inf`` is Eq. 9's
Gaussian). Expectation-maximization over the scales:

* E-step: from the smoothed forcing ``d_kh`` and its covariance ``C_k``
  (:func:`~.tuning.smoothed_forcing_covariance`), the expected energy of each block in the
  unscaled weight, ``e_kh = d_kh' Qd_kh^-1 d_kh + tr(Qd_kh^-1 C_k,hh)``, and
  ``E[lam_kh] = (nu + b_h) / (nu + e_kh)`` (``b_h`` the block's length);
* M-step: one SMACK iteration with ``Qd_kh / E[lam_kh]``, warm-started from the last solution
  (a generalized EM step: it lowers J' under the new scales); after the last EM iteration
  SMACK is iterated to convergence.

Each update is over-relaxed in log scale (:data:`RELAX`) and rounded to powers of
``2 ** SCALE_QUANTUM``, so that intervals share their discretizations (a few dozen distinct
ones instead of one per interval); the iteration ends when the scales stop moving
(:data:`SETTLED_FRACTION`). The final solution is a
Gaussian smoother with per-interval weights: its covariance (and every check of the verdict)
follows from them, so the sigmas widen where the forcing bursts.
"""
from __future__ import annotations

import numpy as np

from .tuning import MAX_TUNING_SAMPLES, _head_blocks, smoothed_forcing_covariance

__all__ = ["student_t_forcing", "burst_note", "SCALE_QUANTUM", "MAX_EM_ITERATIONS", "DEFAULT_DOF", "BURST_SCALE"]

#: Scales are rounded to powers of 2 ** SCALE_QUANTUM (a factor 1.41 in Q, 1.19 in the forcing's
#: sigma; quarter powers took twice the EM iterations for the same normalized errors).
SCALE_QUANTUM = 0.5
#: Most EM iterations (each one a warm-started SMACK solve).
MAX_EM_ITERATIONS = 30
#: The scales are converged when no block's scale moved by more than one quantum in the last
#: EM iteration and fewer than this fraction of the blocks moved at all.
SETTLED_FRACTION = 0.02
#: Over-relaxation of each EM update in log scale (EM on a scale mixture converges linearly and
#: slowly; measured on examples 1 and 5, seeds 1-3: 1.6 reaches the scales plain EM settles at
#: in about half the iterations, 7-17 against 11-30).
RELAX = 1.6
#: Degrees of freedom when the estimation file asks for the Student-t forcing without a number.
#: Measured on the default flight (examples 1-5, seeds 1-2): with 1 the pitch rate's RMS
#: normalized error is 0.9-2.2 (Gaussian 2.6-5.3; 2 dof 1.9-2.2, 4 dof 3.1, 8 dof 3.3-3.6).
DEFAULT_DOF = 1.0
#: Scales beyond these bounds are clipped (2^-6 .. 2^30 of the configured Q).
SCALE_BOUNDS = (2.0 ** -6, 2.0 ** 30)


def _quantize(s):
    s = np.clip(s, *SCALE_BOUNDS)
    return 2.0 ** (np.round(np.log2(s) / SCALE_QUANTUM) * SCALE_QUANTUM)


def forcing_energies(problem, sol):
    """``{head: e_kh}`` (N-1,): each interval's expected forcing energy of chain ``h`` in
    the configured (unscaled) weight, at a converged solution; see the module docstring."""
    m = problem.N - 1
    disc, inv, C = smoothed_forcing_covariance(problem, sol, backward=getattr(sol, "backward_info", None))
    scale = problem.forcing_scale
    d = np.asarray(sol.d, float)[:m]
    out = {}
    for head, pos in _head_blocks(problem).items():
        ix = np.ix_(pos, pos)
        W = np.stack([np.linalg.inv(dc[1][ix]) for dc in disc])[inv[:m]]      # scaled Qd_kh^-1
        dh = d[:, pos]
        e = np.einsum("ki,kij,kj->k", dh, W, dh) + np.einsum("kij,kji->k", W, C[:, pos][:, :, pos])
        out[head] = e * (scale[:m, pos[0]] if scale is not None else 1.0)      # in the unscaled weight
    return out


def student_t_forcing(problem, sol, dof, resolve, max_em=MAX_EM_ITERATIONS, step=None):
    """EM of the Student-t forcing's scales from a converged Gaussian SMACK solution.

    Parameters
    ----------
    problem : Problem
        Euler-model problem; its ``forcing_scale`` is set to the final scales (N-1, nd).
    sol : SmackSolution
        Converged solution under the configured (Gaussian) weights.
    dof : float
        Degrees of freedom ``nu`` (> 0) of the forcing's Student-t.
    resolve : callable(problem, x0, d) -> SmackSolution
        SMACK from a warm start under the problem's current scales, to convergence.
    max_em : int
    step : callable(problem, x0, d) -> SmackSolution, optional
        One SMACK iteration from a warm start: the M-step of every EM iteration but the last
        (a generalized EM: each step lowers J' under the new scales; the solution is then
        iterated to convergence with ``resolve``). Default: ``resolve``.

    Returns
    -------
    sol : SmackSolution
        The last solution (its ``iterations`` summed over every solve).
    info : dict
        ``em_iterations``, ``converged`` (the scales settled), ``message``, ``heads``
        (``{head: positions in d}``).
    """
    if problem.N > MAX_TUNING_SAMPLES:
        raise ValueError(f"the Student-t forcing holds the record's covariances whole; a record of {problem.N} "
                         f"samples, expected at most {MAX_TUNING_SAMPLES} (estimate stretches of the flight)")
    m, nd = problem.N - 1, problem.nd
    heads = _head_blocks(problem)
    total = int(sol.iterations)
    prev = np.ones((m, nd)) if problem.forcing_scale is None else problem.forcing_scale.copy()
    info = {"em_iterations": 0, "converged": False, "message": "", "heads": heads}
    seen = {prev.tobytes()}
    for em in range(1, max_em + 1):
        new = np.ones((m, nd))
        for head, e in forcing_energies(problem, sol).items():
            pos = heads[head]
            lam = (dof + len(pos)) / (dof + e)
            target = np.log2(prev[:, pos[0]]) + RELAX * (np.log2(1.0 / lam) - np.log2(prev[:, pos[0]]))
            new[:, pos] = _quantize(2.0 ** target)[:, None]
        moved = np.abs(np.log2(new) - np.log2(prev))
        info["em_iterations"] = em - 1
        if moved.max() <= SCALE_QUANTUM + 1e-9 and np.mean(moved > 0) < SETTLED_FRACTION:
            info.update(converged=True, message=f"the forcing's scales settled in {em - 1} EM iterations")
            break
        if new.tobytes() in seen:
            # back to an earlier set of (quantized) scales: the iteration cycles between sets a
            # quantum apart (example 2 ran to its cap of 30 with the same estimate at 60 and 120)
            info.update(converged=True, message=f"the forcing's scales settled in {em - 1} EM iterations (they "
                                                f"returned to an earlier set, a quantum apart)")
            break
        seen.add(new.tobytes())
        problem.forcing_scale = new
        nxt = (step or resolve)(problem, sol.x0, sol.d)
        total += int(nxt.iterations)
        if step is None and not nxt.converged:
            info["message"] = f"SMACK did not converge under the Student-t forcing's scales of EM iteration {em}: " \
                              f"{nxt.message}"
            nxt.iterations = total
            info["em_iterations"] = em
            return nxt, info
        sol, prev = nxt, new
    else:
        info["em_iterations"] = max_em
        info["message"] = (f"the forcing's scales still moved after {max_em} EM iterations (by one quantum, "
                           f"2^{SCALE_QUANTUM:g}, in a few intervals: the estimate is that of the last scales)")
    if problem.forcing_scale is None:
        problem.forcing_scale = np.ones((m, nd))     # settled at once: the Gaussian's, recorded as such
    if step is not None:
        fin = resolve(problem, sol.x0, sol.d)
        total += int(fin.iterations)
        if not fin.converged:
            info["message"] = f"SMACK did not converge under the Student-t forcing's final scales: {fin.message}"
            info["converged"] = False
        sol = fin
    sol.iterations = total
    return sol, info


#: :func:`burst_note` names the stretches where a chain's Q is multiplied by this or more.
BURST_SCALE = 16.0


def burst_note(problem, heads, per_chain: int = 6) -> str | None:
    """A note naming where the Student-t forcing burst (a chain's scale of Q at least
    :data:`BURST_SCALE`), chain by chain in time order: a maneuver's onset, or a sensor fault
    the forcing absorbed. The Gaussian's local-misfit and bias checks do not see what the
    bursts absorb (a 5-s step of 5 m/s in tas, a 1 deg step in theta: "converged" without a
    note), so the note says where to look (every window, not the largest few: a fault's burst
    at 100 s was lost among a climb onset's)."""
    scale = problem.forcing_scale
    if scale is None:
        return None
    t = problem.t
    parts = []
    for head, pos in heads.items():
        s = scale[:, pos[0]]
        hot = s >= BURST_SCALE
        if not hot.any():
            continue
        edges = np.flatnonzero(np.diff(np.r_[0, hot.astype(int), 0]))
        wins = [f"{t[a] - t[0]:.4g}-{t[b] - t[0]:.4g}" for a, b in zip(edges[::2], edges[1::2])]
        more = f" and {len(wins) - per_chain} more" if len(wins) > per_chain else ""
        parts.append(f"{head} (Q x up to {float(s.max()):.3g}) at {', '.join(wins[:per_chain])}{more} s")
    if not parts:
        return None
    return (f"the Student-t forcing burst (Q multiplied by {BURST_SCALE:g} or more) in {'; '.join(parts)}: a "
            "maneuver's onset, or a sensor fault the forcing absorbed (a step or a held value in a channel; the "
            "checks of the fit do not see what a burst absorbs): compare the measured channels there")
