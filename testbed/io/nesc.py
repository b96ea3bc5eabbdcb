"""Read NASA NESC 6-DOF check-case trajectories (NASA/TM-2015-218675) as truth files.

The NESC CSV files (English units, 10 Hz) come from simulators other than JSBSim, so a
truth file made from them lets the sensor models and the smoother run on a trajectory the
testbed did not make.  What the file gives is converted exactly to the contract's flat
frame (tangent-plane NED at a radar site placed relative to the start); what it lacks is
derived and said so in the variable's ``comment``:

* ``p, q, r``: the files give body rates relative to inertial space; Earth rate is
  removed to get the rates relative to the Earth (the rates of the Euler angles).
* ``ax, ay, az``: no thrust is recorded, so specific force is derived from the flat
  relation ``f = L (dv/dt - [0, 0, g])`` (5-point derivative, g = the file's local gravity).
* ``wind_*``: zero, unless a steady wind is given (the F-16 cases fly in still air; case 7
  is a 20 ft/s wind from the west).
* ``tas, alpha, beta``: from the body air velocity; the file's own true airspeed, where
  present, is kept as ``tas_recorded`` for comparison.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from testbed import frames
from testbed.errors import FlightDataError
from testbed.units import FOOT, KNOT

DEG = np.pi / 180.0

_REQUIRED = ("time", "feVelocity_ft_s_X", "feVelocity_ft_s_Y", "feVelocity_ft_s_Z", "altitudeMsl_ft",
             "longitude_deg", "latitude_deg", "localGravity_ft_s2", "eulerAngle_deg_Yaw",
             "eulerAngle_deg_Pitch", "eulerAngle_deg_Roll", "bodyAngularRateWrtEi_deg_s_Roll",
             "bodyAngularRateWrtEi_deg_s_Pitch", "bodyAngularRateWrtEi_deg_s_Yaw")


def _read_csv(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline().strip().split(",")
    except OSError as exc:
        raise FlightDataError(f"{path}: cannot read file ({exc.strerror or exc})") from exc
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise FlightDataError(f"{path}: not a numeric NESC CSV file ({exc})") from exc
    cols = {}
    for i, name in enumerate(header):
        cols.setdefault(name, data[:, i])  # sim_05 files repeat a column; keep the first
    missing = [c for c in _REQUIRED if c not in cols]
    if missing:
        raise FlightDataError(f"{path}: {missing[0]}: missing NESC column; expected all of {list(_REQUIRED)}")
    return cols


def _d5(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """5-point central derivative on a uniform grid, 3-point at the ends."""
    h = t[1] - t[0]
    d = np.gradient(x, t, edge_order=2)
    d[2:-2] = (x[:-4] - 8 * x[1:-3] + 8 * x[3:-1] - x[4:]) / (12 * h)
    return d


def nesc_truth(path, *, site_north: float = -20000.0, site_east: float = -15000.0,
               wind_ned: tuple = (0.0, 0.0, 0.0)) -> xr.Dataset:
    """A NESC check-case CSV as a truth Dataset of the flight-data contract.

    Parameters
    ----------
    path : path-like
        A NESC ``Atmos_*_sim_*.csv`` file.
    site_north, site_east : float
        Position of the radar site (the flat frame's origin) relative to the first sample,
        in the tangent plane at sea level below it. [m]
    wind_ned : tuple of float
        Steady wind of the case in local NED (zero for the F-16 cases). [m s-1]
    """
    path = Path(path)
    c = _read_csv(path)
    t = c["time"] - c["time"][0]
    if np.any(np.diff(t) <= 0):
        raise FlightDataError(f"{path}: time: expected strictly increasing sample times")
    lat, lon = c["latitude_deg"] * DEG, c["longitude_deg"] * DEG
    alt = c["altitudeMsl_ft"] * FOOT
    # the site: (site_north, site_east) from the start, on the sea-level tangent plane below it
    lat0, lon0, alt0 = frames.geodetic_from_ned(site_north, site_east, 0.0, lat[0], lon[0], 0.0)
    T = frames.local_to_site_rotation(lat, lon, lat0, lon0)
    ned = frames.ned_from_geodetic(lat, lon, alt, lat0, lon0, alt0)
    v_local = np.stack([c["feVelocity_ft_s_X"], c["feVelocity_ft_s_Y"], c["feVelocity_ft_s_Z"]], -1) * FOOT
    v = np.einsum("nij,nj->ni", T, v_local)
    wind = np.einsum("nij,j->ni", T, np.asarray(wind_ned, dtype=float))
    L_local = frames.dcm_ned_to_body(c["eulerAngle_deg_Roll"] * DEG, c["eulerAngle_deg_Pitch"] * DEG,
                                     c["eulerAngle_deg_Yaw"] * DEG)
    L = np.einsum("nij,nkj->nik", L_local, T)
    phi, theta, psi = frames.euler_from_dcm(L)
    quat = frames.quat_from_euler(phi, theta, psi)
    # Earth rate in local NED is Omega [cos lat, 0, -sin lat]; in body axes through L_local
    w_ie = frames.earth_rate_ned(lat)
    rates_inertial = np.stack([c["bodyAngularRateWrtEi_deg_s_Roll"], c["bodyAngularRateWrtEi_deg_s_Pitch"],
                               c["bodyAngularRateWrtEi_deg_s_Yaw"]], -1) * DEG
    rates = rates_inertial - np.einsum("nij,nj->ni", L_local, w_ie)
    gravity = float(np.mean(c["localGravity_ft_s2"]) * FOOT)
    accel = np.stack([_d5(v[:, i], t) for i in range(3)], -1)
    f_body = frames.specific_force_body(L, accel, gravity=gravity)
    tas, alpha, beta = frames.air_data_from_body_velocity(frames.body_air_velocity(L, v, wind))
    north, east, h = ned[:, 0], ned[:, 1], -ned[:, 2]
    rng, brg = frames.radar_range_bearing(north, east, h)

    def var(x, units, long_name, comment=None):
        attrs = {"units": units, "long_name": long_name}
        if comment:
            attrs["comment"] = comment
        return ("time", np.asarray(x, dtype=float), attrs)

    data = {
        "north": var(north, "m", "position north of the radar site"),
        "east": var(east, "m", "position east of the radar site"),
        "h": var(h, "m", "height above the radar site's tangent plane"),
        "vn": var(v[:, 0], "m s-1", "inertial velocity, north"),
        "ve": var(v[:, 1], "m s-1", "inertial velocity, east"),
        "vd": var(v[:, 2], "m s-1", "inertial velocity, down"),
        "phi": var(phi, "rad", "roll angle"),
        "theta": var(theta, "rad", "pitch angle"),
        "psi": var(psi, "rad", "yaw angle"),
        "qw": var(quat[:, 0], "1", "attitude quaternion, scalar part"),
        "qx": var(quat[:, 1], "1", "attitude quaternion, x"),
        "qy": var(quat[:, 2], "1", "attitude quaternion, y"),
        "qz": var(quat[:, 3], "1", "attitude quaternion, z"),
        "p": var(rates[:, 0], "rad s-1", "body roll rate relative to the Earth", "NESC inertial rate minus Earth rate"),
        "q": var(rates[:, 1], "rad s-1", "body pitch rate relative to the Earth", "NESC inertial rate minus Earth rate"),
        "r": var(rates[:, 2], "rad s-1", "body yaw rate relative to the Earth", "NESC inertial rate minus Earth rate"),
        # what a gyro reads (as JSBSim truth files carry it): the sensor models read these
        "p_inertial": var(rates_inertial[:, 0], "rad s-1", "body roll rate relative to inertial space",
                          "NESC bodyAngularRateWrtEi"),
        "q_inertial": var(rates_inertial[:, 1], "rad s-1", "body pitch rate relative to inertial space",
                          "NESC bodyAngularRateWrtEi"),
        "r_inertial": var(rates_inertial[:, 2], "rad s-1", "body yaw rate relative to inertial space",
                          "NESC bodyAngularRateWrtEi"),
        "ax": var(f_body[:, 0], "m s-2", "specific force, body x", "derived: flat relation, 5-point dv/dt"),
        "ay": var(f_body[:, 1], "m s-2", "specific force, body y", "derived: flat relation, 5-point dv/dt"),
        "az": var(f_body[:, 2], "m s-2", "specific force, body z", "derived: flat relation, 5-point dv/dt"),
        "tas": var(tas, "m s-1", "true airspeed", "from body air velocity"),
        "alpha": var(alpha, "rad", "angle of attack", "from body air velocity"),
        "beta": var(beta, "rad", "sideslip angle", "from body air velocity"),
        "range": var(rng, "m", "radar slant range"),
        "bearing": var(brg, "rad", "radar bearing"),
        "wind_n": var(wind[:, 0], "m s-1", "wind, north", "steady wind of the case"),
        "wind_e": var(wind[:, 1], "m s-1", "wind, east", "steady wind of the case"),
        "wind_d": var(wind[:, 2], "m s-1", "wind, down", "steady wind of the case"),
        "altitude": var(alt, "m", "altitude above mean sea level (NESC altitudeMsl)"),
    }
    if "trueAirspeed_nmi_h" in c:
        data["tas_recorded"] = var(c["trueAirspeed_nmi_h"] * KNOT, "m s-1", "true airspeed as recorded by NESC")
    attrs = {"kind": "truth", "title": f"Truth from NASA NESC check case {path.stem}",
             "source": f"NASA/TM-2015-218675 check case {path.name} (NESC 6-DOF simulation, not JSBSim)",
             "gravity": gravity, "earth_model": "wgs84", "origin_lat": float(lat0 / DEG), "origin_lon": float(lon0 / DEG),
             "origin_alt": float(alt0), "radar_site": "origin", "history": ""}
    return xr.Dataset(data, coords={"time": ("time", t, {"units": "s"})}, attrs=attrs)
