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

import math
from functools import lru_cache

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import oaconvolve

from testbed import frames

from .problem import misfit_window

__all__ = ["initial_guess", "smooth_series"]



@lru_cache(maxsize=64)
def _cubic_window(win: int, h: float):
    """``(x, P)``: the window's abscissae (win,) and the map (4, win) from its data to the
    coefficients of its least-squares cubic ``c0 + c1 x + c2 x^2 + c3 x^3``. O(win) memory,
    so a window of thousands of samples (a 6 s window at 1 kHz) costs nothing to keep."""
    x = (np.arange(win) - win // 2) * h
    return x, np.linalg.pinv(np.vander(x, 4, increasing=True))


def _cubic_derivative(c, x, d):
    """Derivative ``d`` of the cubics with coefficients ``c`` (4,) at ``x``."""
    if d > 3:
        return np.zeros_like(x)
    # the derivative's coefficients, then Horner: c_j j!/(j-d)! x^(j-d), j = d..3
    cd = [c[j] * math.factorial(j) / math.factorial(j - d) for j in range(d, 4)]
    v = np.full_like(x, cd[-1])
    for cj in cd[-2::-1]:
        v = v * x + cj
    return v


#: Above this window the interior is an FFT (overlap-add) convolution, O(N log win) instead
#: of O(N win): a 6 s window at 1 kHz is 6001 samples.
_FFT_WINDOW = 64


def _savgol(yg, win, h, max_deriv):
    """Values and derivatives of local cubic fits over ``win`` samples of a uniform series
    (Savitzky-Golay, with the edge fits of scipy's mode="interp": the first and last
    ``win // 2`` points take the derivatives of the first and last window's cubic)."""
    x, P = _cubic_window(win, float(h))
    half = win // 2
    c_first, c_last = P @ yg[:win], P @ yg[-win:]
    windows = np.lib.stride_tricks.sliding_window_view(yg, win) if win <= _FFT_WINDOW else None
    out = []
    for d in range(max_deriv + 1):
        # the window's cubic's derivative d at its centre (a cubic's 4th and higher are 0)
        center = math.factorial(d) * P[d] if d < 4 else np.zeros(win)
        v = np.empty_like(yg)
        if windows is not None:
            v[half:len(yg) - half] = windows @ center
        else:
            v[half:len(yg) - half] = oaconvolve(yg, center[::-1], mode="valid")
        v[:half] = _cubic_derivative(c_first, x[:half], d)
        v[len(yg) - half:] = _cubic_derivative(c_last, x[half + 1:], d)
        out.append(v)
    return out


#: :func:`smooth_series` widens its window to hold at least this many of a sparse series'
#: own samples (a cubic needs four; 1 Hz series keep their 6-s window).
MIN_SAMPLES_PER_WINDOW = 5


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
        Smoothing window, at least :data:`MIN_SAMPLES_PER_WINDOW` of the series' own sample
        intervals. [s]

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
    # at least MIN_SAMPLES_PER_WINDOW of the series' own samples in a window: a radar every
    # 4.7 s on an 8 Hz record got a 6-s window of one or two plots, and the cubics' second
    # derivative of their linear interpolation put 154 m/s^2 peaks into the guess (truth: 6)
    window_s = misfit_window(tt, window_s, MIN_SAMPLES_PER_WINDOW)
    ng = int(round((t[-1] - t[0]) / h)) + 1
    grid = t[0] + h * np.arange(ng)
    # a series without gaps on a regular clock is its own grid: no interpolation either way
    on_grid = len(tt) == len(t) == ng and float(np.max(np.abs(grid - t))) <= 1e-9 * h
    yg = yy if on_grid else np.interp(grid, tt, yy)
    win = max(7, int(round(window_s / h)) | 1)
    win = min(win, ng if ng % 2 else ng - 1)
    if win >= 5:
        out = _savgol(yg, win, h, derivatives)
        return out if on_grid else [np.interp(t, grid, v) for v in out]
    out = [yg]
    for _ in range(derivatives):
        out.append(np.gradient(out[-1], t))
    return out


def _series(problem, name, min_samples=2):
    """Channel ``name``'s column (NaN where no sample), or None if it is not fitted or has
    fewer than ``min_samples`` samples."""
    if name not in problem.channels:
        return None
    z = problem.z[:, problem.channels.index(name)]
    return z if np.isfinite(z).sum() >= min_samples else None


#: Samples of a position axis below which it is not smoothed into a track (its velocity would
#: be meaningless) but only anchors the integrated velocity (:func:`anchor_positions`).
MIN_TRACK_SAMPLES = 4


def _interp_finite(t, y, unwrap=False):
    """``y`` (NaN where no sample) interpolated at every ``t`` inside its sampled span, NaN
    outside it."""
    ok = np.isfinite(y)
    tt, yy = t[ok], y[ok]
    if unwrap:
        yy = np.unwrap(yy)
    out = np.interp(t, tt, yy)
    out[(t < tt[0]) | (t > tt[-1])] = np.nan
    return out


def raw_positions(problem):
    """Position samples the channels give: ``{"north", "east", "h"}`` (any of them), NaN
    where none. [m]

    North/east come from north/east channels or else from radar range and bearing: each of
    the two interpolated at the other's sample times within both spans (a radar need not
    report range and bearing on the same clock), with the altitude interpolated over its
    gaps (0 without one)."""
    t = problem.t
    pos = {}
    h = _series(problem, "h", 1)
    north, east = _series(problem, "north", 1), _series(problem, "east", 1)
    R, B = _series(problem, "range", 1), _series(problem, "bearing", 1)
    if north is not None and east is not None:
        pos["north"], pos["east"] = north, east
    elif R is not None and B is not None:
        either = np.isfinite(R) | np.isfinite(B)
        Ri, Bi = _interp_finite(t, R), _interp_finite(t, B, unwrap=True)
        # the altitude over its gaps, its end values held outside its span (0 without one)
        hh = np.interp(t, t[np.isfinite(h)], h[np.isfinite(h)]) if h is not None else np.zeros(len(t))
        rh = np.sqrt(np.maximum(Ri ** 2 - hh ** 2, 0.0))
        keep = either & np.isfinite(rh) & np.isfinite(Bi)
        pos["north"] = np.where(keep, rh * np.cos(Bi), np.nan)
        pos["east"] = np.where(keep, rh * np.sin(Bi), np.nan)
    if h is not None:
        pos["h"] = h
    return {k: v for k, v in pos.items() if np.isfinite(v).any()}


def measured_position(raw):
    """The position axes of :func:`raw_positions` with enough samples to smooth into a
    track (:data:`MIN_TRACK_SAMPLES`); NaN where no sample. [m]"""
    return {k: v for k, v in raw.items() if np.count_nonzero(np.isfinite(v)) >= MIN_TRACK_SAMPLES}


def anchor_positions(raw, name, integrated):
    """A position axis integrated from the velocity, shifted to pass through the few
    position samples :func:`raw_positions` has of it (one radar plot is enough to place the
    track), else unchanged. [m]"""
    raw = raw.get(name)
    if raw is None:
        return integrated
    ok = np.isfinite(raw)
    return integrated + float(np.mean(raw[ok] - integrated[ok]))


def _relative_attitude(t, rates):
    """Body attitude relative to the first sample, ``C_k`` with ``L_k = C_k L_0``, from body rates.

    The body rates turn the body frame whatever its initial attitude, so this is integrated
    once and any initial attitude is then a matrix product (no re-integration per trial):
    ``C_{k+1} = R(h_k (w_k + w_{k+1}) / 2) C_k``, ``R`` the frame rotation of a rotation
    vector. (N, 3, 3)
    """
    w = np.stack(rates, 1)
    rv = 0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None]
    dC = frames.dcm_from_quat(frames.quat_from_rotation_vector(rv))
    C = np.empty((len(t), 3, 3))
    C[0] = np.eye(3)
    for k in range(len(t) - 1):
        C[k + 1] = dC[k] @ C[k]
    return C


