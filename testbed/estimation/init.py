"""Initial guess of the nominal solution, from whatever the fitted channels provide.

SMACK needs ``x0`` and a forcing history ``d`` in the basin of the minimum. The guess is
built per state group from the most direct source available, every series smoothed by local
cubic fits (Savitzky-Golay over a few seconds), derivatives from the same fits:

* attitude: measured Euler angles; else body rates integrated through the Euler
  kinematics from initial angles fitted so that the accelerometers, rotated to NED and
  integrated, reproduce the velocity history (from radar, or air data plus known winds);
  else a coordinated-flight guess from the velocity (heading = track, pitch = climb + alpha,
  ``tan(roll) = V psi_dot / g``);
* position: north/east, or radar range/bearing with altitude; velocity and acceleration
  from the position spline, from accelerometers rotated to NED, or from air data;
* winds (states): inertial velocity minus the air velocity rotated to NED, else zero;
* constants: zero.

The forcing is then ``d_k = x_{k+1} - Phi_k x_k``, so the first nominal solution passes
through the guess exactly.
"""
from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter
from scipy.optimize import least_squares

from testbed import frames

__all__ = ["initial_guess", "smooth_series"]



def smooth_series(t, y, *, derivatives=2, unwrap=False, window_s=6.0):
    """Local-polynomial (Savitzky-Golay) smoothing of a series with gaps; values and derivatives.

    The series is interpolated linearly over its gaps onto a uniform grid of the median
    sample interval, smoothed with a cubic over ``window_s`` seconds (at least 7 samples),
    and interpolated back to ``t``. Only the initial guess uses it, so speed matters more
    than optimality: SMACK replaces it after one iteration.

    Parameters
    ----------
    t : ndarray, shape (N,)
    y : ndarray, shape (N,)
        NaN where no sample.
    derivatives : int
    unwrap : bool
        Unwrap angles before smoothing.
    window_s : float
        Smoothing window. [s]

    Returns
    -------
    list of ndarray, shape (N,)
        ``[y, y', y'', ...]``.
    """
    ok = np.isfinite(y)
    tt, yy = t[ok], y[ok]
    if unwrap:
        yy = np.unwrap(yy)
    if len(tt) == 0:
        return [np.zeros_like(t) for _ in range(derivatives + 1)]
    if len(tt) < 8:
        v = np.interp(t, tt, yy)
        out = [v]
        for _ in range(derivatives):
            out.append(np.gradient(out[-1], t))
        return out
    h = float(np.median(np.diff(t)))
    ng = int(round((t[-1] - t[0]) / h)) + 1
    grid = t[0] + h * np.arange(ng)
    yg = np.interp(grid, tt, yy)
    win = max(7, int(round(window_s / h)) | 1)
    win = min(win, ng if ng % 2 else ng - 1)
    out = []
    for dv in range(derivatives + 1):
        if win >= 5:
            sg = savgol_filter(yg, win, 3, deriv=dv, delta=h, mode="interp")
        else:
            sg = yg if dv == 0 else np.gradient(out[-1], t)
        out.append(np.interp(t, grid, sg) if win >= 5 else sg)
    return out


def _series(problem, name):
    if name not in problem.channels:
        return None
    z = problem.z[:, problem.channels.index(name)]
    return z if np.isfinite(z).sum() >= 2 else None


def _integrate_euler(t, p, q, r, ang0):
    """Euler angles from body rates (Heun steps on the sample grid)."""
    N = len(t)
    ang = np.empty((N, 3))
    ang[0] = ang0
    rates = np.stack([p, q, r], 1)

    def f(a, w):
        return np.array(frames.euler_rates_from_body_rates(a[0], a[1], w[0], w[1], w[2]))

    for k in range(N - 1):
        h = t[k + 1] - t[k]
        k1 = f(ang[k], rates[k])
        k2 = f(ang[k] + h * k1, rates[k + 1])
        ang[k + 1] = ang[k] + 0.5 * h * (k1 + k2)
    return ang


def _cumtrapz(t, y):
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t)[:, None], axis=0)
    return out


