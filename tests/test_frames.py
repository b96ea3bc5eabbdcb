"""testbed.frames against published vectors (../shared/data/oracle_vectors) and identities."""

import json
from pathlib import Path

import numpy as np
import pytest

from testbed import frames as F

SHARED = Path(__file__).resolve().parents[2] / "shared"
VECTORS = json.loads((SHARED / "data" / "oracle_vectors" / "check_vectors.json").read_text())

# Identities between exact formulas in float64: a handful of roundings of O(1) numbers, so
# 1e-12 is ~5000 ulp -- loose enough for any platform, tight enough to catch a wrong sign
# or a transposed matrix (those give O(1) or O(angle) errors).
EXACT = 1e-12


def _deg(expr):
    """Degrees from a JSON value that is a number or an arithmetic string like '34 + 0.1/3600'."""
    if isinstance(expr, (int, float)):
        return float(expr)
    if not set(expr) <= set("0123456789.+-*/() "):
        raise ValueError(expr)
    return float(eval(expr, {"__builtins__": {}}))  # noqa: S307 - digits and operators only


def _angdiff(a, b):
    """Angle difference insensitive to 2 pi, computed without the cancellation of wrap()."""
    return np.arctan2(np.sin(a - b), np.cos(a - b))


@pytest.fixture
def rng():
    return np.random.default_rng(20240607)


def _random_euler(rng, n=2000, theta_max=np.pi / 2 * 0.999):
    return (rng.uniform(-np.pi, np.pi, n), rng.uniform(-theta_max, theta_max, n), rng.uniform(-np.pi, np.pi, n))


# ----------------------------------------------------------------------------- oracles
@pytest.mark.parametrize("case", [c for c in VECTORS["geodetic"] if "expect_ecef_m" in c], ids=lambda c: c["id"])
def test_geodetic_to_ecef_oracle(case):
    i = case["input"]
    xyz = F.geodetic_to_ecef(np.radians(_deg(i["lat_deg"])), np.radians(_deg(i["lon_deg"])), i["h_m"])
    assert xyz.shape == (3,)
    np.testing.assert_allclose(xyz, case["expect_ecef_m"], rtol=0, atol=case["abs_tol_m"])


def test_ned_from_geodetic_oracle():
    case = next(c for c in VECTORS["geodetic"] if c["id"] == "navpy_lla2ned")
    ref, pt = case["ref"], case["point"]
    ned = F.ned_from_geodetic(np.radians(_deg(pt["lat_deg"])), np.radians(_deg(pt["lon_deg"])), pt["h_m"],
                              np.radians(_deg(ref["lat_deg"])), np.radians(_deg(ref["lon_deg"])), ref["h_m"])
    # N and E to the published 1e-3 m; the note in the JSON says the book's D is good to ~2e-3 m.
    np.testing.assert_allclose(ned[:2], case["expect_ned_m"][:2], atol=case["abs_tol_m"])
    np.testing.assert_allclose(ned[2], case["expect_ned_m"][2], atol=3e-3)


def test_ecef_to_ned_matrix_oracle():
    case = next(c for c in VECTORS["geodetic"] if c["id"] == "pymap3d_ecef2nedv")
    i = case["input"]
    C = F.ecef_to_ned_matrix(np.radians(i["lat_deg"]), np.radians(i["lon_deg"]))
    np.testing.assert_allclose(C @ np.array(i["v_ecef"], float), case["expect_ned"], atol=case["abs_tol"])
    np.testing.assert_allclose(C @ C.T, np.eye(3), atol=EXACT)


def test_ned_of_origin_and_of_point_above_it():
    lat0, lon0 = np.radians(37.4), np.radians(-122.0)
    np.testing.assert_allclose(F.ned_from_geodetic(lat0, lon0, 10.0, lat0, lon0, 10.0), 0.0, atol=1e-9)
    # 1000 m straight up the ellipsoid normal is exactly 1000 m "up" (down = -1000).
    np.testing.assert_allclose(F.ned_from_geodetic(lat0, lon0, 1010.0, lat0, lon0, 10.0), [0, 0, -1000], atol=1e-8)


