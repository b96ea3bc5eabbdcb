"""Profile likelihood of the heading where only the wind's variation determines it.

Without a heading, position or radar channel (paper example 2) the heading is seen only
through the wind's variation along the flight: J' has a long, curved, nearly flat valley
in which heading, the wind-relative velocity and the wind history turn together. The
Gauss-Newton covariance describes J' by its quadratic model at the optimum, which along
that valley is several times too curved (its sigma was 3 deg where the estimates spread by
15 deg from seed to seed on the default flight). The honest 1-sigma of a parameter in a
non-quadratic likelihood is its profile's: fix the initial heading at ``psi0* + delta``,
re-optimize every other state and the forcing (the same SMACK iteration, the heading pinned
by a stiff a-priori term), and read how much J' rose::

    J'_p(delta) = min { J'(x0, d) : psi0 = psi0* + delta },
    sigma_profile = h / sqrt(J'_p(+h) - J'_min + J'_p(-h) - J'_min)

(the symmetric second difference; a quadratic profile rises by 1/2 at +-1 sigma). ``h`` is
``width`` Gauss-Newton sigmas. Each side is a warm-started solve from the solution rotated
by ``delta`` along the valley (:meth:`Problem.retract`), a handful of iterations.

The covariance of every state is then widened along the profile's direction, the states'
change per unit heading ``U_k = (X_k(+h) - X_k(-h)) / 2h``, so that psi0's variance becomes
``sigma_profile^2``::

    P_k + (sigma_profile^2 - sigma_gn^2) U_k U_k'

(a rank-one change; heading and the states that turn with it widen, the rest keep their
Gauss-Newton sigmas).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .smack import solution_information, solve, solve_initial_step

__all__ = ["HeadingProfile", "heading_profile", "needs_heading_profile"]

#: Stiffness of the pin on psi0 relative to its Gauss-Newton information: the pinned psi0
#: then sits within ~1e-8 of its Gauss-Newton sigma of the target (the Jacobi-scaled
#: initial-state solve keeps a pin this stiff well conditioned).
_PIN = 1e8

#: A profile sigma more than this many probe half-widths is probed again at that sigma (up to
#: MAX_PROBES pairs, the last at +-90 deg): the quadratic through +-h is trusted to 2 h (a
#: C172 record probed again at 1.9 h rose by 0.46-0.54, a quadratic's 0.5).
REPROBE_RATIO = 2.0
MAX_PROBES = 3

#: A heading profile sigma beyond this is a heading the data do not determine. [rad]
UNDETERMINED_SIGMA = np.pi / 2


@dataclass
class HeadingProfile:
    """The heading's profile likelihood at a converged solution.

    Attributes
    ----------
    deltas : ndarray, shape (2,)
        Heading offsets ``-h, +h`` from the optimum. [rad]
    rise : ndarray, shape (2,)
        ``J'_p(delta) - J'_min`` at each.
    iterations : ndarray, shape (2,)
        SMACK iterations of each pinned solve.
    sigma : float
        Profile 1-sigma of the initial heading. [rad]
    sigma_gn : float
        Gauss-Newton 1-sigma of the initial heading. [rad]
    U : ndarray, shape (N, n)
        States' change per unit initial heading along the profile. [state unit / rad]
    """

    deltas: np.ndarray
    rise: np.ndarray
    iterations: np.ndarray
    sigma: float
    sigma_gn: float
    U: np.ndarray
    #: Set where the sigma reads the quadratic beyond REPROBE_RATIO probe widths because the
    #: wider pair did not converge (the estimate file says so).
    note: str = ""

    @property
    def covariance_gain(self) -> float:
        """``sigma^2 - sigma_gn^2`` (>= 0): the variance added along ``U``. [rad^2]"""
        return max(self.sigma ** 2 - self.sigma_gn ** 2, 0.0)

    @property
    def widen(self):
        """The ``(U, gain)`` pair of :func:`~.smack.smoothed_covariance`."""
        return (self.U, self.covariance_gain)


def needs_heading_profile(problem) -> bool:
    """True where only the wind's variation determines the heading (no heading, position or
    radar channel; heading and horizontal velocity are states)."""
    return bool(getattr(problem, "has_heading_retraction", False))


def _gn_sigma_psi0(problem, sol) -> float:
    ip = problem.names.index("psi")
    e = np.zeros(problem.n)
    e[ip] = 1.0
    var = -solve_initial_step(solution_information(problem, sol), e)[ip]     # (A^+ e)_psi
    return float(np.sqrt(var)) if var > 0 else float("inf")


def _pinned(problem, sol, delta, rel_tol, max_iterations, sigma_gn):
    ip = problem.names.index("psi")
    Xc = sol.X.copy()
    Xc[:, ip] += delta
    Xr = problem.retract(sol.X, Xc)
    P0 = problem.P0_inv.copy()
    P0[ip, ip] += _PIN / sigma_gn ** 2
    prior = problem.x0_prior.copy()
    prior[ip] = sol.x0[ip] + delta
    pinned = problem.with_prior(P0, prior)
    pinned.freeze_delay_shifts = True     # J' is compared under the solution's indexing
    res = solve(pinned, Xr[0].copy(), problem.forcing_of(Xr), max_iterations=max_iterations, rel_tol=rel_tol)
    # the profile value is the original J' (no pin term) at the pinned optimum
    return problem.cost(res.x0, res.d), res


def heading_profile(problem, sol, *, width=3.0, rel_tol=1e-8, max_iterations=40):
    """The :class:`HeadingProfile` at a converged SMACK solution (None if psi is not a state
    or its Gauss-Newton information is zero, or the first pinned pair does not converge; where
    a wider pair does not, the last pair that did, with its ``note``).

    Parameters
    ----------
    problem : Problem
    sol : SmackSolution
        Converged.
    width : float
        Half-width ``h`` of the profile's second difference, in Gauss-Newton sigmas.
    rel_tol, max_iterations :
        Stopping rule of the two pinned solves (a rise of order 0.1-1 needs J' to about
        1e-5, i.e. 1e-8 relative).
    """
    if "psi" not in problem.names or not sol.converged:
        return None
    sigma_gn = _gn_sigma_psi0(problem, sol)
    if not np.isfinite(sigma_gn):
        return None
    h = min(width * sigma_gn, np.pi / 2)
    J0 = float(sol.cost_history[-1])
    found = None
    for probe in range(MAX_PROBES):
        rise, its, Xs = [], [], []
        for delta in (-h, h):
            Jp, res = _pinned(problem, sol, delta, rel_tol, max_iterations, sigma_gn)
            if not res.converged or not np.isfinite(Jp):
                # a wider pair that does not converge keeps the last pair that did (none: None),
                # marked: its sigma is read beyond twice its probes
                if found is not None:
                    found.note = (f"the heading's profile sigma ({np.degrees(found.sigma):.3g} deg) reads the profile "
                                  f"beyond {REPROBE_RATIO:g}x its probes (+-{np.degrees(found.deltas[1]):.3g} deg): "
                                  f"the wider probe at +-{np.degrees(h):.3g} deg did not converge; the heading may be "
                                  "less determined than that")
                return found
            rise.append(max(Jp - J0, 0.0))
            its.append(res.iterations)
            Xs.append(res.X)
        total = rise[0] + rise[1]
        # a flat profile (no rise at all) leaves the heading undetermined: 100x Gauss-Newton
        sigma = h / np.sqrt(total) if total > 0 else 100.0 * sigma_gn
        found = HeadingProfile(np.array([-h, h]), np.array(rise), np.array(its), float(sigma), sigma_gn,
                               (Xs[1] - Xs[0]) / (2.0 * h))
        if not sigma > REPROBE_RATIO * h or h >= np.pi / 2:
            break
        if probe == MAX_PROBES - 1:
            # out of probes with the sigma still read beyond twice them: said, as for a failed probe
            found.note = (f"the heading's profile sigma ({np.degrees(sigma):.3g} deg) reads the profile beyond "
                          f"{REPROBE_RATIO:g}x its probes (+-{np.degrees(h):.3g} deg) after {MAX_PROBES} pairs; the "
                          "heading may be less determined than that")
        # the quadratic read beyond twice its probes: probe again at the sigma it gives (a C172
        # record rose by 0.11-0.16 at +-9.5 deg, read as 18-27 deg; its estimates were 35-140 off)
        h = min(sigma, np.pi / 2)
    return found
