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
``width`` Gauss-Newton sigmas. Each side is a warm-started solve from the solution moved by
``delta`` along the search's last secant (``profile_direction``; else only its heading turned)
and bent along the valley (:meth:`Problem.retract`): 2-4 iterations.

The covariance of every state is then widened along the profile's direction, the states'
change per unit heading ``U_k = (X_k(+h) - X_k(-h)) / 2h``, so that psi0's variance becomes
``sigma_profile^2``::

    P_k + (sigma_profile^2 - sigma_gn^2) U_k U_k'

(a rank-one change; heading and the states that turn with it widen, the rest keep their
Gauss-Newton sigmas).

The same pinned solves find the optimum (:func:`heading_search`, the SMACK method's iteration
on such problems): Gauss-Newton creeps along the valley, the profile does not. Its slope
comes free with each pinned solve (the pin's force, ``dJ'_p/dpsi0 = -w (psi0 - target)``), and
a safeguarded secant on that slope reaches the profile's minimum in 3-12 pinned solves, from
which plain SMACK polishes. The optimum is the same (it is plain SMACK's stopping rule that
ends it); only the way there is shorter.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .smack import RAN_OUT, ran_out_message, solution_information, solve, solve_initial_step

__all__ = ["HeadingProfile", "heading_profile", "heading_search", "needs_heading_profile"]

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


def _pinned_solve(problem, X, target, weight, rel_tol, max_iterations, check=None, U=None):
    """``(J'_p, slope, solution)``: every state and the forcing re-optimized with the initial
    heading pinned at ``target`` (a stiff a-priori term of information ``weight``), warm from
    the history ``X`` rotated there along the valley (:meth:`Problem.retract`). ``J'_p`` is
    the original J' (no pin term) at the pinned optimum; ``slope`` is ``dJ'_p / dpsi0`` there,
    the pin's force (at the optimum of J' + w (psi0 - target)^2 / 2 the two balance).

    ``U`` (N, n), when given, is the states' change per unit initial heading along the profile
    (the secant through two pinned solutions): the start is ``X`` moved along it, bent by the
    same retraction, instead of ``X`` with only its heading turned -- the other states then
    start near where the pin puts them (a pinned solve from 5 iterations to 2-3)."""
    ip = problem.names.index("psi")
    if U is not None:
        Xc = X + (target - X[0, ip]) * U
    else:
        Xc = X.copy()
        Xc[:, ip] += target - X[0, ip]
    Xr = problem.retract(X, Xc)
    P0 = problem.P0_inv.copy()
    P0[ip, ip] += weight
    prior = problem.x0_prior.copy()
    prior[ip] = target
    pinned = problem.with_prior(P0, prior)
    pinned.freeze_delay_shifts = True     # J' is compared under the solution's indexing
    res = solve(pinned, Xr[0].copy(), problem.forcing_of(Xr), max_iterations=max_iterations, rel_tol=rel_tol,
                check=check)
    return problem.cost_at(res.X, res.x0, res.d), float(-weight * (res.x0[ip] - target)), res


def _pinned(problem, sol, delta, rel_tol, max_iterations, sigma_gn):
    ip = problem.names.index("psi")
    Jp, _, res = _pinned_solve(problem, sol.X, sol.x0[ip] + delta, _PIN / sigma_gn ** 2, rel_tol, max_iterations,
                               U=getattr(sol, "profile_direction", None))
    return Jp, res


#: The heading search (:func:`heading_search`): plain SMACK iterations before it (the fast
#: modes settle, and the Gauss-Newton sigma that scales it is read there) ...
SEARCH_WARM_ITERATIONS = 3
#: ... its first curvature, in Gauss-Newton units (J' along the valley curves 4-20x less than
#: Gauss-Newton's model of it: 87 against 342 /rad^2 at example 2's optimum; these three constants
#: chosen on 24 records, checked on 14 others: docs/estimation.md) ...
SEARCH_FIRST_CURVATURE = 0.1
#: ... its first step limit, in Gauss-Newton sigmas, doubled while steps at the limit keep
#: falling (starts 150 deg from the optimum are common: the guess cannot see the heading) ...
SEARCH_FIRST_STEP = 30.0
#: ... at most this far in one step [rad], halved up to SEARCH_BACKTRACKS times where the pinned
#: solve there fails (a 90-deg step's pinned solve hit the Euler-singularity check) ...
SEARCH_MAX_STEP = np.pi / 4
SEARCH_BACKTRACKS = 3
#: ... its pinned solves' stopping rule (the slope needs a J' to ~1e-4), the most pinned
#: solves, and the predicted fall (relative) below which plain SMACK takes over.
SEARCH_REL_TOL = 1e-7
#: ... the stopping rule of the pinned solve that confirms the end (and of those after it) ...
SEARCH_FINAL_REL_TOL = 1e-11
SEARCH_MAX_POINTS = 20
SEARCH_PINNED_ITERATIONS = 40
#: Fewer iterations allowed than this (``max_iterations``), and plain SMACK is iterated: the
#: search alone takes 12-60.
SEARCH_MIN_BUDGET = 20
SEARCH_STOP_FALL = 1e-7