def test_dcm_oracle_navpy():
    case = next(c for c in VECTORS["attitude"] if c["id"] == "navpy_angle2dcm")
    i = case["input"]
    L = F.dcm_ned_to_body(np.radians(i["roll_deg"]), np.radians(i["pitch_deg"]), np.radians(i["yaw_deg"]))
    np.testing.assert_allclose(L, case["expect_C_nav_to_body"], atol=case["abs_tol"])


@pytest.mark.parametrize("case", [c for c in VECTORS["attitude"] if "expect_q_wxyz" in c], ids=lambda c: c["id"])
def test_quaternion_oracle_pymavlink(case):
    i = case["input"]
    angles = np.radians([i["roll_deg"], i["pitch_deg"], i["yaw_deg"]])
    q = F.quat_from_euler(*angles)
    np.testing.assert_allclose(q, case["expect_q_wxyz"], atol=case["abs_tol"])
    # The published matrix is body-to-nav, the transpose of our NED-to-body L.
    np.testing.assert_allclose(F.dcm_from_quat(q).T, case["expect_C_body_to_nav"], atol=case["abs_tol"])
    np.testing.assert_allclose(F.dcm_ned_to_body(*angles).T, case["expect_C_body_to_nav"], atol=case["abs_tol"])
    np.testing.assert_allclose(F.euler_from_quat(q), angles, atol=EXACT)


def test_euler_rate_matrix_oracle_navpy():
    case = next(c for c in VECTORS["attitude"] if c["id"] == "navpy_omega2rates")
    i = case["input"]
    H = F.euler_rate_matrix(np.radians(i["roll_deg"]), np.radians(i["pitch_deg"]))
    np.testing.assert_allclose(H, case["expect_matrix"], atol=case["abs_tol"])
    # The component functions apply the same matrix.
    pqr = np.array([0.1, -0.2, 0.3])
    rates = F.euler_rates_from_body_rates(np.radians(i["roll_deg"]), np.radians(i["pitch_deg"]), *pqr)
    np.testing.assert_allclose(rates, H @ pqr, atol=EXACT)


# ----------------------------------------------------------------------- hand values
def test_dcm_hand_cases():
    # Heading 90 deg (east): the NED east axis is the body nose.
    np.testing.assert_allclose(F.dcm_ned_to_body(0, 0, np.pi / 2) @ [0, 1, 0], [1, 0, 0], atol=EXACT)
    # Pitch up 90 deg: "up" (-down) is the nose.
    np.testing.assert_allclose(F.dcm_ned_to_body(0, np.pi / 2, 0) @ [0, 0, -1], [1, 0, 0], atol=EXACT)
    # Right bank 90 deg: gravity (down) points along the right wing (+y body).
    np.testing.assert_allclose(F.dcm_ned_to_body(np.pi / 2, 0, 0) @ [0, 0, 1], [0, 1, 0], atol=EXACT)


def test_specific_force_level_and_banked():
    L = F.dcm_ned_to_body(0.0, 0.0, 1.0)
    np.testing.assert_allclose(F.specific_force_body(L, [0, 0, 0]), [0, 0, -F.G0], atol=EXACT)
    # Steady level turn at bank phi: horizontal centripetal g tan(phi) toward the right
    # wing; the accelerometer reads -g/cos(phi) along body z and nothing along y.
    phi = np.radians(30)
    L = F.dcm_ned_to_body(phi, 0.0, 0.0)
    f = F.specific_force_body(L, [0, F.G0 * np.tan(phi), 0])
    np.testing.assert_allclose(f, [0, 0, -F.G0 / np.cos(phi)], atol=EXACT)
    np.testing.assert_allclose(F.specific_force_body(L, [0, 0, 0], gravity=9.8)[2], -9.8 * np.cos(phi), atol=EXACT)


def test_air_data_hand_cases():
    tas, alpha, beta = F.air_data_from_body_velocity([100.0, 0.0, 10.0])
    assert tas == pytest.approx(np.hypot(100, 10), abs=EXACT)
    assert alpha == pytest.approx(np.arctan(0.1), abs=EXACT)  # w > 0 (down) = nose above the flow
    assert beta == 0.0
    tas, alpha, beta = F.air_data_from_body_velocity([100.0, 10.0, 0.0])
    assert beta == pytest.approx(np.arcsin(10 / tas), abs=EXACT)  # v > 0: wind from the right
    assert F.air_data_from_body_velocity([0.0, 0.0, 0.0])[2] == 0.0  # defined at rest, no warning


