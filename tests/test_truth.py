"""Truth from JSBSim against the identities the contract implies, and the maneuver's shape.

Tolerance policy.  The truth is sampled at 20 Hz from a 120 Hz integration, and the pilot's
commands are held for 1/60 s, so angular accelerations have small steps.  Derivatives here
use a 5-point central stencil (error h^4/30 f^(5) on smooth segments); at a command step
the error is of order h * (jump in angular acceleration), a few 1e-3 deg/s.  Each tolerance
below is (a) above that derivative error and (b) at least ten times below the default
sensor noise of the channel (rates 0.1 deg/s, accelerometers 0.01 g, air data 1 kt /
0.1 deg), so a residual that passes is invisible to every estimate made from this truth.
"""
import dataclasses
import importlib.util
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from testbed import frames
from testbed.cli import main as cli_main
from testbed.io import read_flight_data, validate_flight_data, write_flight_data
from testbed.sim import fly as fly_module
from testbed.sim.fly import FlightError, fly, fly_cached
from testbed.sim.maneuver import DEFAULT_MANEUVER, Limits, load_maneuver, parse_maneuver
from testbed.units import KNOT

DEG = math.pi / 180
OMEGA_EARTH = 7.292115e-5  # rad s-1, WGS-84
SHARED = Path(__file__).resolve().parents[2] / "shared"


@pytest.fixture(scope="module")
def truth():
    return fly()


def d5(x, h):
    """5-point central derivative; NaN at the two end samples on each side."""
    d = np.full_like(x, np.nan)
    d[2:-2] = (x[:-4] - 8 * x[1:-3] + 8 * x[3:-1] - x[4:]) / (12 * h)
    return d


def rms(x):
    return float(np.sqrt(np.nanmean(np.asarray(x) ** 2)))


def test_truth_follows_the_contract(truth, tmp_path):
    validate_flight_data(truth, "truth")
    assert truth.attrs["kind"] == "truth"
    for name in ("ax", "ay", "az", "p", "q", "r", "phi", "theta", "psi", "tas", "alpha", "beta", "range",
                 "bearing", "h", "north", "east", "vn", "ve", "vd", "wind_n", "wind_e", "wind_d",
                 "qw", "qx", "qy", "qz"):
        assert name in truth and truth[name].dims == ("time",), name
        assert np.all(np.isfinite(truth[name].values)), name
    t = truth["time"].values
    assert t[0] == 0.0 and t[-1] == pytest.approx(180.0) and np.allclose(np.diff(t), 0.05)
    for key in ("origin_lat", "origin_lon", "origin_alt", "gravity", "source", "maneuver_text",
                "jsbsim_version", "testbed_version"):
        assert key in truth.attrs, key
    assert "737" in truth.attrs["source"] and "JSBSim" in truth.attrs["source"]
    path = write_flight_data(truth, tmp_path / "truth.nc")
    back = read_flight_data(path, kind="truth")
    np.testing.assert_array_equal(back["phi"].values, truth["phi"].values)


def test_euler_kinematics_match_body_rates(truth):
    h = 0.05
    phi, theta, psi = truth["phi"].values, truth["theta"].values, np.unwrap(truth["psi"].values)
    pqr = frames.body_rates_from_euler_rates(phi, theta, d5(phi, h), d5(theta, h), d5(psi, h))
    for name, est in zip("pqr", pqr):
        res = est - truth[name].values
        # rms below 0.005 deg/s and every sample below 0.05 deg/s (command steps): the gyro
        # noise is 0.1 deg/s
        assert rms(res) < 0.005 * DEG, name
        assert np.nanmax(np.abs(res)) < 0.05 * DEG, name


