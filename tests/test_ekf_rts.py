"""Tests of testbed.estimation.ekf_rts: the paper's EKF + backward (RTS) smoother alternative.

Records are 30 s windows (1 Hz) of the analytic truth inside the turn, sensed with the paper
presets, so each estimate takes well under a second.
"""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation import build_problem, ekf_rts, estimate, example_config, smack
from testbed.estimation.init import initial_guess
from testbed.estimation.measurement import CHANNELS
from testbed.sensors import load_suite, sense

WINDOW = slice(40, 70)  # 30 s at 1 Hz, inside the 180-deg turn (roll-in near 12-24 s)


@pytest.fixture(scope="module")
def truth(flat_truth):
    return flat_truth


def _record(truth, example, seed=1, window=WINDOW):
    return sense(truth, load_suite(f"example{example}"), seed=seed).isel(time=window)


def _sigmas(P):
    return np.sqrt(np.einsum("kii->ki", P))


# -- agreement with SMACK -----------------------------------------------------------------
@pytest.mark.parametrize("example", [1, 2, 3, 4, 5])
def test_iterated_ekf_rts_reaches_the_smack_minimum(truth, example):
    meas = _record(truth, example)
    # example 2 (heading seen only through the known winds) converges slowly in both
    cfg = example_config(example).with_(max_iterations=300)
    rs = estimate(meas, cfg)
    re = estimate(meas, cfg, method="iekf-rts")
    assert rs.success and re.success, (rs.message, re.message)
    Js, Je = rs.cost_history[-1], re.cost_history[-1]
    # Both stop when an iteration lowers J' by < 1e-9 J' (rel_tol); a Gauss-Newton iteration
    # that converges linearly with rate < 0.9 then leaves a gap below ~1e-8 J'. 1e-7 is a
    # margin of 10 on that; a mis-stated R, Q or P0 in the filter moves J' by >> 1e-4.
    assert abs(Je - Js) <= 1e-7 * Js
    # From entry 1 on (after the EKF pass) the history never rises.
    assert np.all(np.diff(re.cost_history[1:]) <= 0)
    # States: a cost gap dJ allows a state offset of ~sqrt(2 dJ) posterior sigmas
    # (sqrt(2e-7 * 150) ~ 5e-3); 2e-2 sigma leaves room, a wrong minimum is >> 1 sigma.
    P = smack.smoothed_covariance(rs.problem, rs.solution.X)
    dev = np.abs(re.solution.X - rs.solution.X) / _sigmas(P)
    assert np.max(dev) < 2e-2, (rs.problem.names[int(np.argmax(dev.max(axis=0)))], dev.max())


def test_covariance_equals_the_smack_two_filter_covariance(truth):
    meas = _record(truth, 4)
    re = estimate(meas, example=4, method="iekf-rts")
    pb, sol = re.problem, re.solution
    Ps = smack.smoothed_covariance(pb, sol.X)
    # The RTS covariance and SMACK's (Lambda_k + M_k)^-1 are two factorizations of the same
    # posterior covariance of the linearized problem; they differ only by the pseudo-prior
    # information 1/(10 s)^2 of the diffuse start (relative ~1e-4 here) and by the
    # linearization point (last-but-one vs final iterate, < 1e-6).
    np.testing.assert_allclose(_sigmas(sol.covariance), _sigmas(Ps), rtol=1e-3)
    ds = re.dataset
    assert ds.attrs["method"] == "iekf-rts" and ds.attrs["converged"] == 1
    assert np.all(np.isfinite(ds["tas_sigma"].values)) and np.all(ds["tas_sigma"].values > 0)