def _integrate_euler(t, p, q, r, ang0):
    """Euler angles (N, 3) from body rates and the initial angles ``ang0``."""
    C = _relative_attitude(t, (p, q, r))
    L = C @ frames.dcm_ned_to_body(*ang0)
    ang = np.stack(frames.euler_from_dcm(L), 1)
    ang[:, 2] = np.unwrap(ang[:, 2])
    return ang


def _cumtrapz(t, y):
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t)[:, None], axis=0)
    return out


def _attitude_from_rates(t, rates, f_body, v_ned=None, uvw=None, wind=None, gravity=frames.G0, free_heading=True):
    """Initial Euler angles that make the rotated accelerometers integrate to the velocity
    (``free_heading`` False: the initial heading stays at the coarse grid's best)."""
    sel = np.unique(np.linspace(0, len(t) - 1, min(len(t), 600)).astype(int))
    ts = t[sel]
    C_all = _relative_attitude(t, rates)
    C = C_all[sel]
    fb = f_body[sel]
    g = np.array([0.0, 0.0, gravity])
    dts = np.diff(ts)
    # L_k' f = L0' (C_k' f): rotate the body vectors back to the first body frame once, so a
    # trial L0 costs one (B, Ns, 3) x (3, 3) product instead of an (B, Ns, 3, 3) attitude stack.
    cfb = np.einsum("nji,nj->ni", C, fb)
    cuvw = np.einsum("nji,nj->ni", C, uvw[sel]) if v_ned is None else None

    def resid(prm):
        """Residuals of a batch of trial parameters ``prm`` (B, 6): (B, 3 Ns)."""
        prm = np.atleast_2d(prm)
        L0 = frames.dcm_ned_to_body(prm[:, 0], prm[:, 1], prm[:, 2])          # (B, 3, 3)
        a_ned = cfb[None] @ L0 + g
        if v_ned is not None:
            v = np.broadcast_to(v_ned[sel], a_ned.shape)
        else:
            v = cuvw[None] @ L0 + wind[sel]
        vint = np.zeros_like(a_ned)
        vint[:, 1:] = np.cumsum(0.5 * (a_ned[:, 1:] + a_ned[:, :-1]) * dts[None, :, None], axis=1)
        return (v - prm[:, None, 3:] - vint).reshape(len(prm), -1)

    v0 = v_ned[0] if v_ned is not None else np.zeros(3)
    grid = np.array([[phi0, 0.0, psi0, *v0] for psi0 in np.radians(np.arange(0, 360, 30))
                     for phi0 in (0.0, np.radians(30.0), -np.radians(30.0))])
    costs = 0.5 * np.sum(resid(grid) ** 2, axis=1)
    x = grid[int(np.argmin(costs))]

    def jac(prm):
        # forward differences, all six perturbations in one batch
        h = 1e-6 * np.maximum(1.0, np.abs(prm))
        r0 = resid(prm)[0]
        return ((resid(prm[None, :] + np.diag(h)) - r0) / h[:, None]).T

    if free_heading:
        sol = least_squares(lambda p_: resid(p_)[0], x, jac=jac, method="lm", max_nfev=200)
        prm = sol.x
    else:
        # the heading left at the grid's: only the wind's variation sees it, the fit creeps
        # along that valley to its cap (200 evaluations, 40 ms), and wind_aligned_heading
        # replaces it anyway
        keep = np.array([0, 1, 3, 4, 5])

        def full(p_):
            out = x.copy()
            out[keep] = p_
            return out

        sol = least_squares(lambda p_: resid(full(p_))[0], x[keep], jac=lambda p_: jac(full(p_))[:, keep],
                            method="lm", max_nfev=200)
        prm = full(sol.x)
    L = C_all @ frames.dcm_ned_to_body(*prm[:3])
    ang = np.stack(frames.euler_from_dcm(L), 1)
    ang[:, 2] = np.unwrap(ang[:, 2])
    return ang