def test_quaternion_matches_euler(truth):
    q = np.stack([truth[k].values for k in ("qw", "qx", "qy", "qz")], -1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    L = frames.dcm_ned_to_body(truth["phi"].values, truth["theta"].values, truth["psi"].values)
    np.testing.assert_allclose(frames.dcm_from_quat(q), L, atol=1e-12)


def test_air_data_equal_inertial_velocity_minus_wind(truth):
    L = frames.dcm_ned_to_body(truth["phi"].values, truth["theta"].values, truth["psi"].values)
    v = np.stack([truth[k].values for k in ("vn", "ve", "vd")], -1)
    w = np.stack([truth[k].values for k in ("wind_n", "wind_e", "wind_d")], -1)
    tas, alpha, beta = frames.air_data_from_body_velocity(frames.body_air_velocity(L, v, w))
    # the same instant, the same rotation: only rounding and JSBSim's float32-free doubles remain
    np.testing.assert_allclose(tas, truth["tas"].values, rtol=1e-9)
    np.testing.assert_allclose(alpha, truth["alpha"].values, atol=1e-9)
    np.testing.assert_allclose(beta, truth["beta"].values, atol=1e-9)


def test_radar_and_position_identities(truth):
    n, e, hh = truth["north"].values, truth["east"].values, truth["h"].values
    rng, brg = frames.radar_range_bearing(n, e, hh)
    np.testing.assert_allclose(truth["range"].values, rng, rtol=1e-12)
    np.testing.assert_allclose(frames.wrap_angle(truth["bearing"].values - brg), 0.0, atol=1e-12)
    h = 0.05
    # position differentiated vs velocity: 5-point error h^4/30 * a''' ~ 1e-6 m/s; the radar's
    # range noise is 10 m per second
    assert rms(d5(n, h) - truth["vn"].values) < 1e-3
    assert rms(d5(e, h) - truth["ve"].values) < 1e-3
    assert rms(d5(hh, h) + truth["vd"].values) < 1e-3


def test_specific_force_is_what_an_accelerometer_reads(truth):
    """f = L (a + 2 Omega x v - g n) on a round rotating Earth; the flat relation's residue
    is the Coriolis term and the tilt of the local vertical, both measured and bounded."""
    h = 0.05
    t = truth["time"].values
    L = frames.dcm_ned_to_body(truth["phi"].values, truth["theta"].values, truth["psi"].values)
    v = np.stack([truth[k].values for k in ("vn", "ve", "vd")], -1)
    a = np.stack([d5(v[:, i], h) for i in range(3)], -1)
    f = np.stack([truth[k].values for k in ("ax", "ay", "az")], -1)
    lat0, lon0 = truth.attrs["origin_lat"] * DEG, truth.attrs["origin_lon"] * DEG
    C0 = frames.ecef_to_ned_matrix(lat0, lon0)
    Cl = frames.ecef_to_ned_matrix(truth["latitude"].values * DEG, truth["longitude"].values * DEG)
    local_down = np.einsum("ij,nj->ni", C0, Cl[:, 2, :])  # local vertical in site axes
    omega = C0 @ np.array([0.0, 0.0, OMEGA_EARTH])
    coriolis = 2.0 * np.cross(omega, v)
    g_eff = np.nanmedian(np.linalg.norm((a + coriolis - np.einsum("nji,nj->ni", L, f))[2:-2], axis=1))
    round_earth = np.einsum("nij,nj->ni", L, a + coriolis - g_eff * local_down) - f
    sl = slice(2, -2)
    # normal gravity varies 1.7e-3 m/s2 over the 550 m climb; 0.003 m/s2 is 1/30 of 0.01 g
    assert rms(round_earth[sl]) < 0.003
    flat = np.einsum("nij,nj->ni", L, a - np.array([0.0, 0.0, truth.attrs["gravity"]])) - f
    # the flat relation cannot be better than those two terms allow, nor worse than their sum
    bound = np.max(np.linalg.norm(coriolis, axis=1)) + g_eff * np.max(
        np.arccos(np.clip(local_down[:, 2], -1, 1)))
    flat_rms = np.sqrt(np.nanmean(flat[sl] ** 2, axis=0))
    assert np.all(flat_rms < bound)
    assert rms(flat[sl]) > 3 * rms(round_earth[sl])
    np.testing.assert_allclose(truth.attrs["flat_earth_specific_force_residual_rms_m_s2"], flat_rms, rtol=0.05)
    assert 9.76 < truth.attrs["gravity"] < 9.80
    del t


def test_independent_checker_agrees(truth):
    spec = importlib.util.spec_from_file_location("flightdata_check", SHARED / "tools" / "flightdata_check.py")
    chk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(chk)
    res = chk.truth_residuals(truth)
    # its 3-point gradient at 20 Hz: h^2/6 * angular jerk, a few 1e-3 deg/s in the roll-in
    for k in "pqr":
        assert res[f"euler_kin_{k}_rms_deg_s"] < 0.01
    assert res["tas_rms"] < 1e-6 and res["alpha_rms_deg"] < 1e-6 and res["beta_rms_deg"] < 1e-6
    assert res["range_rms"] < 1e-6 and res["bearing_rms_deg"] < 1e-9
    # flat-Earth specific force: Coriolis (2 Omega V = 0.03 m/s2) dominates; under 0.5% of g
    for k in ("ax", "ay", "az"):
        assert res[f"specific_force_{k}_rms"] < 0.05


def test_default_maneuver_shape(truth):
    t = truth["time"].values
    psi = np.unwrap(truth["psi"].values)
    assert abs(abs(psi[-1] - psi[0]) / DEG - 180.0) <= 3.0
    assert truth["altitude"].values[-1] - truth["altitude"].values[0] > 400.0  # climbs at 4 m/s for 165 s
    assert np.all(np.diff(truth["altitude"].values[t > 20]) > 0)  # rising throughout the turn
    bank = truth["phi"].values[(t > 40) & (t < 120)]
    assert np.all(np.abs(bank / DEG - 30.0) < 2.0)
    roll_in = 15.0 + 30.0 / 4.0  # phase start + bank / roll-rate limit
    assert np.max(np.abs(truth["beta"].values[t > roll_in])) < 0.5 * DEG
    # the radar site sits 20 to 40 km from the turn
    turning = (t > 15) & (t < 140)
    assert 20e3 < truth["range"].values[turning].min() and truth["range"].values[turning].max() < 40e3
    wind_speed, _ = frames.wind_speed_direction(truth["wind_n"].values, truth["wind_e"].values)
    assert 15.0 < wind_speed.min() and wind_speed.max() < 35.0  # tens of knots, sheared


def test_flying_twice_gives_identical_truth(truth):
    again = fly()
    for name in truth.data_vars:
        np.testing.assert_array_equal(again[name].values, truth[name].values, err_msg=name)


def test_cache_flies_each_maneuver_once(tmp_path, monkeypatch):
    first = fly_cached(None, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.nc"))) == 1

    def refuse(*a, **k):
        raise AssertionError("flew again despite the cache")

    monkeypatch.setattr(fly_module, "fly", refuse)
    second = fly_cached(None, cache_dir=tmp_path)
    np.testing.assert_array_equal(first["tas"].values, second["tas"].values)


def _edited(**changes):
    d = tomllib.loads(DEFAULT_MANEUVER.read_text())
    for key, value in changes.items():
        section, _, name = key.rpartition(".")
        (d.setdefault(section, {}) if section else d)[name] = value
    return parse_maneuver(d, text=str(d), source="edited.toml")


def test_stall_is_an_error_with_time_and_state():
    m = dataclasses.replace(load_maneuver(), limits=Limits(alpha_max=2.5 * DEG))
    with pytest.raises(FlightError, match=r"t = \d+\.\d\d s: the 737 stalled \(alpha .* state: h="):
        fly(m)


def test_ground_and_trim_failures_are_errors():
    with pytest.raises(FlightError, match="hit the ground"):
        fly(_edited(**{"limits.min_height_m": 7000.0}))
    with pytest.raises(FlightError, match="trim failed"):
        fly(_edited(**{"initial.airspeed_kt": 60.0}))


def test_the_initial_flight_path_angle_is_flown():
    """``initial.flight_path_deg`` was parsed and then lost (JSBSim's ic/vt-fps, set after
    ic/gamma-rad, reset it to level): a 3-deg descent started level, bit-identical to the
    file without it."""
    # started over the radar site, so that the flat frame's level is the aircraft's (30 km
    # out it tilts by 0.25 deg)
    ds = fly(_edited(**{"initial.flight_path_deg": -3.0, "initial.north_m": 0.0, "initial.east_m": 0.0,
                        "duration_s": 2.0}))
    # the air-relative path angle (JSBSim's gamma; in the maneuver's 40-kt wind the inertial
    # one is 10 % flatter); measured -3.00
    gamma = np.degrees(np.arcsin(-(ds["vd"] - ds["wind_d"]) / ds["tas"]))
    assert float(gamma[0]) == pytest.approx(-3.0, abs=0.02)


def test_cli_writes_nothing_when_the_flight_fails(tmp_path, capsys):
    bad = tmp_path / "stall.toml"
    bad.write_text(DEFAULT_MANEUVER.read_text() + "\n[limits]\nalpha_max_deg = 2.5\n")
    out = tmp_path / "truth.nc"
    code = cli_main(["fly", str(bad), "-o", str(out), "--no-cache"])
    assert code == 2
    assert not out.exists()
    assert "stall.toml" in capsys.readouterr().err


def test_cli_fly_writes_a_contract_file(tmp_path):
    out = tmp_path / "t.nc"
    assert cli_main(["fly", "-o", str(out), "--cache-dir", str(tmp_path / "cache")]) == 0
    ds = read_flight_data(out, kind="truth")
    assert ds.sizes["time"] == 3601
    with xr.open_dataset(out) as raw:
        assert raw.attrs["Conventions"] == "CF-1.8"
        assert raw["phi"].attrs["units"] == "rad"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rising_turn_180_md11_turbulence", "rising_turn_180_c172x",
                                  "f16_high_alpha", "f16_loop"])
