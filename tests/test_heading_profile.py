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