def test_covariance_is_honest_over_seeds(truth):
    """Normalized errors (estimate - truth) / sigma have unit variance over realizations.

    Example 1 (winds estimated): every quantity's uncertainty is in the state covariance.
    (With measured winds as known inputs, examples 2-5, the wind error is not a state and
    tas comes out ~1.5 sigma rms -- a property of the problem, SMACK gives the same.)
    """
    z = {c: [] for c in ("tas", "alpha", "beta", "theta", "north", "h", "wind_n", "wind_e", "wind_d")}
    for seed in range(8):
        res = estimate(_record(truth, 1, seed=seed), example=1, method="iekf-rts")
        assert res.success, res.message
        ds = res.dataset
        tr = truth.interp(time=ds.time)
        for c in z:
            z[c].append(((ds[c] - tr[c]) / ds[f"{c}_sigma"]).values[::10])  # 3 per record
    for c, v in z.items():
        rms = float(np.sqrt(np.mean(np.concatenate(v) ** 2)))
        # 24 values from 8 independent records, correlated within a record (3 per record):
        # effectively 8-24 chi^2 samples, so honest sigmas give an rms in about [0.6, 1.45]
        # (measured 0.73-1.24); a covariance mis-stated by a factor 2 lands near 0.5 or 2.
        assert 0.5 < rms < 1.6, (c, rms)


# -- the filter itself --------------------------------------------------------------------
def test_linear_measurements_single_pass_is_the_exact_minimizer(truth):
    """With linear measurement models the EKF is the Kalman filter and one RTS pass solves J'."""
    ds = truth[["north", "east", "h", "wind_n", "wind_e", "wind_d"]].isel(time=slice(800, 1400, 20))
    rng = np.random.default_rng(5)
    for c in ("north", "east", "h"):
        ds[c] = ds[c] + rng.normal(0.0, 5.0, ds.sizes["time"])
        ds[c].attrs["sigma"] = 5.0
    pb = build_problem(ds, example_config(3).with_(fit=("north", "east", "h")))
    x0, d, _ = initial_guess(pb)
    sm = smack.solve(pb, x0, d, rel_tol=1e-12)
    one = ekf_rts.solve(pb, x0, d, max_iterations=1)
    it = ekf_rts.solve(pb, x0, d, rel_tol=1e-12)
    J = sm.cost_history[-1]
    # the only approximation of the single pass is the diffuse pseudo-prior 1/(10 s)^2: it
    # pulls x0 by ~(sigma_data / (10 s))^2 of its offset from the guess; for the acceleration
    # states (s = 1 m s-2 floor, sigma_data ~0.1) that is ~1e-4, costing ~1e-6..1e-5 of J'
    # (measured 3e-6); 1e-4 bounds it, and the iterated pass removes it (next asserts)
    assert 0 <= one.cost_history[-1] - J <= 1e-4 * J
    assert it.converged and it.iterations <= 4
    assert abs(it.cost_history[-1] - J) <= 1e-10 * J
    # the smoothed states equal the least-squares states (Gauss-Markov), per posterior sigma
    P = smack.smoothed_covariance(pb, sm.X)
    assert np.max(np.abs(it.X - sm.X) / _sigmas(P)) < 1e-4


def test_missing_samples_are_skipped_per_channel(truth):
    meas = _record(truth, 4, window=slice(40, 80)).copy()
    rng = np.random.default_rng(2)
    for c in ("range", "bearing"):
        v = meas[c].values.copy()
        v[np.arange(v.size) % 5 != 0] = np.nan  # radar every 5 s
        meas[c] = (meas[c].dims, v, meas[c].attrs)
    for c in ("phi", "ax"):
        v = meas[c].values.copy()
        v[rng.random(v.size) < 0.3] = np.nan  # random dropouts on one channel at a time
        meas[c] = (meas[c].dims, v, meas[c].attrs)
    re = estimate(meas, example=4, method="iekf-rts")
    rs = estimate(meas, example=4)
    assert re.success, re.message
    assert abs(re.cost_history[-1] - rs.cost_history[-1]) <= 1e-7 * rs.cost_history[-1]
    assert np.isnan(re.dataset["residual_range"].values).sum() == np.isnan(meas["range"].values).sum()