def _extend(hist, iterations, value):
    """Append one J' per pinned iteration to ``hist``: the best so far, ``value`` at the end."""
    best = min(float(value), hist[-1])
    if iterations <= 0:
        hist[-1] = best
        return
    hist.extend([hist[-1]] * (iterations - 1) + [best])


def heading_search(problem, x0, d, *, max_iterations, rel_tol, check=None, report=None):
    """SMACK from ``(x0, d)`` where only the wind's variation determines the heading: a
    secant search along the heading's profile, then plain SMACK (:func:`.smack.solve`) from
    its best point. Returns the :class:`~.smack.SmackSolution` (``iterations``: every SMACK
    iteration, pinned ones included; ``cost_history``: one J' per iteration as for plain
    SMACK -- plain SMACK's before the search, during it the best J'_p found so far after each
    pinned iteration (a pinned solve's own J' includes its pin), then plain SMACK's), or None where the search
    cannot be made (a pinned solve that does not converge, no heading information, or fewer
    than :data:`SEARCH_MIN_BUDGET` iterations allowed): the caller then iterates plain SMACK
    from ``(x0, d)``. ``max_iterations`` bounds every iteration, pinned ones included. A dict
    ``report`` receives, where None is returned, ``why`` and the iterations ``spent`` before.

    Measured on example 2 (24 records: the default flight's seeds 1-12, the C172 and MD-11
    turns and the tuning turn, seeds 1-4): 870 SMACK iterations in all against 2582 for
    plain SMACK (the C172's 146-461 became 36-51), every J' within 3e-9 relative or lower;
    on 14 others, 440 against 1413 (docs/estimation.md). With the wind-aligned guess
    (:func:`.init.wind_aligned_heading`), the secant warm starts and the end at ``rel_tol``:
    search and profile 935 -> 516 iterations on 20 of those records, 590 -> 349 on the 14.
    """
    ip = problem.names.index("psi")

    def give_up(why, spent):
        if report is not None:
            report.update(why=why, spent=int(spent))
        return None

    if max_iterations < SEARCH_MIN_BUDGET:
        return give_up(f"fewer than {SEARCH_MIN_BUDGET} iterations allowed", 0)
    warm = solve(problem, x0, d, max_iterations=SEARCH_WARM_ITERATIONS, rel_tol=rel_tol, check=check)
    if warm.converged or not np.isfinite(warm.cost_history[-1]) or warm.iterations < SEARCH_WARM_ITERATIONS:
        return warm if warm.converged else give_up("its first plain iterations did not end normally",
                                                   warm.iterations)
    sigma_gn = _gn_sigma_psi0(problem, warm)
    if not np.isfinite(sigma_gn):
        return give_up("the heading has no Gauss-Newton information", warm.iterations)
    weight = _PIN / sigma_gn ** 2
    used = warm.iterations
    psi = float(warm.x0[ip])
    J, g, res = _pinned_solve(problem, warm.X, psi, weight, SEARCH_REL_TOL,
                              min(SEARCH_PINNED_ITERATIONS, max_iterations - used), check)
    used += res.iterations
    if not res.converged or not np.isfinite(J):
        return give_up(f"its first pinned solve did not converge ({res.message})", used)
    hist = list(warm.cost_history)
    _extend(hist, res.iterations, J)
    points = 1
    c = SEARCH_FIRST_CURVATURE / sigma_gn ** 2
    limit = SEARCH_FIRST_STEP * sigma_gn
    best = (J, res)
    bracket = None                  # ((psi, slope), (psi, slope)): slopes of opposite signs
    prev = None                     # (psi, solution) of the pinned solve before the current one

    def secant():
        """The states' change per unit heading between the last two pinned solutions."""
        if prev is None or prev[0] == psi:
            return None
        return (res.X - prev[1].X) / (psi - prev[0])
    tol = SEARCH_REL_TOL
    for _ in range(SEARCH_MAX_POINTS):
        budget = min(SEARCH_PINNED_ITERATIONS, max_iterations - used)
        if budget < 1:
            break
        fall = g * g / (2.0 * c)
        if tol == SEARCH_FINAL_REL_TOL and fall <= min(rel_tol, SEARCH_STOP_FALL) * max(abs(J), 1.0):
            # within what plain SMACK's own stopping rule resolves: its polish is then an
            # iteration or two (stopped at SEARCH_STOP_FALL it crept 9 iterations for 0.1 deg)
            break
        if fall <= SEARCH_STOP_FALL * max(abs(J), 1.0) and tol != SEARCH_FINAL_REL_TOL:
            # the loose solves' slope is good to ~0.05 (a C172 search stopped 17 deg short, its
            # slope +0.013 where the exact one was -0.052): confirm it with a tight solve here
            tol = SEARCH_FINAL_REL_TOL
            Jn, gn, resn = _pinned_solve(problem, res.X, psi, weight, tol, budget, check)
            used += resn.iterations
            _extend(hist, resn.iterations, best[0])
            points += 1
            if not np.isfinite(Jn) or not resn.converged:
                break
            J, g, res = Jn, gn, resn
            if bracket is not None:
                # the bracket's end here takes the confirmed slope (a loose one of the wrong sign
                # kept the secant creeping toward it: 8 tight solves for 0.4 deg); no bracket if
                # both ends now fall the same way
                ends = [(p_, g if p_ == psi else g_) for p_, g_ in bracket]
                bracket = tuple(ends) if np.sign(ends[0][1]) != np.sign(ends[1][1]) else None
            if J < best[0]:
                best = (J, res)
                hist[-1] = min(hist[-1], J)
            continue
        step = -g / c
        at_limit = abs(step) > limit
        target = psi + float(np.clip(step, -limit, limit))
        if bracket is not None:
            (pa, ga), (pb, gb) = bracket
            if not min(pa, pb) < target < max(pa, pb):
                target = pa - ga * (pb - pa) / (gb - ga)     # the secant through the bracket's ends
        for _retry in range(SEARCH_BACKTRACKS + 1):
            Jn, gn, resn = _pinned_solve(problem, res.X, target, weight, tol, budget, check, secant())
            used += resn.iterations
            _extend(hist, resn.iterations, best[0])
            budget = min(SEARCH_PINNED_ITERATIONS, max_iterations - used)
            if (np.isfinite(Jn) and resn.converged) or budget < 1:
                break
            # a long rotation along the valley can start a pinned solve where the Gauss-Newton
            # step fails (seen at 90 deg: the Euler-singularity check fired); half the step
            target = 0.5 * (psi + target)
        if not np.isfinite(Jn) or not (resn.converged or used >= max_iterations):
            return give_up(f"a pinned solve did not converge, its step halved {SEARCH_BACKTRACKS} times "
                           f"({resn.message})", used)
        if not resn.converged:
            points += 1
            break              # out of iterations: the polish below says so
        if bracket is None:
            if np.sign(gn) != np.sign(g):
                bracket = ((psi, g), (target, gn))
        else:
            (pa, ga), (pb, gb) = bracket
            bracket = ((target, gn), (pb, gb)) if np.sign(gn) == np.sign(ga) else ((pa, ga), (target, gn))
        cn = (gn - g) / (target - psi)
        # a concave stretch (J'_p falls faster than any parabola through here): longer steps
        c = cn if cn > 0 else c / 4.0
        if at_limit and np.sign(gn) == np.sign(g) and Jn < J:
            limit = min(2.0 * limit, SEARCH_MAX_STEP)
        prev = (psi, res)
        psi, J, g, res = target, Jn, gn, resn
        if J < best[0]:
            best = (J, res)
            hist[-1] = min(hist[-1], J)
        points += 1
    direction = secant()   # along the profile near its end: the profile's probes start along it
    res = best[1]          # out of points too: plain SMACK goes on from the best of them
    # no iterations left: solve() makes none and says it ran out, with the cost history
    final = solve(problem, res.x0, res.d, max_iterations=max(max_iterations - used, 0), rel_tol=rel_tol,
                  check=check)
    final.iterations += used
    # a search along a flat profile can walk a whole turn (a 30-s record, profile sigma 53 deg:
    # 55 -> 415 deg): the heading is the same, and is put back within half a turn of the guess's
    # (without a heading or bearing channel, psi enters the model through its trigonometric
    # functions only; a constant offset of its chain is a solution of the same forcing)
    turns = np.round((final.x0[ip] - float(x0[ip])) / (2.0 * np.pi))
    if turns and not {"psi", "bearing"} & set(problem.channels):
        final.x0[ip] -= 2.0 * np.pi * turns
        final.X[:, ip] -= 2.0 * np.pi * turns
    final.heading_search = points
    final.profile_direction = direction
    final.cost_history = hist + list(final.cost_history)[1:]
    final.unresolved = warm.unresolved
    if final.message.startswith(RAN_OUT):
        # the last fall of J' itself (the search's history repeats its best value)
        changes = [v for i, v in enumerate(final.cost_history) if i == 0 or v != final.cost_history[i - 1]]
        final.message = ran_out_message(max_iterations, changes, 0)
    return final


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
