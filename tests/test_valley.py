"""The heading valley of example 2: the measured curvature of J' and the covariance it widens.

Example 2 has no heading, position or radar channel: only the wind's variation determines
the heading, the residuals are large, and the Gauss-Newton curvature along the valley in
which heading and wind-relative velocity turn together overstates the cost's own (see
``smack.ValleyCurvature``). These tests check the correction against the cost itself, not
against the formula that made it.
"""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation import estimate, smack
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth


@pytest.fixture(scope="module")
def ex2():
    meas = sense(kinematic_truth(), load_suite("example2"), seed=3)
    res = estimate(meas, example=2)
    assert res.success, res.message
    return res


def test_valley_is_measured_only_where_heading_is_weak(ex2):
    assert ex2.solution.valley is not None
    # examples with a heading or position channel have no valley (and no widening)
    meas = sense(kinematic_truth(), load_suite("example5"), seed=3)
    assert estimate(meas, example=5).solution.valley is None


def test_reported_heading_sigma_is_the_profile_half_width(ex2):
    """Along the valley, J' rises by about 1/2 at the reported 1-sigma of psi (the
    likelihood-ratio definition of 1 sigma), and by much less at the Gauss-Newton sigma."""
    pb, sol = ex2.problem, ex2.solution
    v = sol.valley
    ip = pb.names.index("psi")
    J0 = sol.cost_history[-1]
    sigma = float(ex2.dataset["psi_sigma"].values[0])

    def rise(dpsi):
        lam = dpsi / v.dX[0, ip]
        return 0.5 * sum(smack._bent_cost(pb, sol.X, sol.x0, sol.d, v.dx0, v.dd, s * lam) - J0 for s in (1, -1))

    r = rise(sigma)
    # 1/2 for a quadratic profile; the valley flattens toward the minimum and the path is
    # the Gauss-Newton-conditional one (other states not re-optimized: J' at or above the
    # true profile), so allow [0.3, 0.9].
    assert 0.3 < r < 0.9, (r, np.degrees(sigma))
    assert v.ratio > 2.0
    assert rise(sigma / np.sqrt(v.ratio)) < 0.5 * r


def test_widening_is_rank_one_along_the_valley(ex2):
    """The covariance gains exactly ``gain * dX dX'``: the variance of a quantity orthogonal
    (per sample) to the valley's state change is the Gauss-Newton one."""
    pb, sol = ex2.problem, ex2.solution
    P_gn = smack.smoothed_covariance(pb, sol.X)
    P = smack.smoothed_covariance(pb, sol.X, valley=sol.valley)
    U = sol.valley.dX
    np.testing.assert_allclose(P - P_gn, sol.valley.covariance_gain * U[:, :, None] * U[:, None, :],
                               rtol=1e-9, atol=1e-12)
