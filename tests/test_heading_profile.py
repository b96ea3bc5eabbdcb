"""The heading's profile likelihood (example 2: only the wind's variation fixes the heading).

Checked against the cost itself, not against the formula that made the sigma: the profile
(every other state re-optimized with the heading pinned) must rise by about 1/2 at the
reported 1-sigma, and the covariance must change only along the profile's direction.
"""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation import estimate, smack
from testbed.estimation.profile import _pinned
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth


@pytest.fixture(scope="module")
def ex2():
    res = estimate(sense(kinematic_truth(), load_suite("example2"), seed=3), example=2)
    assert res.success, res.message
    return res


def test_profile_only_where_heading_is_weak(ex2):
    assert ex2.solution.heading_profile is not None
    # a heading (or position) channel determines the heading: no profile, no widening
    res5 = estimate(sense(kinematic_truth(), load_suite("example5"), seed=3), example=5)
    assert res5.solution.heading_profile is None


def test_reported_sigma_is_where_the_profile_rises_by_one_half(ex2):
    pb, sol = ex2.problem, ex2.solution
    prof = sol.heading_profile
    sigma = float(ex2.dataset["psi_sigma"].values[0])
    # psi0's reported variance is the profile's (the widening is exactly rank one on it)
    assert sigma == pytest.approx(prof.sigma, rel=1e-6)
    J0 = sol.cost_history[-1]
    rise = [_pinned(pb, sol, s * sigma, 1e-8, 40, prof.sigma_gn)[0] - J0 for s in (-1, 1)]
    # a quadratic profile rises by 1/2 at +-1 sigma; the sigma came from +-3 Gauss-Newton
    # sigmas, so this third point tests how quadratic the profile is: allow [0.35, 0.65]
    assert 0.35 < np.mean(rise) < 0.65, rise
    # and the Gauss-Newton sigma understates it: the profile rises far less than 1/2 there
    gn = [_pinned(pb, sol, s * prof.sigma_gn, 1e-8, 40, prof.sigma_gn)[0] - J0 for s in (-1, 1)]
    assert prof.sigma > 1.3 * prof.sigma_gn and np.mean(gn) < 0.35


def test_widening_is_rank_one_along_the_profile(ex2):
    pb, sol = ex2.problem, ex2.solution
    prof = sol.heading_profile
    P_gn = smack.smoothed_covariance(pb, sol.X)
    P = smack.smoothed_covariance(pb, sol.X, widen=prof.widen)
    U = prof.U
    np.testing.assert_allclose(P - P_gn, prof.covariance_gain * U[:, :, None] * U[:, None, :],
                               rtol=1e-9, atol=1e-12)
    assert U[0, pb.names.index("psi")] == pytest.approx(1.0, abs=1e-6)


def test_a_failed_profile_is_said_in_the_file(monkeypatch):
    """If the profile cannot be computed the estimate file says its heading sigma is the
    optimistic Gauss-Newton one (never silently)."""
    from testbed.estimation import api

    monkeypatch.setattr(api, "heading_profile", lambda pb, sol: None)
    res = estimate(sense(kinematic_truth(), load_suite("example2"), seed=3), example=2)
    assert res.success
    assert "Gauss-Newton" in res.dataset.attrs["heading_sigma_note"]
    assert "could not be computed" in res.dataset.attrs["heading_sigma_note"]
    assert "psi_sigma is the Gauss-Newton one" in res.message          # also in the message


@pytest.mark.parametrize("method, attitude", [("smack", "quaternion"), ("iekf-rts", "euler")])
def test_estimates_without_the_profile_say_so(method, attitude):
    """Only SMACK on the Euler model computes the profile. Any other estimate of such a record
    that passes the verdict says its heading sigma is the optimistic Gauss-Newton one (a user:
    quaternion example 2, heading 15.3 deg off with a 3.0 deg sigma, z 5.1, as a plain
    success). On this record both succeed."""
    res = estimate(sense(kinematic_truth(), load_suite("example2"), seed=3), example=2, method=method,
                   attitude=attitude)
    assert res.success, res.message
    note = res.dataset.attrs["heading_sigma_note"]
    assert "psi_sigma is the Gauss-Newton one" in note and "--method smack --attitude euler" in note
    assert note in res.message


