"""Initial guess of the quaternion model's nominal solution (no Euler angles anywhere in the chain).

Per state group, from the most direct source, as :mod:`.init` does for the Euler model but
without integrating Euler kinematics (which fails at the vertical):

* attitude: measured Euler angles turned into quaternions (the DCM is continuous through
  the vertical even where phi and psi jump), made sign-continuous and smoothed; else body
  rates integrated as quaternions from an initial attitude found in closed form: with
  ``q_k = q0 (x) dq_k`` the rotated accelerometers are ``L0' b_k`` (``b_k`` the specific
  force in the initial body axes), so matching their integral to the velocity (radar, or
  air data plus known winds) is Wahba's problem, solved by one SVD; else a
  coordinated-flight guess from the velocity;
* body rates: measured rates, else ``2 vec(q* (x) q_dot)`` of the smoothed quaternions;
* position, velocity, acceleration and winds as in :mod:`.init`.

The forcing is then ``d_k = x_{k+1} - Phi_k x_k`` with the rotation increments
``rho_k = Log(q_k^-1 q_{k+1})``, so the first nominal passes through the guess.
"""
from __future__ import annotations

import numpy as np

from testbed import frames

from .init import _cumtrapz, _series, anchor_positions, measured_position, raw_positions, smooth_series
from .quaternion import RATES, RATE_DOTS, QuaternionProblem, _qexp, _qmul

__all__ = ["initial_guess", "wahba", "integrate_rates", "sign_continuous"]


def sign_continuous(Q):
    """Quaternions (N, 4) with signs flipped so that consecutive ones have a positive dot product."""
    Q = np.array(Q, float)
    for k in range(1, len(Q)):
        if Q[k] @ Q[k - 1] < 0:
            Q[k] = -Q[k]
    return Q


def wahba(u, y):
    """``min over L0 in SO(3), c`` of ``sum_k |L0' u_k + c - y_k|^2``.

    Parameters
    ----------
    u : ndarray, shape (K, 3)
        Vectors in the initial body axes.
    y : ndarray, shape (K, 3)
        Their NED targets (up to the common offset ``c``).

    Returns
    -------
    L0 : ndarray, shape (3, 3)
        NED-to-body DCM. (Wahba's problem on the centred vectors, solved by SVD.)
    """
    uc = u - u.mean(axis=0)
    yc = y - y.mean(axis=0)
    B = uc.T @ yc  # maximize tr(R B), R = L0' (body to NED)
    U, _, Vt = np.linalg.svd(B)
    V = Vt.T
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(V @ U.T)) or 1.0])
    R = V @ D @ U.T
    return R.T


def integrate_rates(t, rates, q0=None):
    """Quaternions (N, 4) from body rates (N, 3): ``q_{k+1} = q_k (x) exp(mean rate dt)``."""
    rho = 0.5 * (rates[1:] + rates[:-1]) * np.diff(t)[:, None]
    dq = _qexp(rho)
    Q = np.empty((len(t), 4))
    Q[0] = np.array([1.0, 0, 0, 0]) if q0 is None else q0
    for k in range(len(t) - 1):
        Q[k + 1] = _qmul(Q[k], dq[k])
    return Q / np.linalg.norm(Q, axis=1, keepdims=True)


def _smooth_quats(t, Q, window_s):
    """Component-wise smoothing of sign-continuous quaternions, normalized; and q_dot."""
    Q = sign_continuous(Q)
    comps = [smooth_series(t, Q[:, i], derivatives=1, window_s=window_s) for i in range(4)]
    Qs = np.stack([c[0] for c in comps], 1)
    Qd = np.stack([c[1] for c in comps], 1)
    nrm = np.linalg.norm(Qs, axis=1, keepdims=True)
    return Qs / nrm, Qd / nrm