#: An RMS horizontal wind rate below this is a steady wind to :func:`wind_aligned_heading`: no
#: heading in it (smoothing an exactly constant series leaves ~1e-15, which set a 30-deg turn
#: by rounding). [m s-2]
STEADY_WIND_RATE = 1e-6


def wind_aligned_heading(t, ang, f_body, uvw, wind, gravity=frames.G0) -> float:
    """The turn about the vertical that puts a heading-free attitude guess on the heading the
    wind's variation asks for. [rad]

    Where no channel sees the heading (paper example 2: accelerometers, rates, air data and
    known winds), the inertial acceleration is both the rotated specific force and the rate
    of the rotated air velocity plus the wind's rate. With the attitude ``L`` right but for a
    turn ``delta`` about the vertical::

        R(delta) (L' f + g - d/dt (L' v_air)) = d/dt wind       (horizontal components)

    so ``delta`` is the angle that best turns the left side's bracket ``e`` onto the wind's
    rate, in closed form (the 2-D Procrustes rotation): ``atan2(sum e x w', sum e . w')``,
    the series smoothed and differentiated by :func:`smooth_series`. Measured on the default
    flight (seeds 1-8): 2-41 deg from the optimum, where the integrated fit of
    :func:`_attitude_from_rates` lands 50-180 deg off (the integration's drift over the
    record swamps the wind's few m/s).

    Parameters
    ----------
    t : ndarray, shape (N,)
    ang : ndarray, shape (N, 3)
        Euler angles of the guess. [rad]
    f_body : ndarray, shape (N, 3)
        Specific force, body axes. [m s-2]
    uvw : ndarray, shape (N, 3)
        Air velocity, body axes. [m s-1]
    wind : ndarray, shape (N, 3)
        Wind, NED. [m s-1]
    """
    L = frames.dcm_ned_to_body(ang[:, 0], ang[:, 1], ang[:, 2])
    va = np.einsum("nji,nj->ni", L, uvw)
    e = np.einsum("nji,nj->ni", L, f_body)[:, :2] - np.stack([smooth_series(t, va[:, i], derivatives=1)[1]
                                                                for i in range(2)], 1)
    wd = np.stack([smooth_series(t, wind[:, i], derivatives=1)[1] for i in range(2)], 1)
    if not np.sqrt(np.mean(np.sum(wd * wd, axis=1))) > STEADY_WIND_RATE:
        return 0.0              # a steady wind says nothing of the heading (its rate is rounding)
    cross = float(np.sum(e[:, 0] * wd[:, 1] - e[:, 1] * wd[:, 0]))
    dot = float(np.sum(e[:, 0] * wd[:, 0] + e[:, 1] * wd[:, 1]))
    return float(np.arctan2(cross, dot))


