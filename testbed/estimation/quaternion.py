"""Quaternion attitude model of the SMACK smoother: pitch through +-90 deg without a singularity.

The paper (Bach & Wingrove 1985, last sections) notes that the Euler-angle state model
(Eqs. 13-15) breaks down as pitch approaches 90 deg and that quaternions were "under
investigation". This module is that second state model, iterated with the same algorithm.

State
-----
* attitude: the unit quaternion ``q_k`` (NED to body, :mod:`testbed.frames` convention), kept
  on the manifold -- it is never a 4-vector with a norm constraint;
* per body axis the chain ``[rho, omega, omega_dot]`` (``rho`` a rotation increment, see
  below; ``omega`` = ``p``, ``q``, ``r``; ``omega_dot`` = ``p_dot`` ...), forcing
  ``omega_ddot`` -- the attitude analogue of the Euler model's ``[a, a_dot, a_ddot]`` with
  forcing ``a_dddot``, so the spectral densities ``forcing.phi/theta/psi`` of a config are
  read as those of the body x / y / z axes (same units, (rad s-3)^2 s);
* positions, velocities, accelerations per axis, winds (states or known inputs) and
  appended constants exactly as in the Euler model (:mod:`.state_models`): biases, scale
  factors (of angle channels through the corrected measured attitude) and time delays
  (re-indexed by whole samples as on the Euler path, extrapolated on the manifold over the
  remaining fraction of a step: :meth:`QuaternionProblem._delayed_value`).

Discrete model
--------------
The linear part is the Euler model's exactly discretized :class:`LinearStateModel` (Van
Loan), with the attitude chain heads read as the rotation accumulated over one interval:

    rho_{k+1} = [Phi x_k]_rho + d_rho,k        (the angle chain with its head reset to 0)
    q_{k+1}   = q_k (x) exp(rho_{k+1} / 2)       (body-frame increment)

so the forcing cost ``1/2 d' Qd^-1 d`` is the Euler model's, term for term; only the attitude
kinematics is nonlinear. (``exp`` of the integrated rate neglects the coning term
``~ |omega x omega_dot| dt^3 / 12``, which is part of the discrete model's definition.)

Linearization
-------------
Error state ``dx = [dtheta (3), d(linear states)]`` with ``q = q_nom (x) exp(dtheta / 2)``.
Along the nominal, ``dtheta_{k+1} = R(rho_k)' dtheta_k + J_r(rho_k) drho_{k+1}`` (``R`` the
rotation matrix of ``rho``, ``J_r`` the right Jacobian of SO(3)): ``f_x`` (``Phi_k``) and the
forcing matrix ``E_k`` are time varying. The backward information filter / forward pass of
:mod:`.smack` is written here for general ``Phi_k, E_k`` (:func:`backward_pass`,
:func:`forward_pass`); the update is retracted onto the manifold
(``q0 <- q0 (x) exp(dtheta0 / 2)``), the nominal re-propagated from ``(q0, x0, d)`` and the
step halved until J' falls, as in :func:`.smack.solve`.

Euler-angle measurements
------------------------
When phi, theta and psi are fitted and sampled together they form one attitude
measurement: the residual is the body-frame rotation vector ``r`` with
``q_meas = q_model (x) exp(r / 2)``, weighted by ``C^-1``, ``C = E S E' + (0.1 sigma_min)^2 I``
with ``E = body_rate_matrix`` at the measured angles and ``S = diag(sigma^2)`` -- the first-order
image of independent Euler-angle noise. No ``1 / cos(theta)`` appears: at the vertical the
combination ``phi + psi`` that the angles do not define falls in the null space of ``E``. The
floor bounds the weight of the direction that the noise model calls exact at the vertical
(it is exact only to first order). Away from the vertical ``r' C^-1 r`` equals the Euler
model's ``sum ((z - y) / sigma)^2`` up to the floor. Samples with only some of the angles
use scalar Euler-angle residuals (ill-conditioned near the vertical, as they must be).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import xarray as xr

from testbed import frames

from .config import EstimationConfig, EstimationConfigError
from .measurement import EulerKinematics, Geometry, Quantity, _skew, channel_value
from .problem import RecordProblem, build_problem, wind_rate_term
from .smack import (NO_STEP_CONVERGED, NO_STEP_NOT_CONVERGED, SmackSolution, _chunks_backward, _with_prior,
                    bias_augmented_information, bias_statistics, check_unindexed_delays, delay_sigmas,
                    ran_out_message, refine_delay_shifts, solve_initial_step, undetermined_descriptions,
                    weak_directions)
from .state_models import LinearStateModel, build_euler_model, euler_chains

__all__ = [
    "ROT", "RATES", "RATE_DOTS", "EULER_TO_BODY",
    "QuaternionKinematics", "QuaternionProblem", "QuaternionSolution",
    "build_quaternion_problem", "right_jacobian", "left_jacobian_inverse",
    "transitions", "error_transition", "forcing_transition", "backward_pass", "forward_pass", "solve",
    "smoothed_covariance", "negative_log_likelihood", "estimate_quaternion", "LOOP_FORCING", "EULER_FLOOR", "attitude_error", "euler_errors",
]

#: Error-state names of the rotation (body axes) and of the body rate chains.
ROT = ("rot_x", "rot_y", "rot_z")
RATES = ("p", "q", "r")
RATE_DOTS = ("p_dot", "q_dot", "r_dot")
#: Euler-model chain state -> quaternion-model state (the chain heads become rotation increments).
EULER_TO_BODY = {"phi": "rot_x", "phi_dot": "p", "phi_ddot": "p_dot",
                 "theta": "rot_y", "theta_dot": "q", "theta_ddot": "q_dot",
                 "psi": "rot_z", "psi_dot": "r", "psi_ddot": "r_dot"}
_EULER_ATT = tuple(EULER_TO_BODY)
#: Forcing weights for aggressive maneuvers (the 4-g loop): maximum marginal likelihood
#: (:func:`negative_log_likelihood`) on a grid of decades and half-decades, F-16 loop, example-5
#: sensors at 10 Hz, seed 1000. ``DEFAULT_FORCING`` (from a gentle analytic turn) is far too
#: stiff there: the loop's jerk of ~5 m s-3 costs J' ~ 1e5 at q = 4e-2.
LOOP_FORCING = {"phi": 1e-3, "theta": 1e-3, "psi": 1e-3, "north": 3.0, "east": 3.0, "h": 3.0}
#: Floor of the Euler-angle attitude-measurement covariance, as a fraction of the smallest sigma.
EULER_FLOOR = 0.1


# -- SO(3) helpers (the cross-product matrix is measurement._skew) ---------------------------

def right_jacobian(rv):
    """Right Jacobian of SO(3): ``Exp(rv + d) ~ Exp(rv) Exp(J_r(rv) d)``.

    Parameters
    ----------
    rv : ndarray, shape (..., 3)
        Rotation vector. [rad]

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``I - (1 - cos a)/a^2 [rv x] + (a - sin a)/a^3 [rv x]^2`` (series below 1e-4 rad).
    """
    rv = np.asarray(rv, float)
    a = np.linalg.norm(rv, axis=-1)
    small = a < 1e-4
    a_s = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5 - a * a / 24.0, (1.0 - np.cos(a_s)) / a_s ** 2)
    c2 = np.where(small, 1.0 / 6.0 - a * a / 120.0, (a_s - np.sin(a_s)) / a_s ** 3)
    S = _skew(rv)
    return np.eye(3) - c1[..., None, None] * S + c2[..., None, None] * (S @ S)


def left_jacobian_inverse(rv):
    """Inverse left Jacobian of SO(3): ``Log(Exp(d) Exp(rv)) ~ rv + J_l^-1(rv) d``.

    Parameters
    ----------
    rv : ndarray, shape (..., 3), ``|rv| < pi``. [rad]

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``I - 1/2 [rv x] + (1/a^2 - (1 + cos a) / (2 a sin a)) [rv x]^2``.
    """
    rv = np.asarray(rv, float)
    a = np.linalg.norm(rv, axis=-1)
    small = a < 1e-4
    a_s = np.where(small, 1.0, a)
    c2 = np.where(small, 1.0 / 12.0 + a * a / 720.0,
                  1.0 / a_s ** 2 - (1.0 + np.cos(a_s)) / (2.0 * a_s * np.sin(a_s)))
    S = _skew(rv)
    return np.eye(3) - 0.5 * S + c2[..., None, None] * (S @ S)


def _qexp(rv):
    """Quaternion of a body rotation vector (no sign canonicalization needed below pi)."""
    return frames.quat_from_rotation_vector(rv)


def _qmul(a, b):
    return frames.quat_multiply(a, b)


# -- kinematics ----------------------------------------------------------------------------
class QuaternionKinematics(EulerKinematics):
    """Kinematic primitives of the quaternion model along a nominal history.

    Translation, winds and their partials are the Euler model's (inherited); the attitude
    comes from the quaternions, with partials with respect to the body rotation error
    ``rot_x, rot_y, rot_z`` (``q = q_nom (x) exp(dtheta / 2)``), and the body rates are states.

    Parameters
    ----------
    Q : ndarray, shape (N, 4)
        Attitude quaternions (NED to body). [1]
    X : ndarray, shape (N, n)
        Linear states (the ``rot_*`` columns are not used).
    names : list of str
    wind_input : ndarray, shape (N, 3), optional
    """

    def __init__(self, Q, X, names, wind_input=None, input_partials=False):
        super().__init__(X, names, wind_input=wind_input, input_partials=input_partials)
        self.Q = np.asarray(Q, float)

    def dcm(self):
        """``L`` (N, 3, 3) and ``{rot_i: dL/d rot_i = -[e_i x] L}``."""
        if "dcm" not in self._memo:
            L = frames.dcm_from_quat(self.Q)
            dL = {nm: -np.einsum("ij,njk->nik", _skew(np.eye(3)[i]), L)
                  for i, nm in enumerate(ROT) if self.has(nm)}
            self._memo["dcm"] = (L, dL)
        return self._memo["dcm"]

    def _vec(self, names):
        return self._linear_vec(names, (1.0, 1.0, 1.0))

    def omega(self) -> Quantity:
        return self._vec(RATES)

    def omega_dot(self) -> Quantity:
        return self._vec(RATE_DOTS)

    def euler_all(self):
        """Euler angles (N, 3) and ``d(phi, theta, psi)/d rot`` (N, 3, 3) = ``euler_rate_matrix``."""
        if "euler" not in self._memo:
            L, _ = self.dcm()
            ang = np.stack(frames.euler_from_dcm(L), axis=1)
            # A body-frame rotation increment dtheta moves the angles by H dtheta (H = E^-1,
            # the Euler-rate matrix): unbounded as cos(theta) -> 0, which is the truth.
            with np.errstate(divide="ignore", invalid="ignore"):
                H = frames.euler_rate_matrix(ang[:, 0], ang[:, 1])
            self._memo["euler"] = (ang, H)
        return self._memo["euler"]

    def euler(self, name) -> Quantity:
        ang, H = self.euler_all()
        i = ("phi", "theta", "psi").index(name)
        return Quantity(ang[:, i], {nm: H[:, i, j] for j, nm in enumerate(ROT) if self.has(nm)})


def _quantity_states(name, names, geometry=None):
    """States of ``names`` that quantity ``name`` depends on (probe at a generic state)."""
    names = list(names)
    X = (0.1 + np.arange(len(names)) / 100.0)[None, :].repeat(2, axis=0)
    Q = frames.quat_from_euler(0.3, 0.2, 0.1)[None, :].repeat(2, axis=0)
    k = QuaternionKinematics(Q, X, names, wind_input=None if "wind_n" in names else np.full((2, 3), 0.3))
    g = Geometry(r_air=np.array([1.0, 0.2, 0.1]), r_acc=np.array([0.5, 0.1, 0.2]))
    qv = channel_value(name, k, g)
    return {s for s, d in qv.jac.items() if np.any(d != 0)}


# -- the problem ---------------------------------------------------------------------------
@dataclass
class QuaternionProblem(RecordProblem):
    """The discretized estimation problem with the quaternion attitude model.

    The data of :class:`~testbed.estimation.problem.RecordProblem`; ``model`` is the linear
    part (Euler layout with the attitude chains renamed, see :data:`EULER_TO_BODY`), ``rot``
    the indices of the rotation error in the error state.
    """

    def __post_init__(self):
        super().__post_init__()
        self.rot = np.array([self.model.index(s) for s in ROT])
        self._index = {s: i for i, s in enumerate(self.names)}
        self._par = {c: tuple(self.model.index(f"{c}_{kind}") if self.model.has(f"{c}_{kind}") else None
                              for kind in ("bias", "scale_factor")) for c in self.channels}
        self._eul = [self.channels.index(a) for a in ("phi", "theta", "psi")] \
            if all(a in self.channels for a in ("phi", "theta", "psi")) else None
        # A scale factor multiplies the continuous angle (the contract's measured = (1 + s)
        # true + b, with true continuous in time, as the sensor models apply it); the model's
        # angles from the quaternion are wrapped. For a scaled angle channel the measurement
        # is unwrapped in time once here, and the model angle is put on its branch (below).
        self._z_unw = self.z.copy()
        self._scaled_angle = {}
        for j, c in enumerate(self.channels):
            if c in ("phi", "theta", "psi") and self._par[c][1] is not None:
                ok = np.isfinite(self.z[:, j])
                self._z_unw[ok, j] = np.unwrap(self.z[ok, j])
                self._scaled_angle[c] = j
        self._block = np.zeros(self.N, bool)
        self._eul_par = None
        if self._eul is not None:
            self._block = np.all(self.mask[:, self._eul], axis=1)
            # row of each sample in the attitude-measurement arrays (valid where _block)
            self._block_row = np.cumsum(self._block) - 1
            zm = self.z[self._block][:, self._eul]
            self._z_eul = self._z_unw[self._block][:, self._eul]
            self._q_meas = frames.quat_from_euler(zm[:, 0], zm[:, 1], zm[:, 2])
            # bias / scale-factor states of the three angle channels (None where not estimated)
            pars = [self._par[c] for c in ("phi", "theta", "psi")]
            self._eul_par = pars if any(i is not None for p in pars for i in p) else None
            sig = self.sigma[self._eul]
            E = frames.body_rate_matrix(zm[:, 0], zm[:, 1])
            C = E @ np.diag(sig ** 2) @ np.swapaxes(E, 1, 2) + (EULER_FLOOR * sig.min()) ** 2 * np.eye(3)
            # whitening W = chol(C)^-1, so that |W r|^2 = r' C^-1 r
            self._W = np.linalg.inv(np.linalg.cholesky(C))
        uniq, self._inv = np.unique(np.round(self.dts, 12), return_inverse=True)
        self._disc = self.model.discretize_many(uniq)

    # -- dynamics ----------------------------------------------------------------------------
    def propagate(self, q0, x0, d):
        """Nominal history of ``(q0, x0, d)``: quaternions (N, 4), linear states (N, n), rho (N-1, 3).

        ``X[:, rot]`` holds the accumulated rotation increments (only their differences,
        the ``rho_k``, are used).
        """
        x0 = np.asarray(x0, float).copy()
        x0[self.rot] = 0.0
        X = self.model.propagate(x0, np.asarray(d, float), self.dts)
        rho = np.diff(X[:, self.rot], axis=0)
        dq = _qexp(rho)
        Q = np.empty((self.N, 4))
        q = frames.quat_normalize(q0)
        Q[0] = q
        for k in range(self.N - 1):
            q = _qmul(q, dq[k])
            Q[k + 1] = q
        Q /= np.linalg.norm(Q, axis=1, keepdims=True)  # rounding only; each step is unit
        return Q, X, rho

    def kinematics(self, Q, X, sl=slice(None)):
        wi = None if self.wind_input is None else self.wind_input[sl]
        return QuaternionKinematics(Q[sl], X[sl], self.names, wind_input=wi)

    # -- measurements --------------------------------------------------------------------------
    def predict(self, Q, X, jacobian=False, sl=slice(None)):
        """Model of every fitted channel (Nb, m) and, optionally, ``dy/d(error state)`` (Nb, m, n),
        over the samples ``sl`` of the histories ``Q`` (N, 4), ``X`` (N, n)."""
        Q, X = Q[sl], X[sl]
        N, m = len(X), len(self.channels)
        wi = None if self.wind_input is None else self.wind_input[sl]
        k = QuaternionKinematics(Q, X, self.names, wind_input=wi)
        idx = self._index
        y = np.empty((N, m))
        H = np.zeros((N, m, self.n)) if jacobian else None
        for j, c in enumerate(self.channels):
            delayed = self._delay[c] is not None
            if delayed:
                qv, T, dtau = self._delayed_value(c, Q, X, sl, jacobian)
            else:
                qv = channel_value(c, k, self.geometry)
            ib, isc = self._par[c]
            s = X[:, isc] if isc is not None else 0.0
            b = X[:, ib] if ib is not None else 0.0
            val = qv.val
            if c in self._scaled_angle:
                # the model angle on the branch of the unwrapped measurement, (z - b) / (1 + s)
                # (a piecewise constant 2 pi k: no change to the Jacobian)
                ref = (self._z_unw[sl, j] - b) / (1.0 + s)
                val = np.where(np.isfinite(ref), ref + frames.wrap_angle(val - np.nan_to_num(ref)), val)
            y[:, j] = (1.0 + s) * val + b
            if jacobian:
                for st, dd in qv.jac.items():
                    if st in idx:
                        H[:, j, idx[st]] = dd
                if delayed:
                    # back to the error state of sample i; the delay's own column
                    H[:, j, :] = np.einsum("ni,nij->nj", H[:, j, :], T)
                    H[:, j, self._delay[c]] = dtau
                H[:, j, :] *= (1.0 + s) if np.ndim(s) == 0 else (1.0 + s)[:, None]
                if isc is not None:
                    H[:, j, isc] += val
                if ib is not None:
                    H[:, j, ib] += 1.0
        return y, H

    def _delayed_value(self, c, Q, X, sl, jacobian):
        """Model of delayed channel ``c`` on ``Q``, ``X``, the histories over the samples ``sl``
        (already sliced): the reading at ``t_i + delta``, ``delta = t_src - t_i - tau``
        (:meth:`~.problem.RecordProblem.delay_offsets`: ``m dt - tau`` on a uniform grid, ``m``
        the channel's whole-sample re-indexing, :meth:`update_delay_shifts`), from sample
        ``i``'s state extrapolated without forcing.

        The linear states go to ``Phi(delta) x_i``; the attitude to
        ``q_i (x) exp(rho / 2)``, ``rho`` the body rotation of the rate chain over ``delta``
        (``[Phi(delta) x_i]_rot`` from a zero head, as :meth:`propagate` steps). Known winds
        are taken at ``t_i + delta``.

        Returns
        -------
        qv : Quantity
            Value (Nb,) and partials with respect to the error state at ``t_i + delta``.
        T : ndarray, shape (Nb, n, n) or None
            Error transition from sample ``i`` to ``t_i + delta`` (:func:`error_transition`
            of ``Phi(delta)``; the samples of one chunk, see :func:`_chunk_terms`).
        dtau : ndarray, shape (Nb,) or None
            ``dy / dtau = -dy / d delta``: the value's rate along the extrapolation, plus the
            known wind's rate.
        """
        idl, rot = self._delay[c], self.rot
        tau = float(X[0, idl])
        offset = self.delay_offsets(c, tau, sl)
        Pm = self.model.transitions_at(offset)
        Xl = X.copy()
        Xl[:, rot] = 0.0
        Xd = np.einsum("nij,nj->ni", Pm, Xl)
        rho = Xd[:, rot]
        Qd = _qmul(Q, _qexp(rho))
        wi = wdot = None
        if self.wind_input is not None:
            wi, wdot = self.wind_input_at(self.t[sl] + offset)
        kd = QuaternionKinematics(Qd, Xd, self.names, wind_input=wi, input_partials=wi is not None)
        qv = channel_value(c, kd, self.geometry)
        if not jacobian:
            return qv, None, None
        T, Jr = error_transition(Pm, rho, rot)
        rate = Xd @ self.model.F.T                         # d/d delta of the extrapolated states
        rate[:, rot] = np.einsum("nij,nj->ni", Jr, rate[:, rot])  # body rotation rate at t + delta
        ddelta = np.zeros(len(X))
        for st, dd in qv.jac.items():
            if st in self._index:
                ddelta += dd * rate[:, self._index[st]]
        if wdot is not None:
            ddelta = ddelta + wind_rate_term(qv.jac, wdot)
        return qv, T, -ddelta

    def whitened_residuals(self, sol) -> np.ndarray:
        """Whitened residuals (N, m) of a solution (``Q``, ``X``), as :meth:`linearize` gives them."""
        return self.linearize(sol.Q, sol.X, jacobian=False)[0]

    def linearize(self, Q, X, jacobian=True, sl=slice(None)):
        """Whitened residuals ``r`` (Nb, m) and Jacobian ``H`` (Nb, m, n): data cost
        ``1/2 |r - H dx|^2``, over the samples ``sl``.

        Rows of fully sampled Euler-angle triples hold the whitened rotation residual
        (module docstring); other rows are ``(z - y) / sigma`` (angles wrapped).
        """
        y, H = self.predict(Q, X, jacobian=jacobian, sl=sl)
        mask = self.mask[sl]
        e = self.z[sl] - y
        e[:, self._angle] = frames.wrap_angle(e[:, self._angle])
        e = np.where(mask, e, 0.0)
        r = e / self.sigma
        if jacobian:
            H = H * (mask / self.sigma)[:, :, None]
        block = self._block[sl]
        if self._eul is not None and block.any():
            b = block
            rows = self._block_row[sl][b]
            Wb = self._W[rows]
            q_meas, eul_par = self._q_meas[rows], None
            if self._eul_par is not None:
                q_meas, eul_par = self._corrected_attitude(X[sl][b], rows)
            rv = frames.rotation_vector_from_quat(_qmul(frames.quat_conjugate(Q[sl][b]), q_meas))
            r[np.ix_(b, self._eul)] = np.einsum("nij,nj->ni", Wb, rv)
            if jacobian:
                Hb = np.zeros((int(b.sum()), 3, self.n))
                # q_meas = q (x) exp(r): a model error dtheta changes r by -J_l^-1(r) dtheta
                Hb[:, :, self.rot] = np.einsum("nij,njk->nik", Wb, left_jacobian_inverse(rv))
                if eul_par is not None:
                    # corrected angles eps = (z - b) / (1 + s); q_meas(eps + de) = q_meas (x)
                    # exp(E(eps) de) (body-frame increment), which changes r by J_r^-1(r) E de
                    # (J_r^-1(r) = J_l^-1(-r)); H = -dr/dx
                    G = np.einsum("nij,njk,nkl->nil", Wb, left_jacobian_inverse(-rv), eul_par[0])
                    for i, (ib, isc) in enumerate(self._eul_par):
                        if ib is not None:
                            Hb[:, :, ib] -= G[:, :, i] * eul_par[1][:, i, None]
                        if isc is not None:
                            Hb[:, :, isc] -= G[:, :, i] * eul_par[2][:, i, None]
                Hsel = H[b]
                Hsel[:, self._eul, :] = Hb
                H[b] = Hsel
        return r, H

    def _corrected_attitude(self, Xb, rows):
        """The measured attitude with the estimated angle biases / scale factors taken out.

        ``eps_i = (z_i - b_i) / (1 + s_i)`` per angle channel (``z = (1 + s) angle + b``).
        Returns ``q(eps)`` (nb, 4) and ``(E(eps), deps/db, deps/ds)``: the body-rate matrix
        (nb, 3, 3) and the partials (nb, 3) of each angle (0 where not estimated).
        """
        zb = self._z_eul[rows]
        b = np.zeros_like(zb)
        s = np.zeros_like(zb)
        for i, (ib, isc) in enumerate(self._eul_par):
            if ib is not None:
                b[:, i] = Xb[:, ib]
            if isc is not None:
                s[:, i] = Xb[:, isc]
        eps = (zb - b) / (1.0 + s)
        q = frames.quat_from_euler(eps[:, 0], eps[:, 1], eps[:, 2])
        E = frames.body_rate_matrix(eps[:, 0], eps[:, 1])
        return q, (E, -1.0 / (1.0 + s), -(zb - b) / (1.0 + s) ** 2)

    # -- cost ----------------------------------------------------------------------------------
    def forcing_whitened(self, d):
        d = np.asarray(d, float)
        out = np.empty_like(d)
        for u_i, disc in enumerate(self._disc):
            sel = self._inv == u_i
            out[sel] = d[sel] @ disc[3].T
        return out

    def cost(self, q0, x0, d) -> float:
        """J' of ``(q0, x0, d)``: a-priori + fitted samples + forcing (as Eq. 9, discretized)."""
        Q, X, _ = self.propagate(q0, x0, d)
        return self.cost_at(Q, X, x0, d)

    def cost_of(self, sol) -> float:
        """``J'`` of a solution, recomputed from its history."""
        return self.cost_at(sol.Q, sol.X, sol.x0, sol.d)

    def rotated_cost(self, sol, angle, air_relative=False) -> float:
        """``J'`` of the solution turned about the vertical by ``angle``
        (:meth:`~.problem.RecordProblem.heading_rotation_rise`): every attitude left-multiplied
        by the NED rotation, the horizontal state pairs rotated (the body-rate chains and their
        accumulated increments stay), the forcing that propagates to them."""
        qz = frames.quat_from_euler(0.0, 0.0, float(angle))
        Q = frames.quat_normalize(_qmul(np.broadcast_to(qz, sol.Q.shape), sol.Q))
        X = self._turn_heading_biases(self._rotate_horizontal(sol.X, angle, air_relative), angle)
        return self.cost_at(Q, X, X[0].copy(), self.forcing_of(X))

    def cost_at(self, Q, X, x0, d) -> float:
        r, _ = self.linearize(Q, X, jacobian=False)
        pw = self.prior_whitened(x0)
        fw = self.forcing_whitened(d)
        return 0.5 * float(np.sum(r * r) + pw @ pw + np.sum(fw * fw))


def error_transition(Phi_lin, rho, rot):
    """Error-state transition over rotation increments ``rho`` (B, 3): ``Phi_lin`` (the
    linear model's transition, (n, n) or (B, n, n)) with the rotation rows
    ``dtheta' = R(rho)' dtheta + J_r(rho) [Phi_lin dx]_rot``.

    Returns ``(Phi, Jr)``: (B, n, n) and the right Jacobians (B, 3, 3). One definition for the
    smoother's intervals, the EKF's and a delayed channel's extrapolation.
    """
    Jr = right_jacobian(rho)
    Phi = np.array(np.broadcast_to(Phi_lin, (len(rho),) + np.shape(Phi_lin)[-2:]))
    Phi[:, rot, :] = Jr @ Phi[:, rot, :]
    Phi[:, rot[:, None], rot[None, :]] = frames.dcm_from_quat(_qexp(rho))   # R(rho)' (dcm = transpose)
    return Phi, Jr


def forcing_transition(Jr, n, nd, rot):
    """``E_k`` (B, n, nd): the forcing enters the chain heads, the rotation's through ``J_r``."""
    E = np.zeros((len(Jr), n, nd))
    E[:, np.arange(nd), np.arange(nd)] = 1.0
    E[:, rot[:, None], rot[None, :]] = Jr
    return E


def transitions(problem: QuaternionProblem, rho, k0: int = 0):
    """Time-varying ``Phi_k`` (m, n, n) and ``E_k`` (m, n, nd) of the error state over the
    intervals ``k0 ... k0 + m - 1`` (``rho`` their rotation increments, shape (m, 3)):
    :func:`error_transition` and :func:`forcing_transition`; every other row is the linear
    model's.
    """
    # the distinct interval lengths of these intervals only (a jittered clock has ~one per interval)
    uniq, loc = np.unique(problem._inv[k0:k0 + len(rho)], return_inverse=True)
    Phi, Jr = error_transition(np.stack([problem._disc[i][0] for i in uniq])[loc], rho, problem.rot)
    return Phi, forcing_transition(Jr, problem.n, problem.nd, problem.rot)


# -- SMACK with time-varying Phi_k, E_k -------------------------------------------------------------
# Memory: like the Euler path (smack.CHUNK), the record is processed in chunks of samples. The
# backward filter keeps its information only at chunk starts; the forward pass and the
# covariance re-linearize a chunk when they reach it. Nothing of size (N, n, n) is held.
def _info(problem, Q, X, sl=slice(None)):
    """Sample information ``Y_k = H'H`` (Nb, n, n) and ``y_k = H'r`` (Nb, n) over ``sl``."""
    r, H = problem.linearize(Q, X, sl=sl)
    Ht = np.swapaxes(H, 1, 2)
    return Ht @ H, (Ht @ r[:, :, None])[:, :, 0]


def _chunk_terms(problem, Q, X, rho, k0, k1):
    """``(Y, y, Phi, E)`` of chunk ``[k0, k1)``: the samples' information and the
    transitions of the intervals ``k0 ... min(k1, N - 1) - 1``."""
    Y, yv = _info(problem, Q, X, slice(k0, k1))
    Phi, E = transitions(problem, rho[k0:min(k1, problem.N - 1)], k0)
    return Y, yv, Phi, E


def _sweep(problem, terms, d, k0, k1, M, a, *, K=None, kappa=None, logdet=False):
    """Backward information filter over the samples ``k1-1 ... k0`` of one chunk.

    ``(M, a)``: the information of the samples from ``k1`` on (None when ``k1 == N``).
    ``K``, ``kappa`` (intervals of the chunk, nd, n) / (.., nd), when given, receive the gains.
    Returns ``(M, a, sum log det S)`` at sample ``k0``.
    """
    Y, yv, Phi, E = terms
    lds = 0.0
    if M is None:
        M, a = Y[-1].copy(), -yv[-1]
        start = k1 - 2
    else:
        start = k1 - 1
    for k in range(start, k0 - 1, -1):
        j = k - k0
        Ek = E[j]
        ME = M @ Ek
        S = problem._disc[problem._inv[k]][2] + Ek.T @ ME
        Sinv = np.linalg.inv(S)
        Kj = Sinv @ ME.T
        kj = Sinv @ (Ek.T @ a)
        if K is not None:
            K[j], kappa[j] = Kj, kj
        Mt = M - ME @ Kj
        at = a - ME @ kj - Mt @ (Ek @ d[k])
        if logdet:
            lds += np.linalg.slogdet(S)[1]
        M = Y[j] + Phi[j].T @ Mt @ Phi[j]
        M = 0.5 * (M + M.T)
        a = -yv[j] + Phi[j].T @ at
    return M, a, lds


def backward_pass(problem, Y, yv, Phi, E, d, logdet=False):
    """Backward information filter (discrete Eq. 10) with time-varying ``Phi_k``, ``E_k``,
    on whole-record arrays (``Y`` (N, n, n), ``yv`` (N, n), ``Phi`` / ``E`` (N-1, ...)).

    ``S = Qd^-1 + E' M E``, ``K = S^-1 E' M``, ``kappa = S^-1 E' alpha``,
    ``M~ = M - M E K``, ``alpha~ = alpha - M E kappa``, ``M_k = Y_k + Phi' M~ Phi``,
    ``alpha_k = -y_k + Phi' (alpha~ - M~ E d_k)``. With ``E = [I; 0]`` this is
    :func:`testbed.estimation.smack.backward_pass`. The solver runs the same recursion chunk
    by chunk (:func:`_backward_checkpoints`).

    Returns
    -------
    M0 (n, n), alpha0 (n,), K (N-1, nd, n), kappa (N-1, nd), logdet_S (float)
    """
    N, n, nd = problem.N, problem.n, problem.nd
    K = np.zeros((N - 1, nd, n))
    kappa = np.zeros((N - 1, nd))
    M, a, lds = _sweep(problem, (Y, yv, Phi, E), d, 0, N, None, None, K=K, kappa=kappa, logdet=logdet)
    return M, a, K, kappa, lds


def _backward_checkpoints(problem, Q, X, rho, d, *, gains=True, logdet=False, deterministic=False):
    """Backward filter over the record chunk by chunk, keeping the information at chunk
    starts (``ck[k1] = (M, a)`` from ``k1`` on) and, with ``gains``, the first chunk's terms
    and gains (the forward pass needs them first). ``deterministic``: ``E_k = 0`` (the
    trajectory without forcing, for ``--check``).

    Returns ``(M0, alpha0, ck, first, sum log det S)``.
    """
    from . import smack as _smack

    N, n, nd = problem.N, problem.n, problem.nd
    ck, first, lds = {}, None, 0.0
    M = a = None
    for k0, k1 in _smack._chunks_backward(N):
        ck[k1] = (M, a)
        terms = _chunk_terms(problem, Q, X, rho, k0, k1)
        if deterministic:
            terms = terms[:3] + (np.zeros_like(terms[3]),)
        K = kap = None
        if gains and k0 == 0:
            m = min(k1, N - 1) - k0
            K, kap = np.zeros((m, nd, n)), np.zeros((m, nd))
            first = (k1, terms, K, kap)
        M, a, l_ = _sweep(problem, terms, d, k0, k1, M, a, K=K, kappa=kap, logdet=logdet)
        lds += l_
    return M, a, ck, first, lds


def _forward_chunked(problem, Q, X, rho, d, dx0, ck, first):
    """Forward pass (Eqs. 11-12) over the chunks, each later chunk's gains recomputed from
    its checkpoint: error states ``dX`` (N, n) and forcing change ``dd`` (N-1, nd)."""
    from . import smack as _smack

    N, n, nd = problem.N, problem.n, problem.nd
    dX = np.empty((N, n))
    dd = np.empty((N - 1, nd))
    dx = np.asarray(dx0, float).copy()
    dX[0] = dx
    k0 = 0
    while k0 < N - 1:
        if k0 == 0:
            k1, terms, K, kap = first
        else:
            k1 = min(N, k0 + _smack.CHUNK)
            terms = _chunk_terms(problem, Q, X, rho, k0, k1)
            m = min(k1, N - 1) - k0
            K, kap = np.zeros((m, nd, n)), np.zeros((m, nd))
            M, a = ck[k1]
            _sweep(problem, terms, d, k0, k1, M, a, K=K, kappa=kap)
        Phi, E = terms[2], terms[3]
        dx = _forward_steps(Phi, E, K, kap, d, k0, dx, dX, dd)
        k0 = k1
    return dX, dd


def _forward_steps(Phi, E, K, kappa, d, k0, dx, dX, dd):
    for j in range(len(Phi)):
        k = k0 + j
        xi = Phi[j] @ dx - E[j] @ d[k]
        u = -(K[j] @ xi + kappa[j])
        dd[k] = u - d[k]
        dx = xi + E[j] @ u
        dX[k + 1] = dx
    return dx


def forward_pass(problem, dx0, d, K, kappa, Phi, E):
    """Forward pass (Eqs. 11-12) on whole-record arrays: error states ``dX`` (N, n) and
    forcing change ``dd`` (N-1, nd)."""
    N, n, nd = problem.N, problem.n, problem.nd
    dX = np.empty((N, n))
    dd = np.empty((N - 1, nd))
    dx = np.asarray(dx0, float).copy()
    dX[0] = dx
    _forward_steps(Phi, E, K, kappa, d, 0, dx, dX, dd)
    return dX, dd


@dataclass
class QuaternionSolution(SmackSolution):
    """Result of :func:`solve`: the fields of :class:`~.smack.SmackSolution` (``x0`` with the
    rotation entries 0, ``d``, ``X``, ``cost_history``, ...) plus the attitude.

    Attributes
    ----------
    q0 : ndarray, shape (4,)
        Initial attitude quaternion.
    Q : ndarray, shape (N, 4)
        Attitude history.
    covariance : ndarray, shape (N, n, n) or None
        Smoothed error-state covariances, where the method carries them (EKF-RTS); SMACK's
        are computed chunk by chunk when the dataset is written (:func:`smoothed_covariance`).
    """

    q0: np.ndarray | None = None
    Q: np.ndarray | None = None
    covariance: np.ndarray | None = None


def _retract(problem, q0, x0, dx0, lam):
    q0n = frames.quat_normalize(_qmul(q0, _qexp(lam * dx0[problem.rot])))
    x0n = x0 + lam * dx0
    x0n[problem.rot] = 0.0
    return q0n, x0n


def solve(problem: QuaternionProblem, q0, x0, d, *, max_iterations=50, rel_tol=1e-9):
    """Iterate SMACK on the quaternion model from ``(q0, x0, d)`` until J' stops falling.

    Parameters
    ----------
    problem : QuaternionProblem
    q0 : ndarray, shape (4,)
        Initial attitude quaternion.
    x0 : ndarray, shape (n,)
        Initial linear states (``rot`` entries ignored).
    d : ndarray, shape (N-1, nd)
        Discrete forcing.
    max_iterations : int
    rel_tol : float
        Converged when an accepted step lowers J' by less than ``rel_tol * J'``.

    Returns
    -------
    QuaternionSolution
    """
    t_start = time.perf_counter()
    q0 = frames.quat_normalize(q0)
    x0 = np.asarray(x0, float).copy()
    x0[problem.rot] = 0.0
    d = np.asarray(d, float).copy()
    Q, X, rho = problem.propagate(q0, x0, d)
    J = problem.cost_at(Q, X, x0, d)
    hist = [J]
    converged, message, it, unresolved = False, "", 0, []
    if not np.isfinite(J):
        return QuaternionSolution(x0=x0, d=d, X=X, cost_history=hist, converged=False,
                                  message="initial cost is not finite (check the initial guess and the "
                                  "measurements)", iterations=0, wall_time_s=time.perf_counter() - t_start,
                                  q0=q0, Q=Q)
    problem.reset_delay_history()
    reindexed = 0
    for it in range(1, max_iterations + 1):
        if problem.update_delay_shifts(X):
            # a delayed channel was re-indexed by whole samples (see smack.solve): go on from
            # the same (q0, x0, d) under the new indexing
            J = problem.cost_at(Q, X, x0, d)
            hist.append(J)
            reindexed += 1
        M0, a0, ck, first, _ = _backward_checkpoints(problem, Q, X, rho, d)
        A = problem.P0_inv + M0
        b = problem.P0_inv @ (x0 - problem.x0_prior) + a0
        dx0 = solve_initial_step(A, b)
        if it == 1:
            unresolved = undetermined_descriptions(A, problem.names)
        _, dd = _forward_chunked(problem, Q, X, rho, d, dx0, ck, first)
        lam, accepted = 1.0, False
        while lam >= 2.0 ** -20:
            q0n, x0n = _retract(problem, q0, x0, dx0, lam)
            dn = d + lam * dd
            Qn, Xn, rhon = problem.propagate(q0n, x0n, dn)
            Jn = problem.cost_at(Qn, Xn, x0n, dn)
            if np.isfinite(Jn) and Jn <= J:
                accepted = True
                break
            lam *= 0.5
        if not accepted:
            q1, x1 = _retract(problem, q0, x0, dx0, 1.0)
            converged = abs(problem.cost(q1, x1, d + dd) - J) <= 1e3 * rel_tol * max(J, 1e-300)
            message = NO_STEP_CONVERGED if converged else NO_STEP_NOT_CONVERGED
            it -= 1
            break
        fall = J - Jn
        q0, x0, d, J, Q, X, rho = q0n, x0n, dn, Jn, Qn, Xn, rhon
        hist.append(J)
        if fall <= rel_tol * max(J, 1e-300):
            if problem.update_delay_shifts(X):
                J = problem.cost_at(Q, X, x0, d)   # converged under the old indexing: go on
                hist.append(J)
                reindexed += 1
                continue
            converged = True
            message = f"converged: J' fell by {fall / max(J, 1e-300):.1e} (relative) in the last iteration"
            break
    else:
        message = ran_out_message(max_iterations, hist, reindexed)
    return QuaternionSolution(q0=q0, x0=x0, d=d, Q=Q, X=X, cost_history=hist, converged=converged,
                              message=message, iterations=it, unresolved=unresolved,
                              wall_time_s=time.perf_counter() - t_start)


def bias_score(problem: QuaternionProblem, sol: QuaternionSolution, channels):
    """:func:`testbed.estimation.smack.bias_score` on the quaternion model: the same score
    test of an unestimated constant bias per channel, from one backward pass of the error
    state augmented with the biases (constant: identity transition, no forcing)."""
    n, nd, N = problem.n, problem.nd, problem.N
    chans = [c for c in channels if c in problem.channels]
    if not chans:
        return []
    cols = [problem.channels.index(c) for c in chans]
    na = n + len(chans)
    rho = np.diff(sol.X[:, problem.rot], axis=0)
    M = a = None
    for k0, k1 in _chunks_backward(N):
        r, H = problem.linearize(sol.Q, sol.X, sl=slice(k0, k1))
        Phi, E = transitions(problem, rho[k0:min(k1, N - 1)], k0)
        Pa = np.zeros((len(Phi), na, na))
        Pa[:, :n, :n] = Phi
        Pa[:, np.arange(n, na), np.arange(n, na)] = 1.0
        Ea = np.zeros((len(E), na, nd))
        Ea[:, :n, :] = E
        Y, yv = bias_augmented_information(H, r, problem.mask[k0:k1], cols)
        M, a, _ = _sweep(problem, (Y, yv, Pa, Ea), sol.d, k0, k1, M, a)
    return bias_statistics(*_with_prior(problem, M, a, sol.x0), n, chans, problem.names)


def smoothed_covariance(problem: QuaternionProblem, sol: QuaternionSolution, consumer=None):
    """Error-state covariance of the smoothed solution, ``P_k = (Lambda_k + M_k)^-1``.

    ``Lambda_k``: forward information filter from ``P0^-1`` and the samples before ``k``
    (prediction through ``x_{k+1} = Phi_k x_k + E_k w``, ``w ~ N(0, Qd_k)``); ``M_k``: backward
    filter (samples from ``k`` on). The rotation block is the covariance of ``dtheta`` (body
    axes, rad^2).

    Memory is O(CHUNK n^2) whatever N when a ``consumer`` is given (as
    :func:`.smack.smoothed_covariance`): the forward filter keeps its information at chunk
    starts and is re-run over each chunk, re-linearized, as the backward filter reaches it.

    Parameters
    ----------
    consumer : callable(k0, k1, P), optional
        Called with each block of covariances ``P`` (k1-k0, n, n), last block first.

    Returns
    -------
    ndarray, shape (N, n, n), or None when a consumer is given
    """
    from . import smack as _smack

    N, n = problem.N, problem.n
    Q, X = sol.Q, sol.X
    rho = np.diff(X[:, problem.rot], axis=0)
    chunks = [(k0, min(N, k0 + _smack.CHUNK)) for k0 in range(0, N, _smack.CHUNK)]

    def forward(k0, k1, Lm, terms, Lam=None):
        """Forward information filter (prior and samples before k) over [k0, k1)."""
        Y, _, Phi, E = terms
        for k in range(k0, k1):
            if Lam is not None:
                Lam[k - k0] = Lm
            if k == N - 1:
                break
            j = k - k0
            A = np.linalg.inv(Phi[j])
            G = A.T @ (Lm + Y[j]) @ A
            GE = G @ E[j]
            S = problem._disc[problem._inv[k]][2] + E[j].T @ GE
            G = G - GE @ np.linalg.solve(S, GE.T)
            Lm = 0.5 * (G + G.T)
        return Lm

    starts, last = {}, None
    Lm = problem.P0_inv.copy()
    for k0, k1 in chunks:
        starts[k0] = Lm
        if k1 < N:
            Lm = forward(k0, k1, Lm, _chunk_terms(problem, Q, X, rho, k0, k1))
        else:
            last = _chunk_terms(problem, Q, X, rho, k0, k1)    # the backward sweep starts with it
    out = np.empty((N, n, n)) if consumer is None else None
    M = None
    for k0, k1 in reversed(chunks):
        terms = last if k1 == N else _chunk_terms(problem, Q, X, rho, k0, k1)
        Y, _, Phi, E = terms
        Lam = np.empty((k1 - k0, n, n))
        forward(k0, k1, starts[k0], terms, Lam)
        for k in range(k1 - 1, k0 - 1, -1):
            j = k - k0
            if M is None:
                M = Y[j].copy()
            else:
                ME = M @ E[j]
                S = problem._disc[problem._inv[k]][2] + E[j].T @ ME
                Mt = M - ME @ np.linalg.solve(S, ME.T)
                M = Y[j] + Phi[j].T @ Mt @ Phi[j]
                M = 0.5 * (M + M.T)
            Lam[j] += M
        P = _smack._robust_inv_batch(Lam)
        if consumer is None:
            out[k0:k1] = P
        else:
            consumer(k0, k1, P)
    return out


def negative_log_likelihood(problem: QuaternionProblem, sol: QuaternionSolution) -> float:
    """Laplace ``-log p(z | Q)`` at a solution, as :func:`.smack.negative_log_likelihood`."""
    rho = np.diff(sol.X[:, problem.rot], axis=0)
    M0, _, _, _, lds = _backward_checkpoints(problem, sol.Q, sol.X, rho, sol.d, gains=False, logdet=True)
    from .smack import _scaled_eig
    lam, _, D = _scaled_eig(problem.P0_inv + M0)
    ld_A = float(np.sum(np.log(np.maximum(lam, 1e-300))) + 2.0 * np.sum(np.log(D)))
    uniq, counts = np.unique(np.round(problem.dts, 12), return_counts=True)
    ld_Q = sum(c * np.linalg.slogdet(problem.model.discretize(u)[1])[1] for u, c in zip(uniq, counts))
    return float(sol.cost_history[-1] + 0.5 * lds + 0.5 * ld_A + 0.5 * ld_Q)


# -- building the problem ---------------------------------------------------------------------
#: Measured pitch beyond which roll and heading have no continuous branch (they jump by
#: 180 deg as pitch passes +-90 deg), so a scale factor of them is not defined. [rad]
SCALED_ANGLE_PITCH_LIMIT = np.radians(80.0)


def _check_scaled_angles(pb, cfg):
    """Refuse a scale factor of roll or heading on a record through the vertical.

    ``measured = (1 + s) true + b`` needs the true angle continuous in time; roll and
    heading jump by 180 deg where pitch passes +-90 deg, and which way the jump is unwrapped
    (+180 or -180) changes ``s true`` by ``2 pi s``. Seen as a jump of the measured angle
    of more than 0.75 pi between samples, or as measured pitch beyond 80 deg.
    """
    for c in ("phi", "psi"):
        if c not in cfg.scale_factor or c not in pb.channels:
            continue
        z = pb.z[:, pb.channels.index(c)]
        z = z[np.isfinite(z)]
        jumps = np.abs(frames.wrap_angle(np.diff(z))) > 0.75 * np.pi
        steep = False
        if "theta" in pb.channels:
            th = pb.z[:, pb.channels.index("theta")]
            steep = bool(np.any(np.abs(th[np.isfinite(th)]) > SCALED_ANGLE_PITCH_LIMIT))
        if jumps.any() or steep:
            raise EstimationConfigError(cfg.source, "parameters.scale_factor", (
                f"a scale factor of {c} is not defined on this record: it passes the vertical (measured "
                f"pitch beyond {np.degrees(SCALED_ANGLE_PITCH_LIMIT):.0f} deg or a 180 deg jump of {c}), where "
                f"roll and heading jump by 180 deg and (1 + s) {c} has no single branch; estimate a bias of {c}, "
                "or a scale factor of theta"))


def build_quaternion_problem(meas: xr.Dataset, config: EstimationConfig,
                             source: str | None = None) -> QuaternionProblem:
    """The :class:`QuaternionProblem` of one record and a config (``attitude`` may be either).

    The data part (channels, SI values, sigmas, known winds, geometry, which translational
    states the fit sees) is :func:`testbed.estimation.problem.build_problem`'s, so both
    models read a file the same way; the full attitude chain is always carried.

    Raises
    ------
    FlightDataError
        As :func:`~testbed.estimation.problem.build_problem`.
    EstimationConfigError
        Time delays of the Euler-angle channels, or a-priori information on attitude states
        (not supported by this model); a scale factor of roll or heading on a record through the vertical
        (:func:`_check_scaled_angles`).
    """
    cfg = config
    src = cfg.source
    bad = [c for c in cfg.delay if c in ("phi", "theta", "psi")]
    if bad:
        raise EstimationConfigError(src, "parameters.delay", "the quaternion attitude model does not "
                                    f"estimate time delays of the Euler-angle channels (got {bad}; they are "
                                    "fitted as one attitude measurement); use attitude = 'euler'")
    att_prior = sorted(s for s in set(cfg.prior_sigma) | set(cfg.prior_mean) if s in _EULER_ATT)
    if att_prior:
        raise EstimationConfigError(src, "prior", f"a-priori information on Euler-model attitude states "
                                    f"{att_prior} has no meaning in the quaternion model; remove it")
    pb = build_problem(meas, cfg.with_(attitude="euler"), source)
    _check_scaled_angles(pb, cfg)
    winds = pb.model.has("wind_n")
    keep = set(pb.model.names[: pb.model.nd]) | set(_EULER_ATT)
    if winds:
        keep |= {"wind_n", "wind_e", "wind_d"}
    lin = build_euler_model(keep, cfg.parameter_names, cfg.forcing)
    names = [EULER_TO_BODY.get(s, s) for s in lin.names]
    model = LinearStateModel(names=names, F=lin.F, forcing_names=[
        {"phi_dddot": "p_ddot", "theta_dddot": "q_ddot", "psi_dddot": "r_ddot"}.get(f, f)
        for f in lin.forcing_names], G=lin.G, q=lin.q, dyn=lin.dyn, const=lin.const)
    n = model.n
    P0_inv = np.zeros((n, n))
    x0_prior = np.zeros(n)
    for s, i in zip(pb.names, range(pb.n)):
        if model.has(s) and pb.P0_inv[i, i] > 0:
            j = model.index(s)
            P0_inv[j, j] = pb.P0_inv[i, i]
            x0_prior[j] = pb.x0_prior[i]
    full = [s for ch in euler_chains(winds) for s in ch]
    dropped = [s for s in full if s not in keep]
    return QuaternionProblem(t=pb.t, model=model, channels=list(pb.channels), z=pb.z, sigma=pb.sigma,
                             wind_input=pb.wind_input, geometry=pb.geometry, P0_inv=P0_inv,
                             x0_prior=x0_prior, dropped=dropped, source=pb.source, raw=pb.raw,
                             # the Euler problem's config: the sensor positions resolved from the file
                             config=cfg.with_(air_data_position=pb.config.air_data_position,
                                              accelerometer_position=pb.config.accelerometer_position),
                             notes=list(pb.notes), record_summary=pb.record_summary, frozen=list(pb.frozen),
                             repeated=list(pb.repeated))


def check_quaternion_observability(problem: QuaternionProblem, q0, x0, d, **kw):
    """The ``--check`` report of the quaternion model at the nominal ``(q0, x0, d)``.

    The information with forcing is ``P0^-1 + M_0`` of :func:`backward_pass`; without it
    (the deterministic trajectory) the same recursion with ``E_k = 0`` (``K_k = 0``:
    ``M_k = Y_k + Phi_k' M_{k+1} Phi_k``). The rotation error ``rx, ry, rz`` (body axes)
    stands for the attitude.
    """
    from .observability import observability_report

    return observability_report(problem, *initial_information(problem, q0, x0, d, deterministic=True), **kw)


def initial_information(problem: QuaternionProblem, q0, x0, d, *, deterministic=False):
    """``P0^-1 + M_0``, the initial-state information at the nominal ``(q0, x0, d)`` (n, n);
    with ``deterministic``, also that of the deterministic trajectory (``E_k = 0``)."""
    Q, X, rho = problem.propagate(q0, x0, d)
    A = problem.P0_inv + _backward_checkpoints(problem, Q, X, rho, d, gains=False)[0]
    if not deterministic:
        return A
    return A, problem.P0_inv + _backward_checkpoints(problem, Q, X, rho, d, gains=False, deterministic=True)[0]


# -- front door -----------------------------------------------------------------------------------
def estimate_quaternion(meas: xr.Dataset, cfg: EstimationConfig, source: str | None = None,
                        check_only: bool = False):
    """Estimate one record with the quaternion attitude model (what ``--attitude quaternion`` runs).

    Parameters
    ----------
    meas : xarray.Dataset
        One measurement record (no ``run`` dim).
    cfg : EstimationConfig
        Any ``attitude``; the method must be ``"smack"``.
    source : str, optional
    check_only : bool
        Only the observability report (``--check``) at the initial guess.

    Returns
    -------
    testbed.estimation.api.EstimateResult
        ``dataset`` per the contract (``attitude = "quaternion"``; phi, theta, psi and
        qw..qz with sigmas), ``problem`` a :class:`QuaternionProblem`, ``solution`` a
        :class:`QuaternionSolution`.
    """
    from .api import EstimateResult, verdict
    from .quaternion_init import initial_guess
    from .quaternion_output import estimate_dataset

    t0 = time.perf_counter()
    if cfg.method not in ("smack", "ekf-rts"):
        raise EstimationConfigError(cfg.source, "method", f"the quaternion attitude model is solved by "
                                    f"'smack' or 'ekf-rts' (one pass), got {cfg.method!r}")
    source = source or str(meas.attrs.get("title", "<dataset>"))
    qp = build_quaternion_problem(meas, cfg, source)
    q0, x0, d, _ = initial_guess(qp)
    if check_only:
        from .api import check_heading

        rep = check_quaternion_observability(qp, q0, x0, d)
        Q, X, _ = qp.propagate(q0, x0, d)
        check_heading(rep, qp, QuaternionSolution(x0=x0, d=d, X=X, cost_history=[], converged=False, message="",
                                                  iterations=0, q0=q0, Q=Q))
        return EstimateResult(None, rep.determined, str(rep), 0, [], cfg, qp, rep, time.perf_counter() - t0)
    t_solve = time.perf_counter()
    if cfg.method == "ekf-rts":
        from .quaternion_ekf import solve_single_pass

        from .ekf_rts import judge_one_pass

        sol = solve_single_pass(qp, q0, x0, d)       # carries its RTS covariance
        judge_one_pass(qp, sol, lambda k: solve(qp, sol.q0, sol.x0, sol.d, max_iterations=k, rel_tol=cfg.rel_tol),
                       rotation=lambda s: frames.rotation_vector_from_quat(
                           _qmul(frames.quat_conjugate(sol.Q), s.Q)))      # body axes, as the error state
    else:
        sol = solve(qp, q0, x0, d, max_iterations=cfg.max_iterations, rel_tol=cfg.rel_tol)
        if cfg.delay:
            sol = refine_delay_shifts(qp, sol, lambda s, x0_: solve(
                qp, s.q0, x0_, s.d, max_iterations=cfg.max_iterations, rel_tol=cfg.rel_tol),
                delay_sigma=lambda s: delay_sigmas(qp, initial_information(qp, s.q0, s.x0, s.d)))
    check_unindexed_delays(qp, sol)                # every method: a long delay off any grid
    solve_time = time.perf_counter() - t_solve
    sol.wall_time_s = time.perf_counter() - t0
    ds = estimate_dataset(qp, sol)
    sol.wall_time_s = time.perf_counter() - t0           # the covariance is computed for the dataset
    ds.attrs["wall_time_s"] = time.perf_counter() - t0
    success, message = verdict(qp, sol, ds, "quaternion")    # the Euler path's goodness of fit too
    return EstimateResult(ds, success, message, sol.iterations, list(sol.cost_history),
                          cfg, qp, sol, time.perf_counter() - t0, {"solve_time_s": solve_time})


# -- error measures ---------------------------------------------------------------------------------
def attitude_error(q_est, q_true):
    """Rotation angle of ``q_est^-1 (x) q_true`` (the attitude error, any attitude). [rad], shape (...)"""
    e = frames.rotation_vector_from_quat(_qmul(frames.quat_conjugate(q_est), q_true))
    return np.linalg.norm(e, axis=-1)


def euler_errors(est_angles, true_angles, *, vertical_deg=80.0):
    """Euler-angle errors (estimate minus truth, wrapped), made meaningful at gimbal lock.

    Parameters
    ----------
    est_angles, true_angles : tuple of 3 ndarray, shape (N,)
        ``(phi, theta, psi)``. [rad]
    vertical_deg : float
        Where ``|theta_true|`` is above this, roll and yaw are not separately defined (an
        attitude error ``e`` moves them by up to ``|e| / cos(theta)``): the returned phi / psi
        errors there are those of the combination the DCM does define (``phi - psi`` nose
        up, ``phi + psi`` nose down, wrapped). At the default 80 deg the magnification
        ``1 / cos(theta)`` is 5.8: beyond it a per-angle roll / yaw number measures the
        parametrization more than the estimate (use :func:`attitude_error` there). [deg]

    Returns
    -------
    ndarray, shape (N, 3)
        Errors of phi, theta, psi. [rad]
    """
    pe, te, se = (np.asarray(a, float) for a in est_angles)
    pt, tt, st = (np.asarray(a, float) for a in true_angles)
    err = np.stack([frames.wrap_angle(pe - pt), te - tt, frames.wrap_angle(se - st)], axis=1)
    vert = np.abs(tt) > np.radians(vertical_deg)
    if vert.any():
        sgn = np.sign(tt[vert])
        # nose up (theta = +90 deg) the DCM fixes phi - psi; nose down phi + psi
        comb = frames.wrap_angle((pe[vert] - sgn * se[vert]) - (pt[vert] - sgn * st[vert]))
        err[vert, 0] = comb
        err[vert, 2] = comb
    return err
