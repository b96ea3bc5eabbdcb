"""The scripted wind: pure functions of time and altitude (turbulence is JSBSim's)."""
from __future__ import annotations

import math

import numpy as np

from testbed.sim.maneuver import WindScript


def gust_profile(t: float, start: float, length: float) -> float:
    """Shape of a discrete (1 - cos) gust: 0 outside [start, start + length], peak 1.

    t : float  Time. [s]
    """
    x = (t - start) / length
    if x <= 0.0 or x >= 1.0:
        return 0.0
    return 0.5 * (1.0 - math.cos(2.0 * math.pi * x))


def wind_at(t: float, altitude: float, script: WindScript) -> tuple:
    """Velocity of the air mass (no turbulence) in local NED axes at one instant.

    t : float  Time from the start of the record. [s]
    altitude : float  Altitude. [m]
    script : WindScript  The maneuver's wind script.

    Returns
    -------
    (wind_n, wind_e, wind_d) : floats  Air-mass velocity, down positive. [m s-1]

    The horizontal wind has speed ``speed + speed_shear*(h - h_ref) + speed_rate*t`` (never
    negative) blowing FROM ``wind_from + from_shear*(h - h_ref) + from_rate*t``.  Scalar
    and plain ``math`` on purpose: the flight loop calls it at the pilot rate.
    """
    dh = altitude - script.reference_altitude
    speed = max(script.speed + script.speed_shear * dh + script.speed_rate * t, 0.0)
    wind_from = script.wind_from + script.from_shear * dh + script.from_rate * t
    # blowing FROM wind_from means moving TOWARD wind_from + pi
    wind_n = -speed * math.cos(wind_from)
    wind_e = -speed * math.sin(wind_from)
    wind_up = script.up
    for g in script.gusts:
        shape = gust_profile(t, g.start, g.length)
        if shape:
            wind_n += g.north * shape
            wind_e += g.east * shape
            wind_up += g.up * shape
    return wind_n, wind_e, -wind_up


def scripted_wind_ned(t, altitude, script: WindScript):
    """:func:`wind_at` over arrays: returns (wind_n, wind_e, wind_d), each shaped like t. [m s-1]"""
    t, altitude = np.broadcast_arrays(np.asarray(t, dtype=float), np.asarray(altitude, dtype=float))
    out = np.array([wind_at(float(a), float(b), script) for a, b in zip(t.ravel(), altitude.ravel())])
    out = out.reshape(t.shape + (3,))
    return out[..., 0], out[..., 1], out[..., 2]
