"""Tests of the heavy-tailed (Student-t) forcing: testbed.estimation.robust and the per-interval
forcing scales every pass reads (smack._intervals, Problem.forcing_whitened)."""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation import build_problem, estimate, example_config, smack
from testbed.estimation.config import EstimationConfigError, config_from_dict, config_to_toml
from testbed.estimation.init import initial_guess
from testbed.estimation.reference import solve_reference
from testbed.estimation.tuning import _head_blocks
from testbed.sensors import load_suite, sense


def _small_problem(truth, example=1, window=slice(30, 60), seed=1):
    meas = sense(truth, load_suite(f"example{example}"), seed=seed).isel(time=window)
    return build_problem(meas, example_config(example))


def _random_scales(pb, seed=0):
    """Chain-constant scales (N-1, nd) on the robust model's grid, as the EM sets them."""
    rng = np.random.default_rng(seed)
    s = np.ones((pb.N - 1, pb.nd))
    for pos in _head_blocks(pb).values():
        s[:, pos] = (2.0 ** rng.integers(-2, 8, pb.N - 1).astype(float))[:, None]
    return s


def test_unit_scales_change_nothing(flat_truth):
    pb = _small_problem(flat_truth)
    x0, d, _ = initial_guess(pb)
    J = pb.cost(x0, d)
    disc0, inv0 = smack._intervals(pb)
    pb.forcing_scale = np.ones((pb.N - 1, pb.nd))
    disc1, inv1 = smack._intervals(pb)
    assert pb.cost(x0, d) == pytest.approx(J, rel=1e-14)
    for k in range(pb.N - 1):
        for a, b in zip(disc0[inv0[k]], disc1[inv1[k]]):
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)


def test_scaled_forcing_cost_matches_its_discretization(flat_truth):
    """The whitened forcing (cost) and the sweep's weight Qd_inv of a scaled interval agree:
    d' Qd_s^-1 d = |C_s^-1 d|^2, and a scale s on every chain divides the forcing term by s."""
    pb = _small_problem(flat_truth)
    x0, d, _ = initial_guess(pb)
    X = pb.propagate(x0, d)
    f0 = pb.cost_terms(X, x0, d)["forcing"]
    pb.forcing_scale = np.full((pb.N - 1, pb.nd), 4.0)
    assert pb.cost_terms(X, x0, d)["forcing"] == pytest.approx(f0 / 4.0, rel=1e-12)
    pb.forcing_scale = _random_scales(pb)
    disc, inv = smack._intervals(pb)
    quad = sum(float(d[k] @ disc[inv[k]][2] @ d[k]) for k in range(pb.N - 1))
    fw = pb.forcing_whitened(d)
    assert 0.5 * float(np.sum(fw * fw)) == pytest.approx(0.5 * quad, rel=1e-10)
    for Phi, Qd, Qd_inv, C_inv in disc:
        np.testing.assert_allclose(Qd @ Qd_inv, np.eye(pb.nd), atol=1e-8)
        np.testing.assert_allclose(C_inv.T @ C_inv, Qd_inv, rtol=1e-10, atol=1e-12 * np.abs(Qd_inv).max())


def test_smack_under_scales_reaches_the_generic_least_squares_minimum(flat_truth):
    """With per-interval scales SMACK still minimizes the same discretized J' as the generic
    sparse solver (the reference reads the scales through the same discretizations)."""
    pb = _small_problem(flat_truth)
    pb.forcing_scale = _random_scales(pb, seed=3)
    x0, d, _ = initial_guess(pb)
    sol = smack.solve(pb, x0, d, max_iterations=300, rel_tol=1e-12)
    assert sol.converged, sol.message
    xr, dr, J_ref = solve_reference(pb, x0, d)
    # the issue's criterion for the Gaussian J' (measured ~1e-12 there)
    assert abs(sol.cost_history[-1] - J_ref) <= 1e-6 * J_ref


def test_student_t_forcing_table_is_read_checked_and_written(tmp_path):
    base = {"channels": {"fit": ["phi", "theta", "psi", "tas"]}}
    assert config_from_dict(base).forcing_dof is None
    cfg = config_from_dict({**base, "forcing_model": {"distribution": "student-t"}})
    assert cfg.forcing_dof == 1.0                    # robust.DEFAULT_DOF
    cfg = config_from_dict({**base, "forcing_model": {"distribution": "student-t", "dof": 3}})
    assert cfg.forcing_dof == 3.0
    import tomllib

    assert config_from_dict(tomllib.loads(config_to_toml(cfg))).forcing_dof == 3.0
    for bad, key in (({"distribution": "cauchy"}, "forcing_model.distribution"),
                     ({"distribution": "gaussian", "dof": 2}, "forcing_model.dof"),
                     ({"distribution": "student-t", "dof": -1}, "forcing_model.dof"),
                     ({"distribution": "student-t", "nu": 2}, "forcing_model.nu")):
        with pytest.raises(EstimationConfigError) as err:
            config_from_dict({**base, "forcing_model": bad})
        assert key in str(err.value)
    with pytest.raises(EstimationConfigError, match="smack"):
        config_from_dict({**base, "method": "ekf-rts", "forcing_model": {"distribution": "student-t"}})
    # an override of the method on the command line is refused too, naming the table
    from testbed.estimation.api import resolve_config

    with pytest.raises(EstimationConfigError, match="forcing_model"):
        resolve_config(example_config(1).with_(forcing_dof=1.0), method="ekf-rts")


