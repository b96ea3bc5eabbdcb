"""Unit conversion at the edges: the only place (with :mod:`testbed.io`) that knows non-SI units.

Inside the testbed every quantity is SI with angles in radians. Files may carry any unit
of the right dimension, written the way people write them (``kt``, ``ft/s``, ``deg``,
``m s-1``, ``m/s^2``, ``g`` ...); :func:`to_si` converts them and refuses anything it does
not know, or a unit of the wrong dimension, with a message that names the file and the
variable.

Unit strings are matched after normalisation: case-insensitive, surrounding blanks
dropped, ``*``/``.``/``**``/``^`` removed or turned into blanks, and ``a/b`` or ``a/b2``
rewritten as the CF/UDUNITS form ``a b-1`` / ``a b-2``; so ``"m/s"``, ``"m s-1"``,
``"m.s-1"`` and ``"M/S"`` are the same unit.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

import numpy as np

from testbed.errors import FlightDataError

__all__ = [
    "G0",
    "KNOT",
    "FOOT",
    "NAUTICAL_MILE",
    "DEG",
    "Unit",
    "UNITS",
    "SI_UNITS",
    "normalize_unit",
    "parse_unit",
    "to_si",
    "from_si",
]

#: Standard gravity (CGPM 1901; also the ``gravity`` default of the file contract). [m s-2]
G0 = 9.80665
#: International foot. [m]
FOOT = 0.3048
#: International nautical mile. [m]
NAUTICAL_MILE = 1852.0
#: Knot, one nautical mile per hour. [m s-1]
KNOT = NAUTICAL_MILE / 3600.0
#: One degree. [rad]
DEG = math.pi / 180.0


class Unit(NamedTuple):
    """A unit: its dimension and the affine map to SI, ``si = value * factor + offset``."""

    dimension: str
    factor: float
    offset: float = 0.0


#: SI unit string (as written in files the testbed writes) of each dimension.
SI_UNITS: dict[str, str] = {
    "length": "m",
    "velocity": "m s-1",
    "acceleration": "m s-2",
    "angle": "rad",
    "angular_rate": "rad s-1",
    "dimensionless": "1",
    "time": "s",
    "pressure": "Pa",
    "temperature": "K",
    "density": "kg m-3",
}


def _table() -> dict[str, Unit]:
    length = {"m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
              "km": 1000.0, "ft": FOOT, "feet": FOOT, "foot": FOOT,
              "nmi": NAUTICAL_MILE, "nautical_mile": NAUTICAL_MILE, "nautical_miles": NAUTICAL_MILE}
    time = {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
            "ms": 1e-3, "msec": 1e-3, "millisecond": 1e-3, "milliseconds": 1e-3,
            # xarray encodes datetime64 times as "nanoseconds since ..." (or micro-): CF's units too
            "us": 1e-6, "usec": 1e-6, "microsecond": 1e-6, "microseconds": 1e-6,
            "ns": 1e-9, "nsec": 1e-9, "nanosecond": 1e-9, "nanoseconds": 1e-9,
            "min": 60.0, "mins": 60.0, "minute": 60.0, "minutes": 60.0, "h": 3600.0, "hr": 3600.0,
            "hrs": 3600.0, "hour": 3600.0, "hours": 3600.0, "day": 86400.0, "days": 86400.0}
    angle = {"rad": 1.0, "radian": 1.0, "radians": 1.0,
             "deg": DEG, "degree": DEG, "degrees": DEG, "\N{DEGREE SIGN}": DEG}
    t: dict[str, Unit] = {}
    for k, f in length.items():
        t[k] = Unit("length", f)
    for k, f in time.items():
        t[k] = Unit("time", f)
    for k, f in angle.items():
        t[k] = Unit("angle", f)
    # Rates: "ft s-1", "deg/s", "ft/min", "degrees/second" ("NM", nanometres in SI, is left out)
    rate_times = {"s": 1.0, "sec": 1.0, "second": 1.0, "min": 60.0, "minute": 60.0, "h": 3600.0, "hr": 3600.0,
                  "hour": 3600.0}
    for k, f in length.items():
        for tk, tf in rate_times.items():
            t[f"{k} {tk}-1"] = Unit("velocity", f / tf)
        t[f"{k} s-2"] = Unit("acceleration", f)
        t[f"{k} sec-2"] = Unit("acceleration", f)
    for k, f in angle.items():
        for tk, tf in rate_times.items():
            t[f"{k} {tk}-1"] = Unit("angular_rate", f / tf)
    for k in ("kt", "kts", "kn", "knot", "knots"):
        t[k] = Unit("velocity", KNOT)
    t["km h-1"] = Unit("velocity", 1000.0 / 3600.0)
    t["mph"] = Unit("velocity", 0.44704)               # statute miles per hour
    t["fpm"] = Unit("velocity", FOOT / 60.0)           # feet per minute (a vertical speed)
    t["kph"] = Unit("velocity", 1000.0 / 3600.0)
    for k in ("g", "g0", "gee", "g_n"):
        t[k] = Unit("acceleration", G0)
    for k in ("1", "", "-", "none", "dimensionless", "unitless"):
        t[k] = Unit("dimensionless", 1.0)
    t["percent"] = Unit("dimensionless", 0.01)
    t["%"] = Unit("dimensionless", 0.01)
    for k, f in {"pa": 1.0, "hpa": 100.0, "kpa": 1000.0, "mbar": 100.0, "bar": 1e5,
                 "psf": 47.880258980335840, "lbf ft-2": 47.880258980335840,
                 "psi": 6894.757293168361, "inhg": 3386.389}.items():
        t[k] = Unit("pressure", f)
    t["k"] = Unit("temperature", 1.0)
    t["kelvin"] = Unit("temperature", 1.0)
    for k in ("degc", "celsius", "deg_c", "degree_celsius"):
        t[k] = Unit("temperature", 1.0, 273.15)
    t["kg m-3"] = Unit("density", 1.0)
    t["slug ft-3"] = Unit("density", 14.593902937206364 / FOOT**3)
    return t


#: Known units, keyed by normalised spelling (see :func:`normalize_unit`).
UNITS: dict[str, Unit] = _table()

_EXAMPLES = {
    "length": "m, ft, km",
    "velocity": "m s-1, m/s, ft/s, kt",
    "acceleration": "m s-2, ft s-2, g",
    "angle": "rad, deg",
    "angular_rate": "rad s-1, deg/s",
    "dimensionless": "1",
    "time": "s, min",
    "pressure": "Pa, hPa",
    "temperature": "K, degC",
    "density": "kg m-3",
}

_SLASH = re.compile(r"\s*/\s*([a-z_]+)(\d*)")


def normalize_unit(unit: str) -> str:
    """Normalised spelling of a unit string (the key into :data:`UNITS`).

    Parameters
    ----------
    unit : str
        Unit as written, e.g. ``"ft/s"``, ``"m.s-1"``, ``"m/s^2"``, ``" Deg "``.

    Returns
    -------
    str
        Lower-case CF form with single blanks: ``"ft s-1"``, ``"m s-1"``, ``"m s-2"``, ``"deg"``.
    """
    s = str(unit).strip().lower().replace("**", "").replace("^", "")
    s = re.sub(r"(?<=[a-z])[.*\u00b7](?=[a-z])", " ", s)  # "m.s-1", "m*s-1" -> "m s-1"
    s = _SLASH.sub(lambda m: f" {m[1]}-{m[2] or '1'}", s)
    s = re.sub(r"\b([a-z]+)-1 \1-1\b", r"\1-2", s)      # "m/s/s" -> "m s-2"
    return " ".join(s.split())


def parse_unit(unit: str) -> Unit | None:
    """The :class:`Unit` of a unit string, or ``None`` if it is not known."""
    return UNITS.get(normalize_unit(unit))


def _article(word: str) -> str:
    return "an" if word[:1].lower() in "aeiou" else "a"


def unknown_unit_hint(unit) -> str:
    """What to say of a unit string that is not read (" (... write 'nmi')" for "NM", else "")."""
    if normalize_unit(unit) == "nm":
        return f" ({str(unit).strip()!r} reads as nanometres in SI and as nautical miles in aviation: write 'nmi')"
    return ""


def to_si(values, unit, *, dimension: str, name: str = "<value>", source: str = "<dataset>"):
    """Convert values to SI (angles to radians).

    Parameters
    ----------
    values : array_like, any shape
        Numeric values in ``unit``.
    unit : str or None
        Their unit (a ``units`` attribute). ``None`` means the attribute is missing.
    dimension : str
        Expected dimension, a key of :data:`SI_UNITS` (``"length"``, ``"velocity"``,
        ``"acceleration"``, ``"angle"``, ``"angular_rate"``, ``"dimensionless"``, ``"time"``, ...).
    name : str
        Variable (or attribute) name, for the error message.
    source : str
        File path or dataset description, for the error message.

    Returns
    -------
    ndarray, float64, same shape as ``values``
        Values in ``SI_UNITS[dimension]``.

    Raises
    ------
    FlightDataError
        Missing, unknown or wrong-dimension unit, or non-numeric values; the message names
        ``source``, ``name``, the unit found and the dimension expected.
    """
    if dimension not in SI_UNITS:
        raise ValueError(f"to_si: unknown dimension {dimension!r}; known: {sorted(SI_UNITS)}")
    expect = f"{_article(dimension)} {dimension.replace('_', ' ')} unit such as {_EXAMPLES[dimension]}"
    if unit is None:
        raise FlightDataError(f"{source}: variable {name!r} has no 'units' attribute; expected {expect}")
    u = parse_unit(unit)
    if u is None:
        hint = unknown_unit_hint(unit)
        raise FlightDataError(f"{source}: variable {name!r} has units {unit!r}, which is not a known unit{hint}; "
                              f"expected {expect}")
    if u.dimension != dimension:
        raise FlightDataError(f"{source}: variable {name!r} has units {unit!r}, {_article(u.dimension)} "
                              f"{u.dimension.replace('_', ' ')} unit; "
                              f"expected {expect}")
    try:
        x = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FlightDataError(f"{source}: variable {name!r} is not numeric ({exc})") from None
    if u.factor == 1.0 and u.offset == 0.0:
        return x.copy()
    return x * u.factor + u.offset


def from_si(values, unit: str, *, dimension: str | None = None):
    """Convert SI values to ``unit`` (for reports: knots, degrees, feet).

    Parameters
    ----------
    values : array_like
        Values in SI (radians for angles).
    unit : str
        Target unit, any spelling in :data:`UNITS`.
    dimension : str, optional
        If given, the dimension ``unit`` must have.

    Returns
    -------
    ndarray, float64

    Raises
    ------
    ValueError
        Unknown unit or wrong dimension.
    """
    u = parse_unit(unit)
    if u is None:
        raise ValueError(f"from_si: unknown unit {unit!r}")
    if dimension is not None and u.dimension != dimension:
        raise ValueError(f"from_si: unit {unit!r} is a {u.dimension} unit, expected {dimension}")
    return (np.asarray(values, dtype=np.float64) - u.offset) / u.factor
