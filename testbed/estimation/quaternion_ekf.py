"""The paper's alternative on the quaternion attitude model: one EKF pass and its RTS smoother.

The same discretized problem SMACK solves (:class:`~.quaternion.QuaternionProblem`): the
linear chains with the exact ``Phi`` and Van Loan ``Qd`` of their intervals, and the
attitude carried as a unit quaternion with a body-axes rotation error ``dtheta`` in the
error state (right-multiplicative: ``q = qhat (x) exp(dtheta)``), whose transition over an
interval with rotation increment ``rho`` is that of :func:`~.quaternion.transitions`::

    predict   x-_{k+1} = Phi_lin x_k (rotation entries: the increment rho_k, then reset to 0),
              q-_{k+1} = q_k (x) exp(rho_k),   P-_{k+1} = Phi_k P_k Phi_k' + E_k Qd_k E_k'
    update    (whitened residual r and Jacobian H of the samples at k, linearized about the
              prediction)  S = H P- H' + I,  K = P- H' S^-1,  delta = K r,
              q = q- (x) exp(delta_rot),  x = x- + delta,  P = (I - K H) P- (I - K H)' + K K'
    smooth    C_k = P_k Phi_k' (P-_{k+1})^-1,  e_{k+1} = [log(q-_{k+1}^-1 qs_{k+1}), xs_{k+1} - x-_{k+1}],
              qs_k = q_k (x) exp((C_k e_{k+1})_rot),  xs_k = x_k + C_k e_{k+1},
              Ps_k = P_k + C_k (Ps_{k+1} - P-_{k+1}) C_k'

Each sample is linearized about the filter's own prediction: the classical, not iterated,
EKF -- the approximate solution of the two-point boundary-value problem the paper compares
SMACK with. The smoothed history is converted to the problem's decision variables (``q0``,
``x0`` and the forcing ``d_k`` that reproduces it), so ``problem.cost`` is the J' reported,
comparable with SMACK's. The start is the diffuse pseudo-prior of :mod:`.ekf_rts` about the
initial guess (attitude error 1 rad 1-sigma); the reset of the error state after each
update is taken to first order (the common EKF practice).
"""
from __future__ import annotations

import time

import numpy as np

from testbed import frames

from .ekf_rts import PRIOR_SCALE, _spd_solve, _state_scales, diffuse_prior
from .measurement import _skew
from .quaternion import QuaternionSolution, _qexp, _qmul, error_transition, forcing_transition

__all__ = ["solve_single_pass"]

#: Scale of the rotation error in the diffuse start (its 1-sigma is PRIOR_SCALE times it). [rad]
ROTATION_SCALE = 0.1


def _interval(problem, k, rho):
    """``Phi_k`` (n, n), ``E_k`` (n, nd) and ``Qd_k`` of interval ``k`` with increment ``rho`` (3,)."""
    Phi_lin, Qd = problem._disc[problem._inv[k]][0], problem._disc[problem._inv[k]][1]
    Phi, Jr = error_transition(Phi_lin, rho[None, :], problem.rot)
    return Phi_lin, Phi[0], forcing_transition(Jr, problem.n, problem.nd, problem.rot)[0], Qd


def _log_error(q_ref, q):
    """Rotation vector of ``q_ref^-1 (x) q`` (body axes of ``q_ref``). [rad]"""
    return frames.rotation_vector_from_quat(_qmul(frames.quat_conjugate(q_ref[None, :]), q[None, :]))[0]