def test_every_shipped_maneuver_flies(name):
    m = load_maneuver(name)
    ds = fly(m)
    validate_flight_data(ds, name)
    assert ds.sizes["time"] == round(m.duration * m.output_rate) + 1
    assert ds.attrs["aircraft"] == m.aircraft
    t = ds["time"].values
    if name.startswith("rising_turn"):
        psi = np.unwrap(ds["psi"].values)
        assert abs(abs(psi[-1] - psi[0]) / DEG - 180.0) <= 3.0
        assert ds["altitude"].values[-1] > ds["altitude"].values[0] + 50.0
    if name == "f16_high_alpha":
        assert ds["alpha"].values.max() > 15 * DEG
    if name == "f16_loop":
        # pitch passes the vertical twice: Euler roll and yaw flip by 180 deg there
        assert np.max(np.abs(ds["theta"].values)) > 85 * DEG
        assert np.any(np.abs(ds["phi"].values) > 170 * DEG)
        q = np.stack([ds[k].values for k in ("qw", "qx", "qy", "qz")], -1)
        # the quaternion stays continuous through the vertical (up to its sign)
        dots = np.abs(np.sum(q[1:] * q[:-1], axis=-1))
        assert dots.min() > math.cos(10 * DEG / 2)
    del t


def test_missed_targets_are_noted():
    """A target the pilot cannot reach (a 60-deg bank at 390 kt losing speed at full throttle,
    a roll rate flown at 60 %) was flown without a word. pilot_notes compares each phase's end
    with its targets: on a truth that holds 380 kt where the phase asks 390, and turns 80 of
    the 90 deg asked, both are named; the phases' sum against duration_s too."""
    from testbed.sim.fly import pilot_notes
    from testbed.sim.maneuver import Phase

    t = np.arange(0.0, 60.0, 0.5)
    n = t.size
    ds = xr.Dataset({"tas": ("time", np.full(n, 380 * KNOT)), "phi": ("time", np.full(n, 0.5)),
                     "psi": ("time", np.radians(np.linspace(0.0, 80.0, n))), "altitude": ("time", np.full(n, 6000.0)),
                     "theta": ("time", np.zeros(n)), "alpha": ("time", np.zeros(n)), "az": ("time", np.full(n, -9.81)),
                     "vd": ("time", np.zeros(n)), "wind_d": ("time", np.zeros(n)), "p": ("time", np.zeros(n)),
                     "q": ("time", np.zeros(n))}, coords={"time": t}, attrs={"gravity": 9.81})
    m = dataclasses.replace(load_maneuver(), duration=60.0, phases=(
        Phase("turn", 60.0, ("turn", np.radians(90.0)), ("climb_rate", 0.0), ("airspeed", 390 * KNOT)),))
    notes = pilot_notes(m, ds)
    assert len(notes) == 2
    assert notes[0].startswith("phase[0] (turn, 0-60 s): turn target 90 deg, flown 80 deg")
    assert "airspeed target 390 kt, flown 380 kt" in notes[1]
    # a phase duration_s cuts short is not a missed target: only the mismatch is noted
    longer = dataclasses.replace(m, duration=50.0)
    assert pilot_notes(longer, ds) == ["the phases take 60 s and the flight duration_s is 50 s: the flight ends "
                                       "inside the phases"]
    ok = dataclasses.replace(m, phases=(Phase("turn", 60.0, ("turn", np.radians(80.0)), ("climb_rate", 0.0),
                                              ("airspeed", 381 * KNOT)),))
    assert pilot_notes(ok, ds) == []