@pytest.mark.slow
def test_student_t_forcing_gives_honest_sigmas_at_the_climb_onset():
    """The default flight's climb onset steps the pitch acceleration within a 1-s interval.
    Under the Gaussian forcing the pitch rate was 57 sigmas off there (RMS normalized error
    5.3 over the flight, seed 1); with the Student-t forcing the sigmas widen where the forcing
    bursts. Bounds: measured 1.2-2.1 RMS (examples 1 and 5, seeds 1-3), against 2.6-5.3."""
    from testbed.sim.fly import fly_cached

    truth = fly_cached()                              # the default maneuver, flown by JSBSim
    meas = sense(truth, load_suite("example1"), seed=1)
    out = {}
    for dof in (None, 1.0):
        res = estimate(meas, example_config(1).with_(forcing_dof=dof))
        assert res.success, res.message
        ds = res.dataset
        t = ds.time.values
        z = (ds["q"].values - np.interp(t, truth.time.values, truth["q"].values)) / ds["q_sigma"].values
        out[dof] = float(np.sqrt(np.mean(z ** 2)))
    assert out[None] > 4.0                            # the defect this model is for (measured 5.27)
    assert out[1.0] < 2.5                             # measured 1.58
    assert ds.attrs["forcing_model"].startswith("student-t")
    assert "settled" in ds.attrs["forcing_em"]
    theta_scale = ds["forcing_scale_theta"].values
    onset = (t >= 13) & (t <= 19)
    # the pitch chain's scale bursts at the onset and stays near 1 (or below) in the steady turn
    assert np.nanmax(theta_scale[onset]) >= 8.0
    assert np.nanmedian(theta_scale[(t > 60) & (t < 120)]) <= 1.0


def _meas(seed=2):
    from testbed.synthetic import kinematic_truth

    return sense(kinematic_truth(), load_suite("example1"), seed=seed)


def test_student_t_is_refused_where_only_the_wind_sees_the_heading():
    """Example 2 (no heading, position or radar channel): the bursts absorbed the wind's
    variation that determines the heading (a C172's 75 deg off at a sigma of 4 deg, passing)."""
    from testbed.synthetic import kinematic_truth

    meas = sense(kinematic_truth(), load_suite("example2"), seed=1)
    with pytest.raises(EstimationConfigError, match=r"forcing_model.distribution: the Student-t forcing is refused "
                                                    r"where only the wind's variation determines the heading"):
        estimate(meas, example_config(2).with_(forcing_dof=1.0))


def test_student_t_says_when_the_gaussian_fit_fails():
    """Sigmas stated a third of the noise: the Gaussian fit fails (2J'/m ~ 9). Under the
    Student-t the estimate says so (an F-16 record's bursts carried a failed Gaussian fit:
    honest on example 5, alpha 3.4 sigmas off RMS on example 3), whatever its own verdict."""
    meas = _meas()
    cfg = example_config(1)
    small = {c: float(meas[c].attrs["sigma"]) / 3.0 for c in cfg.fit}
    res = estimate(meas, cfg.with_(measurement_sigma=small, forcing_dof=1.0))
    assert "under the configured forcing weights the fit fails (2J'/m = " in res.message, res.message


def test_student_t_records_what_it_did():
    meas = _meas()
    # settled at once (a huge nu is the Gaussian): still recorded as the Student-t, scales 1
    res = estimate(meas, example_config(1).with_(forcing_dof=1e9))
    assert res.success and res.dataset.attrs["forcing_model"].startswith("student-t")
    assert np.all(res.dataset["forcing_scale_theta"].values[:-1] == 1.0)
    # the Gaussian start did not converge: said, not dropped
    res = estimate(meas, example_config(1).with_(forcing_dof=1.0, max_iterations=1))
    assert not res.success and "the Student-t forcing was not applied" in res.message
    assert "not applied" in res.dataset.attrs["forcing_model"]
    # where the forcing burst is named (the bursts absorb what the fit checks would see)
    res = estimate(meas, example_config(1).with_(forcing_dof=1.0))
    import re

    assert res.success and re.search(r"the Student-t forcing burst \(Q multiplied by 16 or more\) in \w+ \(Q x up "
                                     r"to [\d.e+]+\) at [\d.]+-[\d.]+", res.message), res.message
    assert "[forcing_model]" not in res.message          # not advised to the one who asked for it


def test_a_long_record_is_refused_before_the_solve():
    from testbed.estimation.tuning import MAX_TUNING_SAMPLES
    from testbed.synthetic import kinematic_truth

    tr = kinematic_truth(duration=(MAX_TUNING_SAMPLES + 10) / 100.0, rate=100.0)
    meas = tr[list(example_config(1).fit)]               # the truth itself as a 100 Hz record
    for c in meas.data_vars:
        meas[c].attrs["sigma"] = 0.01
    with pytest.raises(EstimationConfigError, match=r"forcing_model.distribution: .*a record of \d+ samples"):
        estimate(meas, example_config(1).with_(forcing_dof=1.0))