def align_angle_priors(problem, x0) -> None:
    """Put the a-priori means of the angles (phi, psi) on the branch of ``x0`` (in place on
    ``problem.x0_prior``): a heading prior of -1 deg on a record logged 0..360 cost J' its 2 pi
    offset and failed the fit. Called by :func:`initial_guess`, and wherever a fresh problem
    is solved from a warm start instead (``testbed tune``'s evaluations)."""
    names = problem.names
    for a in ("phi", "psi"):
        if a in names and problem.P0_inv[names.index(a), names.index(a)] > 0:
            i = names.index(a)
            problem.x0_prior[i] += 2.0 * np.pi * np.round((x0[i] - problem.x0_prior[i]) / (2.0 * np.pi))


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
    raw_pos = raw_positions(problem)
    pos = measured_position(raw_pos)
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
    if wind is None and all(_series(problem, w) is not None for w in ("wind_n", "wind_e", "wind_d")):
        # measured winds fitted as measurements: their smoothed series is the guess
        wind = np.stack([smooth_series(t, _series(problem, w), derivatives=0, window_s=20.0)[0]
                         for w in ("wind_n", "wind_e", "wind_d")], 1)
    f_body = None
    if all(_series(problem, c) is not None for c in ("ax", "ay", "az")):
        f_body = np.stack([smooth_series(t, _series(problem, c), derivatives=0)[0] for c in ("ax", "ay", "az")], 1)
    v_ned = None
    if all(a in vel for a in ("north", "east", "h")):
        v_ned = np.stack([vel["north"], vel["east"], -vel["h"]], 1)
    # attitude from the rates with nothing but the wind's variation to see the heading: the fit
    # leaves the heading, wind_aligned_heading sets it
    by_wind = False
    if ang is None and all(_series(problem, c) is not None for c in ("p", "q", "r")):
        rates = [smooth_series(t, _series(problem, c), derivatives=0)[0] for c in ("p", "q", "r")]
        if f_body is not None and (v_ned is not None or (uvw is not None and wind is not None)):
            by_wind = v_ned is None and problem.heading_seen_by_wind_only
            ang = _attitude_from_rates(t, rates, f_body, v_ned=v_ned, uvw=uvw, wind=wind, gravity=g,
                                       free_heading=not by_wind)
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
    if by_wind:
        ang[:, 2] += wind_aligned_heading(t, ang, f_body, uvw, wind, g)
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
            setv(ax_name, anchor_positions(raw_pos, ax_name, _cumtrapz(t, v_series[:, None])[:, 0]))

    # --- winds ------------------------------------------------------------------------
    if "wind_n" in names:
        if problem.wind_input is None and wind is not None:
            for i, nm in enumerate(("wind_n", "wind_e", "wind_d")):
                setv(nm, wind[:, i])
        elif uvw is not None:
            vi = np.stack([val["north_dot"], val["east_dot"], -val["h_dot"]], 1)
            w = vi - np.einsum("nji,nj->ni", L, uvw)
            for i, nm in enumerate(("wind_n", "wind_e", "wind_d")):
                setv(nm, smooth_series(t, w[:, i], derivatives=0)[0])

    x0 = Xg[0].copy()
    align_angle_priors(problem, x0)
    return x0, problem.forcing_of(Xg), Xg