def test_a_priori_information_is_used_not_replaced(truth):
    """States with P0^-1 > 0 keep the problem's prior; the J' minimum includes its term."""
    meas = _record(truth, 5)
    # a pitch prior 0.03 rad (~6 sigma) off the truth (~0.074 rad at t = 40 s), and one on phi
    cfg = example_config(5).with_(prior_sigma={"theta": 0.005, "phi": 0.02}, prior_mean={"theta": 0.1})
    pb = build_problem(meas, cfg)
    x0, d, _ = initial_guess(pb)
    sm = smack.solve(pb, x0, d)
    ek = ekf_rts.solve(pb, x0, d)
    assert sm.converged and ek.converged, (sm.message, ek.message)
    assert abs(ek.cost_history[-1] - sm.cost_history[-1]) <= 1e-7 * sm.cost_history[-1]
    assert pb.cost_terms(ek.X, ek.x0, ek.d)["prior"] > 1.0  # the off-truth pitch prior is felt
    m0, P0 = ekf_rts.diffuse_prior(pb, x0, np.ones(pb.n))
    i, j = pb.names.index("theta"), pb.names.index("phi")
    assert m0[i] == pytest.approx(0.1) and P0[i, i] == pytest.approx(0.005 ** 2)
    assert m0[j] == pytest.approx(0.0) and P0[j, j] == pytest.approx(0.02 ** 2)
    k = pb.names.index("psi")  # diffuse: centred on the guess, sigma = prior_scale * scale
    assert m0[k] == pytest.approx(x0[k]) and P0[k, k] == pytest.approx(ekf_rts.PRIOR_SCALE ** 2)


def test_single_pass_is_worse_or_equal_and_flagged(truth):
    meas = _record(truth, 5)
    pb = build_problem(meas, example_config(5))
    x0, d, _ = initial_guess(pb)
    one = ekf_rts.solve(pb, x0, d, max_iterations=1)
    sm = smack.solve(pb, x0, d)
    assert one.iterations == 1 and one.converged and "single" in one.message
    assert len(one.cost_history) == 2 and one.covariance.shape == (pb.N, pb.n, pb.n)
    assert one.cost_history[-1] >= sm.cost_history[-1] * (1 - 1e-12)
    np.testing.assert_allclose(one.X, pb.propagate(one.x0, one.d), rtol=0, atol=1e-9)


def test_noiseless_record_returns_the_truth(truth):
    chans = ["phi", "theta", "psi", "ax", "ay", "az", "range", "bearing", "h", "wind_n", "wind_e", "wind_d"]
    ds = truth[chans].isel(time=slice(0, None, 20))
    for c in chans[:9]:
        ds[c].attrs["sigma"] = 1e-3 if CHANNELS[c] == "angle" else 0.05
    res = estimate(ds, example=4, method="iekf-rts")
    assert res.success, res.message
    e = res.dataset
    tr = truth.interp(time=e.time)
    # exact samples: what remains is the kinematic-model mismatch of the 1 Hz triple-integrator
    # fit at the tanh roll-in ramps -- the same bounds as SMACK's noiseless test, since both
    # find the same minimum
    assert np.max(np.abs(e.tas - tr.tas)) < 0.2
    assert np.degrees(np.sqrt(np.mean((e.alpha - tr.alpha) ** 2))) < 0.05
    assert np.degrees(np.sqrt(np.mean((e.beta - tr.beta) ** 2))) < 0.05
    assert np.degrees(np.max(np.abs(e.alpha - tr.alpha))) < 0.25


def test_euler_singularity_check_stops_the_iteration(truth):
    pb = build_problem(_record(truth, 4), example_config(4))
    x0, d, _ = initial_guess(pb)
    sol = ekf_rts.solve(pb, x0, d, check=lambda X: "not converged: test check")
    assert not sol.converged and sol.message == "not converged: test check" and sol.iterations == 1