def test_a_profile_flat_to_90_degrees_is_not_determined():
    """A profile sigma beyond 90 deg (J' rises by less than a sigma's worth with the heading
    pinned at +-90 deg) is a heading the data do not determine: the verdict says so, naming
    the rises; a profile within 90 deg passes."""
    from testbed.estimation.api import _flat_profile_message
    from testbed.estimation.profile import HeadingProfile

    flat = HeadingProfile(np.radians([-90.0, 90.0]), np.array([0.12, 0.2]), np.array([5, 5]), np.radians(112.0),
                          np.radians(3.0), np.zeros((2, 2)))
    msg = _flat_profile_message(flat)
    assert msg.startswith("not determined: the heading -- pinned at +-90 deg") and "0.12 and 0.2" in msg
    ok = HeadingProfile(np.radians([-9.0, 9.0]), np.array([0.2, 0.25]), np.array([5, 5]), np.radians(13.4),
                        np.radians(3.0), np.zeros((2, 2)))
    assert _flat_profile_message(ok) is None and _flat_profile_message(None) is None


def test_a_profile_read_beyond_twice_its_probes_is_probed_again(ex2, monkeypatch):
    """A profile that rises by 0.02 at +-3 Gauss-Newton sigmas reads as a sigma 15x the probe
    if the quadratic is extrapolated; it is probed again at that sigma (up to three pairs, the
    last at +-90 deg), and the sigma is the last pair's: here the second pair, at 5x the first
    half-width, sees J'_p = 1 - cos(delta) (a 1-rad sigma at the optimum) and stops there."""
    from types import SimpleNamespace

    from testbed.estimation import profile

    sol = ex2.solution
    J0 = float(sol.cost_history[-1])
    calls = []

    def fake_pinned(problem, s, delta, rel_tol, max_iterations, sigma_gn):
        calls.append(delta)
        shape = 0.02 * (delta / (3 * sigma_gn)) ** 2 if len(calls) <= 2 else 1.0 - np.cos(delta)
        return J0 + shape, SimpleNamespace(converged=True, iterations=1, X=s.X)

    monkeypatch.setattr(profile, "_pinned", fake_pinned)
    prof = profile.heading_profile(ex2.problem, sol)
    first, second = abs(calls[0]), abs(calls[2])
    assert second == pytest.approx(min(first / np.sqrt(0.04), np.pi / 2))
    assert prof.deltas[1] == pytest.approx(second)
    assert prof.sigma == pytest.approx(second / np.sqrt(2 * (1 - np.cos(second))))


def test_a_wider_probe_that_fails_keeps_the_last_pair_and_says_so(ex2, monkeypatch):
    """The re-probe's wider pair, the most nonlinear, may not converge: the profile is then the
    last pair that did (it used to be dropped, and the narrow Gauss-Newton sigma passed the
    verdict), with a note that its sigma reads the quadratic beyond twice its probes."""
    from types import SimpleNamespace

    from testbed.estimation import profile

    sol = ex2.solution
    J0 = float(sol.cost_history[-1])
    calls = []

    def fake_pinned(problem, s, delta, rel_tol, max_iterations, sigma_gn):
        calls.append(delta)
        ok = len(calls) <= 2
        return J0 + 0.02 * (delta / (3 * sigma_gn)) ** 2, SimpleNamespace(converged=ok, iterations=1, X=s.X)

    monkeypatch.setattr(profile, "_pinned", fake_pinned)
    prof = profile.heading_profile(ex2.problem, sol)
    assert prof is not None and prof.deltas[1] == pytest.approx(abs(calls[0]))
    assert "did not converge" in prof.note and "beyond 2x its probes" in prof.note


