"""Tests of testbed.estimation.reference: a generic sparse least-squares solver of the same J'.

The reference starts from the estimator's initial guess, not from SMACK's answer, and shares
nothing with SMACK but ``Problem``; agreement of the two minima is therefore a check of SMACK
(and of EKF-RTS, in test_ekf_rts.py, which is compared with SMACK).
"""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation import build_problem, estimate, example_config, smack
from testbed.estimation.init import initial_guess
from testbed.estimation.reference import ReferenceSystem, solve_reference
from testbed.sensors import load_suite, sense


@pytest.fixture(scope="module")
def truth(flat_truth):
    return flat_truth


def _record(truth, example, seed=1, window=slice(30, 60)):
    return sense(truth, load_suite(f"example{example}"), seed=seed).isel(time=window)


def _parameter_problem(truth, window=slice(40, 48)):
    """A small problem with every kind of appended constant (bias, scale factor, delay)."""
    meas = _record(truth, 2, window=window)
    cfg = example_config(2).with_(bias=("alpha", "beta", "q"), scale_factor=("tas",), delay=("r",))
    return build_problem(meas, cfg)


def test_residuals_are_the_problems_weighted_residuals(truth):
    pb = _parameter_problem(truth, window=slice(40, 60))
    x0, d, _ = initial_guess(pb)
    rs = ReferenceSystem(pb)
    u = rs.to_u(x0, d)
    assert rs.n_u == pb.N * pb.nd + (pb.n - pb.nd) and pb.n > pb.nd
    v = pb.weighted_residuals(x0, d)
    # the two differ only by rounding in propagate vs. the differences of the states
    np.testing.assert_allclose(rs.residuals(u), v, rtol=0, atol=1e-9 * np.max(np.abs(v)))
    x0b, db = rs.to_x0_d(u)
    np.testing.assert_allclose(x0b, x0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(db, d, rtol=0, atol=1e-8 * np.max(np.abs(d)))


def test_analytic_jacobian_matches_finite_differences(truth):
    pb = _parameter_problem(truth)
    x0, d, _ = initial_guess(pb)
    rs = ReferenceSystem(pb)
    u = rs.to_u(x0, d)
    u[rs.col_c] = [0.01, -0.02, 0.001, 0.03, 0.05]  # away from 0: scale factor and delay partials live
    # central differences with h ~ 1e-6 |u|: truncation ~h^2 f''' and rounding ~eps/h, both
    # below 1e-7 of the largest entry; a wrong block (sign, time index, missing term) is O(1)
    assert rs.jacobian_check(u) < 1e-6


@pytest.mark.parametrize("example", [1, 3, 4, pytest.param(2, marks=pytest.mark.slow),
                                     pytest.param(5, marks=pytest.mark.slow)])
def test_smack_minimum_equals_the_generic_least_squares_minimum(truth, example):
    meas = _record(truth, example)
    cfg = example_config(example).with_(rel_tol=1e-12, max_iterations=300)
    res = estimate(meas, cfg)
    assert res.success, res.message
    pb = res.problem
    x0, d, _ = initial_guess(pb)
    xr, dr, J_ref = solve_reference(pb, x0, d)
    J = res.cost_history[-1]
    # the criterion; measured agreement is ~1e-12 (both are converged to rounding)
    assert abs(J - J_ref) <= 1e-6 * J_ref
    # states within 1e-3 posterior sigma: a cost gap dJ allows ~sqrt(2 dJ) sigma of state
    # offset, i.e. 1e-3 sigma at dJ ~ 5e-7 (relative ~5e-9) -- a different minimum is >= 1 sigma
    P = smack.smoothed_covariance(pb, res.solution.X)
    sig = np.sqrt(np.einsum("kii->ki", P))
    dev = np.abs(pb.propagate(xr, dr) - res.solution.X) / sig
    assert np.max(dev) < 1e-3, (pb.names[int(np.argmax(dev.max(axis=0)))], float(dev.max()))
    assert J_ref == pytest.approx(pb.cost(xr, dr), rel=1e-14)


@pytest.mark.parametrize("example", [4, pytest.param(1, marks=pytest.mark.slow),
                                     pytest.param(2, marks=pytest.mark.slow),
                                     pytest.param(3, marks=pytest.mark.slow),
                                     pytest.param(5, marks=pytest.mark.slow)])
def test_sparse_direct_reference_on_the_full_record(truth, example):
    """180 s at 1 Hz: the sparse Levenberg-Marquardt path (too long for a dense Jacobian)."""
    meas = sense(truth, load_suite(f"example{example}"), seed=1)
    res = estimate(meas, example_config(example).with_(rel_tol=1e-12, max_iterations=300))
    assert res.success, res.message
    pb = res.problem
    x0, d, _ = initial_guess(pb)
    _, _, J_ref = solve_reference(pb, x0, d)  # default: sparse-direct at this size
    J = res.cost_history[-1]
    assert abs(J - J_ref) <= 1e-6 * J_ref  # measured <= 1e-12 on all five examples


def test_the_check_can_fail(truth):
    """An unconverged SMACK (one iteration) sits measurably above the reference minimum."""
    pb = build_problem(_record(truth, 5), example_config(5))  # 5: ~10 iterations to converge
    x0, d, _ = initial_guess(pb)
    one = smack.solve(pb, x0, d, max_iterations=1)
    _, _, J_ref = solve_reference(pb, x0, d, tr_solver="sparse-direct")
    assert one.cost_history[-1] - J_ref > 1e-6 * J_ref


def test_dense_and_sparse_direct_solvers_agree(truth):
    pb = build_problem(_record(truth, 4, window=slice(40, 60)), example_config(4))
    x0, d, _ = initial_guess(pb)
    _, _, J_exact = solve_reference(pb, x0, d, tr_solver="exact")
    _, _, J_sparse = solve_reference(pb, x0, d, tr_solver="sparse-direct")
    # two different algorithms converged to 1e-15 tolerances: the same minimum to rounding
    assert J_sparse == pytest.approx(J_exact, rel=1e-10)
