"""ICAO / ISA standard atmosphere (ICAO Doc 7488, 1993; identical to US 1976 below 86 km).

The atmosphere is defined on *geopotential* altitude ``H``: a temperature profile made of
linear layers in ``H`` and hydrostatic equilibrium with constant ``g0``. Aircraft and the
testbed use *geometric* altitude ``h`` (height above mean sea level), converted with the
Earth radius of the standard, ``H = r0 h / (r0 + h)``, ``r0 = 6356766 m``. The two differ by
``h^2 / r0``: 16 m at 10 km, 63 m at 20 km. Every function here takes geometric altitude
unless its name or a keyword says otherwise.

Seven layers, from -5 km to 84.852 km geopotential (troposphere, tropopause, stratosphere
1 and 2, stratopause, mesosphere 1 and 2); below -5 km / above the top the last layer's
law is extrapolated. A uniform temperature offset ``delta_T`` (a "hot" or "cold" day, as
JSBSim models it: sea-level pressure unchanged, ``T = T_std(H) + delta_T``) is supported by
the pressure and density functions.

All functions are pure and broadcast over array inputs.
"""

from __future__ import annotations

import numpy as np

from testbed.units import G0

__all__ = [
    "R_AIR",
    "GAMMA_AIR",
    "R0_EARTH",
    "T0",
    "P0",
    "RHO0",
    "A0",
    "geopotential_altitude",
    "geometric_altitude",
    "isa_temperature",
    "isa_pressure",
    "isa_density",
    "isa_speed_of_sound",
    "isa",
    "pressure_altitude",
    "density_altitude",
]

#: Specific gas constant of dry air used by the standard (R* / M0). [J kg-1 K-1]
R_AIR = 287.05287
#: Ratio of specific heats of air. [1]
GAMMA_AIR = 1.4
#: Earth radius of the geometric/geopotential conversion. [m]
R0_EARTH = 6356766.0
#: Sea-level temperature. [K]
T0 = 288.15
#: Sea-level pressure. [Pa]
P0 = 101325.0
#: Sea-level density, P0 / (R T0). [kg m-3]
RHO0 = P0 / (R_AIR * T0)
#: Sea-level speed of sound. [m s-1]
A0 = float(np.sqrt(GAMMA_AIR * R_AIR * T0))

# Layer bases: geopotential altitude [m] and temperature lapse rate dT/dH [K m-1].
_H_BASE = np.array([0.0, 11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0])
_LAPSE = np.array([-6.5e-3, 0.0, 1.0e-3, 2.8e-3, 0.0, -2.8e-3, -2.0e-3])
_T_BASE = T0 + np.concatenate([[0.0], np.cumsum(_LAPSE[:-1] * np.diff(_H_BASE))])
_GMR = G0 / R_AIR  # hydrostatic constant g0 / R [K m-1]


def geopotential_altitude(h):
    """Geopotential altitude of a geometric altitude.

    Parameters
    ----------
    h : array_like
        Geometric altitude above mean sea level. [m]

    Returns
    -------
    ndarray
        ``H = r0 h / (r0 + h)``, ``r0 = 6356766 m``. [m]
    """
    h = np.asarray(h, dtype=float)
    return R0_EARTH * h / (R0_EARTH + h)


def geometric_altitude(H):
    """Geometric altitude of a geopotential altitude (inverse of :func:`geopotential_altitude`).

    Parameters
    ----------
    H : array_like
        Geopotential altitude. [m]

    Returns
    -------
    ndarray
        ``h = r0 H / (r0 - H)``. [m]
    """
    H = np.asarray(H, dtype=float)
    return R0_EARTH * H / (R0_EARTH - H)


def _layer(H):
    return np.clip(np.searchsorted(_H_BASE, H, side="right") - 1, 0, len(_H_BASE) - 1)


def _base_pressures(dT):
    """Pressure at each layer base for a temperature offset ``dT``: shape dT.shape + (7,)."""
    dT = np.asarray(dT, dtype=float)
    pb = [np.full(dT.shape, P0)]
    for i in range(len(_H_BASE) - 1):
        pb.append(_pressure_in_layer(i, _H_BASE[i + 1], pb[-1], dT))
    return np.stack(pb, axis=-1)


def _pressure_in_layer(i, H, pb, dT):
    tb = _T_BASE[i] + dT
    lam = _LAPSE[i]
    dh = H - _H_BASE[i]
    if lam == 0.0:
        return pb * np.exp(-_GMR * dh / tb)
    return pb * ((tb + lam * dh) / tb) ** (-_GMR / lam)


def _std_temperature_H(H):
    i = _layer(H)
    return _T_BASE[i] + _LAPSE[i] * (H - _H_BASE[i])


def _pressure_H(H, dT=0.0):
    H, dT = np.broadcast_arrays(np.asarray(H, dtype=float), np.asarray(dT, dtype=float))
    pb = _base_pressures(dT)
    i = _layer(H)
    out = np.empty(H.shape)
    for k in range(len(_H_BASE)):
        m = i == k
        if np.any(m):
            out[m] = _pressure_in_layer(k, H[m], pb[..., k][m], dT[m])
    return out