def _attitude_from_rates(t, rates, f_body, v_ned=None, uvw=None, wind=None, gravity=frames.G0):
    """Initial Euler angles that make the rotated accelerometers integrate to the velocity."""
    sel = np.unique(np.linspace(0, len(t) - 1, min(len(t), 600)).astype(int))
    ts = t[sel]
    p, q, r = (rates[i][sel] for i in range(3))
    fb = f_body[sel]
    g = np.array([0.0, 0.0, gravity])

    def resid(prm):
        ang = _integrate_euler(ts, p, q, r, prm[:3])
        L = frames.dcm_ned_to_body(ang[:, 0], ang[:, 1], ang[:, 2])
        a_ned = np.einsum("nji,nj->ni", L, fb) + g
        if v_ned is not None:
            v = v_ned[sel]
        else:
            v = np.einsum("nji,nj->ni", L, uvw[sel]) + wind[sel]
        return (v - prm[3:] - _cumtrapz(ts, a_ned)).ravel()

    best = None
    for psi0 in np.radians(np.arange(0, 360, 45)):
        for phi0 in (0.0, np.radians(30.0), -np.radians(30.0)):
            v0 = v_ned[0] if v_ned is not None else np.zeros(3)
            x = np.concatenate([[phi0, 0.0, psi0], v0])
            c = 0.5 * np.sum(resid(x) ** 2)
            if best is None or c < best[0]:
                best = (c, x)
    sol = least_squares(resid, best[1], method="lm", max_nfev=200)
    return _integrate_euler(t, rates[0], rates[1], rates[2], sol.x[:3])


