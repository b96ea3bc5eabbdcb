"""Tests of testbed.estimation (SMACK): models, discretization, the iteration, outputs, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from scipy.linalg import expm
from scipy.optimize import least_squares

from testbed.errors import FlightDataError
from testbed.estimation import (EstimationConfig, EstimationConfigError, build_problem, config_to_toml,
                                estimate, example_config, load_config)
from testbed.estimation import api, smack
from testbed.estimation.config import config_from_dict
from testbed.estimation.init import initial_guess
from testbed.estimation.measurement import CHANNELS
from testbed.metrics import table2_over_seeds
from testbed.estimation.state_models import build_euler_model
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth


@pytest.fixture(scope="module")
def truth():
    return kinematic_truth()


@pytest.fixture(scope="module")
def meas1(truth):
    return sense(truth, load_suite("example1"), seed=7)


def _noiseless(truth, channels, sigma=None, step=20):
    """1 Hz exact samples of ``channels`` with a sigma attribute (weights only, no noise)."""
    ds = truth[list(channels)].isel(time=slice(0, None, step))
    sig = sigma or {c: 1e-3 if CHANNELS[c] in ("angle", "angular_rate") else 0.05 for c in channels}
    for c in channels:
        ds[c].attrs["sigma"] = sig.get(c, 0.05) if isinstance(sig, dict) else sig
    return ds


# -- state model --------------------------------------------------------------------------
def test_discretization_matches_closed_form_triple_integrator():
    model = build_euler_model({"phi", "phi_dot", "phi_ddot"}, [], {"phi": 2.0})
    dt = 0.7
    Phi, Qd, Qd_inv, Ci = model.discretize(dt)
    np.testing.assert_allclose(Phi, [[1, dt, dt ** 2 / 2], [0, 1, dt], [0, 0, 1]], atol=1e-14)
    # controllability Gramian of x''' = w, intensity q (hand-integrated)
    q = 2.0
    G = q * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6], [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                      [dt ** 3 / 6, dt ** 2 / 2, dt]])
    np.testing.assert_allclose(Qd, G, rtol=1e-12)
    np.testing.assert_allclose(Qd_inv @ Qd, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(Ci @ Qd @ Ci.T, np.eye(3), atol=1e-10)


def test_propagate_equals_the_recursion_with_irregular_steps():
    keep = {"phi", "phi_dot", "phi_ddot", "h_dot", "h_ddot", "wind_n"}
    model = build_euler_model(keep, ["tas_bias"], {"phi": 1.0, "h": 1.0, "wind_n": 1.0})
    rng = np.random.default_rng(1)
    dts = rng.uniform(0.2, 1.5, 40)
    x0 = rng.normal(size=model.n)
    d = rng.normal(size=(40, model.nd))
    X = model.propagate(x0, d, dts)
    x = x0.copy()
    for k, dt in enumerate(dts):
        x = expm(model.F * dt) @ x
        x[:model.nd] += d[k]
        np.testing.assert_allclose(X[k + 1], x, rtol=1e-12, atol=1e-12)


# -- measurement model -------------------------------------------------------------------
@pytest.mark.parametrize("earth", ["flat", "round"])
def test_jacobians_match_finite_differences(truth, earth):
    chans = [c for c in CHANNELS if c in truth and not c.startswith("wind")]
    ds = _noiseless(truth, chans + ["wind_n", "wind_e", "wind_d", "wind_speed", "wind_from"])
    ds.attrs.update(origin_lat=37.0, origin_alt=100.0, source="hand-made")
    cfg = EstimationConfig(fit=tuple(chans) + ("wind_speed", "wind_from"), bias=("alpha",),
                           scale_factor=("tas", "psi"), delay=("ax", "tas", "r"),
                           air_data_position=(5.0, 0.5, -0.3), accelerometer_position=(1.0, -0.5, 0.4),
                           earth_model=earth)
    pb = build_problem(ds, cfg)
    assert (pb.geometry.earth is None) == (earth == "flat")
    _, _, X = initial_guess(pb)
    X = X + np.random.default_rng(0).normal(0, 0.01, X.shape)
    for nm, v in (("ax_delay", 0.3), ("tas_delay", -0.2), ("r_delay", 0.1), ("tas_scale_factor", 0.02)):
        X[:, pb.names.index(nm)] = v
    sl = slice(3, 9)
    _, H = pb.predict(X, sl, jacobian=True)
    for j in range(pb.n):
        h = 1e-6 * max(1.0, np.abs(X[sl, j]).max())
        Xp, Xm = X.copy(), X.copy()
        Xp[:, j] += h
        Xm[:, j] -= h
        fd = (pb.predict(Xp, sl)[0] - pb.predict(Xm, sl)[0]) / (2 * h)
        # central differences: truncation ~h^2 |h'''| and rounding ~1e-16 |y| / h: 1e-6 is ample
        np.testing.assert_allclose(H[:, :, j], fd, rtol=1e-6, atol=1e-6 * (1 + np.abs(fd).max()),
                                   err_msg=pb.names[j])


def _truth_states(tr):
    """Euler-model state history of a truth record (derivatives by 5-point differences)."""
    t = tr["time"].values
    h = float(np.median(np.diff(t)))

    def d5(y):
        out = np.gradient(y, t)
        out[2:-2] = (y[:-4] - 8 * y[1:-3] + 8 * y[3:-1] - y[4:]) / (12 * h)
        return out
    cols = {"phi": tr.phi.values, "theta": tr.theta.values, "psi": np.unwrap(tr.psi.values),
            "north": tr.north.values, "east": tr.east.values, "h": tr.h.values,
            "north_dot": tr.vn.values, "east_dot": tr.ve.values, "h_dot": -tr.vd.values}
    for a in ("north", "east", "h"):
        cols[f"{a}_ddot"] = d5(cols[f"{a}_dot"])
    names = list(cols)
    return np.stack([cols[k] for k in names], 1), names


def test_round_earth_specific_force_reproduces_jsbsim_truth():
    """With the Coriolis term, the tilt of the vertical and normal gravity the model
    reproduces JSBSim's accelerometers (tests/test_truth.py: 5e-4 m/s2 with a fitted g);
    the flat relation with the file's g leaves ~0.04 m/s2 (docs/truth.md)."""
    from testbed.estimation.measurement import EarthModel, EulerKinematics, Geometry, channel_value
    from testbed.sim.fly import fly_cached
    tr = fly_cached()
    X, names = _truth_states(tr)
    f = np.stack([tr[c].values for c in ("ax", "ay", "az")], 1)
    em = EarthModel.at_site(np.radians(tr.attrs["origin_lat"]), tr.attrs["origin_alt"])
    sl = slice(4, -4)
    rms = {}
    for label, geo in (("round", Geometry(gravity=tr.attrs["gravity"], earth=em)),
                       ("flat", Geometry(gravity=tr.attrs["gravity"]))):
        k = EulerKinematics(X, names, wind_input=np.zeros((len(X), 3)))  # fresh: primitives are memoized
        model = np.stack([channel_value(c, k, geo).val for c in ("ax", "ay", "az")], 1)
        rms[label] = np.sqrt(np.mean((model - f)[sl] ** 2, axis=0))
    # round: measured 5e-4/2e-4/1.7e-3 (az: the free-air formula vs JSBSim's gravity model,
    # and the 5-point derivative at the pilot's steps); 0.003 is 1/30 of the 0.01 g noise
    assert np.all(rms["round"] < 0.003), rms
    # flat: the documented 0.035/0.040/0.015 m/s2 RMS
    assert np.all(rms["flat"][:2] > 0.02) and np.all(rms["flat"] > 5 * rms["round"]), rms
    # normal gravity: WGS-84 at 37 deg, sea level 9.7991 m/s2 (Somigliana), -3.09e-6 s-2 per m
    g0, dg = em.gravity(0.0)
    assert abs(g0 - 9.7991) < 1e-3 and abs(dg + 3.086e-6) < 0.02e-6
    # Earth rate in site axes: 7.292e-5 rad/s, tilted by the latitude
    np.testing.assert_allclose(em.omega_ned, 7.292115e-5 * np.array([np.cos(np.radians(37)), 0,
                                                                     -np.sin(np.radians(37))]))


