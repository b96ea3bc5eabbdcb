"""``testbed sense`` end to end: statistics of the applied errors, hand-derived cases run
through :func:`sense`, reproducibility, frames, and the CLI round trip.

Statistical tolerances: two-sided intervals at a false-alarm rate of 1e-6 per check
(z = 4.89), from the exact law of each statistic (chi-square for a sample variance with
known mean, normal for a mean or a least-squares coefficient). Seeds are fixed, so the
tests are deterministic, but the intervals would hold for essentially every seed.
"""

import math

import numpy as np
import pytest
import xarray as xr
from scipy import stats

from testbed import frames
from testbed.io import VARIABLES, read_flight_data, write_flight_data
from testbed.sensors import ChannelSpec, RadarSite, SensorSuite, load_suite, parse_suite, sense
from testbed.sensors.sense import CIRCULAR_CHANNELS, add_parser, main, run
from testbed.synthetic import kinematic_truth

ALPHA = 1e-6
Z = stats.norm.isf(ALPHA / 2)
DEG = math.pi / 180


def chi2_ratio_interval(n):
    """Interval of sqrt(mean(e^2)) / sigma for n iid N(0, sigma^2) values."""
    lo, hi = stats.chi2.ppf([ALPHA / 2, 1 - ALPHA / 2], n)
    return math.sqrt(lo / n), math.sqrt(hi / n)


@pytest.fixture(scope="module")
def truth():
    return kinematic_truth()  # 180 s at 20 Hz, the default record


def at(truth, meas, name):
    """Truth of ``name`` at the measurement instants (they lie on the truth grid)."""
    return truth[name].sel(time=meas["time"]).values


def error(truth, meas, name):
    e = meas[name].values - at(truth, meas, name)
    return frames.wrap_angle(e) if name in CIRCULAR_CHANNELS else e


def make_truth(t, **series):
    """A hand-made truth dataset (SI) with the given variables on ``t``."""
    data = {k: ("time", np.broadcast_to(np.asarray(v, float), t.shape).copy(), {"units": VARIABLES[k].units})
            for k, v in series.items()}
    return xr.Dataset(data, coords={"time": ("time", t, {"units": "s"})}, attrs={"kind": "truth", "title": "hand"})


def suite_of(*channels, site=RadarSite()):
    return SensorSuite(channels=tuple(channels), site=site)


# ---------------------------------------------------------------------------- noise, bias, scale
def test_noise_sigma_of_every_example1_channel_within_its_chi_square_interval(truth):
    suite = load_suite("example1")
    meas = sense(truth, suite, seed=11, runs=200)
    for ch in suite.channels:
        e = error(truth, meas, ch.name)
        assert e.shape == (200, 181)
        sigma = meas[ch.name].attrs["sigma"]
        assert sigma == ch.sigma
        lo, hi = chi2_ratio_interval(e.size)
        assert lo < np.sqrt(np.mean(e**2)) / sigma < hi, ch.name
        assert abs(e.mean()) < Z * sigma / math.sqrt(e.size), ch.name


def test_example2_bias_and_scale_factor_recovered_from_measured_minus_truth(truth):
    meas = sense(truth, load_suite("example2"), seed=5, runs=100)
    for name, bias in (("alpha", 0.5 * DEG), ("beta", -0.5 * DEG)):
        e = error(truth, meas, name)
        sigma = meas[name].attrs["sigma"]
        assert meas[name].attrs["sensor_bias"] == pytest.approx(bias)
        assert abs(e.mean() - bias) < Z * sigma / math.sqrt(e.size)
    # tas is constant in this truth, so the scale factor is the mean of measured/true - 1,
    # whose sd is sigma / (V sqrt(N)).
    true_tas = at(truth, meas, "tas")
    ratio = meas["tas"].values / true_tas - 1.0
    sd = meas["tas"].attrs["sigma"] / (true_tas.mean() * math.sqrt(ratio.size))
    assert meas["tas"].attrs["sensor_scale_factor"] == 0.02
    assert abs(ratio.mean() - 0.02) < Z * sd
    for name in ("p", "wind_n"):
        assert meas[name].attrs["sensor_bias"] == 0 and meas[name].attrs["sensor_scale_factor"] == 0


