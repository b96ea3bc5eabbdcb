"""NASA NESC check cases (simulators other than JSBSim) converted to contract truth files."""
import math
from pathlib import Path

import numpy as np
import pytest

from testbed import frames
from testbed.errors import FlightDataError
from testbed.io import validate_flight_data
from testbed.io.nesc import _d5, nesc_truth
from testbed.units import FOOT

NESC = Path(__file__).resolve().parents[2] / "shared" / "data" / "nesc"
F16_TURN = NESC / "Atmos_13p3_SubsonicHeadingChangeF16" / "Atmos_13p3_sim_05.csv"
SPHERE_WIND = NESC / "Atmos_07_DroppedSphereSteadyWind" / "Atmos_07_sim_01.csv"
DEG = math.pi / 180


def rms(x):
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)))


def test_f16_heading_change_becomes_a_contract_truth_file():
    ds = nesc_truth(F16_TURN)
    validate_flight_data(ds, F16_TURN.name)
    t = ds["time"].values
    assert ds.sizes["time"] == 2400 and t[0] == 0.0
    # NESC's own true airspeed (no wind in case 13.3) against |v| through our frames:
    # the file's 8 significant digits give ~1e-5 m/s
    np.testing.assert_allclose(ds["tas"].values, ds["tas_recorded"].values, atol=1e-4)
    # position vs velocity through the exact geodetic conversion; 10 Hz 5-point derivative
    for pos, vel, sign in (("north", "vn", 1), ("east", "ve", 1), ("h", "vd", -1)):
        assert rms((_d5(ds[pos].values, t) - sign * ds[vel].values)[3:-3]) < 0.01
    # the 15 deg heading change
    psi = np.unwrap(ds["psi"].values)
    assert abs((psi[-1] - psi[0]) / DEG - 15.0) < 0.5
    # the radar site 25 km from the start (default placement)
    assert ds["range"].values[0] == pytest.approx(25e3, rel=0.01)


def test_f16_euler_kinematics_away_from_the_roll_transients():
    """The NESC autopilot rolls at up to 155 deg/s; at 10 Hz a derivative cannot follow
    that, so the identity is checked where |p| < 5 deg/s (the rest of the record)."""
    ds = nesc_truth(F16_TURN)
    t = ds["time"].values
    phi, theta, psi = ds["phi"].values, ds["theta"].values, np.unwrap(ds["psi"].values)
    p, q, r = frames.body_rates_from_euler_rates(phi, theta, _d5(phi, t), _d5(theta, t), _d5(psi, t))
    calm = np.abs(ds["p"].values) < 5 * DEG
    calm[:3] = calm[-3:] = False
    calm &= np.convolve(~calm, np.ones(9), mode="same") == 0  # and 4 samples away from any transient
    assert calm.sum() > 2000
    for name, est in zip("pqr", (p, q, r)):
        # 0.05 deg/s: half the default gyro noise; Earth rate (0.004 deg/s) was removed
        assert rms((est - ds[name].values)[calm]) < 0.05 * DEG, name


def test_dropped_sphere_in_steady_wind_checks_the_wind_triangle():
    """NESC case 7: a sphere dropped in a 20 ft/s wind from the west.  The recorded true
    airspeed must equal |v - wind| through the testbed's frames (sims 01, 02, 05 agree)."""
    wind = (0.0, 20.0 * FOOT, 0.0)
    ds = nesc_truth(SPHERE_WIND, wind_ned=wind)
    np.testing.assert_allclose(ds["tas"].values, ds["tas_recorded"].values, atol=1e-3 * FOOT)
    # at release the sphere is at rest relative to the Earth: the air moves past at the wind speed
    assert ds["tas"].values[0] == pytest.approx(20.0 * FOOT, abs=1e-4)
    speed, wind_from = frames.wind_speed_direction(ds["wind_n"].values, ds["wind_e"].values)
    # the local wind, rotated into the site's axes, tilts by the site distance over the
    # Earth's radius (2e-3 rad here): the horizontal magnitude changes by ~(2e-3)^2 / 2
    np.testing.assert_allclose(speed, 20.0 * FOOT, rtol=1e-5)
    np.testing.assert_allclose(np.mod(wind_from, 2 * np.pi), 270 * DEG, atol=0.01 * DEG)  # from the west


def test_bad_nesc_files_are_refused(tmp_path):
    with pytest.raises(FlightDataError, match="cannot read"):
        nesc_truth(tmp_path / "absent.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("time,altitudeMsl_ft\n0,1000\n0.1,1001\n")
    with pytest.raises(FlightDataError, match="bad.csv: feVelocity_ft_s_X: missing NESC column"):
        nesc_truth(bad)
    text = tmp_path / "text.csv"
    text.write_text("time,x\n0,abc\n")
    with pytest.raises(FlightDataError, match="not a numeric NESC CSV"):
        nesc_truth(text)
