"""The estimate dataset of a quaternion-model solution (same variables as the Euler path's).

Every quantity the model determines is written with ``X_sigma = sqrt(J P_k J')``, ``J`` its
partials with respect to the error state (rotation error ``dtheta`` in body axes) and
``P_k`` the smoothed error-state covariance. The Euler angles come from ``q`` and their
sigmas from ``d(phi, theta, psi) = H dtheta`` (``H = euler_rate_matrix``): near the vertical
the phi / psi sigmas grow as ``1 / cos(theta)`` -- honestly, since those angles are not
defined there -- while ``qw..qz`` and their sigmas (``dq = 1/2 q (x) [0, dtheta]``) stay
regular. ``attitude_error_sigma`` is the 1-sigma of the rotation error about the worst axis.
"""
from __future__ import annotations

import numpy as np
import xarray as xr

from testbed import __version__, frames

from .config import config_to_toml
from .measurement import CHANNELS, channel_value
from .output import OUTPUT_QUANTITIES, time_coordinate
from . import output as _euler_output
from .quaternion import (EULER_TO_BODY, QuaternionKinematics, QuaternionProblem, QuaternionSolution, _quantity_states,
                         smoothed_covariance)
from . import smack as _smack
from .state_models import euler_chains

__all__ = ["estimate_dataset", "quat_jacobian"]

_SI = _euler_output._SI     # SI unit of each channel kind: one table


def quat_jacobian(q):
    """``dq / d dtheta`` (N, 4, 3) for ``q (x) exp(dtheta / 2)``: ``1/2 q (x) [0, dtheta]``."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return 0.5 * np.stack([np.stack([-x, -y, -z], 1), np.stack([w, -z, y], 1),
                           np.stack([z, w, -x], 1), np.stack([-y, x, w], 1)], 1)


def _determined(problem, name, full):
    winds_state = problem.model.has("wind_n")
    if name.startswith("wind") and not winds_state:
        return problem.wind_input is not None
    return _quantity_states(name, full) <= set(problem.names)


def estimate_dataset(problem: QuaternionProblem, sol: QuaternionSolution) -> xr.Dataset:
    """Estimate dataset of a quaternion-model solution (module docstring).

    The covariance is consumed chunk by chunk (:func:`~.quaternion.smoothed_covariance`), or
    taken from ``sol.covariance`` where the method carries its own (EKF-RTS).
    """
    N, n = problem.N, problem.n
    winds_state = problem.model.has("wind_n")
    full = [EULER_TO_BODY.get(s, s) for ch in euler_chains(winds_state) for s in ch]
    names = [q for q in OUTPUT_QUANTITIES if _determined(problem, q, full)]
    idx = {s: i for i, s in enumerate(problem.names)}
    # quaternion, canonical sign qw >= 0
    Qc = sol.Q * np.where(sol.Q[:, :1] < 0, -1.0, 1.0)
    sig = {q: np.full(N, np.nan) for q in names}
    qsig = np.empty((N, 4))
    att_sig = np.empty(N)
    P0 = {}

    at_cg = problem.geometry.at_cg()

    def consume(k0, k1, P):
        """The sigmas of samples [k0, k1) from their covariances (the record's P is never held)."""
        sl = slice(k0, k1)
        wi = None if problem.wind_input is None else problem.wind_input[sl]
        kin = QuaternionKinematics(sol.Q[sl], sol.X[sl], problem.names, wind_input=wi)
        for q in names:
            qv = channel_value(q, kin, at_cg)
            if qv.jac:
                J = np.zeros((k1 - k0, n))
                for s, dd in qv.jac.items():
                    J[:, idx[s]] = dd
                with np.errstate(invalid="ignore"):
                    sig[q][sl] = np.sqrt(np.maximum(np.einsum("ki,kij,kj->k", J, P, J), 0.0))
        Prot = P[:, problem.rot[:, None], problem.rot[None, :]]
        Jq = quat_jacobian(Qc[sl])
        qsig[sl] = np.sqrt(np.maximum(np.einsum("kij,kjl,kil->ki", Jq, Prot, Jq), 0.0))
        att_sig[sl] = np.sqrt(np.linalg.eigvalsh(Prot)[:, -1])
        if k0 == 0:
            P0["P"] = P[0].copy()

    if sol.covariance is not None:          # a method that carries its own (EKF-RTS)
        C = _smack.CHUNK
        for k0 in range(0, N, C):
            consume(k0, min(N, k0 + C), sol.covariance[k0:k0 + C])
    else:
        smoothed_covariance(problem, sol, consumer=consume)
    k = QuaternionKinematics(sol.Q, sol.X, problem.names, wind_input=problem.wind_input)
    long = getattr(_euler_output, "_LONG", {})
    data = {}
    for q in names:
        v = channel_value(q, k, at_cg).val
        if q in ("psi", "bearing", "wind_from", "phi"):
            v = frames.wrap_angle(v)
        unit = _SI[CHANNELS[q]]
        known = q.startswith("wind") and not winds_state
        data[q] = (("time",), v, _euler_output.quantity_attrs(
            q, unit, ("estimated " if not known else "known input: ") + long.get(q, q)))
        data[f"{q}_sigma"] = _euler_output.sigma_variable(q, sig[q], unit, known)
    for i, nm in enumerate(("qw", "qx", "qy", "qz")):
        data[nm] = (("time",), Qc[:, i], {"units": "1", "long_name": f"estimated attitude quaternion "
                                          f"NED to body, {'scalar part' if i == 0 else nm[1]}"})
        data[f"{nm}_sigma"] = (("time",), qsig[:, i], {"units": "1", "long_name": f"1-sigma of {nm}"})
    data["attitude_error_sigma"] = (("time",), att_sig,
                                    {"units": "rad", "long_name": "1-sigma of the attitude error about "
                                     "its worst axis (body rotation vector)"})
    data.update(_euler_output._constants(problem, sol.X, P0["P"]))      # the same constants block
    data.update(_euler_output.residual_variables(problem, problem.predict(sol.Q, sol.X)[0]))
    data["cost"] = _euler_output.cost_variable(sol)
    coords = {"time": time_coordinate(problem),
              "iteration": ("iteration", np.arange(len(sol.cost_history)),
                            {"long_name": "iteration of the estimator (0: the initial guess)"})}
    cfg = problem.config
    attrs = {
        "Conventions": "CF-1.8", "featureType": "trajectory",
        "title": f"estimate ({cfg.method}, quaternion) of: {problem.source}",
        "history": f"testbed.estimation {cfg.method} (quaternion attitude model)",
        "source": f"testbed {__version__} testbed.estimation.quaternion",
        "kind": "estimate", "method": cfg.method, "attitude": "quaternion", "example": int(cfg.example),
        "converged": int(bool(sol.converged)), "iterations": int(sol.iterations), "message": str(sol.message),
        "config": config_to_toml(cfg.with_(attitude="quaternion")), "fitted_channels": " ".join(problem.channels),
        "unobserved_states": " ".join(problem.dropped),
        "weakly_determined": "; ".join(sol.unresolved or []),
        "wall_time_s": float(sol.wall_time_s), "gravity": float(problem.geometry.gravity),
        "earth_model": "flat" if getattr(problem.geometry, "earth", None) is None else "round",
        "measurements_summary": str(getattr(problem, "record_summary", "")),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)