def solve_single_pass(problem, q0, x0, d, *, prior_scale=PRIOR_SCALE):
    """One EKF pass and its RTS smoother on a :class:`~.quaternion.QuaternionProblem`.

    Parameters
    ----------
    problem : QuaternionProblem
    q0 : ndarray, shape (4,)
        Initial attitude of the guess (the centre of the diffuse start).
    x0 : ndarray, shape (n,)
        Initial linear states of the guess.
    d : ndarray, shape (N-1, nd)
        Forcing of the guess (only its J' is recorded, as the history's first entry).

    Returns
    -------
    QuaternionSolution
        With ``covariance`` (N, n, n), the smoothed error-state covariances; ``converged``
        is True when the pass completed with a finite J'.
    """
    t_start = time.perf_counter()
    N, n, rot = problem.N, problem.n, problem.rot
    Qg, Xg, _ = problem.propagate(q0, x0, d)
    J_guess = problem.cost_at(Qg, Xg, x0, d)
    scales = _state_scales(problem, Xg)
    scales[rot] = ROTATION_SCALE
    xc = np.asarray(x0, float).copy()
    xc[rot] = 0.0
    m0, P = diffuse_prior(problem, xc, scales, prior_scale)
    x = m0.copy()
    x[rot] = 0.0
    q = frames.quat_normalize(np.asarray(q0, float))
    Qf, Xf = np.empty((N, 4)), np.empty((N, n))          # filtered
    Qp, Xp = np.empty((N, 4)), np.empty((N, n))          # predicted
    Pf, Pp = np.empty((N, n, n)), np.empty((N, n, n))
    Phis = np.empty((max(N - 1, 0), n, n))
    eye = np.eye(n)
    for k in range(N):
        if k > 0:
            xp = problem._disc[problem._inv[k - 1]][0] @ x
            rho = xp[rot].copy()
            xp[rot] = 0.0
            _, Phi, E, Qd = _interval(problem, k - 1, rho)
            q = frames.quat_normalize(_qmul(q[None, :], _qexp(rho[None, :]))[0])
            x = xp
            P = Phi @ P @ Phi.T + E @ Qd @ E.T
            P = 0.5 * (P + P.T)
            Phis[k - 1] = Phi
        Qp[k], Xp[k], Pp[k] = q, x, P
        r, H = problem.linearize(Qp, Xp, sl=slice(k, k + 1))       # row k only
        r, H = r[0], H[0]
        used = np.any(H != 0.0, axis=1)
        if used.any():
            r, H = r[used], H[used]
            S = H @ P @ H.T + np.eye(len(r))
            K = _spd_solve(S, H @ P).T                   # P H' S^-1 (S, P symmetric)
            delta = K @ r
            IKH = eye - K @ H
            P = IKH @ P @ IKH.T + K @ K.T
            P = 0.5 * (P + P.T)
            q = frames.quat_normalize(_qmul(q[None, :], _qexp(delta[rot][None, :]))[0])
            x = x + delta
            x[rot] = 0.0
            # error-state reset: the error is now about the corrected attitude
            G = eye.copy()
            G[np.ix_(rot, rot)] = np.eye(3) - 0.5 * _skew(delta[rot])
            P = G @ P @ G.T
        Qf[k], Xf[k], Pf[k] = q, x, P
    # RTS smoother
    Qs, Xs, Ps = Qf.copy(), Xf.copy(), Pf.copy()
    for k in range(N - 2, -1, -1):
        C = _spd_solve(Pp[k + 1], Phis[k] @ Pf[k]).T     # Pf Phi' Pp^-1
        e = Xs[k + 1] - Xp[k + 1]
        e[rot] = _log_error(Qp[k + 1], Qs[k + 1])
        delta = C @ e
        Qs[k] = frames.quat_normalize(_qmul(Qf[k][None, :], _qexp(delta[rot][None, :]))[0])
        Xs[k] = Xf[k] + delta
        Xs[k, rot] = 0.0
        Ps[k] = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
        Ps[k] = 0.5 * (Ps[k] + Ps[k].T)
    # decision variables: accumulated rotation increments in X[:, rot], forcing from the history
    rho = np.array([_log_error(Qs[k], Qs[k + 1]) for k in range(N - 1)]).reshape(-1, 3)
    X = Xs.copy()
    X[:, rot] = np.vstack([np.zeros((1, 3)), np.cumsum(rho, axis=0)])
    dd = np.empty((N - 1, problem.nd))
    for k in range(N - 1):
        dd[k] = (X[k + 1] - problem._disc[problem._inv[k]][0] @ X[k])[:problem.nd]
    q0s, x0s = Qs[0].copy(), X[0].copy()
    Qn, Xn, _ = problem.propagate(q0s, x0s, dd)
    J = problem.cost_at(Qn, Xn, x0s, dd)
    ok = bool(np.isfinite(J))
    msg = (f"one EKF-RTS pass (not iterated): J' = {J:.6g}" if ok else
           "not converged: the EKF pass gives a non-finite J' (check the initial guess)")
    sol = QuaternionSolution(q0=q0s, x0=x0s, d=dd, Q=Qn, X=Xn, cost_history=[J_guess, J], converged=ok,
                             message=msg, iterations=1, unresolved=[],
                             wall_time_s=time.perf_counter() - t_start)
    sol.covariance = Ps
    return sol