def test_body_air_velocity_headwind():
    # Flying north at 100 m/s into a 20 m/s wind from the north (air moving south).
    uvw = F.body_air_velocity(F.dcm_ned_to_body(0, 0, 0), [100, 0, 0], [-20, 0, 0])
    np.testing.assert_allclose(uvw, [120, 0, 0], atol=EXACT)


@pytest.mark.parametrize(
    "wind_n, wind_e, speed, from_deg",
    [
        (0.0, 10.0, 10.0, 270.0),   # blowing toward east = westerly, FROM 270
        (0.0, -10.0, 10.0, 90.0),   # blowing toward west = easterly, FROM 090
        (-10.0, 0.0, 10.0, 0.0),    # blowing toward south = northerly, FROM 000
        (10.0, 0.0, 10.0, 180.0),   # blowing toward north = southerly, FROM 180
        (-3.0, -4.0, 5.0, np.degrees(np.arctan2(4, 3))),  # toward SW: from the NE quadrant
    ],
)
def test_wind_from_convention(wind_n, wind_e, speed, from_deg):
    s, d = F.wind_speed_direction(wind_n, wind_e)
    assert s == pytest.approx(speed, abs=EXACT)
    assert np.degrees(d) % 360.0 == pytest.approx(from_deg, abs=1e-9)
    assert -np.pi < d <= np.pi
    _, to = F.wind_speed_direction(wind_n, wind_e, convention="to")
    assert np.degrees(to - d) % 360.0 == pytest.approx(180.0, abs=1e-9)


def test_wind_from_southerly_is_plus_pi_and_bad_convention():
    assert F.wind_speed_direction(10.0, 0.0)[1] == np.pi  # not -pi: range is (-pi, pi]
    with pytest.raises(ValueError, match="convention"):
        F.wind_speed_direction(1.0, 1.0, convention="towards")


def test_radar_range_bearing_hand():
    rng_, brg = F.radar_range_bearing(3000.0, -4000.0, 12000.0)
    assert rng_ == pytest.approx(13000.0, abs=1e-9)
    assert np.degrees(brg) == pytest.approx(-np.degrees(np.arctan2(4, 3)), abs=1e-12)  # NW of the radar
    assert F.radar_range_bearing(0.0, 5.0, 0.0)[1] == pytest.approx(np.pi / 2)


def test_wrap_angle():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, -1e-20, 2 * np.pi - 1e-15, 7.0])
    w = F.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=EXACT)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


# -------------------------------------------------------------------- round trips
def test_euler_dcm_quat_round_trips(rng):
    phi, theta, psi = _random_euler(rng)
    L = F.dcm_ned_to_body(phi, theta, psi)
    q = F.quat_from_euler(phi, theta, psi)
    assert L.shape == (phi.size, 3, 3) and q.shape == (phi.size, 4)
    np.testing.assert_allclose(L @ np.swapaxes(L, -1, -2), np.broadcast_to(np.eye(3), L.shape), atol=EXACT)
    np.testing.assert_allclose(np.linalg.det(L), 1.0, atol=EXACT)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=EXACT)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(F.dcm_from_quat(q), L, atol=EXACT)
    np.testing.assert_allclose(F.quat_from_dcm(L), q, atol=EXACT)
    # Euler angles back: near theta = +-90 deg phi and psi individually lose digits
    # (their sum/difference stays exact), so compare the DCM rebuilt from them instead,
    # and the angles themselves where |theta| < 80 deg.
    for back in (F.euler_from_dcm(L), F.euler_from_quat(q)):
        np.testing.assert_allclose(F.dcm_ned_to_body(*back), L, atol=1e-10)
        ok = np.abs(theta) < np.radians(80)
        for a, b in zip(back, (phi, theta, psi)):
            np.testing.assert_allclose(_angdiff(a, b)[ok], 0.0, atol=1e-10)


