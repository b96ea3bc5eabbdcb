"""testbed.units: the unit table and to_si errors."""

import numpy as np
import pytest

from testbed.errors import FlightDataError
from testbed.io import FlightDataError as IOFlightDataError
from testbed.units import DEG, FOOT, G0, KNOT, SI_UNITS, UNITS, from_si, normalize_unit, to_si


def test_constants_exact_definitions():
    assert FOOT == 0.3048  # international foot, exact by definition
    assert KNOT == 1852.0 / 3600.0  # one nautical mile per hour
    assert G0 == 9.80665
    assert DEG == np.pi / 180
    assert IOFlightDataError is FlightDataError and issubclass(FlightDataError, ValueError)


@pytest.mark.parametrize(
    "unit, dimension, factor",
    [
        ("m", "length", 1.0), ("ft", "length", 0.3048), ("km", "length", 1000.0),
        ("m s-1", "velocity", 1.0), ("m/s", "velocity", 1.0), ("m.s-1", "velocity", 1.0),
        ("m s^-1", "velocity", 1.0), ("ft/s", "velocity", 0.3048), ("ft s-1", "velocity", 0.3048),
        ("ft/min", "velocity", 0.3048 / 60), ("kt", "velocity", 1852 / 3600),
        ("knot", "velocity", 1852 / 3600), ("knots", "velocity", 1852 / 3600), ("KTS", "velocity", 1852 / 3600),
        ("m s-2", "acceleration", 1.0), ("m/s^2", "acceleration", 1.0), ("m/s2", "acceleration", 1.0),
        ("ft s-2", "acceleration", 0.3048), ("ft/s^2", "acceleration", 0.3048), ("g", "acceleration", 9.80665),
        ("rad", "angle", 1.0), ("deg", "angle", np.pi / 180), ("degree", "angle", np.pi / 180),
        ("degrees", "angle", np.pi / 180), (" Deg ", "angle", np.pi / 180),
        ("rad s-1", "angular_rate", 1.0), ("rad/s", "angular_rate", 1.0),
        ("deg s-1", "angular_rate", np.pi / 180), ("deg/s", "angular_rate", np.pi / 180),
        ("degrees/s", "angular_rate", np.pi / 180),
        ("1", "dimensionless", 1.0), ("", "dimensionless", 1.0),
        ("s", "time", 1.0), ("min", "time", 60.0),
        ("hPa", "pressure", 100.0), ("K", "temperature", 1.0),
        # a user's logger (refused before): "degrees/second", "m/s/s", "fpm", "mph", nautical miles
        ("degrees/second", "angular_rate", np.pi / 180), ("m/s/s", "acceleration", 1.0),
        ("ft/s/s", "acceleration", 0.3048), ("fpm", "velocity", 0.3048 / 60), ("mph", "velocity", 0.44704),
        ("nautical_miles", "length", 1852.0), ("ft/minute", "velocity", 0.3048 / 60),
    ],
)
def test_unit_table(unit, dimension, factor):
    x = np.array([0.0, 1.0, -2.5])
    np.testing.assert_allclose(to_si(x, unit, dimension=dimension, name="v", source="f.nc"), x * factor,
                               rtol=1e-15, atol=0)


def test_hand_conversions():
    assert to_si(250.0, "kt", dimension="velocity") == pytest.approx(128.6111111111, abs=1e-9)
    assert to_si(10000.0, "ft", dimension="length") == pytest.approx(3048.0, abs=1e-12)
    assert to_si(180.0, "deg", dimension="angle") == pytest.approx(np.pi, abs=1e-15)
    assert to_si(1.0, "g", dimension="acceleration") == 9.80665
    assert to_si(15.0, "degC", dimension="temperature") == pytest.approx(288.15, abs=1e-12)
    assert from_si(np.pi, "deg") == pytest.approx(180.0, abs=1e-12)
    assert from_si(KNOT, "kt", dimension="velocity") == pytest.approx(1.0, abs=1e-15)
    with pytest.raises(ValueError, match="angle unit"):
        from_si(1.0, "deg", dimension="velocity")


def test_to_si_returns_float64_copy():
    x = np.array([1, 2, 3], dtype=np.int32)
    y = to_si(x, "m", dimension="length")
    assert y.dtype == np.float64
    y[0] = 99.0
    assert x[0] == 1


def test_normalize_unit():
    assert normalize_unit("ft/s") == "ft s-1"
    assert normalize_unit("m/s^2") == "m s-2"
    assert normalize_unit("M.S-1") == "m s-1"
    assert normalize_unit("  deg   s-1 ") == "deg s-1"


def test_every_dimension_has_its_si_unit_in_the_table():
    for dim, unit in SI_UNITS.items():
        u = UNITS[normalize_unit(unit)]
        assert (u.dimension, u.factor, u.offset) == (dim, 1.0, 0.0)


def test_unknown_unit_message_names_source_variable_and_dimension():
    with pytest.raises(FlightDataError) as e:
        to_si([1.0], "furlongs", dimension="length", name="north", source="/data/flight.nc")
    msg = str(e.value)
    assert "/data/flight.nc" in msg and "'north'" in msg and "furlongs" in msg and "length unit" in msg


def test_wrong_dimension_message():
    with pytest.raises(FlightDataError) as e:
        to_si([1.0], "kt", dimension="angle", name="alpha", source="x.nc")
    msg = str(e.value)
    assert "x.nc" in msg and "'alpha'" in msg and "velocity" in msg and "angle unit" in msg


def test_missing_unit_message():
    with pytest.raises(FlightDataError, match=r"x\.nc: variable 'tas' has no 'units' attribute"):
        to_si([1.0], None, dimension="velocity", name="tas", source="x.nc")


def test_non_numeric_values():
    with pytest.raises(FlightDataError, match="'tas' is not numeric"):
        to_si(["fast"], "m/s", dimension="velocity", name="tas", source="x.nc")


def test_unknown_dimension_is_a_programming_error():
    with pytest.raises(ValueError, match="unknown dimension"):
        to_si(1.0, "m", dimension="lenght")


@pytest.mark.parametrize("unit, factor", [("ms", 1e-3), ("msec", 1e-3), ("milliseconds", 1e-3), ("days", 86400.0),
                                          ("day", 86400.0), ("hrs", 3600.0), ("mins", 60.0), ("secs", 1.0),
                                          # xarray's own encoding of datetime64 times
                                          ("nanoseconds", 1e-9), ("ns", 1e-9), ("microseconds", 1e-6), ("us", 1e-6)])
def test_time_units_of_cf_epochs(unit, factor):
    """The time units of ``<unit> since <epoch>`` that CF/UDUNITS writers use (a user's
    "milliseconds since 1970-01-01" was "not a known unit")."""
    assert to_si(np.array([2.0]), unit, dimension="time")[0] == pytest.approx(2.0 * factor)


def test_the_expected_unit_is_named_with_its_article():
    with pytest.raises(FlightDataError, match=r"expected an acceleration unit such as") as err:
        to_si(np.array([1.0]), "furlong", dimension="acceleration", name="ax")
    assert "a acceleration" not in str(err.value)
    with pytest.raises(FlightDataError, match=r"'m', a length unit; expected an angular rate unit"):
        to_si(np.array([1.0]), "m", dimension="angular_rate", name="p")


def test_nm_is_refused_with_its_ambiguity_named():
    from testbed.errors import FlightDataError

    with pytest.raises(FlightDataError, match=r"'NM' reads as nanometres in SI and as nautical miles.*write 'nmi'"):
        to_si(np.ones(2), "NM", dimension="length", name="range", source="f.nc")