def test_round_earth_gyros_read_jsbsims_inertial_rates():
    """A gyro reads the rate relative to inertial space. On the rotating Earth the model adds
    the Earth's rotation in body axes (L Omega_ned) to the site-frame rates; the sensor models
    read JSBSim's p_inertial ... (up to 7.3e-5 rad/s from p). The model's term equals the
    truth's p_inertial - p to rounding, on the flat model it is absent."""
    from testbed.estimation.measurement import EarthModel, EulerKinematics, Geometry, channel_value
    from testbed.sensors import ChannelSpec, SensorSuite, sense
    from testbed.sim.fly import fly_cached
    tr = fly_cached()
    X, names = _truth_states(tr)
    em = EarthModel.at_site(np.radians(tr.attrs["origin_lat"]), tr.attrs["origin_alt"])
    for c in ("p", "q", "r"):
        rates = [channel_value(c, EulerKinematics(X, names, wind_input=np.zeros((len(X), 3))), geo).val
                 for geo in (Geometry(earth=em), Geometry())]
        earth_term = tr[f"{c}_inertial"].values - tr[c].values
        assert np.max(np.abs(earth_term)) > 4e-5                      # the Earth rate is there
        np.testing.assert_allclose(rates[0] - rates[1], earth_term, rtol=0, atol=1e-12)
    meas = sense(tr, SensorSuite(channels=tuple(ChannelSpec(c) for c in ("p", "q", "r"))))
    for c in ("p", "q", "r"):
        np.testing.assert_array_equal(meas[c].values, tr[f"{c}_inertial"].sel(time=meas.time).values)


def test_a_moved_radar_site_keeps_the_vertical_of_the_tangent_point():
    """A sensors file's moved site makes the record's positions relative to it; the vertical's
    tilt is the aircraft's from the frame's tangent point (radar_site_* attributes). Without
    that, noiseless example 5 with the site moved 50 km had roll / pitch mean errors of -0.145 /
    -0.051 deg (sigmas 0.21 / 0.31); with it 0.010 / -0.030, as at the origin (0.008 / 0.002)."""
    import dataclasses

    from testbed.sensors import RadarSite, load_suite, sense
    from testbed.sim.fly import fly_cached
    tr = fly_cached()
    suite = load_suite("example5")
    quiet = tuple(dataclasses.replace(c, sigma=0.0, bias=0.0, scale_factor=0.0) for c in suite.channels)
    meas = sense(tr, dataclasses.replace(suite, channels=quiet, site=RadarSite(north=-40e3, east=-30e3)))
    for c in suite.channels:
        meas[c.name].attrs["sigma"] = c.sigma
    assert meas.attrs["radar_site_north"] == -40e3
    ds = estimate(meas, example=5).dataset
    for q in ("phi", "theta"):
        mean = np.degrees(np.mean(ds[q].values - np.interp(ds.time, tr.time, tr[q].values)))
        # a sixth of the smallest sigma (roll's 0.21 deg): the noiseless record's floor
        assert abs(mean) < 0.035, (q, mean)


def test_earth_model_choice_and_its_errors(truth):
    ds = _noiseless(truth, ["phi", "theta", "psi", "ax", "ay", "az", "range", "bearing", "h", "wind_n",
                            "wind_e", "wind_d"])
    cfg = example_config(4)
    # the analytic truth is flat by construction: auto keeps the paper's relation
    assert build_problem(ds, cfg).geometry.earth is None
    ds.attrs = {"gravity": 9.80665}
    assert build_problem(ds, cfg).geometry.earth is None            # auto, no origin_lat: flat
    with pytest.raises(FlightDataError, match="origin_lat"):
        build_problem(ds, cfg.with_(earth_model="round"))
    ds.attrs["origin_lat"] = 37.0
    assert build_problem(ds, cfg).geometry.earth is not None        # auto with origin_lat: round
    ds.attrs["earth_model"] = "flat"
    assert build_problem(ds, cfg).geometry.earth is None            # declared flat
    del ds.attrs["earth_model"]
    assert build_problem(ds, cfg.with_(earth_model="flat")).geometry.earth is None
    ds.attrs["origin_lat"] = 137.0
    with pytest.raises(FlightDataError, match="origin_lat"):
        build_problem(ds, cfg)
    with pytest.raises(EstimationConfigError, match="earth_model"):
        config_from_dict({"channels": {"fit": ["tas"]}, "earth_model": "spherical"}, "x.toml")


# -- the iteration -------------------------------------------------------------------------
def test_example1_converges_monotonically_with_honest_sigmas(truth, meas1):
    res = estimate(meas1, example=1)
    assert res.success, res.message
    assert res.iterations <= 10
    h = np.array(res.cost_history)
    assert np.all(np.diff(h) <= 0)
    ds = res.dataset
    tr = truth.interp(time=ds.time)
    for c in ("phi", "theta", "tas", "alpha", "beta", "wind_n", "wind_e"):
        z = (ds[c].values - tr[c].values) / ds[f"{c}_sigma"].values
        # 181 strongly correlated samples: the rms normalized error of one record is loose;
        # a factor-3 mis-stated sigma fails
        assert 0.3 < np.sqrt(np.mean(z ** 2)) < 2.5, c
    assert ds.attrs["kind"] == "estimate" and ds.attrs["converged"] == 1
    assert "residual_tas" in ds and "cost" in ds and ds["cost"].dims == ("iteration",)
    assert np.isnan(ds["residual_range"].values).sum() == np.isnan(meas1["range"].values).sum()
    st = table2_over_seeds([ds], truth, 1)
    assert abs(st["wind_speed"]["mean"]) < 1.0 and st["wind_speed"]["dev"] < 2.0