@pytest.mark.parametrize("theta", [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-9, -np.pi / 2 + 1e-7])
def test_gimbal_lock_reconstructs_attitude(theta):
    phi, psi = 0.7, -2.1
    L = F.dcm_ned_to_body(phi, theta, psi)
    back = F.euler_from_dcm(L)
    # The rebuilt DCM matches to ~|cos theta| digits lost: 1e-9 is generous for 1e-7 rad.
    np.testing.assert_allclose(F.dcm_ned_to_body(*back), L, atol=1e-9)
    assert abs(back[1]) <= np.pi / 2
    np.testing.assert_allclose(F.dcm_from_quat(F.quat_from_dcm(L)), L, atol=EXACT)


def test_quat_from_dcm_180_degree_rotations():
    # Rotations by pi have qw = 0: the trace branch would divide by zero.
    for phi, theta, psi in [(np.pi, 0, 0), (0, 0, np.pi), (np.pi, 0, np.pi), (np.pi / 2, 0, np.pi)]:
        L = F.dcm_ned_to_body(phi, theta, psi)
        np.testing.assert_allclose(F.dcm_from_quat(F.quat_from_dcm(L)), L, atol=EXACT)


def test_quaternion_composition_rule(rng):
    a = F.quat_from_euler(*_random_euler(rng, 500))
    b = F.quat_from_euler(*_random_euler(rng, 500))
    ab = F.quat_multiply(a, b)
    np.testing.assert_allclose(F.dcm_from_quat(ab), F.dcm_from_quat(b) @ F.dcm_from_quat(a), atol=EXACT)
    # quat_from_euler is q_z(psi) (x) q_y(theta) (x) q_x(phi).
    phi, theta, psi = 0.3, -0.4, 2.0
    qz = F.quat_from_rotation_vector([0, 0, psi])
    qy = F.quat_from_rotation_vector([0, theta, 0])
    qx = F.quat_from_rotation_vector([phi, 0, 0])
    q = F.quat_multiply(F.quat_multiply(qz, qy), qx)
    np.testing.assert_allclose(F.quat_normalize(q), F.quat_from_euler(phi, theta, psi), atol=EXACT)
    # Conjugate is the inverse.
    np.testing.assert_allclose(F.quat_multiply(a, F.quat_conjugate(a)), np.broadcast_to([1, 0, 0, 0], a.shape),
                               atol=EXACT)


def test_rotation_vector_round_trip(rng):
    rv = rng.normal(size=(1000, 3))
    rv = rv[np.linalg.norm(rv, axis=-1) < np.pi * 0.999]
    np.testing.assert_allclose(F.rotation_vector_from_quat(F.quat_from_rotation_vector(rv)), rv, atol=1e-12)
    small = rv * 1e-7  # the series branch
    np.testing.assert_allclose(F.rotation_vector_from_quat(F.quat_from_rotation_vector(small)), small, atol=1e-20)
    np.testing.assert_array_equal(F.quat_from_rotation_vector(np.zeros(3)), [1, 0, 0, 0])
    np.testing.assert_array_equal(F.rotation_vector_from_quat([1.0, 0, 0, 0]), [0, 0, 0])
    # A rotation about x by phi is roll phi.
    np.testing.assert_allclose(F.quat_from_rotation_vector([0.3, 0, 0]), F.quat_from_euler(0.3, 0, 0), atol=EXACT)


def test_quaternion_kinematics_matches_body_rates():
    # q_dot = 1/2 q (x) [0, p, q, r]: one small step of it equals q (x) exp(w dt / 2).
    q0 = F.quat_from_euler(0.2, -0.1, 1.0)
    w = np.array([0.05, -0.02, 0.1])
    dt = 1e-6
    q1 = F.quat_multiply(q0, F.quat_from_rotation_vector(w * dt))
    q_dot = 0.5 * F.quat_multiply(q0, np.concatenate([[0.0], w]))
    # Central difference error ~ dt^2 |q'''| ~ 1e-15; rounding ~ eps/dt ~ 1e-10.
    np.testing.assert_allclose((q1 - q0) / dt, q_dot, atol=1e-9)
    # And the DCM rate: L_dot = -[w x] L.
    L0, L1 = F.dcm_from_quat(q0), F.dcm_from_quat(q1)
    wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    np.testing.assert_allclose((L1 - L0) / dt, -wx @ L0, atol=1e-8)


