"""The smoothed covariance from the solver's last backward filter equals the recomputed one."""
from __future__ import annotations

import numpy as np

from testbed.estimation import estimate, smack
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth


def test_reused_backward_filter_gives_the_recomputed_covariance():
    res = estimate(sense(kinematic_truth(), load_suite("example1"), seed=5), example=1)
    pb, sol = res.problem, res.solution
    assert sol.backward_info is not None
    P_reused = smack.smoothed_covariance(pb, sol.X, backward=sol.backward_info)
    P_fresh = smack.smoothed_covariance(pb, sol.X)
    # The reused filter is linearized at the last nominal, one converged step (J' falls by
    # < 1e-9 relative) from X; measured: sigmas agree to 1.1e-4 at worst. A linearized
    # sigma means nothing finer than ~1 %, so 1e-3 is the tolerance.
    sd_r = np.sqrt(np.einsum("kii->ki", P_reused))
    sd_f = np.sqrt(np.einsum("kii->ki", P_fresh))
    np.testing.assert_allclose(sd_r, sd_f, rtol=1e-3)


def test_forward_propagated_covariance_equals_the_two_filter_form():
    """P_{k+1} = A_k P_k A_k' + E S_k^-1 E' from P_0 (smack._forward_covariance) is the
    two-filter (Lambda_k + M_k)^-1 at the same linearization: the same Gaussian, so equal to
    rounding. Example 2 carries constants (alpha/beta biases, tas scale factor)."""
    for ex in (1, 2):
        res = estimate(sense(kinematic_truth(), load_suite(f"example{ex}"), seed=3), example=ex)
        pb, sol = res.problem, res.solution
        assert len(sol.backward_info) == 4
        disc, inv = smack._intervals(pb)
        P_fwd = smack._forward_covariance(pb, disc, inv, *sol.backward_info)
        assert P_fwd is not None
        P_two = smack.smoothed_covariance(pb, sol.X, backward=sol.backward_info[:2])
        # measured 1e-15 (example 1) to 1e-11 (example 2, whose heading is weakly determined);
        # 1e-8 is far below anything a sigma means and far above rounding
        np.testing.assert_allclose(P_fwd, P_two, rtol=0, atol=1e-8 * np.max(np.abs(P_two)))
        np.testing.assert_allclose(smack.smoothed_covariance(pb, sol.X, backward=sol.backward_info), P_fwd,
                                   rtol=0, atol=0)


def test_forward_covariance_refuses_an_ill_conditioned_start(monkeypatch):
    """An undetermined direction of P0^-1 + M_0 would spread its huge variance's rounding into
    every state: the forward propagation declines (None) and the two-filter form is used."""
    res = estimate(sense(kinematic_truth(), load_suite("example1"), seed=3), example=1)
    pb, sol = res.problem, res.solution
    Y, M, S, K = sol.backward_info
    disc, inv = smack._intervals(pb)
    M_bad = M.copy()
    M_bad[0] = 0.0                       # with P0^-1 = 0: nothing determines the initial state
    assert not np.any(pb.P0_inv)
    assert smack._forward_covariance(pb, disc, inv, Y, M_bad, S, K) is None
    monkeypatch.setattr(smack, "FORWARD_COVARIANCE_MAX_COND", 1.0)
    P = smack.smoothed_covariance(pb, sol.X, backward=sol.backward_info)
    np.testing.assert_allclose(P, smack.smoothed_covariance(pb, sol.X, backward=sol.backward_info[:2]),
                               rtol=0, atol=0)