def test_a_target_is_judged_over_the_phases_last_quarter():
    """An airspeed that reaches its target only in the phase's last 2 s is a miss: the window is
    the last quarter of the phase (here 15 s), at least its last 2 s (it was at most 2 s)."""
    from testbed.sim.fly import pilot_notes
    from testbed.sim.maneuver import Phase

    t = np.arange(0.0, 60.0, 0.5)
    n = t.size
    tas = np.where(t < 57.0, 380.0, 390.0) * KNOT
    ds = xr.Dataset({"tas": ("time", tas), "phi": ("time", np.zeros(n)), "psi": ("time", np.zeros(n)),
                     "altitude": ("time", np.full(n, 6000.0)), "theta": ("time", np.zeros(n)),
                     "alpha": ("time", np.zeros(n)), "az": ("time", np.full(n, -9.81)), "vd": ("time", np.zeros(n)),
                     "wind_d": ("time", np.zeros(n)), "p": ("time", np.zeros(n)), "q": ("time", np.zeros(n))},
                    coords={"time": t}, attrs={"gravity": 9.81})
    m = dataclasses.replace(load_maneuver(), duration=60.0, phases=(
        Phase("level", 60.0, ("bank", 0.0), ("climb_rate", 0.0), ("airspeed", 390 * KNOT)),))
    notes = pilot_notes(m, ds)
    assert len(notes) == 1 and "airspeed target 390 kt, flown 382" in notes[0]