# ------------------------------------------------------------------ Euler kinematics
def test_euler_rate_matrices_are_inverses(rng):
    phi, theta, _ = _random_euler(rng, theta_max=np.radians(85))
    E = F.body_rate_matrix(phi, theta)
    H = F.euler_rate_matrix(phi, theta)
    # cond(E) ~ 1/cos(theta) <= 11.5, so 1e-12 * 12 bounds the product's rounding.
    np.testing.assert_allclose(E @ H, np.broadcast_to(np.eye(3), E.shape), atol=2e-11)
    rates = rng.normal(size=(3, phi.size))
    pqr = F.body_rates_from_euler_rates(phi, theta, *rates)
    np.testing.assert_allclose(np.stack(pqr, -1), (E @ rates.T[..., None])[..., 0], atol=EXACT)
    back = F.euler_rates_from_body_rates(phi, theta, *pqr)
    np.testing.assert_allclose(np.stack(back), rates, atol=1e-10)


def test_body_rates_are_the_dcm_angular_velocity(rng):
    # Independent of the Euler-rate formulas: differentiate L numerically and read
    # [w x] = -L_dot L^T (since L_dot = -[w x] L).
    phi, theta, psi = 0.4, 0.3, -1.0
    rates = np.array([0.2, -0.1, 0.3])
    h = 1e-5
    Lp = F.dcm_ned_to_body(*(np.array([phi, theta, psi]) + h * rates))
    Lm = F.dcm_ned_to_body(*(np.array([phi, theta, psi]) - h * rates))
    W = -((Lp - Lm) / (2 * h)) @ F.dcm_ned_to_body(phi, theta, psi).T
    w = np.array([W[2, 1], W[0, 2], W[1, 0]])
    # Central difference: truncation h^2 |L'''| ~ 1e-11, rounding eps/h ~ 1e-11.
    np.testing.assert_allclose(w, F.body_rates_from_euler_rates(phi, theta, *rates), atol=1e-9)


def test_broadcasting_over_leading_dims():
    phi = np.zeros((2, 5))
    theta = np.linspace(-1, 1, 5)
    L = F.dcm_ned_to_body(phi, theta, 0.3)
    assert L.shape == (2, 5, 3, 3)
    v = np.ones((2, 5, 3))
    assert F.body_air_velocity(L, v, 0.5 * v).shape == (2, 5, 3)
    assert F.specific_force_body(L, v).shape == (2, 5, 3)
    assert F.quat_from_euler(phi, theta, 0.3).shape == (2, 5, 4)
    assert F.euler_from_dcm(L)[0].shape == (2, 5)
    assert F.quat_from_dcm(L).shape == (2, 5, 4)
    assert F.air_data_from_body_velocity(v)[0].shape == (2, 5)
    assert F.euler_rate_matrix(phi, theta).shape == (2, 5, 3, 3)


def test_atan2_angles_stay_in_their_half_open_range():
    """A -0.0 (or -1e-16) sine made atan2 return -pi where (-pi, pi] is promised."""
    _, bearing = F.radar_range_bearing(-1000.0, -0.0, 0.0)
    assert bearing == np.pi
    phi, theta, psi = F.euler_from_dcm(F.dcm_ned_to_body(-np.pi, 0.0, -np.pi))
    assert phi == pytest.approx(np.pi) and psi == pytest.approx(np.pi) and phi > 0 and psi > 0
    # at gimbal lock the outputs are scalars like the other branch's (a 0-d array before)
    out = F.euler_from_dcm(F.dcm_ned_to_body(0.3, np.pi / 2, 0.2))
    assert all(np.ndim(v) == 0 and not isinstance(v, np.ndarray) for v in out)


def test_a_zero_quaternion_is_refused():
    with pytest.raises(ValueError, match="zero quaternion"):
        F.quat_normalize([0.0, 0.0, 0.0, 0.0])
