"""Extended Kalman filter with a backward Rauch-Tung-Striebel smoother on a SMACK :class:`Problem`.

The paper's alternative to SMACK (Bach & Wingrove 1985, the paragraph after Eq. 12): "an
extended Kalman filter coupled with a backward smoother", here on exactly the discretized
problem SMACK solves (:mod:`.problem`), so that the two are compared on one cost:

* state model ``x_{k+1} = Phi_k x_k + E w_k`` with ``w_k ~ N(0, Qd_k)`` on the dynamic
  states -- the same ``Phi`` and the same Van Loan ``Qd`` whose inverse weights the forcing
  in J' (the forcing of least energy of Eq. 9 *is* this discrete process noise);
* measurements ``z_k = y(x_k) + v_k``, ``v_k ~ N(0, R)``, ``R = diag(sigma^2)``, through the
  problem's own sensor models and analytic Jacobians (``Problem.linearize``, which also
  wraps angle residuals and zeroes samples that are missing); a filter update uses only the
  channels sampled at that time;
* the a-priori information ``P0^-1`` and mean ``xbar0`` of the problem.

One filter-smoother pass:

    predict   x-_{k+1} = Phi_k x_k,   P-_{k+1} = Phi_k P_k Phi_k' + E Qd_k E'
    update    nu = r_k - H_k (x-_k - xlin_k)       (whitened: r = (z - y(xlin))/sigma, H = dy/dx / sigma)
              S = H P- H' + I,  K = P- H' S^-1,  x = x- + K nu
              P = (I - K H) P- (I - K H)' + K K'   (Joseph form)
    smooth    C_k = P_k Phi_k' (P-_{k+1})^-1
              xs_k = x_k + C_k (xs_{k+1} - x-_{k+1}),  Ps_k = P_k + C_k (Ps_{k+1} - P-_{k+1}) C_k'

The first pass is the classical EKF: each sample is linearized about the filter's own
prediction (``xlin_k = x-_k``), the approximate solution of the two-point boundary-value
problem the paper refers to (``max_iterations=1`` returns it). When iterating, a second
first pass linearized about the caller's nominal trajectory ``propagate(x0, d)`` is also
run and the iteration continues from the one of lower J' (``first_pass="best"``): the EKF
uses only ``x0`` of the guess, and where attitude is weakly observable (example 2: heading
only through the known winds) it can settle in another basin. Later passes (the iterated EKF-RTS, or iterated Kalman
smoother) relinearize every sample about the previous smoothed trajectory; on this
linear-Gaussian model the RTS smoother returns the exact minimizer of the linearized
J', i.e. a Gauss-Newton step on the same cost. The smoothed trajectory is converted to the
problem's decision variables, ``x0 = xs_0`` and ``d_k = (xs_{k+1} - Phi_k xs_k)`` on the
dynamic states, and ``problem.cost(x0, d)`` is the J' reported. As in SMACK a pass is
accepted only if J' falls (step halving between the previous and the new ``(x0, d)``
otherwise), and the iteration stops when an accepted pass lowers J' by less than
``rel_tol * J'`` -- the same stopping rule.

Diffuse prior (``P0^-1 = 0``)
-----------------------------
A covariance-form filter cannot start from infinite variance. States without a-priori
information start with a large but finite variance ``(prior_scale * s_i)^2`` about a
mean ``m_i``: ``s_i`` is the scale of state ``i`` in the problem (the RMS over the record of
the initial-guess history of that state, floored by a unit-sized scale of its kind: 1 for
chain states in SI, 10 sigma of the channel for a bias, 0.1 for a scale factor, 1 s for a
delay) and ``prior_scale = 10``. The mean is the current linearization point ``x0``
(the caller's initial guess in the first pass, the previous iterate afterwards). This
pseudo-prior is therefore a proximal (Levenberg-Marquardt-like) term centred on the
current iterate: it damps a pass by a relative ``~1 / (1 + prior_scale^2 s^2 M)`` (``M`` the
data information) and vanishes at a fixed point, where the iterate satisfies the
stationarity condition of the *diffuse* J' exactly. ``prior_scale`` is a compromise: larger
values lose accuracy in the covariance-form filter (1e3: the fixed point is off by ~1e-7
of J'; 1e4: the filter loses positive definiteness), smaller ones slow the weakly
determined directions (example 2 takes ~2-4x SMACK's iterations at 10). It is never part of the reported
J' (``problem.cost``). States with a-priori information use the problem's ``P0`` and
``xbar0`` unchanged. The single-pass result carries the (small) bias of the finite
variance; the iterated result does not.

Covariance of the smoothed states is the RTS ``Ps_k`` of the last pass (linearized about
the last-but-one iterate, which agrees with the final one to the stopping tolerance); a
state the data do not determine keeps the large pseudo-prior variance instead of SMACK's
``1 / (1e-14 lambda_max)``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from .config import is_parameter
from .smack import RAN_OUT, SmackSolution, _intervals

__all__ = ["EkfRtsSolution", "solve", "filter_smoother_pass", "diffuse_prior", "decision_variables",
           "judge_one_pass", "PRIOR_SCALE", "ONE_PASS_MAX_SHIFT", "VALLEY_STEPS"]

#: Multiple of a state's scale used as the 1-sigma of its diffuse (P0^-1 = 0) start.
PRIOR_SCALE = 10.0

#: A one-pass EKF-RTS estimate that one Gauss-Newton step from it moves by more than this
#: many of its own sigmas, in any state at any sample, is not the minimum of the cost it is
#: reported with (:func:`judge_one_pass`).
ONE_PASS_MAX_SHIFT = 2.0

#: Gauss-Newton steps of the judgement where only the wind's variation determines the heading
#: (example 2): Gauss-Newton creeps along that valley, so one step moves a pass far from the
#: minimum by little (a review: 1.55 sigmas in one step, 2.6 in two, 21 in five, for a pass
#: 333 sigmas from it, heading 171 deg off, that one step let through).
VALLEY_STEPS = 5


@dataclass
class EkfRtsSolution(SmackSolution):
    """Result of :func:`solve`: the fields of :class:`~.smack.SmackSolution` (``x0``, ``d``,
    ``X``, ``cost_history``, ``converged``, ``message``, ``iterations``, ``unresolved`` --
    always empty here --, ``wall_time_s``) plus the smoothed covariance.

    ``d`` is the smoothed process noise of each interval and ``X = problem.propagate(x0, d)``;
    ``cost_history`` starts with ``problem.cost`` of the caller's ``(x0, d)``, then holds J'
    after every accepted pass (the first pass is the EKF, which does not start from the
    caller's forcing, so entry 1 may exceed entry 0; from entry 1 on it never rises);
    ``iterations`` counts accepted filter-smoother passes.

    Attributes
    ----------
    covariance : ndarray, shape (N, n, n)
        Smoothed covariance of every state.
    """

    covariance: np.ndarray | None = None


def _steps(k: int) -> str:
    return "one Gauss-Newton step" if k == 1 else f"{k} Gauss-Newton steps"


def judge_one_pass(problem, sol, gauss_newton_step, *, rotation=None):
    """Whether a one-pass EKF-RTS estimate is at the minimum of the J' it is reported with.

    The pass linearizes each sample about the filter's own prediction and is not iterated,
    so its trajectory is the minimum of J' only where those predictions were good. One
    Gauss-Newton step from it tells (:data:`VALLEY_STEPS` where only the wind's variation
    determines the heading): ``gauss_newton_step(k)`` returns the solution of ``k`` SMACK
    iterations from the estimate on the same problem (``X``, ``cost_history``). The
    step's change of each state at each sample, over that state's smoothed sigma (the
    pass's covariance), is the estimate's distance from where its own cost pulls it; above
    :data:`ONE_PASS_MAX_SHIFT` ``sol`` is marked not converged, naming the state, the time and
    the J' fall. ``rotation(stepped)``, for an attitude not among the states (quaternion
    model), returns the step's attitude change (N, 3) in the error state's rotation axes
    ``problem.rot``, whose rows of ``X`` are then left out. The delayed channels'
    whole-sample indexing is held during the step and the problem is left as it was.
    ``sol`` is changed in place (``one_pass_shift``: the largest change in sigmas;
    ``one_pass_fall``: the fall of J').
    """
    J = sol.cost_history[-1] if sol.cost_history else np.nan
    P = getattr(sol, "covariance", None)
    if not (sol.converged and np.isfinite(J)) or P is None:
        return sol
    frozen, visits = problem.freeze_delay_shifts, {c: dict(v) for c, v in problem._visits.items()}
    problem.freeze_delay_shifts = True      # the step is taken under the estimate's indexing
    try:
        steps = VALLEY_STEPS if getattr(problem, "heading_seen_by_wind_only", False) else 1
        stepped = gauss_newton_step(steps)
    finally:
        problem.freeze_delay_shifts, problem._visits = frozen, visits
    if stepped.iterations == 0 and not stepped.converged:
        # no step taken, and not because the pass is at the minimum: the reason is the
        # pass's (seen: the Euler check refusing its pitch of 436 deg before a dropout)
        reason = str(stepped.message).removeprefix("not converged: ")
        sol.one_pass_shift, sol.one_pass_fall = np.inf, np.nan
        sol.converged = False
        sol.message = (f"not converged: the one EKF-RTS pass (not iterated) ends at J' = {J:.6g}, and no "
                       f"Gauss-Newton step can be taken from it to check that this is the minimum: {reason}")
        return sol
    hist = np.asarray(stepped.cost_history, float)
    fall = float(hist[0] - hist.min()) if hist.size and np.isfinite(hist).all() else np.inf
    change = np.asarray(stepped.X, float) - np.asarray(sol.X, float)
    if rotation is not None:
        change[:, problem.rot] = rotation(stepped)
    sig = np.sqrt(np.clip(np.diagonal(P, axis1=1, axis2=2), 1e-300, None))
    z = np.abs(change) / sig
    z[~np.isfinite(z)] = np.inf
    k, i = np.unravel_index(int(np.argmax(z)), z.shape)
    shift = float(z[k, i])
    sol.one_pass_shift, sol.one_pass_fall = shift, fall
    name = problem.names[i] if rotation is None or i not in set(np.atleast_1d(problem.rot)) else \
        f"attitude ({problem.names[i]} axis)"
    where = name if is_parameter(name) else f"{name} at {problem.t[k] - problem.t[0]:.6g} s into the record"
    if shift > ONE_PASS_MAX_SHIFT:
        sol.converged = False
        sol.message = (f"not converged: the one EKF-RTS pass (not iterated) is not at the minimum of its J' "
                       f"(= {J:.6g}): {_steps(steps)} from it move{'s' if steps == 1 else ''} {where} by {shift:.3g} of its "
                       f"sigmas (limit {ONE_PASS_MAX_SHIFT:g}) and lower{'s' if steps == 1 else ''} J' by {fall:.4g}; the iterated "
                       f"{'method (--method smack) goes' if rotation is not None else 'methods (--method iekf-rts or smack) go'}"
                       " on to the minimum")
    else:
        sol.message = (f"{sol.message}; {_steps(steps)} from it move{'s' if steps == 1 else ''} no state by more than "
                       f"{shift:.2g} of its sigmas ({where}; limit {ONE_PASS_MAX_SHIFT:g})")
    return sol


def _state_scales(problem, X):
    """Scale ``s_i`` of every state (see module docstring), from a state history ``X`` (N, n)."""
    s = np.sqrt(np.mean(X * X, axis=0))
    floor = np.ones(problem.n)
    for i in problem.model.const:
        nm = problem.names[i]
        if nm.endswith("_scale_factor"):
            floor[i] = 0.1
        elif nm.endswith("_delay"):
            floor[i] = 1.0
        elif nm.endswith("_bias"):
            ch = nm[: -len("_bias")]
            floor[i] = 10.0 * float(problem.sigma[problem.channels.index(ch)]) if ch in problem.channels else 1.0
    return np.maximum(s, floor)


def diffuse_prior(problem, x_center, scales, prior_scale=PRIOR_SCALE):
    """Mean and covariance that start the filter (see module docstring, "Diffuse prior").

    Parameters
    ----------
    problem : Problem
    x_center : ndarray, shape (n,)
        Centre of the pseudo-prior for states without a-priori information.
    scales : ndarray, shape (n,)
        State scales ``s_i``.
    prior_scale : float

    Returns
    -------
    m0 : ndarray, shape (n,)
    P0 : ndarray, shape (n, n)
    """
    P0_inv = np.asarray(problem.P0_inv, float)
    diffuse = ~np.any(P0_inv != 0.0, axis=1)
    info = P0_inv.copy()
    info[diffuse, diffuse] = 1.0 / (prior_scale * scales[diffuse]) ** 2
    rhs = P0_inv @ problem.x0_prior
    rhs[diffuse] += info[diffuse, diffuse] * x_center[diffuse]
    P0 = _spd_inverse(info)
    return P0 @ rhs, P0


def _spd_inverse(A):
    D = np.sqrt(np.diag(A))
    c = cho_factor(A / np.outer(D, D))
    return cho_solve(c, np.eye(len(A))) / np.outer(D, D)


def _spd_solve(A, B):
    """``A^-1 B`` for a symmetric positive definite ``A`` of widely different scales."""
    D = np.sqrt(np.diag(A))
    As = A / np.outer(D, D)
    try:
        c = cho_factor(As)
        return cho_solve(c, B / D[:, None]) / D[:, None]
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(As, B / D[:, None], rcond=None)[0] / D[:, None]


def filter_smoother_pass(problem, m0, P0, X_lin=None, *, covariance=True):
    """One EKF (or linearized Kalman filter) pass and its RTS smoother.

    Parameters
    ----------
    problem : Problem
    m0 : ndarray, shape (n,)
        Mean of the initial state.
    P0 : ndarray, shape (n, n)
        Its covariance (positive definite).
    X_lin : ndarray, shape (N, n), optional
        Linearization trajectory (iterated pass). None: each sample is linearized about the
        filter's prediction (classical EKF).
    covariance : bool
        Also return the smoothed covariances.

    Returns
    -------
    Xs : ndarray, shape (N, n)
        Smoothed means.
    Ps : ndarray, shape (N, n, n) or None
    """
    N, n, nd = problem.N, problem.n, problem.nd
    disc, inv = _intervals(problem)
    mask = problem.mask
    lin_all = problem.linearize(X_lin) if X_lin is not None else None
    X_pred = np.zeros((N, n))  # Problem.linearize indexes a full history with the block slice
    xp = np.empty((N, n))
    Pp = np.empty((N, n, n))
    xf = np.empty((N, n))
    Pf = np.empty((N, n, n))
    x, P = np.asarray(m0, float).copy(), np.asarray(P0, float).copy()
    eye = np.eye(n)
    for k in range(N):
        if k > 0:
            Phi, Qd = disc[inv[k - 1]][:2]
            x = Phi @ x
            P = Phi @ P @ Phi.T
            P[:nd, :nd] += Qd
            P = 0.5 * (P + P.T)
        xp[k], Pp[k] = x, P
        rows = mask[k]
        if rows.any():
            if lin_all is None:
                X_pred[k] = x
                lin = problem.linearize(X_pred, slice(k, k + 1))
                r, H = lin.r[0, rows], lin.H[0, rows]
                nu = r
            else:
                r, H = lin_all.r[k, rows], lin_all.H[k, rows]
                nu = r - H @ (x - X_lin[k])
            PHt = P @ H.T
            S = H @ PHt + np.eye(len(r))
            K = np.linalg.solve(S, PHt.T).T
            x = x + K @ nu
            IKH = eye - K @ H
            P = IKH @ P @ IKH.T + K @ K.T
            P = 0.5 * (P + P.T)
        xf[k], Pf[k] = x, P
    Xs = np.empty((N, n))
    Ps = np.empty((N, n, n)) if covariance else None
    Xs[-1] = xf[-1]
    if covariance:
        Ps[-1] = Pf[-1]
    Psk = Pf[-1]
    for k in range(N - 2, -1, -1):
        Phi = disc[inv[k]][0]
        C = _spd_solve(Pp[k + 1], Phi @ Pf[k]).T
        Xs[k] = xf[k] + C @ (Xs[k + 1] - xp[k + 1])
        if covariance:
            Psk = Pf[k] + C @ (Psk - Pp[k + 1]) @ C.T
            Ps[k] = 0.5 * (Psk + Psk.T)
    return Xs, Ps


def decision_variables(problem, Xs):
    """``(x0, d)`` of a state history: ``x0 = Xs[0]``, ``d_k = (Xs[k+1] - Phi_k Xs[k])`` on ``dyn``."""
    disc, inv = _intervals(problem)
    nd = problem.nd
    d = np.empty((problem.N - 1, nd))
    for ui, dsc in enumerate(disc):
        sel = np.nonzero(inv == ui)[0]
        d[sel] = (Xs[sel + 1] - Xs[sel] @ dsc[0].T)[:, :nd]
    return Xs[0].copy(), d


def solve(problem, x0, d, *, max_iterations=50, rel_tol=1e-9, prior_scale=PRIOR_SCALE, first_pass=None,
          covariance=True, check=None):
    """EKF-RTS, iterated until J' stops falling (``max_iterations=1``: one classical pass).

    Parameters
    ----------
    problem : Problem
    x0 : ndarray, shape (n,)
        Initial guess of the initial state: centre of the diffuse pseudo-prior of the first
        pass and the reference of ``cost_history[0]``.
    d : ndarray, shape (N-1, nd)
        Initial guess of the forcing; only for ``cost_history[0]`` and the state scales (the
        EKF pass predicts with zero-mean process noise and does not use it).
    max_iterations : int
        Filter-smoother passes at most; 1 gives the single-pass EKF-RTS.
    rel_tol : float
        Converged when an accepted pass lowers J' by less than ``rel_tol * J'`` (as SMACK).
    prior_scale : float
        Diffuse start: 1-sigma of a state without a-priori information is ``prior_scale``
        times its scale.
    first_pass : {"ekf", "nominal", "best"}, optional
        First pass: the classical EKF linearized about its own predictions ("ekf"), the
        Kalman smoother linearized about the caller's nominal ``propagate(x0, d)``
        ("nominal"), or both, continuing from the one of lower J' ("best"). Default: "ekf"
        for a single pass, "best" when iterated.
    covariance : bool
        Return the smoothed covariance (N, n, n).
    check : callable(X) -> str or None, optional
        Validity check of a trajectory (e.g. the Euler-angle singularity); a message stops
        the iteration as not converged.

    Returns
    -------
    EkfRtsSolution
    """
    t_start = time.perf_counter()
    x0 = np.asarray(x0, float).copy()
    d = np.asarray(d, float).copy()
    J = problem.cost(x0, d)
    hist = [J]
    X = problem.propagate(x0, d)
    scales = _state_scales(problem, X)
    it, Ps = 0, None

    def done(msg, conv):
        return EkfRtsSolution(x0=x0, d=d, X=X, cost_history=hist, converged=conv, message=msg,
                              iterations=it, covariance=Ps if covariance else None,
                              wall_time_s=time.perf_counter() - t_start)

    if first_pass is None:
        first_pass = "ekf" if max_iterations <= 1 else "best"
    if first_pass not in ("ekf", "nominal", "best"):
        raise ValueError(f"first_pass must be 'ekf', 'nominal' or 'best', got {first_pass!r}")
    # pass 1: the classical EKF (linearized about its own predictions) and/or the Kalman
    # smoother linearized about the caller's nominal trajectory
    m0, P0 = diffuse_prior(problem, x0, scales, prior_scale)
    starts = []
    for mode in (("ekf", "nominal") if first_pass == "best" else (first_pass,)):
        Xs, Ps1 = filter_smoother_pass(problem, m0, P0, None if mode == "ekf" else X, covariance=covariance)
        x0s, ds = decision_variables(problem, Xs)
        Js = problem.cost(x0s, ds)
        starts.append((Js if np.isfinite(Js) else np.inf, mode, x0s, ds, Ps1))
    J, start_mode, x0, d, Ps = min(starts, key=lambda s: s[0])
    X = problem.propagate(x0, d)
    it = 1
    hist.append(J)
    if not np.isfinite(J):
        return done("not converged: the EKF pass gives a non-finite J' (check the initial guess "
                    "and the measurements)", False)
    if max_iterations <= 1:
        msg = check(X) if check is not None else None
        return done(msg or f"single EKF-RTS pass ({start_mode}, not iterated)", msg is None)
    for it in range(2, max_iterations + 1):
        if check is not None:
            msg = check(X)
            if msg:
                it -= 1
                return done(msg, False)
        m0, P0 = diffuse_prior(problem, x0, scales, prior_scale)
        Xs, Ps_new = filter_smoother_pass(problem, m0, P0, X, covariance=covariance)
        x0n, dn = decision_variables(problem, Xs)
        dx0, dd = x0n - x0, dn - d
        lam, accepted = 1.0, False
        while lam >= 2.0 ** -20:
            Jn = problem.cost(x0 + lam * dx0, d + lam * dd)
            if np.isfinite(Jn) and Jn <= J:
                accepted = True
                break
            lam *= 0.5
        if not accepted:
            it -= 1
            conv = abs(problem.cost(x0n, dn) - J) <= 1e3 * rel_tol * max(J, 1e-300)
            msg = ("converged: no pass lowers J' further" if conv else
                   "not converged: no step towards the relinearized smoother solution lowers J'")
            return done(msg, conv)
        fall = J - Jn
        x0, d, J = x0 + lam * dx0, d + lam * dd, Jn
        X = problem.propagate(x0, d)
        Ps = Ps_new
        hist.append(J)
        if fall <= rel_tol * max(J, 1e-300):
            msg = check(X) if check is not None else None
            if msg:
                return done(msg, False)
            return done(f"converged: J' fell by {fall / max(J, 1e-300):.1e} (relative) in the last pass "
                        f"(first pass: {start_mode})", True)
    return done(f"{RAN_OUT} {max_iterations} passes (last relative fall "
                f"{(hist[-2] - hist[-1]) / max(hist[-1], 1e-300):.1e})", False)