def isa_temperature(h, delta_T=0.0):
    """Static air temperature.

    Parameters
    ----------
    h : array_like
        Geometric altitude. [m]
    delta_T : float or array_like, optional
        Uniform offset from the standard day. [K]

    Returns
    -------
    ndarray
        ``T_std(H(h)) + delta_T``. [K]
    """
    return _std_temperature_H(geopotential_altitude(h)) + np.asarray(delta_T, dtype=float)


def isa_pressure(h, delta_T=0.0):
    """Static pressure (hydrostatic, sea-level pressure 101325 Pa on any day).

    Parameters
    ----------
    h : array_like
        Geometric altitude. [m]
    delta_T : float or array_like, optional
        Uniform temperature offset from the standard day. [K]

    Returns
    -------
    ndarray
        [Pa]
    """
    return _pressure_H(geopotential_altitude(h), delta_T)


def isa_density(h, delta_T=0.0):
    """Air density ``p / (R T)``.

    Parameters
    ----------
    h : array_like
        Geometric altitude. [m]
    delta_T : float or array_like, optional
        Uniform temperature offset. [K]

    Returns
    -------
    ndarray
        [kg m-3]
    """
    return isa_pressure(h, delta_T) / (R_AIR * isa_temperature(h, delta_T))


def isa_speed_of_sound(h, delta_T=0.0):
    """Speed of sound ``sqrt(gamma R T)``.

    Parameters
    ----------
    h : array_like
        Geometric altitude. [m]
    delta_T : float or array_like, optional
        Uniform temperature offset. [K]

    Returns
    -------
    ndarray
        [m s-1]
    """
    return np.sqrt(GAMMA_AIR * R_AIR * isa_temperature(h, delta_T))


def isa(h, delta_T=0.0):
    """Temperature, pressure, density and speed of sound at geometric altitude ``h``.

    Returns
    -------
    T : ndarray  [K]
    p : ndarray  [Pa]
    rho : ndarray  [kg m-3]
    a : ndarray  [m s-1]
    """
    T = isa_temperature(h, delta_T)
    p = isa_pressure(h, delta_T)
    return T, p, p / (R_AIR * T), np.sqrt(GAMMA_AIR * R_AIR * T)


def _check_kind(kind):
    if kind not in ("geopotential", "geometric"):
        raise ValueError(f"kind must be 'geopotential' or 'geometric', got {kind!r}")


def pressure_altitude(p, kind="geopotential"):
    """Altitude of the standard atmosphere at which the static pressure is ``p``.

    Parameters
    ----------
    p : array_like
        Static pressure, > 0. [Pa]
    kind : {"geopotential", "geometric"}
        ``"geopotential"`` (default) is the conventional pressure altitude (what an
        altimeter set to 1013.25 hPa shows); ``"geometric"`` converts it with
        :func:`geometric_altitude`, which is what JSBSim reports as ``pressure-altitude``.

    Returns
    -------
    ndarray
        [m]
    """
    _check_kind(kind)
    p = np.asarray(p, dtype=float)
    pb = _base_pressures(0.0)
    # Pressure decreases with H: layer k holds pb[k] >= p > pb[k+1].
    i = np.clip(len(_H_BASE) - 1 - np.searchsorted(pb[::-1], p, side="left"), 0, len(_H_BASE) - 1)
    tb, lam, hb, pk = _T_BASE[i], _LAPSE[i], _H_BASE[i], pb[i]
    lam_safe = np.where(lam == 0.0, 1.0, lam)
    grad = hb + tb / lam_safe * ((p / pk) ** (-lam_safe / _GMR) - 1.0)
    iso = hb - tb / _GMR * np.log(p / pk)
    H = np.where(lam == 0.0, iso, grad)
    return H if kind == "geopotential" else geometric_altitude(H)


def density_altitude(rho, kind="geopotential"):
    """Altitude of the standard atmosphere at which the density is ``rho``.

    Parameters
    ----------
    rho : array_like
        Air density, > 0. [kg m-3]
    kind : {"geopotential", "geometric"}
        As in :func:`pressure_altitude` (JSBSim's ``density-altitude`` is geometric).

    Returns
    -------
    ndarray
        [m]
    """
    _check_kind(kind)
    rho = np.asarray(rho, dtype=float)
    rb = _base_pressures(0.0) / (R_AIR * _T_BASE)
    i = np.clip(len(_H_BASE) - 1 - np.searchsorted(rb[::-1], rho, side="left"), 0, len(_H_BASE) - 1)
    tb, lam, hb, rk = _T_BASE[i], _LAPSE[i], _H_BASE[i], rb[i]
    lam_safe = np.where(lam == 0.0, 1.0, lam)
    # Gradient layer: rho/rho_b = (T/T_b)^-(g0/(R lam) + 1).
    grad = hb + tb / lam_safe * ((rho / rk) ** (-1.0 / (_GMR / lam_safe + 1.0)) - 1.0)
    iso = hb - tb / _GMR * np.log(rho / rk)
    H = np.where(lam == 0.0, iso, grad)
    return H if kind == "geopotential" else geometric_altitude(H)