@pytest.mark.parametrize("example", [1, 4, 5])
def test_single_pass_method_is_the_papers_alternative(truth, example):
    """``--method ekf-rts`` is one classical EKF pass and its RTS smoother: its J' can only be
    at or above SMACK's minimum of the same cost, and it is converged exactly when one
    Gauss-Newton step from it moves no state by more than ONE_PASS_MAX_SHIFT of its sigmas
    (``ekf_rts.judge_one_pass``). That judgement is checked against the minimum itself: where
    the pass is accepted SMACK's solution is within that many sigmas of it, where it is not
    (example 5 on this window: measured 9.7 sigmas for the step, J' 301 above the minimum)
    the minimum lies farther than that."""
    meas = _record(truth, example)
    rs = estimate(meas, example=example)
    re = estimate(meas, example=example, method="ekf-rts")
    assert re.iterations == 1 and "one EKF-RTS pass" in re.message
    assert re.dataset.attrs["method"] == "ekf-rts"
    # SMACK stops within rel_tol 1e-9 of its minimum; the pass cannot go below that
    assert re.cost_history[-1] >= rs.cost_history[-1] * (1 - 1e-8)
    limit = ekf_rts.ONE_PASS_MAX_SHIFT
    z_min = np.abs(rs.solution.X - re.solution.X) / _sigmas(re.solution.covariance)
    assert re.success == (re.solution.one_pass_shift <= limit), re.message
    if example in (1, 4):                  # the pass lands at the minimum (0.02-0.03 sigma)
        assert re.success, re.message
        assert "moves no state by more than" in re.message
        assert z_min.max() < limit
    else:
        assert not re.success and "is not at the minimum of its J'" in re.message, re.message
        assert "iekf-rts" in re.message
        assert z_min.max() > limit
        assert re.cost_history[-1] - rs.cost_history[-1] > 10.0
    # the judgement leaves the problem as it found it: the estimate file's J' is the pass's
    assert re.dataset["cost"].values[-1] == pytest.approx(re.cost_history[-1], rel=1e-12)


@pytest.mark.parametrize("example", [4, 5])
def test_single_pass_is_judged_on_the_quaternion_model_too(truth, example):
    """The quaternion model's one pass gets the same judgement; its attitude change is the
    rotation between the two attitudes in body axes. Example 4 lands at the minimum (0.03
    sigmas), example 5 on this window does not (measured 4.1 sigmas, the attitude)."""
    meas = _record(truth, example)
    re = estimate(meas, example=example, method="ekf-rts", attitude="quaternion")
    assert re.success == (re.solution.one_pass_shift <= ekf_rts.ONE_PASS_MAX_SHIFT)
    assert re.success == (example == 4), re.message
    if example == 5:
        rs = estimate(meas, example=example, attitude="quaternion")
        assert rs.success and re.cost_history[-1] - rs.cost_history[-1] > 10.0


def test_single_pass_beyond_the_euler_limit_is_not_converged(truth):
    """Example 5 whose first 40 s are a dropout after one sample (a user's record): the
    pass's pitch reaches 436 deg at t = 0. The pass's own Euler check says so (the method
    used to overwrite it with "one EKF-RTS pass" as converged)."""
    meas = sense(truth, load_suite("example5"), seed=0)
    t = meas.time.values
    cut = meas.isel(time=np.nonzero((t <= t[0]) | (t >= t[0] + 40.0))[0])
    re = estimate(cut, example=5, method="ekf-rts")
    assert not re.success and "singular" in re.message and "pitch reaches" in re.message, re.message
    assert estimate(cut, example=5).success       # SMACK goes across the dropout


def test_a_pass_that_no_step_can_leave_is_not_shown_at_the_minimum(truth):
    """Where the Gauss-Newton steps of the judgement cannot be taken at all (and not because
    the pass is at the minimum), the pass is not converged, with the steps' reason (before:
    no change, "moves no state")."""
    from types import SimpleNamespace

    meas = _record(truth, 1)
    re = estimate(meas, example=1, method="ekf-rts")
    sol = re.solution
    sol.converged, sol.message = True, "one EKF-RTS pass (not iterated)"
    refused = SimpleNamespace(iterations=0, converged=False, message="not converged: test refusal",
                              cost_history=[sol.cost_history[-1]], X=sol.X)
    ekf_rts.judge_one_pass(re.problem, sol, lambda k: refused)
    assert not sol.converged and "no Gauss-Newton step can be taken from it" in sol.message
    assert sol.message.endswith("test refusal")
    at_minimum = SimpleNamespace(iterations=0, converged=True, message=smack.NO_STEP_CONVERGED,
                                 cost_history=[sol.cost_history[-1]], X=sol.X)
    sol.converged, sol.message = True, "one EKF-RTS pass (not iterated)"
    ekf_rts.judge_one_pass(re.problem, sol, lambda k: at_minimum)
    assert sol.converged and sol.one_pass_shift == 0.0