def initial_guess(problem: QuaternionProblem):
    """Initial ``(q0, x0, d)`` of a :class:`~testbed.estimation.quaternion.QuaternionProblem`.

    Returns
    -------
    q0 : ndarray, shape (4,)
    x0 : ndarray, shape (n,)
    d : ndarray, shape (N-1, nd)
    (Q, X) : the guessed histories, (N, 4) and (N, n)
    """
    t = problem.t
    N = len(t)
    names = problem.names
    g = problem.geometry.gravity
    gvec = np.array([0.0, 0.0, g])
    X = np.zeros((N, problem.n))
    val = {}
    win = min(6.0, max(2.0, 0.25 * (t[-1] - t[0])))

    def setv(name, series):
        if name in names:
            X[:, names.index(name)] = series
        val[name] = series

    # --- position -------------------------------------------------------------------------
    raw_pos = raw_positions(problem)
    pos = measured_position(raw_pos)
    vel, acc = {}, {}
    for ax in ("north", "east", "h"):
        if ax in pos:
            s = smooth_series(t, pos[ax], window_s=win)
            setv(ax, s[0])
            vel[ax], acc[ax] = s[1], s[2]
    v_ned = None
    if all(a in vel for a in ("north", "east", "h")):
        v_ned = np.stack([vel["north"], vel["east"], -vel["h"]], 1)
    elif all(_series(problem, c) is not None for c in ("vn", "ve", "vd")):
        v_ned = np.stack([smooth_series(t, _series(problem, c), derivatives=0, window_s=win)[0]
                          for c in ("vn", "ve", "vd")], 1)

    # --- air data, accelerometers, winds ---------------------------------------------------
    uvw = None
    if all(_series(problem, c) is not None for c in ("tas", "alpha", "beta")):
        tas, al, be = (smooth_series(t, _series(problem, c), derivatives=0, window_s=win)[0]
                       for c in ("tas", "alpha", "beta"))
        uvw = frames.body_air_velocity_from_air_data(tas, al, be)
    f_body = None
    if all(_series(problem, c) is not None for c in ("ax", "ay", "az")):
        f_body = np.stack([smooth_series(t, _series(problem, c), derivatives=0, window_s=win)[0]
                           for c in ("ax", "ay", "az")], 1)
    wind = problem.wind_input
    rates = None
    if all(_series(problem, c) is not None for c in RATES):
        rates = np.stack([smooth_series(t, _series(problem, c), derivatives=0, window_s=2.0)[0]
                          for c in RATES], 1)

    # --- attitude -------------------------------------------------------------------------
    Q = None
    angles = [_series(problem, a) for a in ("phi", "theta", "psi")]
    triples = all(a is not None for a in angles) and int(np.sum(np.all(
        [np.isfinite(a) for a in angles], axis=0))) >= 2
    if all(a is not None for a in angles) and (triples or rates is None):
        ok = np.all([np.isfinite(a) for a in angles], axis=0)
        if not triples:
            # the three angles never (or once) at the same instant (channels logged on their own
            # clocks) and no rates to integrate: each angle on every sample time from its own
            # samples, roll and heading unwrapped first, for the guess only
            filled = []
            for name, a in zip(("phi", "theta", "psi"), angles):
                have = np.isfinite(a)
                v = np.unwrap(a[have]) if name != "theta" else a[have]
                filled.append(np.interp(t, t[have], v))
            angles, ok = filled, np.ones(len(t), bool)
        zq = sign_continuous(frames.quat_from_euler(*(a[ok] for a in angles)))
        Qm = np.stack([np.interp(t, t[ok], zq[:, i]) for i in range(4)], 1)
        Q, Qdot = _smooth_quats(t, Qm, window_s=min(win, 3.0))
    elif rates is not None:
        Qrel = integrate_rates(t, rates)
        L0 = None
        if f_body is not None and (v_ned is not None or (uvw is not None and wind is not None)):
            Lrel = frames.dcm_from_quat(Qrel)
            # specific force in the initial body axes: L_k' f_k = L0' Lrel_k' f_k
            b = np.einsum("nji,nj->ni", Lrel, f_body)
            Bint = _cumtrapz(t, b)
            if v_ned is not None:
                L0 = wahba(Bint, v_ned - gvec * t[:, None])
            else:
                c = np.einsum("nji,nj->ni", Lrel, uvw)
                L0 = wahba(c - Bint, gvec * t[:, None] - wind)
        q0 = frames.quat_from_dcm(L0) if L0 is not None else np.array([1.0, 0, 0, 0])
        Q = _qmul(q0[None, :], Qrel)
    if Q is None:
        # coordinated flight from the velocity (heading = track, pitch = climb + alpha)
        if v_ned is not None:
            va = v_ned - (wind if wind is not None else 0.0)
            psi = np.unwrap(np.arctan2(va[:, 1], va[:, 0]))
            V = np.linalg.norm(va, axis=1)
            gam = np.arcsin(np.clip(-va[:, 2] / np.maximum(V, 1e-6), -1, 1))
            al = _series(problem, "alpha")
            al = smooth_series(t, al, derivatives=0)[0] if al is not None else 0.0
            psid = smooth_series(t, psi, derivatives=1)[1]
            Q = frames.quat_from_euler(np.arctan(V * psid / g), gam + al, psi)
        else:
            Q = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
    Q = sign_continuous(Q)
    if rates is None:
        Qs, Qdot = _smooth_quats(t, Q, window_s=min(win, 3.0))
        rates = 2.0 * _qmul(frames.quat_conjugate(Qs), Qdot)[:, 1:]
    for i, nm in enumerate(RATES):
        s = smooth_series(t, rates[:, i], derivatives=1, window_s=2.0)
        setv(nm, s[0])
        setv(RATE_DOTS[i], s[1])
    L = frames.dcm_from_quat(Q)

    # --- velocity and acceleration ----------------------------------------------------------
    if v_ned is None and uvw is not None:
        v_ned = np.einsum("nji,nj->ni", L, uvw) + (wind if wind is not None else 0.0)
    a_ned = np.einsum("nji,nj->ni", L, f_body) + gvec if f_body is not None else None
    for i, (ax, sign) in enumerate((("north", 1.0), ("east", 1.0), ("h", -1.0))):
        if ax in vel and a_ned is None:
            setv(f"{ax}_dot", vel[ax])
            setv(f"{ax}_ddot", acc[ax])
            continue
        if ax in vel:
            v_series = vel[ax]
        elif v_ned is not None:
            v_series = sign * v_ned[:, i]
        else:
            v_series = np.zeros(N)
        a_series = (sign * smooth_series(t, a_ned[:, i], derivatives=0, window_s=2.0)[0] if a_ned is not None
                    else smooth_series(t, v_series, derivatives=1)[1])
        setv(f"{ax}_dot", v_series)
        setv(f"{ax}_ddot", a_series)
        if ax not in pos and ax in names:
            setv(ax, anchor_positions(raw_pos, ax, _cumtrapz(t, v_series[:, None])[:, 0]))

    # --- winds (states) -----------------------------------------------------------------------
    if "wind_n" in names and uvw is not None:
        vi = np.stack([val["north_dot"], val["east_dot"], -val["h_dot"]], 1)
        w = vi - np.einsum("nji,nj->ni", L, uvw)
        for i, nm in enumerate(("wind_n", "wind_e", "wind_d")):
            setv(nm, smooth_series(t, w[:, i], derivatives=0)[0])

    # --- rotation increments and forcing ---------------------------------------------------------
    rho = frames.rotation_vector_from_quat(_qmul(frames.quat_conjugate(Q[:-1]), Q[1:]))
    rot = problem.rot
    X[1:, rot] = np.cumsum(rho, axis=0)
    d = np.empty((N - 1, problem.nd))
    for ui, disc in enumerate(problem._disc):
        sel = np.nonzero(problem._inv == ui)[0]
        d[sel] = (X[sel + 1] - X[sel] @ disc[0].T)[:, :problem.nd]
    x0 = X[0].copy()
    return frames.quat_normalize(Q[0]), x0, d, (Q, X)