def test_heading_search_finds_plain_smacks_optimum(ex2):
    """The search along the profile (the SMACK method's way on such records) ends where plain
    SMACK does, from the guess and from a start rotated 150 deg along the valley (the
    JSBSim flight's guesses start 50-170 deg off): J' to the stopping rule's reach (the
    valley is flat: a 1e-9 relative fall leaves J' ~1e-8 relative from its minimum), psi0
    within 2 % of its Gauss-Newton sigma."""
    from testbed.estimation.init import initial_guess
    from testbed.estimation.profile import heading_search

    pb = ex2.problem
    ip = pb.names.index("psi")
    x0, d, _ = initial_guess(pb)
    plain = smack.solve(pb, x0, d, max_iterations=500, rel_tol=1e-9)
    assert plain.converged
    sigma_gn = ex2.solution.heading_profile.sigma_gn
    X = pb.propagate(x0, d)
    Xc = X.copy()
    Xc[:, ip] += np.radians(150.0)
    far = pb.retract(X, Xc)
    for start in ((x0, d), (far[0].copy(), pb.forcing_of(far))):
        sol = heading_search(pb, *start, max_iterations=500, rel_tol=1e-9)
        assert sol is not None and sol.converged, getattr(sol, "message", None)
        assert sol.heading_search >= 1
        assert abs(sol.cost_history[-1] - plain.cost_history[-1]) <= 1e-8 * plain.cost_history[-1]
        dpsi = np.angle(np.exp(1j * (sol.x0[ip] - plain.x0[ip])))
        assert abs(dpsi) <= 0.02 * sigma_gn, np.degrees(dpsi)
        # the history is J' falling, one value per iteration as plain SMACK's: the search
        # records its best point so far
        assert np.all(np.diff(sol.cost_history) <= 1e-9 * plain.cost_history[-1])
        assert len(sol.cost_history) == sol.iterations + 1


def test_heading_search_keeps_to_the_iteration_limit(ex2):
    """``max_iterations`` bounds the pinned solves too: a record that needs more ends as
    plain SMACK's would, not converged, with the limit in its message."""
    from testbed.estimation.init import initial_guess
    from testbed.estimation.profile import SEARCH_MIN_BUDGET, heading_search

    pb = ex2.problem
    x0, d, _ = initial_guess(pb)
    # a guess 150 deg off (the wind-aligned guess starts this record near its optimum, where
    # the search ends within the budget): the search then needs more than the budget
    x0 = x0.copy()
    x0[pb.names.index("psi")] += np.radians(150.0)
    sol = heading_search(pb, x0, d, max_iterations=SEARCH_MIN_BUDGET, rel_tol=1e-15)
    assert sol is not None and not sol.converged
    assert sol.iterations <= SEARCH_MIN_BUDGET
    assert sol.message.startswith(smack.RAN_OUT) and f"after {SEARCH_MIN_BUDGET} iterations" in sol.message
    assert heading_search(pb, x0, d, max_iterations=SEARCH_MIN_BUDGET - 1, rel_tol=1e-9) is None


def test_a_search_that_gives_up_is_said_in_the_file(monkeypatch):
    """Where a pinned solve fails past its backtracks, plain SMACK from the guess takes over,
    and the estimate says so with the iterations the search had spent."""
    import dataclasses

    from testbed.estimation import profile

    real = profile._pinned_solve

    def failing(*args, **kwargs):
        J, g, res = real(*args, **kwargs)
        return J, g, dataclasses.replace(res, converged=False, message="made to fail")

    monkeypatch.setattr(profile, "_pinned_solve", failing)
    res = estimate(sense(kinematic_truth(), load_suite("example2"), seed=3), example=2)
    assert res.success and res.solution.heading_search == 0
    assert res.dataset.attrs["heading_search"].startswith("the search along the heading's profile gave up after")
    assert "made to fail" in res.dataset.attrs["heading_search"]
