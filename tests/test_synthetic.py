"""testbed.synthetic.kinematic_truth: the contract identities hold, to the accuracy of the check.

Two independent ways of checking:

* the shared checker (../shared/tools/flightdata_check.py, written apart from testbed):
  it differentiates with np.gradient (2nd order), so on an exactly consistent record its
  residuals are pure truncation error ~ dt^2 f'''/6 and must fall by 4.00x when the rate
  doubles. An inconsistency (wrong sign, a missing wind term, a lag) would not shrink.
* our own 5-point (4th-order) differences: residuals ~ dt^4 f^(5)/30, 16x per halving.
"""

import importlib.util
import time
from pathlib import Path

import numpy as np
import pytest

from testbed import frames as F
from testbed.io import read_flight_data, validate_flight_data, write_flight_data
from testbed.synthetic import TRUTH_VARIABLES, kinematic_truth

SHARED = Path(__file__).resolve().parents[2] / "shared"


def _load_checker():
    spec = importlib.util.spec_from_file_location("flightdata_check", SHARED / "tools" / "flightdata_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


CHECK = _load_checker()


@pytest.fixture(scope="module")
def truth():
    return kinematic_truth()


@pytest.fixture(scope="module")
def truth40():
    return kinematic_truth(rate=40.0)


def _d5(x, dt):
    """4th-order central difference, NaN at the two samples at each end."""
    d = np.full_like(x, np.nan)
    d[2:-2] = (x[:-4] - 8 * x[1:-3] + 8 * x[3:-1] - x[4:]) / (12 * dt)
    return d


INNER = slice(2, -2)

# Checker residuals measured at 20 Hz on the defaults (rms): p 2.2e-4 deg/s, q 5.3e-6,
# r 1.6e-5, ax 4.3e-6 m/s2, ay 4.3e-5, az 1.5e-5, pos-vel 1.1e-4 m/s -- all the dt^2 error
# of np.gradient during the 2-s roll ramps (p''' ~ 0.5 deg/s^4). Bounds are ~2.5x those:
# room for platform rounding, far below any physical inconsistency (a wind term left out
# of the acceleration is ~0.03 m/s2; a missing sin(theta) term in p is ~0.1 deg/s).
CHECKER_BOUNDS = {
    "euler_kin_p_rms_deg_s": 5e-4,
    "euler_kin_q_rms_deg_s": 1.5e-5,
    "euler_kin_r_rms_deg_s": 4e-5,
    "specific_force_ax_rms": 1e-5,
    "specific_force_ay_rms": 1e-4,
    "specific_force_az_rms": 4e-5,
    "pos_vel_rms": 3e-4,
    # Algebraic relations: rounding only (1e-14 relative of 230 m/s and of angles).
    "tas_rms": 1e-12,
    "alpha_rms_deg": 1e-12,
    "beta_rms_deg": 1e-12,
    "range_rms": 1e-9,
    "bearing_rms_deg": 1e-12,
}


def test_checker_identities(truth):
    res = CHECK.truth_residuals(truth)
    for key, bound in CHECKER_BOUNDS.items():
        assert res[key] < bound, (key, res[key])
    # The air-relative track turns exactly 180 deg; the body heading differs from it by
    # ~alpha * mu where the time-varying wind asks for a small bank (0.9 deg at the end):
    # 0.035 deg measured.
    assert res["heading_change_deg"] == pytest.approx(180.0, abs=0.1)
    assert res["duration_s"] == 180.0
    # Bank from coordination: nominal 30 deg; the climb and alpha add ~0.8 deg.
    assert 29.5 < res["max_abs_phi_deg"] < 31.5
    assert res["max_abs_beta_deg"] < 1e-12


def test_checker_residuals_are_only_its_differencing_error(truth, truth40):
    r20, r40 = CHECK.truth_residuals(truth), CHECK.truth_residuals(truth40)
    for key in ("euler_kin_p_rms_deg_s", "euler_kin_q_rms_deg_s", "euler_kin_r_rms_deg_s",
                "specific_force_ax_rms", "specific_force_ay_rms", "specific_force_az_rms", "pos_vel_rms"):
        # Second-order convergence: 4.000 measured; any O(1) inconsistency would give ~1.
        assert r20[key] / r40[key] == pytest.approx(4.0, rel=0.02), key


def test_euler_kinematics_4th_order(truth):
    dt = 1.0 / 20.0
    phi, theta, psi = (truth[k].values for k in ("phi", "theta", "psi"))
    pqr = F.body_rates_from_euler_rates(phi, theta, _d5(phi, dt), _d5(theta, dt), _d5(np.unwrap(psi), dt))
    # dt^4/30 * p^(5): measured max 3.8e-8 rad/s (p), 5e-10 (q), 1.6e-9 (r).
    for est, k in zip(pqr, "pqr"):
        np.testing.assert_allclose(est[INNER], truth[k].values[INNER], rtol=0, atol=1e-7)


def test_specific_force_4th_order(truth):
    dt = 1.0 / 20.0
    L = F.dcm_ned_to_body(*(truth[k].values for k in ("phi", "theta", "psi")))
    a = np.stack([_d5(truth[k].values, dt) for k in ("vn", "ve", "vd")], axis=-1)
    f = F.specific_force_body(L[INNER], a[INNER], gravity=truth.attrs["gravity"])
    # Measured max 1.5e-7 m/s2 (ay channel, roll ramps); 5e-7 bound.
    for i, k in enumerate(("ax", "ay", "az")):
        np.testing.assert_allclose(f[:, i], truth[k].values[INNER], rtol=0, atol=5e-7)


def test_position_is_the_integral_of_velocity(truth):
    dt = 1.0 / 20.0
    # 5-point derivative of the Gauss-Legendre integral: measured max 1.5e-7 m/s.
    np.testing.assert_allclose(_d5(truth["north"].values, dt)[INNER], truth["vn"].values[INNER], atol=5e-7)
    np.testing.assert_allclose(_d5(truth["east"].values, dt)[INNER], truth["ve"].values[INNER], atol=5e-7)
    np.testing.assert_allclose(_d5(truth["h"].values, dt)[INNER], -truth["vd"].values[INNER], atol=5e-7)


def test_algebraic_relations_exact(truth):
    v = {k: truth[k].values for k in TRUTH_VARIABLES}
    L = F.dcm_ned_to_body(v["phi"], v["theta"], v["psi"])
    q = np.stack([v["qw"], v["qx"], v["qy"], v["qz"]], axis=-1)
    # Rounding of O(1) quantities: 1e-12.
    np.testing.assert_allclose(F.dcm_from_quat(q), L, atol=1e-12)
    assert np.all(v["qw"] >= 0)
    uvw = F.body_air_velocity(L, np.stack([v["vn"], v["ve"], v["vd"]], -1),
                              np.stack([v["wind_n"], v["wind_e"], v["wind_d"]], -1))
    tas, alpha, beta = F.air_data_from_body_velocity(uvw)
    np.testing.assert_allclose(tas, v["tas"], atol=1e-10)  # 1e-12 relative of 230 m/s
    np.testing.assert_allclose(alpha, v["alpha"], atol=1e-12)
    np.testing.assert_allclose(beta, v["beta"], atol=1e-12)
    rng, brg = F.radar_range_bearing(v["north"], v["east"], v["h"])
    np.testing.assert_array_equal(rng, v["range"])
    np.testing.assert_array_equal(brg, v["bearing"])
    spd, frm = F.wind_speed_direction(v["wind_n"], v["wind_e"])
    np.testing.assert_array_equal(spd, v["wind_speed"])
    np.testing.assert_array_equal(frm, v["wind_from"])


def test_coordinated_and_constant_airspeed(truth):
    # Coordination is solved in closed form (wind acceleration included), so the lateral
    # specific force is zero to rounding of ~10 m/s2 terms, and sideslip is zero.
    assert np.max(np.abs(truth["ay"].values)) < 1e-12
    assert np.max(np.abs(truth["beta"].values)) < 1e-12
    np.testing.assert_allclose(truth["tas"].values, 230.0, atol=1e-10)


def test_maneuver_shape(truth):
    t = truth["time"].values
    assert t[0] == 0.0 and t[-1] == 180.0 and np.allclose(np.diff(t), 0.05)
    # Level at the ends (tanh ramps of tau = 4 s, >= 12 s from the ends): climb < 0.1 m/s
    # apart from the 0.2 m/s mean + 0.3 m/s sinusoidal vertical wind.
    hdot = -truth["vd"].values
    wind_up = -truth["wind_d"].values
    assert abs(hdot[0] - wind_up[0]) < 1e-2 and abs(hdot[-1] - wind_up[-1]) < 1e-2
    # Mid-turn: air-relative climb 5 m/s, bank ~30 deg right, pitch ~ alpha + gamma.
    mid = t.size // 2
    assert hdot[mid] - wind_up[mid] == pytest.approx(5.0, abs=1e-6)
    assert np.degrees(truth["phi"].values[mid]) == pytest.approx(30.0, abs=1.0)
    # Flight-path angle (air-relative) from attitude and air data, zero sideslip:
    # sin(gamma) = cos(a) sin(th) - sin(a) cos(ph) cos(th): exact, so pitch is alpha + gamma
    # with alpha rotated by the bank (theta ~ gamma + alpha cos(phi)).
    a, th, ph = (truth[k].values for k in ("alpha", "theta", "phi"))
    sin_gamma = (hdot - wind_up) / 230.0
    np.testing.assert_allclose(np.cos(a) * np.sin(th) - np.sin(a) * np.cos(ph) * np.cos(th), sin_gamma, atol=1e-12)
    # alpha = alpha_1g * load factor: 3 deg level, 3 deg / cos(30 deg) in the turn.
    assert np.degrees(truth["alpha"].values[0]) == pytest.approx(3.0, abs=0.01)
    assert np.degrees(truth["alpha"].values[mid]) == pytest.approx(3.0 / np.cos(np.radians(30)), abs=0.05)
    # The wind varies with altitude (shear 0.004 1/s over ~600 m) and time.
    assert np.ptp(truth["wind_n"].values) > 2.0 and np.ptp(truth["wind_d"].values) > 0.5
    # Starts where asked, relative to the radar.
    assert (truth["north"].values[0], truth["east"].values[0], truth["h"].values[0]) == (-20000.0, 15000.0, 3000.0)


def test_left_turn_and_other_parameters():
    ds = kinematic_truth(duration=120.0, rate=10.0, bank_deg=20.0, turn_deg=-90.0, climb_rate=0.0,
                         tas=150.0, heading_deg=45.0, wind=(0.0, 0.0, 0.0), wind_shear=(0.0, 0.0),
                         wind_amplitude=(0.0, 0.0, 0.0))
    res = CHECK.truth_residuals(ds)
    assert res["heading_change_deg"] == pytest.approx(-90.0, abs=1e-6)
    assert np.min(np.degrees(ds["phi"].values)) == pytest.approx(-20.0, abs=0.5)
    assert res["altitude_gain_m"] == pytest.approx(0.0, abs=1e-9)
    assert np.degrees(ds["psi"].values[0]) == pytest.approx(45.0, abs=1e-6)
    assert ds.sizes["time"] == 1201


def test_turn_that_does_not_fit_is_refused():
    with pytest.raises(ValueError, match="needs duration"):
        kinematic_truth(duration=60.0)


def test_contract_attributes_and_file_round_trip(truth, tmp_path):
    validate_flight_data(truth, source="kinematic_truth", kind="truth")
    assert truth.attrs["kind"] == "truth" and truth.attrs["gravity"] == 9.80665
    for a in ("title", "source", "history", "origin_lat", "origin_lon", "origin_alt"):
        assert a in truth.attrs
    assert set(TRUTH_VARIABLES) <= set(truth.data_vars)
    back = read_flight_data(write_flight_data(truth, tmp_path / "truth.nc"), kind="truth")
    for k in TRUTH_VARIABLES:
        np.testing.assert_array_equal(back[k].values, truth[k].values)


def test_fast():
    kinematic_truth()  # warm caches (first xarray construction imports lazily)
    best = min(_timed(kinematic_truth) for _ in range(3))
    # ~15 ms measured; the budget is 50 ms. 0.2 s keeps slow CI runners from flaking.
    assert best < 0.2


def _timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0