def test_noiseless_record_returns_the_truth(truth):
    chans = ["phi", "theta", "psi", "ax", "ay", "az", "range", "bearing", "h"]
    ds = _noiseless(truth, chans + ["wind_n", "wind_e", "wind_d"])
    for w in ("wind_n", "wind_e", "wind_d"):
        del ds[w].attrs["sigma"]  # exact known inputs
    res = estimate(ds, example=4)
    assert res.success, res.message
    tr = truth.interp(time=res.dataset.time)
    e = res.dataset
    # residual error = kinematic-model mismatch of the 1 Hz triple-integrator fit (tanh ramps)
    # (stiff attitude Q from the tuning rule: the largest errors sit at the roll-in ramps)
    assert np.max(np.abs(e.tas - tr.tas)) < 0.2
    assert np.degrees(np.sqrt(np.mean((e.alpha - tr.alpha) ** 2))) < 0.05
    assert np.degrees(np.sqrt(np.mean((e.beta - tr.beta) ** 2))) < 0.05
    assert np.degrees(np.max(np.abs(e.alpha - tr.alpha))) < 0.25


def test_converged_cost_equals_generic_least_squares_minimum(truth):
    chans = ["phi", "theta", "psi", "ax", "ay", "az", "range", "bearing", "h", "tas"]
    ds = _noiseless(truth, chans + ["wind_n", "wind_e", "wind_d"]).isel(time=slice(20, 36))
    rng = np.random.default_rng(3)
    for c in chans:
        ds[c] = ds[c] + rng.normal(0, ds[c].attrs["sigma"], ds.sizes["time"])
        ds[c].attrs["sigma"] = 1e-3 if CHANNELS[c] == "angle" else 0.05
    for w in ("wind_n", "wind_e", "wind_d"):
        ds[w].attrs.pop("sigma", None)
    cfg = example_config(4).with_(fit=tuple(chans), scale_factor=("tas",), rel_tol=1e-12)
    pb = build_problem(ds, cfg)
    x0, d, _ = initial_guess(pb)
    sol = smack.solve(pb, x0, d, rel_tol=1e-12)
    assert sol.converged, sol.message
    nx = pb.n

    def fun(u):
        return pb.weighted_residuals(u[:nx], u[nx:].reshape(d.shape))

    u0 = np.concatenate([x0, d.ravel()])
    ref = least_squares(fun, u0, method="trf", x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    J_ref = 0.5 * float(ref.fun @ ref.fun)
    assert abs(sol.cost_history[-1] - J_ref) <= 1e-6 * J_ref
    # covariance of x0: the x0 block of the inverse Gauss-Newton Hessian of the same cost
    Jac = ref.jac
    Hinv = np.linalg.inv(Jac.T @ Jac)[:nx, :nx]
    P = smack.smoothed_covariance(pb, sol.X)
    np.testing.assert_allclose(np.sqrt(np.diag(P[0])), np.sqrt(np.diag(Hinv)), rtol=2e-3)


def test_chunked_passes_equal_the_single_block(meas1, monkeypatch):
    """Checkpointed backward/forward passes and covariance (memory O(CHUNK)) give the same
    iteration and covariances as one block: same arithmetic, regrouped."""
    pb = build_problem(meas1, example_config(1))
    x0, d, _ = initial_guess(pb)
    one = smack.solve(pb, x0, d)
    P1 = smack.smoothed_covariance(pb, one.X)
    widen = (np.random.default_rng(0).normal(0.0, 1e-3, one.X.shape), 0.5)   # a heading profile's
    P1w = smack.smoothed_covariance(pb, one.X, widen=widen)
    monkeypatch.setattr(smack, "CHUNK", 16)   # 181 samples: 12 chunks, a short last one
    many = smack.solve(pb, x0, d)               # every chunk's gains kept (GAIN_MEMORY)
    Pm = smack.smoothed_covariance(pb, one.X)   # propagated forward chunk by chunk
    np.testing.assert_allclose(smack.smoothed_covariance(pb, one.X, widen=widen), P1w, rtol=1e-7,
                               atol=1e-12 * np.abs(P1w).max())
    # gains kept for the first 5 chunks only (21 + 4 x 16 steps): the later ones are recomputed
    # from their checkpoints, crossing from kept to recomputed gains mid-record
    monkeypatch.setattr(smack, "GAIN_MEMORY", 85 * pb.nd * (pb.n + 1) * 8)
    _, _, _, first = smack._backward_checkpoints(pb, one.X, one.d, *smack._intervals(pb))
    assert first[0] == 85
    part = smack.solve(pb, x0, d)
    for other in (many, part):
        assert one.iterations == other.iterations
        np.testing.assert_allclose(other.cost_history, one.cost_history, rtol=1e-10)
        scale = np.abs(one.X).max(axis=0) + 1e-12
        np.testing.assert_allclose(other.X / scale, one.X / scale, rtol=0, atol=1e-8)
    sd1, sdm = np.sqrt(np.einsum("kii->ki", P1)), np.sqrt(np.einsum("kii->ki", Pm))
    np.testing.assert_allclose(sdm, sd1, rtol=1e-8)


def test_no_forcing_special_case_runs_same_code(truth):
    chans = ["phi", "theta", "psi", "range", "bearing", "h"]
    ds = _noiseless(truth, chans + ["wind_n", "wind_e", "wind_d"]).isel(time=slice(0, 30))
    pb = build_problem(ds, example_config(3))
    x0, d, _ = initial_guess(pb)
    sol = smack.solve(pb, x0, d, forcing=False)
    assert sol.converged and np.all(sol.d == 0)
    assert np.all(np.diff(sol.cost_history) <= 0)


def test_not_converged_is_reported_with_history_and_exit_code(meas1, tmp_path):
    cfg = example_config(1).with_(max_iterations=1)
    res = estimate(meas1, cfg)
    assert not res.success and "not converged" in res.message and len(res.cost_history) == 2
    from testbed.io import write_flight_data
    p = write_flight_data(meas1, tmp_path / "m.nc")
    toml = tmp_path / "e.toml"
    toml.write_text(config_to_toml(cfg))
    assert api.main([str(p), "--config", str(toml), "-o", str(tmp_path / "e.nc")]) == 1
    assert api.main([str(p), "--example", "1", "-o", str(tmp_path / "e.nc")]) == 0
    out = xr.open_dataset(tmp_path / "e.nc")
    assert out.attrs["converged"] == 1 and "phi_sigma" in out
    out.close()


def test_euler_model_refuses_pitch_through_90():
    t = np.arange(0.0, 60.0)
    theta = np.radians(np.linspace(30.0, 150.0, t.size))  # pitch loop through +90 deg
    phi = np.zeros_like(t)
    psi = np.zeros_like(t)
    ds = xr.Dataset({k: ("time", v, {"units": "rad", "sigma": 0.002}) for k, v in
                     (("phi", phi), ("theta", np.arcsin(np.sin(theta))), ("psi", psi))},
                    coords={"time": ("time", t, {"units": "s"})})
    cfg = EstimationConfig(fit=("phi", "theta", "psi"), known_inputs=("wind_n", "wind_e", "wind_d"))
    for w in ("wind_n", "wind_e", "wind_d"):
        ds[w] = ("time", np.zeros_like(t), {"units": "m s-1"})
    res = estimate(ds, cfg)
    assert not res.success and "quaternion" in res.message


def test_check_names_the_weak_directions(truth):
    m = sense(truth, load_suite("example2"), seed=1)
    rep = estimate(m, example=2, check_only=True)
    assert "north, east, h" in rep.message and "psi" in rep.message and "alpha_bias" in rep.message
    assert "heading (psi): 1-sigma" in rep.message and "VARIATION" in rep.message


def load_config_text(tmp_path, text):
    p = tmp_path / "t.toml"
    p.write_text(text)
    return load_config(p)


# -- configuration and bad input ------------------------------------------------------------
def test_config_round_trip_and_strict_errors(tmp_path):
    cfg = example_config(2)
    p = tmp_path / "c.toml"
    p.write_text(config_to_toml(cfg))
    back = load_config(p)
    assert back.fit == cfg.fit and back.bias == cfg.bias and back.forcing == cfg.forcing
    assert back.earth_model == cfg.earth_model == "auto"
    assert load_config_text(tmp_path, config_to_toml(cfg.with_(earth_model="flat"))).earth_model == "flat"
    p.write_text('[channels]\nfit = ["tas"]\nfitt = 1\n')
    with pytest.raises(EstimationConfigError, match=r"c\.toml: channels\.fitt"):
        load_config(p)
    with pytest.raises(EstimationConfigError, match=r"parameters\.bias\[0\]"):
        config_from_dict({"channels": {"fit": ["tas"]}, "parameters": {"bias": ["alpha"]}}, "x.toml")
    with pytest.raises(EstimationConfigError, match="forcing.attitude"):
        config_from_dict({"channels": {"fit": ["tas"]}, "forcing": {"attitude": -1.0}}, "x.toml")


def test_bad_input_is_refused_clearly(meas1):
    with pytest.raises(FlightDataError, match="'p' is missing"):
        estimate(meas1, example=2)
    bad = meas1.copy()
    bad["tas"] = bad["tas"].assign_attrs(units="furlong")
    with pytest.raises(FlightDataError, match="tas"):
        estimate(bad, example=1)
    shuffled = meas1.isel(time=np.r_[1, 0, 2:meas1.sizes["time"]])
    with pytest.raises(FlightDataError, match="strictly increasing"):
        estimate(shuffled, example=1)
    nosig = meas1.copy()
    nosig["h"] = nosig["h"].copy()
    nosig["h"].attrs = {"units": "m"}
    with pytest.raises(FlightDataError, match="sigma"):
        estimate(nosig, example=1)
    cfg = EstimationConfig(fit=("phi", "theta", "psi", "range", "bearing", "h"), estimated=("wind_n", "wind_e"))
    with pytest.raises(EstimationConfigError, match="unobservable"):
        estimate(meas1, cfg)
    # not asked for (a radar track alone): the winds are left out, and the estimate says so
    track = build_problem(meas1, cfg.with_(estimated=()))
    assert "wind_n" in track.dropped and not track.model.has("wind_n")
    assert any("nothing sees the winds" in n for n in track.notes)
    # air data need the wind: asked for, refused (review: output with zero wind, tas 22.6 m/s
    # off, "converged"); not asked for, not output
    imu = EstimationConfig(fit=("ax", "ay", "az", "phi", "theta", "psi", "range", "bearing", "h"), estimated=("tas",))
    with pytest.raises(EstimationConfigError, match="unobservable"):
        build_problem(meas1, imu)
    res = estimate(meas1, imu.with_(estimated=()))
    assert res.dataset is not None and not {"tas", "alpha", "beta", "wind_n"} & set(res.dataset.data_vars)


def test_gaps_and_irregular_times_are_handled(meas1):
    ds = meas1.copy(deep=True)
    ds["range"][40:60] = np.nan
    ds["tas"][::3] = np.nan
    keep = np.sort(np.r_[0:90, 91:181:2])  # 1 s then 2 s sampling
    res = estimate(ds.isel(time=keep), example=1)
    assert res.success, res.message
    assert np.all(np.isfinite(res.dataset["wind_n"].values))


def test_delay_bias_and_scale_factor_are_recovered(truth):
    chans = ["phi", "theta", "psi", "ax", "ay", "az", "range", "bearing", "h", "tas", "alpha", "beta"]
    ds = _noiseless(truth, chans + ["wind_n", "wind_e", "wind_d"], step=10)  # 2 Hz
    t = truth.time.values
    delayed = np.interp(ds.time.values - 0.2, t, truth["alpha"].values)
    ds["alpha"] = ("time", delayed + np.radians(0.5), {"units": "rad", "sigma": 1e-3})
    ds["tas"] = ds["tas"] * 1.02
    ds["tas"].attrs.update(units="m s-1", sigma=0.05)
    # pinned weights (not DEFAULT_FORCING, which the Q rule re-tunes): the tolerances below
    # were measured with these
    forcing = {**example_config(4).forcing, "phi": 1e-4, "theta": 1e-5, "psi": 1e-5, "north": 3.3e-2,
               "east": 3.3e-2, "h": 2.2e-2, "wind_n": 1.7e-2, "wind_e": 1.7e-2, "wind_d": 3.0e-5}
    cfg = EstimationConfig(fit=tuple(chans), bias=("alpha",), scale_factor=("tas",), delay=("alpha",),
                           forcing=forcing)
    res = estimate(ds, cfg)
    assert res.success, res.message
    e = res.dataset
    # exact data but an approximate kinematic model (ramps): 0.15 deg, 0.1 %. The alpha delay
    # is not pinned by these data: the winds are estimated and no wind channel is fitted, so
    # alpha is the only channel that sees the vertical wind and the delay trades against it;
    # the estimate is the forcing prior's choice (measured 0.389 s with the whole-sample
    # re-indexing, 0.349 s before; 1-sigma 0.22 s), and its sigma says so: the check is the
    # honest one, within 3 sigma, and that sigma is wide. Noiseless recovery with the winds
    # pinned: tests/test_delay.py.
    assert abs(float(e.alpha_bias) - np.radians(0.5)) < np.radians(0.15)
    assert abs(float(e.tas_scale_factor) - 0.02) < 1e-3
    sig = float(e.alpha_delay_sigma)
    assert abs(float(e.alpha_delay) - 0.2) < 3 * sig and sig > 0.1, (float(e.alpha_delay), sig)


# -- the Q rule ------------------------------------------------------------------------------
def test_q_rule_recovers_the_intensity_of_a_simulated_random_walk():
    """Maximum marginal likelihood on a record whose forcing intensity is known: winds that
    are random walks of q = 0.02 (horizontal, tied) and 4e-3 (vertical) (m/s2)^2 s, measured
    at 1 Hz with 0.3 m/s noise. With a correlation time sigma/sqrt(q) of 2-5 s, 600 samples
    are ~150 independent ones per axis: ln q has a standard error of ~0.2 (vertical), ~0.1
    (horizontal, two axes tied). Measured ratios on seeds 11-13: 0.91-0.97 horizontal,
    0.79-1.35 vertical; a factor 1.6 is ~2.5 standard errors."""
    from testbed.estimation.tuning import ISOTROPIC_GROUPS, tune_forcing
    rng = np.random.default_rng(11)
    n = 600
    t = np.arange(n, dtype=float)
    q = {"wind_n": 0.02, "wind_e": 0.02, "wind_d": 4e-3}
    ds = xr.Dataset(coords={"time": ("time", t, {"units": "s"})})
    for w, qi in q.items():
        x = np.cumsum(rng.normal(0.0, np.sqrt(qi), n))
        ds[w] = ("time", x + rng.normal(0.0, 0.3, n), {"units": "m s-1", "sigma": 0.3})
    cfg = EstimationConfig(fit=("wind_n", "wind_e", "wind_d"),
                           forcing={**example_config(1).forcing, "wind_n": 1e-3, "wind_e": 1e-3, "wind_d": 1e-2})
    res = tune_forcing(ds, cfg, groups=ISOTROPIC_GROUPS, max_evaluations=80)
    f = res["forcing"]
    assert f["wind_n"] == f["wind_e"]
    assert 1 / 1.6 < f["wind_n"] / 0.02 < 1.6, f
    assert 1 / 1.6 < f["wind_d"] / 4e-3 < 1.6, f


def test_forcing_score_is_the_gradient_of_the_marginal_likelihood():
    """The EM identity ``d(-log p)/d ln q_h = m_h/2 (1 - rho_h)`` against central differences
    of :func:`smack.negative_log_likelihood` re-solved at ``q_h e^{+-0.02}``, on a record where
    every chain is driven and the weights are off (random-walk winds measured with noise,
    attitude and position from the analytic turn). The two agree to the differencing error
    (~1e-3 relative at this step; measured 1e-4 to 4e-4), also where the data ask for a
    looser weight (rho > 1) and where they ask for a stiffer one."""
    from testbed.estimation.smack import negative_log_likelihood
    from testbed.estimation.tuning import forcing_score

    meas = sense(kinematic_truth(duration=60.0, rate=10.0, turn_deg=45.0), load_suite("example5"), seed=4)
    cfg = example_config(5)
    cfg = cfg.with_(forcing={**cfg.forcing, "psi": 10.0 * cfg.forcing["psi"], "h": 0.1 * cfg.forcing["h"]})

    def solved(forcing):
        pb = build_problem(meas, cfg.with_(forcing=forcing))
        x0, d, _ = initial_guess(pb)
        return pb, smack.solve(pb, x0, d, max_iterations=60, rel_tol=1e-13)

    pb, sol = solved(dict(cfg.forcing))
    assert sol.converged
    score = forcing_score(pb, sol)
    # example 5's measured winds carry a sigma: fitted, so the wind chains are driven too
    assert set(score) == {"phi", "theta", "psi", "north", "east", "h", "wind_n", "wind_e", "wind_d"}
    eps = 0.02
    for head in ("phi", "psi", "north", "h", "wind_n"):
        nll = []
        for sign in (1.0, -1.0):
            f = dict(cfg.forcing)
            f[head] *= np.exp(sign * eps)
            nll.append(negative_log_likelihood(*solved(f)))
        fd = (nll[0] - nll[1]) / (2 * eps)
        assert score[head]["grad_ln_q"] == pytest.approx(fd, rel=3e-3, abs=0.02), (head, score[head], fd)
    # psi's weight 10x above the rule's: the data ask for a stiffer one; h's 10x below: looser
    assert score["psi"]["rho"] < 1.0 < score["h"]["rho"], score


def test_default_forcing_has_its_provenance():
    from testbed.estimation.config import DEFAULT_FORCING, DEFAULT_FORCING_PROVENANCE
    from pathlib import Path
    prov = DEFAULT_FORCING_PROVENANCE
    assert prov["seeds"] == (1000, 1001) and "tuning_turn.toml" in prov["maneuver"]
    assert (Path(__file__).resolve().parents[1] / "maneuvers" / "tuning_turn.toml").is_file()
    # the tuning flight is not the scored one
    assert "rising_turn_180" not in prov["maneuver"].split("(")[0]
    # isotropic ties of the rule hold in the stored values
    assert DEFAULT_FORCING["north"] == DEFAULT_FORCING["east"]
    assert DEFAULT_FORCING["wind_n"] == DEFAULT_FORCING["wind_e"]


@pytest.mark.parametrize("rate, window_s", [(1.0, 6.0), (100.0, 6.0), (1000.0, 6.0)])
def test_smoothing_reproduces_a_cubic_and_its_derivatives(rate, window_s):
    """Local cubic fits are exact on a cubic, edges included, on both code paths (sliding
    product for windows up to 64 samples, FFT convolution above: 7, 601 and 6001 samples).
    Tolerance: the FFT's rounding, ~1e-15 of the largest value, divided by h^d for
    derivative d, on values of ~1e3."""
    from testbed.estimation.init import smooth_series

    t = np.arange(0.0, 30.0, 1.0 / rate)
    c = (2.0, -0.5, 0.03, -0.002)                       # y = 2 - 0.5 t + 0.03 t^2 - 0.002 t^3
    y = c[0] + c[1] * t + c[2] * t ** 2 + c[3] * t ** 3
    dy = c[1] + 2 * c[2] * t + 3 * c[3] * t ** 2
    ddy = 2 * c[2] + 6 * c[3] * t
    v, d1, d2 = smooth_series(t, y, derivatives=2, window_s=window_s)
    np.testing.assert_allclose(v, y, atol=1e-9)
    np.testing.assert_allclose(d1, dy, atol=1e-8)
    np.testing.assert_allclose(d2, ddy, atol=1e-7)


def test_smoothing_matches_scipy_savgol():
    """The same filter as scipy's savgol_filter(polyorder=3, mode='interp') on noise (a
    201-sample window, the FFT path): to rounding."""
    from scipy.signal import savgol_filter

    from testbed.estimation.init import smooth_series

    t = np.arange(0.0, 60.0, 0.05)
    y = np.random.default_rng(3).normal(size=t.size).cumsum()
    v, d1 = smooth_series(t, y, derivatives=1, window_s=10.0)
    np.testing.assert_allclose(v, savgol_filter(y, 201, 3, mode="interp"), atol=1e-10)
    np.testing.assert_allclose(d1, savgol_filter(y, 201, 3, deriv=1, delta=0.05, mode="interp"), atol=1e-9)


def _located_record(truth, r_air, r_acc):
    """``(meas, channels)``: example-1-like channels sensed with the air data at ``r_air`` and
    the accelerometers at ``r_acc`` (body axes, m; recorded as ``sensor_location``), sigmas set."""
    from testbed.sensors import ChannelSpec, SensorSuite
    from testbed.sensors.suite import RadarSite

    chans = ("phi", "theta", "psi", "ax", "ay", "az", "tas", "alpha", "beta", "range", "bearing", "h")
    loc = {c: r_air for c in ("tas", "alpha", "beta")} | {c: r_acc for c in ("ax", "ay", "az")}
    suite = SensorSuite(channels=tuple(ChannelSpec(c, location=loc.get(c)) for c in chans), site=RadarSite())
    meas = sense(truth, suite)
    for c in chans:
        meas[c].attrs["sigma"] = 1e-3 if CHANNELS[c] in ("angle", "angular_rate") else 0.05
    return meas, chans


@pytest.mark.parametrize("attitude", ["euler", "quaternion"])
def test_air_data_and_specific_force_are_reported_at_the_cg(truth, attitude):
    """Vanes and pitot on a boom 20 m ahead, accelerometers 8 m aft and off the centre line:
    the sensors read omega x r and omega_dot x r + omega x (omega x r) more than the c.g.
    does. The residuals model the sensors; the estimate file reports the aircraft's own air
    data and specific force at the c.g., the contract's quantities. Lever-arm terms here (max
    over the record): alpha 1.1 mrad, beta 1.9 mrad, ay and az 0.12 m/s^2 (tas and ax: 0.009,
    below this 1 Hz fit's own errors, not checked). Errors of the noiseless fit against the
    c.g. truth, measured: alpha 0.14-0.35 mrad, beta 0.35 mrad, ay, az 0.007 m/s^2 (the
    forcing's smoothing of the 1 Hz record), so 0.4 and 0.1 of the lever terms separate c.g.
    from sensor (reporting the sensor's value makes the error the whole term)."""
    r_air, r_acc = (20.0, 0.0, 0.5), (-8.0, 1.5, 1.0)
    meas, chans = _located_record(truth, r_air, r_acc)
    for w in ("wind_n", "wind_e", "wind_d"):
        meas[w] = truth[w].interp(time=meas.time)
        meas[w].attrs = {k: v for k, v in truth[w].attrs.items() if k != "sigma"}
    cfg = EstimationConfig(fit=chans, known_inputs=("wind_n", "wind_e", "wind_d"), attitude=attitude,
                           air_data_position=r_air, accelerometer_position=r_acc)
    res = estimate(meas, cfg)
    assert res.success, res.message
    est, tr = res.dataset, truth.interp(time=res.dataset.time)
    for c, share in (("alpha", 0.4), ("beta", 0.4), ("ay", 0.1), ("az", 0.1)):
        at_cg = np.abs(est[c].values - tr[c].values).max()
        lever = np.abs(meas[c].values - truth[c].interp(time=meas.time).values).max()
        assert at_cg < share * lever, (c, at_cg, lever)
    # and the residuals are the sensors' own: measured minus the model at the sensor, as
    # small as the fit's errors (against the c.g. model they would be the whole term)
    assert np.nanmax(np.abs(est["residual_beta"].values)) < 0.4 * np.abs(
        meas["beta"].values - truth["beta"].interp(time=meas.time).values).max()


def test_psi_and_bearing_biases_with_estimated_winds_leave_the_heading_undetermined(meas1):
    """Example 1's channels with the psi and the bearing bias estimated (winds are states):
    turning everything about the site, with both biases taking up the turn, leaves J' flat
    (flat Earth), so nothing determines the heading. --check gave each bias a 0.5 deg sigma
    and the solve wandered 16 deg off, "J' still falling", no cause given; the heading test
    was skipped because psi and bearing are fitted. Now both say the heading is not
    determined and name the biases."""
    cfg = api.example_config(1).with_(bias=("psi", "bearing"))
    pb = build_problem(meas1, cfg)
    assert pb.heading_references == set()
    assert build_problem(meas1, api.example_config(1)).heading_references == {"psi", "bearing"}
    check = estimate(meas1, cfg, check_only=True)
    assert not check.success and "not determined: the heading" in check.message
    res = estimate(meas1, cfg)
    assert not res.success
    assert "not determined: the heading" in res.message and "psi_bias and bearing_bias take up the turn" in res.message


def test_an_optimistic_heading_sigma_is_noted(meas1, monkeypatch):
    """Where turning the solution by +-30 deg raises J' by only ~1 (an upper bound of the
    profile's rise), a heading sigma of 3 deg claims the data exclude 30 deg at 10 sigma,
    where they do at no more than sqrt(2 x 1.18) = 1.5: a note says so (user test: psi
    and bearing biases on the round Earth, 7.8 deg off with a 3 deg sigma). A sigma that
    claims no more than twice what the rise allows gets none."""
    import xarray as xr

    cfg = api.example_config(1).with_(bias=("psi", "bearing"))
    pb = build_problem(meas1, cfg)
    _, _, X = initial_guess(pb)
    sol = smack.SmackSolution(x0=X[0], d=pb.forcing_of(X), X=X, cost_history=[0.0], converged=True,
                              message="converged", iterations=1)
    monkeypatch.setattr(type(pb), "heading_rotation_rise", lambda self, s, angles: 1.18)
    ds = xr.Dataset({"psi_sigma": ("time", np.full(5, np.radians(3.0)))})
    note = api._heading_sigma_note(api._heading_rise(pb, sol), ds)
    assert note and "the heading's sigma (3 deg) is optimistic" in note and "1.5 sigma-equivalents" in note
    sol2 = smack.SmackSolution(x0=X[0], d=pb.forcing_of(X), X=X.copy(), cost_history=[0.0], converged=True,
                               message="converged", iterations=1)
    wide = xr.Dataset({"psi_sigma": ("time", np.full(5, np.radians(12.0)))})
    assert api._heading_sigma_note(api._heading_rise(pb, sol2), wide) is None


def test_sensor_positions_come_from_the_file_unless_stated(truth):
    """``testbed sense`` records each located channel's ``sensor_location``. An estimation file
    (or ``--example N``) that states no position takes the file's, so a boom left out of the
    config no longer biases alpha and beta silently (measured by a user: 4-9 sigmas, with the
    same J'); a stated position that differs gets a note naming both; channels the file
    places apart, where the model has one position per group, are refused."""
    from testbed.estimation.problem import build_problem

    r_air, r_acc = (8.0, 0.0, 0.0), (2.0, 0.0, 0.5)
    meas, chans = _located_record(truth, r_air, r_acc)
    pb = build_problem(meas, EstimationConfig(fit=chans), "rec")
    np.testing.assert_array_equal(pb.geometry.r_air, r_air)
    np.testing.assert_array_equal(pb.geometry.r_acc, r_acc)
    assert pb.config.air_data_position == r_air          # the estimate's config attribute records it
    assert not any("sensor_location" in n for n in pb.notes)
    pb = build_problem(meas, example_config(1), "rec")
    np.testing.assert_array_equal(pb.geometry.r_air, r_air)
    flipped = build_problem(meas, EstimationConfig(fit=chans, air_data_position=(-8.0, 0.0, 0.0)), "rec")
    np.testing.assert_array_equal(flipped.geometry.r_air, (-8.0, 0.0, 0.0))
    note = [n for n in flipped.notes if "sensor_location" in n]
    assert len(note) == 1 and "[-8.0, 0.0, 0.0] m" in note[0] and "[8.0, 0.0, 0.0] m (tas, alpha, beta)" in note[0]
    assert not any("accelerometers" in n and "sensor_location" in n for n in flipped.notes)
    apart = meas.copy()
    apart["tas"] = apart["tas"].copy()
    apart["tas"].attrs["sensor_location"] = np.array([6.0, 0.0, 0.0])
    with pytest.raises(FlightDataError, match=r"place the air data apart .*tas at \[6.0, 0.0, 0.0\].*"
                                               r"\[geometry\] air_data_position"):
        build_problem(apart, EstimationConfig(fit=chans), "rec")
    build_problem(apart, EstimationConfig(fit=chans, air_data_position=r_air), "rec")   # stated: a note only
    winds = meas.assign({w: truth[w].interp(time=meas.time) for w in ("wind_n", "wind_e", "wind_d")})
    for w in ("wind_n", "wind_e", "wind_d"):
        winds[w].attrs = {"units": "m s-1"}
    no_air = build_problem(winds, EstimationConfig(fit=("phi", "theta", "psi", "range", "bearing", "h"),
                                                  known_inputs=("wind_n", "wind_e", "wind_d"),
                                                  air_data_position=r_air), "rec")
    assert any("air_data_position" in n and "does not use" in n for n in no_air.notes)
    gps = meas.copy()
    gps["h"] = gps["h"].copy()
    gps["h"].attrs["sensor_location"] = [1.0, 0.0, -1.5]
    assert any("places h off the c.g." in n for n in build_problem(gps, EstimationConfig(fit=chans), "rec").notes)
    for odd in ("8 m ahead", ["8", "0", "0"], [[8.0, 0.0, 0.0]], [True, False, False], [8.0, np.nan, 0.0]):
        apart["tas"].attrs["sensor_location"] = odd
        with pytest.raises(FlightDataError, match=r"rec: variable 'tas' has sensor_location .*; expected 3 "
                                                   r"finite numbers"):
            build_problem(apart, EstimationConfig(fit=chans), "rec")
    apart["tas"].attrs["sensor_location"] = np.float32([8.0, 0.0, 0.0]) + np.float32(1e-6)   # float32: the same place
    assert not any("apart" in n for n in build_problem(apart, EstimationConfig(fit=chans), "rec").notes)


def test_the_q_rule_tunes_a_chain_whose_position_is_not_a_state():
    """Example 2 has no position channel: the model's north chain begins at north_dot. The
    score was keyed by that name, the rule's gradient for north was then 0, and L-BFGS-B
    stopped at once, "converged", the weight 100x off unchanged. An unsolvable trial weight
    (the first step may jump decades) is a wall the search backs off from, not a stop."""
    from testbed.estimation.tuning import forcing_score, tune_forcing

    meas = sense(kinematic_truth(duration=60.0, rate=5.0, turn_deg=45.0), load_suite("example2"), seed=4)
    cfg = example_config(2)
    f = {**cfg.forcing, "north": 100 * cfg.forcing["north"], "east": 100 * cfg.forcing["east"]}
    pb = build_problem(meas, cfg.with_(forcing=f))
    x0, d, _ = initial_guess(pb)
    score = forcing_score(pb, smack.solve(pb, x0, d, max_iterations=500, rel_tol=1e-10))
    assert "north" in score and "north_dot" not in score and score["north"]["grad_ln_q"] > 0
    res = tune_forcing(meas, cfg.with_(forcing=f), heads=["north", "east"], groups=[("north", "east")],
                       max_evaluations=30)
    assert res["converged"] and res["nll"] < res["nll_start"]
    assert res["forcing"]["north"] < 0.3 * f["north"], res


def test_the_q_rule_is_not_fooled_by_a_large_likelihood_or_a_head_the_model_lacks(monkeypatch):
    """-log p of 1e4 or more (two 600-s records) was taken for "SMACK does not converge at the
    starting weights" and refused; a head the model does not have "tuned" to its start in one
    evaluation, exit 0."""
    from testbed.estimation import tuning

    meas = sense(kinematic_truth(duration=60.0, rate=5.0, turn_deg=45.0), load_suite("example4"), seed=4)
    cfg = example_config(4)
    f = {**cfg.forcing, "north": 30 * cfg.forcing["north"], "east": 30 * cfg.forcing["east"]}
    orig = tuning.likelihood_with_filter

    def large(pb, sol):
        nll, back = orig(pb, sol)
        return nll + 1e5, back

    monkeypatch.setattr(tuning, "likelihood_with_filter", large)
    res = tuning.tune_forcing(meas, cfg.with_(forcing=f), heads=["north", "east"], groups=[("north", "east")],
                              max_evaluations=30)
    assert res["nll_start"] > 1e5 and res["converged"] and res["nll"] < res["nll_start"]
    nowind = EstimationConfig(fit=("phi", "theta", "psi", "range", "bearing", "h"),
                              known_inputs=("wind_n", "wind_e", "wind_d"))
    exact = meas.copy()
    for w in ("wind_n", "wind_e", "wind_d"):       # winds without a sigma: exact inputs, no wind chain
        exact[w] = exact[w].copy()
        exact[w].attrs.pop("sigma", None)
    with pytest.raises(ValueError, match=r"has no chain \['wind_n'\]"):
        tuning.tune_forcing(exact, nowind, heads=["wind_n"])


def test_a_wind_direction_sigma_is_at_most_pi():
    """Linearized, a wind direction's sigma is sigma_speed / speed: 28.9 rad at a calm. Beyond
    pi any direction fits, so the output caps it there and says so; other sigmas pass as they are."""
    from testbed.estimation.output import sigma_variable

    dims, values, attrs = sigma_variable("wind_from", [0.1, 28.9], "rad", False)
    assert dims == ("time",) and list(values) == [0.1, np.pi] and "at most pi" in attrs["long_name"]
    assert list(sigma_variable("psi", [0.1, 28.9], "rad", False)[1]) == [0.1, 28.9]


def test_tune_keeps_an_angle_prior_on_the_records_branch():
    """initial_guess puts a heading prior on the record's branch; tune's warm-started
    evaluations build fresh problems and kept the configured branch, so -log p jumped by
    the prior's 2 pi offset between evaluations and L-BFGS-B stopped ABNORMAL."""
    from testbed.estimation.tuning import tune_forcing
    from testbed.sensors import load_suite, sense
    from testbed.synthetic import kinematic_truth

    meas = sense(kinematic_truth(), load_suite("example1"), seed=3)
    psi = meas["psi"].values
    meas["psi"] = ("time", np.mod(psi, 2 * np.pi), dict(meas["psi"].attrs))
    cfg = example_config(1).with_(prior_sigma={"psi": np.radians(20.0)},
                                  prior_mean={"psi": float(np.angle(np.exp(1j * psi[0]))) - 2 * np.pi})
    res = tune_forcing(meas, cfg, heads=["phi"], max_evaluations=25)
    assert res["converged"], res["message"]


def test_the_likelihood_and_its_filter_from_one_sweep_are_the_two_sweeps():
    """tune's evaluation sweeps once (smack.likelihood_with_filter) for -log p and the score."""
    from testbed.estimation.smack import likelihood_with_filter, negative_log_likelihood
    from testbed.estimation.tuning import forcing_score
    from testbed.sensors import load_suite, sense
    from testbed.synthetic import kinematic_truth

    res = estimate(sense(kinematic_truth(), load_suite("example1"), seed=4), example=1)
    pb, sol = res.problem, res.solution
    nll, back = likelihood_with_filter(pb, sol)
    assert nll == pytest.approx(negative_log_likelihood(pb, sol), rel=1e-12)
    one, two = forcing_score(pb, sol, backward=back), forcing_score(pb, sol)
    assert one.keys() == two.keys()
    for h in one:
        assert one[h]["grad_ln_q"] == pytest.approx(two[h]["grad_ln_q"], rel=1e-9, abs=1e-9)


def test_check_report_units_of_states_and_parameters():
    from testbed.estimation.observability import state_unit

    expect = {"phi": "rad", "psi_ddot": "rad s-2", "north_dot": "m s-1", "h_ddot": "m s-2", "wind_d": "m s-1",
              "p": "rad s-1", "q_dot": "rad s-2", "rot_x": "rad", "alpha_bias": "rad", "ax_bias": "m s-2",
              "tas_scale_factor": "1", "beta_delay": "s"}
    assert {k: state_unit(k) for k in expect} == expect


def test_wind_aligned_heading_undoes_a_turn_of_the_guess_and_ignores_a_steady_wind():
    """``init.wind_aligned_heading`` returns the turn about the vertical that puts the
    attitude on the heading the wind's rate asks for: on the analytic turn's exact series with
    the attitude turned by +30 deg it returns -30 deg (both sides pass through the same 6-s
    smoothing, which leaves 0.001 deg on this wind: within 0.05), and 0 on an exactly steady
    wind (no heading in it; its smoothed rate is rounding, which set a 30-deg turn)."""
    from testbed import frames
    from testbed.estimation.init import wind_aligned_heading

    tr = kinematic_truth(rate=1.0)
    t = tr.time.values
    ang = np.stack([tr["phi"].values, tr["theta"].values, tr["psi"].values], 1)
    f = np.stack([tr[c].values for c in ("ax", "ay", "az")], 1)
    tas, al, be = (tr[c].values for c in ("tas", "alpha", "beta"))
    uvw = np.stack([tas * np.cos(al) * np.cos(be), tas * np.sin(be), tas * np.sin(al) * np.cos(be)], 1)
    wind = np.stack([tr[w].values for w in ("wind_n", "wind_e", "wind_d")], 1)
    turned = ang.copy()
    turned[:, 2] += np.radians(30.0)
    delta = wind_aligned_heading(t, turned, f, uvw, wind, frames.G0)
    assert abs(np.degrees(delta) + 30.0) < 0.05, np.degrees(delta)
    steady = np.broadcast_to(wind[0], wind.shape).copy()
    assert wind_aligned_heading(t, turned, f, uvw, steady, frames.G0) == 0.0


def test_sweep_of_a_non_finite_linearization_gives_nan_information(meas1):
    """A linearization that is not finite gives NaN information (the iteration then says no
    step lowers J'), not a LinAlgError out of the compiled sweep."""
    pb = build_problem(meas1, example_config(1))
    x0, d, _ = initial_guess(pb)
    X = pb.propagate(x0, d)
    disc, inv = smack._intervals(pb)
    Y, yv = smack._info_blocks(pb, X, 0, pb.N)
    Y = Y.copy()
    Y[100] = np.nan
    M, a, _ = smack._sweep_back(pb, X, d, disc, inv, 0, pb.N, None, None, info=(Y, yv))
    assert np.isnan(M).all() and np.isnan(a).all()


def test_chunked_passes_on_a_jittered_clock_equal_the_single_block(meas1, monkeypatch):
    """On a clock with jitter (a discretization per interval) each chunk's sweep takes its own
    intervals' discretizations: the same iteration as one block."""
    rng = np.random.default_rng(4)
    t = meas1.time.values + rng.uniform(-1e-3, 1e-3, meas1.sizes["time"])
    ds = meas1.assign_coords(time=("time", t, dict(meas1.time.attrs)))
    pb = build_problem(ds, example_config(1))
    assert len(smack._intervals(pb)[0]) > 100
    x0, d, _ = initial_guess(pb)
    one = smack.solve(pb, x0, d)
    monkeypatch.setattr(smack, "CHUNK", 16)
    monkeypatch.setattr(smack, "GAIN_MEMORY", 85 * pb.nd * (pb.n + 1) * 8)
    many = smack.solve(pb, x0, d)
    assert one.converged and one.iterations == many.iterations
    np.testing.assert_allclose(many.cost_history, one.cost_history, rtol=1e-10)


def test_kernels_compile_uncached_where_numba_cannot_cache(monkeypatch):
    """numba refuses ``cache=True`` at decoration where it finds no writable cache (a read-only
    installation, no home directory): the package's import failed. The kernels are then
    compiled without a cache."""
    from testbed.estimation import kernels

    real = kernels.njit
    asked = []

    def refusing(*args, **kwargs):
        asked.append(kwargs.get("cache"))
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'kernels.py'")
        return real(*args, **kwargs)

    monkeypatch.setattr(kernels, "njit", refusing)

    def twice(x):
        return 2.0 * x

    f = kernels._compiled(twice)
    assert asked == [True, False] and f(1.5) == 3.0