def test_bias_and_scale_factor_together_by_least_squares(truth):
    # phi sweeps 0 -> 30 deg -> 0, so (1 + s) and bias separate; OLS on all runs pooled,
    # with the exact OLS standard errors for known sigma.
    s, b, sigma = 0.03, 0.2 * DEG, 0.05 * DEG
    meas = sense(truth, suite_of(ChannelSpec("phi", sigma=sigma, bias=b, scale_factor=s, rate=2.0)), seed=3, runs=50)
    x = np.broadcast_to(at(truth, meas, "phi"), meas["phi"].shape).ravel()
    y = meas["phi"].values.ravel()
    A = np.stack([x, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    cov = sigma**2 * np.linalg.inv(A.T @ A)
    assert abs(coef[0] - (1 + s)) < Z * math.sqrt(cov[0, 0])
    assert abs(coef[1] - b) < Z * math.sqrt(cov[1, 1])


def test_sigma_in_percent_of_range_is_resolved_and_recorded(truth):
    meas = sense(truth, suite_of(ChannelSpec("h", sigma_percent=0.5, rate=1.0)), seed=2, runs=300)
    h = truth["h"].values
    assert meas["h"].attrs["sigma"] == pytest.approx(0.005 * (h.max() - h.min()))
    assert meas["h"].attrs["sigma_percent_of_range"] == 0.5
    e = error(truth, meas, "h")
    lo, hi = chi2_ratio_interval(e.size)
    assert lo < np.sqrt(np.mean(e**2)) / meas["h"].attrs["sigma"] < hi


def test_wrapped_heading_keeps_the_truths_branch(truth):
    # Heading from 170 deg through 180 deg: psi jumps from +pi to -pi in the truth.
    tr = kinematic_truth(duration=60.0, rate=10.0, heading_deg=170.0, turn_deg=40.0)
    assert np.ptp(tr["psi"].values) > 6.0  # the truth does wrap
    meas = sense(tr, suite_of(ChannelSpec("psi", sigma=0.1 * DEG, rate=1.0)), seed=1, runs=50)
    raw = meas["psi"].values - at(tr, meas, "psi")
    assert np.max(np.abs(raw)) < 1 * DEG  # never 2 pi away from the truth
    lo, hi = chi2_ratio_interval(raw.size)
    assert lo < np.sqrt(np.mean(raw**2)) / (0.1 * DEG) < hi


def test_every_applied_error_is_recorded(truth):
    ch = ChannelSpec("alpha", sigma=0.1 * DEG, bias=0.2 * DEG, drift=1e-4, scale_factor=0.01, time_constant=0.2,
                     delay=0.1, quantization=0.01 * DEG, rate=4.0, phase=0.1, hold=False,
                     dropout_probability=0.02, dropout_mean_gap=2.0, location=(12.0, 0.0, 0.5))
    a = sense(truth, suite_of(ch))["alpha"].attrs
    assert a["units"] == "rad"
    expect = dict(sigma=0.1 * DEG, sensor_bias=0.2 * DEG, sensor_scale_factor=0.01, sensor_delay=0.1,
                  sensor_time_constant=0.2, sensor_drift=1e-4, sensor_quantization=0.01 * DEG, sensor_rate=4.0,
                  sensor_phase=0.1, sensor_hold=0, sensor_dropout_probability=0.02, sensor_dropout_mean_gap=2.0)
    for k, v in expect.items():
        assert a[k] == pytest.approx(v), k
    np.testing.assert_array_equal(a["sensor_location"], [12.0, 0.0, 0.5])


# ---------------------------------------------------------------------------- sampling and gaps
def test_time_axis_is_the_union_of_sample_instants(truth):
    suite = suite_of(ChannelSpec("p", rate=1.0, phase=0.25), ChannelSpec("q", rate=1.0),
                     ChannelSpec("range", rate=0.1), ChannelSpec("r", rate=0.5, hold=True))
    meas = sense(truth, suite)
    t = meas["time"].values
    expect = np.union1d(np.arange(0, 181.0), np.arange(0.25, 180.0, 1.0))
    np.testing.assert_allclose(t, expect, atol=1e-9)
    def where(name):
        return t[np.isfinite(meas[name].values)]
    np.testing.assert_allclose(where("p"), np.arange(0.25, 180.0, 1.0), atol=1e-9)
    np.testing.assert_allclose(where("q"), np.arange(0, 181.0), atol=1e-9)
    np.testing.assert_allclose(where("range"), np.arange(0, 181.0, 10.0), atol=1e-9)
    # Noise-free values are the truth at those instants.
    for name in ("p", "q", "range"):
        ok = np.isfinite(meas[name].values)
        np.testing.assert_allclose(meas[name].values[ok], truth[name].sel(time=t[ok]).values, rtol=0, atol=1e-9)
    # Sample-and-hold r (0.5 Hz): every output instant shows the latest even-second sample.
    held = truth["r"].sel(time=2.0 * np.floor(t / 2.0 + 1e-9)).values
    np.testing.assert_allclose(meas["r"].values, held, rtol=0, atol=1e-15)


def test_a_1hz_record_has_a_1hz_time_axis(truth):
    meas = sense(truth, load_suite("example3"))
    np.testing.assert_allclose(np.diff(meas["time"].values), 1.0, atol=1e-9)
    assert meas.sizes["time"] == 181


def test_dropouts_in_a_record_are_nan_at_the_set_rate(truth):
    p = 0.1
    meas = sense(truth, suite_of(ChannelSpec("q", rate=1.0, dropout_probability=p)), seed=4, runs=300)
    lost = np.isnan(meas["q"].values)
    assert abs(lost.mean() - p) < Z * math.sqrt(p * (1 - p) / lost.size)
    # The gaps differ between runs (independent realizations).
    assert not np.array_equal(lost[0], lost[1])


# ---------------------------------------------------------------------------- hand-derived cases
RAMP_T = np.arange(0, 20.0001, 0.05)


def test_lag_and_delay_of_a_ramp_through_sense():
    # north = c t; a lagged sensor reads c (t - tau + tau exp(-t / tau)); a delayed one
    # c (t - d) once t >= d, c * 0 before; both combined: the lag response shifted by d.
    c, tau, d = 40.0, 0.7, 0.35
    tr = make_truth(RAMP_T, north=c * RAMP_T, east=0.0, h=1000.0)
    lagged = sense(tr, suite_of(ChannelSpec("north", time_constant=tau)))["north"].values
    np.testing.assert_allclose(lagged, c * (RAMP_T - tau + tau * np.exp(-RAMP_T / tau)), atol=1e-9)
    delayed = sense(tr, suite_of(ChannelSpec("north", delay=d)))["north"].values
    np.testing.assert_allclose(delayed, c * np.maximum(RAMP_T - d, 0.0), atol=1e-9)
    both = sense(tr, suite_of(ChannelSpec("north", delay=d, time_constant=tau)))["north"].values
    ts = np.maximum(RAMP_T - d, 0.0)
    np.testing.assert_allclose(both, c * (ts - tau + tau * np.exp(-ts / tau)), atol=1e-9)


def test_quantization_through_sense(truth):
    step = 2.0
    meas = sense(truth, suite_of(ChannelSpec("h", quantization=step, sigma=0.5)), seed=1)
    k = meas["h"].values / step
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)
    assert meas["h"].attrs["sensor_quantization"] == step
    # Noise-free: within half a step of the truth.
    clean = sense(truth, suite_of(ChannelSpec("h", quantization=step)))
    assert np.max(np.abs(clean["h"].values - truth["h"].values)) <= step / 2 + 1e-9


def test_drift_variance_grows_linearly_through_sense():
    s = 0.01  # m s-1/2
    tr = make_truth(RAMP_T, north=0.0, east=0.0, h=0.0)
    meas = sense(tr, suite_of(ChannelSpec("north", drift=s, rate=1.0)), seed=9, runs=4000)
    b = meas["north"].values  # truth is 0: pure drift
    np.testing.assert_array_equal(b[:, 0], 0.0)  # zero at the record start
    lo, hi = chi2_ratio_interval(4000)
    for k in (5, 20):  # t = 5 s, 20 s: Var = s^2 t
        assert lo < np.sqrt(np.mean(b[:, k] ** 2)) / (s * math.sqrt(k)) < hi


def test_accelerometer_and_vane_lever_arms_in_a_steady_yaw_and_pitch():
    # Constant body rates omega = (0, q, r), so omega_dot = 0; sensors at r_vec = (l, 0, 0):
    # omega x r_vec = (0, r l, -q l) and omega x (omega x r_vec) = (-(q^2 + r^2) l, 0, 0).
    q, r, l = 0.05, 0.1, 15.0
    t = np.arange(0, 5.0001, 0.05)
    V, alpha = 120.0, 0.06
    tr = make_truth(t, ax=0.5, ay=0.0, az=-9.8, p=0.0, q=q, r=r, tas=V, alpha=alpha, beta=0.0)
    loc = (l, 0.0, 0.0)
    meas = sense(tr, suite_of(*(ChannelSpec(n, location=loc) for n in ("ax", "ay", "az", "tas", "alpha", "beta"))))
    np.testing.assert_allclose(meas["ax"].values, 0.5 - (q * q + r * r) * l, atol=1e-12)
    np.testing.assert_allclose(meas["ay"].values, 0.0, atol=1e-12)
    np.testing.assert_allclose(meas["az"].values, -9.8, atol=1e-12)
    # Vane on the boom: the point moves at (0, r l, -q l) relative to the c.g.
    u, w, v = V * math.cos(alpha), V * math.sin(alpha) - q * l, r * l
    np.testing.assert_allclose(meas["alpha"].values, math.atan2(w, u), atol=1e-14)
    np.testing.assert_allclose(meas["beta"].values, math.asin(v / math.sqrt(u * u + v * v + w * w)), atol=1e-14)
    np.testing.assert_allclose(meas["tas"].values, math.sqrt(u * u + v * v + w * w), atol=1e-12)
    assert list(meas["ax"].attrs["sensor_location"]) == [l, 0.0, 0.0]


def test_lever_arms_against_the_motion_of_the_sensor_point(truth):
    # Independent of the cross-product formulas: differentiate the sensor point's inertial
    # position p_s = p_cg + L^T r numerically. Accelerometer: L (p_s'' - g e_down); air data
    # of L (p_s' - wind). Second-order central differences at 20 Hz leave errors of order
    # dt^2/12 times the 4th derivative (measured: <= 4e-4 m s-2 and 1.1e-6 rad here); the
    # tolerances are ~5x that, while each lever-arm term (p_dot x r ~ 0.1, omega x omega x r
    # ~ 0.04 m s-2 at 20 m) is >= 10x the tolerance, so a wrong sign or a missing term fails.
    r = np.array([20.0, 1.0, -2.0])
    names = ("ax", "ay", "az", "tas", "alpha", "beta")
    meas = sense(truth, suite_of(*(ChannelSpec(n, location=tuple(r)) for n in names)))
    t = truth["time"].values
    L = frames.dcm_ned_to_body(truth["phi"].values, truth["theta"].values, truth["psi"].values)
    pos = np.stack([truth["north"].values, truth["east"].values, -truth["h"].values], -1)
    ps = pos + np.einsum("tji,j->ti", L, r)
    vs = np.gradient(ps, t, axis=0, edge_order=2)
    acc = np.gradient(vs, t, axis=0, edge_order=2)
    f = frames.specific_force_body(L, acc, gravity=truth.attrs["gravity"])
    wind = np.stack([truth[k].values for k in ("wind_n", "wind_e", "wind_d")], -1)
    air = frames.air_data_from_body_velocity(frames.body_air_velocity(L, vs, wind))
    expect = dict(ax=f[:, 0], ay=f[:, 1], az=f[:, 2], tas=air[0], alpha=air[1], beta=air[2])
    tol = dict(ax=2e-3, ay=2e-3, az=2e-3, tas=3e-4, alpha=6e-6, beta=6e-6)
    inner = slice(40, -40)  # away from the one-sided end differences
    for name in names:
        lever = meas[name].values - truth[name].values
        assert np.max(np.abs(lever[inner])) > 10 * tol[name], name  # the lever arm matters here...
        np.testing.assert_allclose(meas[name].values[inner], expect[name][inner], rtol=0, atol=tol[name],
                                   err_msg=name)  # ...and is right


# ---------------------------------------------------------------------------- radar and frames
def test_radar_site_moves_positions_and_range_bearing_stay_consistent(truth):
    site = RadarSite(north=1000.0, east=-2000.0, up=50.0)
    suite = suite_of(*(ChannelSpec(n) for n in ("north", "east", "h", "range", "bearing")), site=site)
    meas = sense(truth, suite)
    np.testing.assert_allclose(meas["north"].values, truth["north"].values - 1000.0, atol=1e-9)
    np.testing.assert_allclose(meas["east"].values, truth["east"].values + 2000.0, atol=1e-9)
    np.testing.assert_allclose(meas["h"].values, truth["h"].values - 50.0, atol=1e-9)
    rng = np.sqrt(meas["north"] ** 2 + meas["east"] ** 2 + meas["h"] ** 2).values
    np.testing.assert_allclose(meas["range"].values, rng, rtol=1e-13)
    np.testing.assert_allclose(meas["bearing"].values, np.arctan2(meas["east"], meas["north"]).values, atol=1e-13)
    assert (meas.attrs["radar_site_north"], meas.attrs["radar_site_east"], meas.attrs["radar_site_up"]) == (1000.0, -2000.0, 50.0)
    assert "truth_origin_lat" in meas.attrs and "origin_lat" not in meas.attrs


def test_default_site_is_the_truths_origin(truth):
    meas = sense(truth, suite_of(ChannelSpec("range"), ChannelSpec("bearing")))
    np.testing.assert_allclose(meas["range"].values, truth["range"].values, rtol=1e-13)
    np.testing.assert_allclose(meas["bearing"].values, truth["bearing"].values, atol=1e-13)
    assert meas.attrs["origin_lat"] == truth.attrs["origin_lat"]


def test_track_center_site_and_radar_location(truth):
    site = RadarSite(north=-30000.0, relative_to="track_center")
    meas = sense(truth, suite_of(ChannelSpec("north"), ChannelSpec("east"), site=site))
    n, e = truth["north"].values, truth["east"].values
    assert meas.attrs["radar_site_north"] == pytest.approx(0.5 * (n.min() + n.max()) - 30000.0)
    assert meas.attrs["radar_site_east"] == pytest.approx(0.5 * (e.min() + e.max()))
    # A transponder 10 m forward: its range differs from the c.g.'s by the projection.
    r = np.array([10.0, 0.0, 0.0])
    m2 = sense(truth, suite_of(ChannelSpec("range", location=tuple(r))))
    L = frames.dcm_ned_to_body(truth["phi"].values, truth["theta"].values, truth["psi"].values)
    d = np.einsum("tji,j->ti", L, r)
    pos = np.stack([n + d[:, 0], e + d[:, 1], truth["h"].values - d[:, 2]], -1)
    np.testing.assert_allclose(m2["range"].values, np.linalg.norm(pos, axis=1), rtol=1e-13)


# ---------------------------------------------------------------------------- reproducibility
def test_seeded_reproducible_and_seed_sensitive(truth):
    suite = load_suite("example5")
    a, b = sense(truth, suite, seed=42), sense(truth, suite, seed=42)
    c = sense(truth, suite, seed=43)
    for name in suite.names:
        np.testing.assert_array_equal(a[name].values, b[name].values)
        assert not np.allclose(a[name].values, c[name].values)


def test_adding_a_channel_changes_no_other_channels_noise(truth):
    base = load_suite("example3")
    more = parse_suite(base.text + '\n[channels.p]\nunits = "deg/s"\nsigma = 0.1\nrate = 1.0\n'
                       '\n[channels.ax]\nunits = "m s-2"\nsigma = 0.1\nrate = 1.0\ndropout_probability = 0.2\n')
    a, b = sense(truth, base, seed=7, runs=3), sense(truth, more, seed=7, runs=3)
    for name in base.names:
        np.testing.assert_array_equal(a[name].values, b[name].values)


def test_run_k_does_not_depend_on_the_number_of_runs(truth):
    ch = ChannelSpec("alpha", sigma=0.1 * DEG, drift=1e-4, dropout_probability=0.1, dropout_mean_gap=2.0, rate=1.0)
    single = sense(truth, suite_of(ch), seed=3)
    few, many = sense(truth, suite_of(ch), seed=3, runs=2), sense(truth, suite_of(ch), seed=3, runs=20)
    assert single["alpha"].dims == ("time",) and many["alpha"].dims == ("run", "time")
    np.testing.assert_array_equal(few["alpha"].values, many["alpha"].values[:2])
    np.testing.assert_array_equal(single["alpha"].values, many["alpha"].values[0])
    # ... and realizations are independent: the sample correlation of two runs' white noise
    # is ~ N(0, 1/n).
    noise = sense(truth, suite_of(ChannelSpec("q", sigma=1e-3, rate=1.0)), seed=3, runs=2)
    e = error(truth, noise, "q")
    assert abs(np.corrcoef(e[0], e[1])[0, 1]) < Z / math.sqrt(e.shape[1])


def test_measurement_dataset_follows_the_contract(truth, tmp_path):
    meas = sense(truth, load_suite("example1"), seed=1, runs=4)
    assert meas.attrs["kind"] == "measurements" and meas.attrs["Conventions"] == "CF-1.8"
    assert meas.attrs["sensors"] == "example1" and meas.attrs["example"] == 1 and meas.attrs["seed"] == 1
    assert meas.attrs["realizations"] == 4 and "[channels.ax]" in meas.attrs["sensors_config"]
    assert meas.attrs["gravity"] == truth.attrs["gravity"]
    path = write_flight_data(meas, tmp_path / "m.nc")
    back = read_flight_data(path, kind="measurements")
    for name in meas.data_vars:
        np.testing.assert_array_equal(back[name].values, meas[name].values)
        assert back[name].attrs["sigma"] == meas[name].attrs["sigma"]


# ---------------------------------------------------------------------------- CLI
def test_cli_round_trip(truth, tmp_path, capsys):
    truth_path = write_flight_data(truth, tmp_path / "truth.nc")
    out = tmp_path / "meas.nc"
    assert main([str(truth_path), "--sensors", "example2", "-o", str(out), "--seed", "8"]) == 0
    assert "meas.nc" in capsys.readouterr().out
    meas = read_flight_data(out, kind="measurements")
    expect = sense(read_flight_data(truth_path), load_suite("example2"), seed=8)
    for name in expect.data_vars:
        np.testing.assert_array_equal(meas[name].values, expect[name].values)
    assert meas["alpha"].attrs["sensor_bias"] == pytest.approx(0.5 * DEG)
    assert meas.attrs["truth_source"] == str(truth_path)
    out2 = tmp_path / "meas_runs.nc"
    assert main([str(truth_path), "--sensors", "example5", "-o", str(out2), "--runs", "3"]) == 0
    assert read_flight_data(out2)["range"].dims == ("run", "time")


def test_cli_bad_input_exits_2_with_a_message(truth, tmp_path, capsys):
    truth_path = write_flight_data(truth.drop_vars("q"), tmp_path / "truth.nc")
    sensors = tmp_path / "s.toml"
    sensors.write_text("[channels.q]\nsigma = -1\n")
    out = str(tmp_path / "m.nc")
    assert main([str(truth_path), "--sensors", str(sensors), "-o", out]) == 2
    assert f"{sensors}: channels.q.sigma: expected a value >= 0" in capsys.readouterr().err
    sensors.write_text('[channels.q]\nunits = "rad s-1"\nsigma = 1\n')
    assert main([str(truth_path), "--sensors", str(sensors), "-o", out]) == 2
    assert f"{sensors}: channels.q: the truth {truth_path} has no variable 'q'" in capsys.readouterr().err
    assert main([str(tmp_path / "none.nc"), "--sensors", "example1", "-o", out]) == 2
    assert "none.nc: no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(truth_path), "--sensors", "example1", "-o", out, "--runs", "0"])


def test_add_parser_wires_the_verb():
    import argparse

    parser = argparse.ArgumentParser(prog="testbed")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    args = parser.parse_args(["sense", "t.nc", "--sensors", "example1", "-o", "m.nc", "--runs", "5"])
    assert (args.truth, args.sensors, args.output, args.seed, args.runs) == ("t.nc", "example1", "m.nc", 0, 5)
    assert args.run is run


def test_a_truth_in_degrees_and_knots_makes_the_same_record(truth):
    """sense() reads the truth through its units (the contract's rule): a truth written in
    degrees, knots and feet, with its time in ms, gives the SI truth's record. It was read as
    radians and m/s and labelled so (alpha 3.0 'rad')."""
    from testbed.units import FOOT, KNOT

    suite = load_suite("example5")
    ref = sense(truth, suite, seed=7)
    other = truth.copy()
    for name in ("phi", "theta", "psi", "alpha", "beta"):
        other[name] = ("time", np.degrees(truth[name].values), {"units": "deg"})
    other["tas"] = ("time", truth["tas"].values / KNOT, {"units": "kt"})
    other["h"] = ("time", truth["h"].values / FOOT, {"units": "ft"})
    other = other.assign_coords(time=("time", truth["time"].values * 1e3, {"units": "ms"}))
    got = sense(other, suite, seed=7)
    for name in ref.data_vars:
        np.testing.assert_allclose(got[name].values, ref[name].values, rtol=1e-12, atol=1e-9, err_msg=name)
        assert got[name].attrs["units"] == ref[name].attrs["units"]
    np.testing.assert_allclose(got["time"].values, ref["time"].values, atol=1e-9)


# ---------------------------------------------------------------------------- audit of 2026-12-15
def test_units_given_in_code_are_refused_unless_si():
    """A ChannelSpec takes SI values: units="deg" with sigma=0.1 applied 0.1 rad (5.7 deg)."""
    from testbed.sensors import SensorConfigError

    with pytest.raises(SensorConfigError, match=r"channels\.alpha\.units: 'deg'.*SI"):
        ChannelSpec("alpha", sigma=0.1, units="deg")
    assert ChannelSpec("alpha", sigma=0.1, units="rad").sigma == 0.1
    # a file's channel, converted, keeps its unit for the record (and dataclasses.replace works)
    import dataclasses

    ch = load_suite("example2").channel("alpha")
    assert ch.units == "deg" and dataclasses.replace(ch, sigma=0.0).bias == ch.bias


def test_a_sensors_file_without_units_is_refused():
    """Read as SI, an alpha bias of 0.5 was 28.6 deg and a tas bias of 5 was 9.7 kt."""
    from testbed.sensors import SensorConfigError

    with pytest.raises(SensorConfigError, match=r"x\.toml: channels\.alpha\.units: missing; the bias of alpha "
                                                  r"needs a unit.*'rad' \(SI\) or 'deg'"):
        parse_suite("[channels.alpha]\nbias = 0.5\n", "x.toml")
    # unit-free keys need none
    assert parse_suite("[channels.alpha]\nscale_factor = 0.01\nrate = 1.0\n", "x.toml").channel("alpha").rate == 1.0
    with pytest.raises(SensorConfigError, match="nautical miles.*nmi"):
        parse_suite('[channels.range]\nunits = "NM"\nsigma = 0.5\n', "x.toml")


def test_measured_angles_are_written_within_plus_minus_pi(truth):
    """A 2-deg heading bias took a heading of 180.4 deg to 182.4 (the truth's branch)."""
    meas = sense(truth, suite_of(ChannelSpec("psi", bias=3.0 * DEG, sigma=0.5 * DEG)), seed=1)
    assert np.nanmax(np.abs(meas["psi"].values)) <= math.pi
    # the truth's heading passes 180 deg in this turn: the wrap is exercised
    assert np.max(np.abs(truth["psi"].values)) > math.pi - 3.0 * DEG
    e = frames.wrap_angle(meas["psi"].values - at(truth, meas, "psi"))
    assert abs(e.mean() - 3.0 * DEG) < Z * 0.5 * DEG / math.sqrt(e.size)


def test_quantized_angles_are_written_within_minus_pi_pi_too(truth):
    """The quantizer came after the wrap: a 7-deg step took 179 deg to 182, a 1-deg one to +180."""
    for step in (7.0, 1.0):
        meas = sense(truth, suite_of(ChannelSpec("psi", bias=2.0 * DEG, sigma=0.5 * DEG, quantization=step * DEG)),
                     seed=2)
        v = meas["psi"].values
        assert np.all((v >= -math.pi) & (v < math.pi)), step


def test_a_truth_with_a_nan_is_refused_naming_the_variable(truth):
    """One NaN, lagged, took 2301 of 2401 samples, and sense exited 0."""
    from testbed.errors import FlightDataError

    bad = truth.copy(deep=True)
    bad["alpha"].values[100] = np.nan
    with pytest.raises(FlightDataError, match=r"the truth of channel 'alpha'.*1 non-finite value.*t = 5 s"):
        sense(bad, suite_of(ChannelSpec("alpha", time_constant=0.5)))