def initial_guess(problem):
    """Initial ``(x0, d)`` of a :class:`~testbed.estimation.problem.Problem`.

    Returns
    -------
    x0 : ndarray, shape (n,)
    d : ndarray, shape (N-1, nd)
    X_guess : ndarray, shape (N, n)
        The guessed state history.
    """
    t = problem.t
    N = len(t)
    names = problem.names
    g = problem.geometry.gravity
    Xg = np.zeros((N, problem.n))
    val = {}

    def setv(name, series):
        if name in names:
            Xg[:, names.index(name)] = series
        val[name] = series

    # --- position ---------------------------------------------------------------------
    pos = {}
    h = _series(problem, "h")
    if _series(problem, "north") is not None and _series(problem, "east") is not None:
        pos["north"], pos["east"] = _series(problem, "north"), _series(problem, "east")
    elif _series(problem, "range") is not None and _series(problem, "bearing") is not None:
        R, B = _series(problem, "range"), _series(problem, "bearing")
        hh = np.interp(t, t[np.isfinite(h)], h[np.isfinite(h)]) if h is not None else np.zeros(N)
        rh = np.sqrt(np.maximum(R ** 2 - hh ** 2, 0.0))
        pos["north"], pos["east"] = rh * np.cos(B), rh * np.sin(B)
    if h is not None:
        pos["h"] = h
    vel = {}
    acc = {}
    for ax_name, sign in (("north", 1.0), ("east", 1.0), ("h", 1.0)):
        if ax_name in pos:
            s = smooth_series(t, pos[ax_name])
            setv(ax_name, s[0])
            vel[ax_name], acc[ax_name] = s[1], s[2]

    # --- attitude ---------------------------------------------------------------------
    ang = None
    if all(_series(problem, a) is not None for a in ("phi", "theta", "psi")):
        ang = np.stack([smooth_series(t, _series(problem, a), derivatives=0, unwrap=(a == "psi"))[0]
                        for a in ("phi", "theta", "psi")], 1)
    air = all(_series(problem, c) is not None for c in ("tas", "alpha", "beta"))
    uvw = None
    if air:
        tas, al, be = (smooth_series(t, _series(problem, c), derivatives=0)[0] for c in ("tas", "alpha", "beta"))
        uvw = np.stack([tas * np.cos(al) * np.cos(be), tas * np.sin(be), tas * np.sin(al) * np.cos(be)], 1)
    wind = problem.wind_input
    f_body = None
    if all(_series(problem, c) is not None for c in ("ax", "ay", "az")):
        f_body = np.stack([smooth_series(t, _series(problem, c), derivatives=0)[0] for c in ("ax", "ay", "az")], 1)
    v_ned = None
    if all(a in vel for a in ("north", "east", "h")):
        v_ned = np.stack([vel["north"], vel["east"], -vel["h"]], 1)
    if ang is None and all(_series(problem, c) is not None for c in ("p", "q", "r")):
        rates = [smooth_series(t, _series(problem, c), derivatives=0)[0] for c in ("p", "q", "r")]
        if f_body is not None and (v_ned is not None or (uvw is not None and wind is not None)):
            ang = _attitude_from_rates(t, rates, f_body, v_ned=v_ned, uvw=uvw, wind=wind, gravity=g)
        else:
            ang = _integrate_euler(t, *rates, np.zeros(3))
    if ang is None:
        # coordinated-flight guess from the velocity
        if v_ned is not None:
            va = v_ned - (wind if wind is not None else 0.0)
            psi = np.unwrap(np.arctan2(va[:, 1], va[:, 0]))
            V = np.linalg.norm(va, axis=1)
            gam = np.arcsin(np.clip(-va[:, 2] / np.maximum(V, 1e-6), -1, 1))
            al = smooth_series(t, _series(problem, "alpha"), derivatives=0)[0] if _series(problem, "alpha") is not None else 0.0
            psid = smooth_series(t, psi, derivatives=1)[1]
            ang = np.stack([np.arctan(V * psid / g), gam + al, psi], 1)
        else:
            ang = np.zeros((N, 3))
    for i, a in enumerate(("phi", "theta", "psi")):
        s = smooth_series(t, ang[:, i])
        for nm, v in zip((a, f"{a}_dot", f"{a}_ddot"), s):
            setv(nm, v)
    L = frames.dcm_ned_to_body(val["phi"], val["theta"], val["psi"])

    # --- velocity and acceleration ------------------------------------------------------
    if v_ned is None:
        vv = [_series(problem, c) for c in ("vn", "ve", "vd")]
        if all(v is not None for v in vv):
            v_ned = np.stack(vv, 1)
        elif uvw is not None:
            v_ned = np.einsum("nji,nj->ni", L, uvw) + (wind if wind is not None else 0.0)
    if f_body is not None:
        a_ned = np.einsum("nji,nj->ni", L, f_body) + np.array([0.0, 0.0, g])
    else:
        a_ned = None
    for i, (ax_name, sign) in enumerate((("north", 1.0), ("east", 1.0), ("h", -1.0))):
        if ax_name in vel and a_ned is None:
            setv(f"{ax_name}_dot", vel[ax_name])
            setv(f"{ax_name}_ddot", acc[ax_name])
            continue
        if ax_name in vel:
            v_series = vel[ax_name]
        elif v_ned is not None:
            v_series = sign * smooth_series(t, v_ned[:, i], derivatives=0)[0]
        else:
            v_series = np.zeros(N)
        if a_ned is not None:
            a_series = sign * smooth_series(t, a_ned[:, i], derivatives=0)[0]
        else:
            a_series = smooth_series(t, v_series, derivatives=1)[1]
        setv(f"{ax_name}_dot", v_series)
        setv(f"{ax_name}_ddot", a_series)
        if ax_name not in pos and ax_name in names:
            setv(ax_name, _cumtrapz(t, v_series[:, None])[:, 0])

    # --- winds ------------------------------------------------------------------------
    if "wind_n" in names:
        if uvw is not None:
            vi = np.stack([val["north_dot"], val["east_dot"], -val["h_dot"]], 1)
            w = vi - np.einsum("nji,nj->ni", L, uvw)
            for i, nm in enumerate(("wind_n", "wind_e", "wind_d")):
                setv(nm, smooth_series(t, w[:, i], derivatives=0)[0])

    x0 = Xg[0].copy()
    d = np.empty((N - 1, problem.nd))
    disc_idx = np.unique(np.round(problem.dts, 12), return_inverse=True)
    for ui, u in enumerate(disc_idx[0]):
        Phi = problem.model.discretize(u)[0]
        sel = np.nonzero(disc_idx[1] == ui)[0]
        d[sel] = (Xg[sel + 1] - Xg[sel] @ Phi.T)[:, :problem.nd]
    return x0, d, Xg
