"""testbed.io: the flight-data contract, read/validate/write."""

import os

import numpy as np
import pytest
import xarray as xr

from testbed.io import (
    VARIABLES,
    FlightDataError,
    convert_to_si,
    read_flight_data,
    validate_flight_data,
    variable_spec,
    write_flight_data,
)
from testbed.units import SI_UNITS


def _ds(n=6, **over):
    t = np.linspace(0.0, 2.5, n)
    ds = xr.Dataset(
        {
            "tas": ("time", np.full(n, 250.0), {"units": "kt", "sigma": 2.0, "sensor_bias": 1.0,
                                                 "sensor_scale_factor": 0.01, "sensor_delay": 0.05}),
            "alpha": ("time", np.full(n, 3.0), {"units": "deg"}),
            "h": ("time", np.full(n, 10000.0), {"units": "ft"}),
            "vd": ("time", np.full(n, -10.0), {"units": "ft/s"}),
            "az": ("time", np.full(n, -1.0), {"units": "g"}),
            "p": ("time", np.full(n, 5.0), {"units": "deg/s"}),
            "qw": ("time", np.ones(n), {"units": "1"}),
            "pilot_note": ("time", np.arange(n) * 2, {"units": "furlongs", "comment": "not ours"}),
        },
        coords={"time": ("time", t, {"units": "s"})},
        attrs={"kind": "measurements", "title": "test", "source": "hand made"},
    )
    for k, v in over.items():
        ds[k] = v
    return ds


def _write_raw(ds, path):
    """Write with plain xarray (no validation): how a third party would make a file."""
    ds.to_netcdf(path)
    return path


def test_variables_table_covers_the_contract():
    contract = ("ax ay az p q r phi theta psi tas alpha beta range bearing h north east vn ve vd "
                "wind_n wind_e wind_d qw qx qy qz wind_speed wind_from time").split()
    assert set(contract) == set(VARIABLES)
    for name, spec in VARIABLES.items():
        assert spec.units == SI_UNITS[spec.dimension], name
        assert spec.long_name
    assert VARIABLES["wind_from"].standard_name == "wind_from_direction"
    assert VARIABLES["wind_from"].units == "rad" and VARIABLES["wind_speed"].units == "m s-1"


def test_derived_variable_specs():
    assert variable_spec("tas_sigma").dimension == "velocity"
    assert variable_spec("wind_from_sigma").units == "rad"
    assert variable_spec("residual_range").dimension == "length"
    assert variable_spec("ax_bias").units == "m s-2"
    assert variable_spec("ax_bias_sigma").units == "m s-2"
    assert variable_spec("tas_scale_factor").units == "1"
    assert variable_spec("range_delay").units == "s"
    assert variable_spec("cost") is None and variable_spec("pilot_note") is None


def test_round_trip_converts_to_si(tmp_path):
    path = _write_raw(_ds(), tmp_path / "in.nc")
    ds = read_flight_data(path, kind="measurements")
    assert ds["tas"].attrs["units"] == "m s-1"
    np.testing.assert_allclose(ds["tas"], 250.0 * 1852 / 3600, rtol=1e-15)
    np.testing.assert_allclose(ds["alpha"], np.radians(3.0), rtol=1e-15)
    np.testing.assert_allclose(ds["h"], 3048.0, rtol=1e-15)
    np.testing.assert_allclose(ds["vd"], -3.048, rtol=1e-15)
    np.testing.assert_allclose(ds["az"], -9.80665, rtol=1e-15)
    np.testing.assert_allclose(ds["p"], np.radians(5.0), rtol=1e-15)
    # sigma and sensor_bias are in the variable's unit and are converted with it.
    assert ds["tas"].attrs["sigma"] == pytest.approx(2.0 * 1852 / 3600, rel=1e-15)
    assert ds["tas"].attrs["sensor_bias"] == pytest.approx(1852 / 3600, rel=1e-15)
    assert ds["tas"].attrs["sensor_scale_factor"] == 0.01 and ds["tas"].attrs["sensor_delay"] == 0.05
    for name in ("tas", "alpha", "h", "vd", "az", "p", "qw"):
        assert ds[name].dtype == np.float64
    # Unknown variables pass through untouched (values, dtype, attributes).
    assert ds["pilot_note"].attrs["units"] == "furlongs"
    assert ds["pilot_note"].dtype.kind == "i"
    assert ds.attrs["title"] == "test"

    out = write_flight_data(ds, tmp_path / "out.nc")
    assert out == tmp_path / "out.nc"
    back = read_flight_data(out)
    assert set(back.variables) == set(ds.variables)
    for name in ds.variables:
        assert back[name].dims == ds[name].dims
        np.testing.assert_array_equal(back[name].values, ds[name].values)
        for key in ("units", "sigma", "sensor_bias"):
            assert back[name].attrs.get(key) == ds[name].attrs.get(key), (name, key)
    assert back.attrs["Conventions"] == "CF-1.8" and back.attrs["featureType"] == "trajectory"
    assert "write_flight_data" in back.attrs["history"]
    assert back["tas"].attrs["standard_name"] == "platform_speed_wrt_air"
    # Appends rather than replaces history.
    again = read_flight_data(write_flight_data(back, tmp_path / "again.nc"))
    assert again.attrs["history"].count("write_flight_data") == 2


def test_read_closes_the_file(tmp_path):
    path = write_flight_data(convert_to_si(_ds()), tmp_path / "a.nc")
    ds = read_flight_data(path)
    os.replace(write_flight_data(ds, tmp_path / "b.nc"), path)  # overwrite what we read
    assert float(read_flight_data(path)["tas"][0]) == pytest.approx(float(ds["tas"][0]))


def test_run_dimension_in_front_of_time(tmp_path):
    ds = _ds()
    ds["tas"] = (("run", "time"), np.stack([np.full(6, 100.0), np.full(6, 200.0)]), {"units": "kt"})
    back = read_flight_data(_write_raw(ds, tmp_path / "r.nc"))
    assert back["tas"].dims == ("run", "time")
    np.testing.assert_allclose(back["tas"][:, 0], [100 * 1852 / 3600, 200 * 1852 / 3600])


def test_time_after_sweep_dims_is_required(tmp_path):
    ds = _ds()
    ds["tas"] = (("time", "run"), np.zeros((6, 2)), {"units": "m/s"})
    with pytest.raises(FlightDataError, match=r"'tas'.*'time' must be the last"):
        validate_flight_data(ds, source="sweep.nc")


def test_irregular_time_and_nan_samples_are_fine(tmp_path):
    ds = _ds()
    ds = ds.assign_coords(time=("time", [0.0, 0.05, 0.1, 1.0, 1.05, 10.0], {"units": "s"}))
    ds["tas"][2] = np.nan  # sensor without a sample
    back = read_flight_data(_write_raw(ds, tmp_path / "irr.nc"))
    assert np.isnan(back["tas"][2]) and back.sizes["time"] == 6


def _error(path, **kw):
    with pytest.raises(FlightDataError) as e:
        read_flight_data(path, **kw)
    return str(e.value)


def test_bad_unit_names_file_and_variable(tmp_path):
    ds = _ds()
    ds["alpha"].attrs["units"] = "gradians"
    path = _write_raw(ds, tmp_path / "bad_unit.nc")
    msg = _error(path)
    assert str(path) in msg and "'alpha'" in msg and "gradians" in msg and "angle unit" in msg


def test_wrong_dimension_names_file_and_variable(tmp_path):
    ds = _ds()
    ds["h"].attrs["units"] = "kt"
    msg = _error(_write_raw(ds, tmp_path / "wrong_dim.nc"))
    assert "wrong_dim.nc" in msg and "'h'" in msg and "velocity" in msg and "length unit" in msg


def test_missing_units_names_file_and_variable(tmp_path):
    ds = _ds()
    del ds["vd"].attrs["units"]
    msg = _error(_write_raw(ds, tmp_path / "no_units.nc"))
    assert "no_units.nc" in msg and "'vd'" in msg and "no 'units'" in msg


def test_non_monotonic_time(tmp_path):
    ds = _ds().assign_coords(time=("time", [0.0, 0.1, 0.2, 0.2, 0.3, 0.4], {"units": "s"}))
    msg = _error(_write_raw(ds, tmp_path / "time.nc"))
    assert "time.nc" in msg and "'time'" in msg and "strictly increasing" in msg and "index 3" in msg


def test_missing_time(tmp_path):
    ds = _ds().rename({"time": "t"})
    msg = _error(_write_raw(ds, tmp_path / "no_time.nc"))
    assert "no_time.nc" in msg and "'time'" in msg


def test_time_in_minutes_and_cf_since_form(tmp_path):
    ds = _ds().assign_coords(time=("time", np.arange(6.0), {"units": "min"}))
    np.testing.assert_allclose(read_flight_data(_write_raw(ds, tmp_path / "m.nc"))["time"], 60.0 * np.arange(6))
    ds = _ds().assign_coords(time=("time", np.arange(6.0), {"units": "seconds since 2020-01-01"}))
    back = read_flight_data(_write_raw(ds, tmp_path / "since.nc"))
    assert back["time"].dtype == np.float64 and back["time"].attrs["units"] == "s"


def test_decoded_and_duration_times_are_seconds():
    """What ``xarray.open_dataset`` makes of a CF time (datetime64 instants) and timedelta64
    durations are read as seconds, an instant from the first one (kept as time_origin); NaT
    and a time without units are refused by name. (In memory, estimate() once raised a
    singular matrix on datetime64[ns] and ran datetime64[ms] 1000x too long.)"""
    from testbed.io import time_seconds

    t0 = np.datetime64("2026-03-01T10:00:00", "ns")
    for unit in ("ns", "ms", "s"):
        ds = _ds().assign_coords(time=("time", (t0 + np.arange(6) * np.timedelta64(500, "ms")).astype(f"datetime64[{unit}]")
                                       if unit != "s" else t0.astype("datetime64[s]") + np.arange(6) * np.timedelta64(1, "s")))
        out = convert_to_si(ds)
        step = 1.0 if unit == "s" else 0.5
        np.testing.assert_allclose(out["time"].values, step * np.arange(6))
        assert out["time"].attrs["units"] == "s" and out["time"].attrs["time_origin"].startswith("2026-03-01T10:00")
    dur = convert_to_si(_ds().assign_coords(time=("time", np.arange(6) * np.timedelta64(250, "ms"))))
    np.testing.assert_allclose(dur["time"].values, 0.25 * np.arange(6))
    assert "time_origin" not in dur["time"].attrs
    nat = (t0 + np.arange(6) * np.timedelta64(1, "s")).copy()
    nat[2] = np.datetime64("NaT")
    with pytest.raises(FlightDataError, match="'time' has NaT"):
        convert_to_si(_ds().assign_coords(time=("time", nat)))
    with pytest.raises(FlightDataError, match="'time' has no 'units' attribute"):
        time_seconds(xr.DataArray(np.arange(3.0), dims="time"))


@pytest.mark.parametrize("values, dtype", [(np.full(6, 1.0 + 1000j), "complex128"), (np.ones(6, bool), "bool")])
def test_complex_and_boolean_variables_are_refused(values, dtype):
    """numpy drops an imaginary part with a warning and reads a boolean as 0/1: a complex h
    (1000 m imaginary) and a boolean ax both "converged" before."""
    with pytest.raises(FlightDataError, match=rf"variable 'h' has dtype {dtype}; expected real numbers"):
        convert_to_si(_ds(h=("time", values, {"units": "m"})))


def test_not_a_netcdf(tmp_path):
    path = tmp_path / "notes.nc"
    path.write_text("this is not a NetCDF file\n")
    msg = _error(path)
    assert str(path) in msg and "not a readable NetCDF" in msg
    assert "no such file" in _error(tmp_path / "missing.nc")


def test_kind_is_checked(tmp_path):
    path = _write_raw(_ds(), tmp_path / "k.nc")
    msg = _error(path, kind="truth")
    assert "k.nc" in msg and "'kind'" in msg and "'measurements'" in msg and "'truth'" in msg
    ds = _ds()
    ds.attrs["kind"] = "guess"
    with pytest.raises(FlightDataError, match="kind"):
        validate_flight_data(ds)


def test_validate_does_not_convert():
    ds = _ds()
    validate_flight_data(ds, source="mem")
    assert ds["tas"].attrs["units"] == "kt" and float(ds["tas"][0]) == 250.0


def test_write_refuses_an_invalid_dataset_and_leaves_no_file(tmp_path):
    ds = _ds()
    ds["alpha"].attrs["units"] = "gradians"
    with pytest.raises(FlightDataError, match="alpha"):
        write_flight_data(ds, tmp_path / "x.nc")
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path, monkeypatch):
    path = write_flight_data(convert_to_si(_ds()), tmp_path / "flight.nc")
    before = path.read_bytes()

    def broken_to_netcdf(self, target, *args, **kwargs):
        with open(target, "wb") as fh:  # a partial file, then the "crash"
            fh.write(b"\x89HDF\r\n\x1a\n partial")
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(xr.Dataset, "to_netcdf", broken_to_netcdf)
    ds = convert_to_si(_ds())
    ds["tas"] = ds["tas"] * 2
    with pytest.raises(OSError, match="simulated"):
        write_flight_data(ds, path)
    assert path.read_bytes() == before  # old file intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight.nc"]  # no temp file left
    with pytest.raises(OSError, match="simulated"):
        write_flight_data(ds, tmp_path / "new.nc")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight.nc"]  # no partial new file


def test_write_does_not_modify_the_input(tmp_path):
    ds = convert_to_si(_ds())
    attrs = dict(ds.attrs)
    write_flight_data(ds, tmp_path / "a.nc")
    assert ds.attrs == attrs and "long_name" not in ds["alpha"].attrs


def test_bool_attributes_are_written_as_integers(tmp_path):
    ds = convert_to_si(_ds())
    ds.attrs["converged"] = True
    assert read_flight_data(write_flight_data(ds, tmp_path / "b.nc")).attrs["converged"] == 1


def test_estimate_style_variables_are_converted(tmp_path):
    ds = _ds()
    ds["tas_sigma"] = ("time", np.full(6, 1.0), {"units": "kt"})
    ds["alpha_bias"] = ((), 0.5, {"units": "deg"})
    ds["residual_h"] = ("time", np.full(6, 10.0), {"units": "ft"})
    ds["cost"] = ("iteration", [3.0, 2.0, 1.0])
    back = read_flight_data(_write_raw(ds, tmp_path / "est.nc"))
    assert float(back["tas_sigma"][0]) == pytest.approx(1852 / 3600)
    assert float(back["alpha_bias"]) == pytest.approx(np.radians(0.5))
    assert float(back["residual_h"][0]) == pytest.approx(3.048)
    np.testing.assert_array_equal(back["cost"], [3.0, 2.0, 1.0])


def test_a_file_whose_variables_are_in_a_group_says_so(tmp_path):
    """A recorder export with everything in a NetCDF-4 group: the error names the group
    (before: only "no 'time' coordinate")."""
    import netCDF4

    path = tmp_path / "grouped.nc"
    with netCDF4.Dataset(path, "w") as nc:
        g = nc.createGroup("fdr")
        g.createDimension("time", 3)
        g.createVariable("time", "f8", ("time",))[:] = [0.0, 1.0, 2.0]
    with pytest.raises(FlightDataError, match=r"only group\(s\) \['fdr'\]; the contract expects 'time'"):
        read_flight_data(path)


def test_the_si_fast_path_refuses_what_the_full_path_refuses():
    """A record already in SI skips the conversion, but not the checks: a text sensor_bias is
    refused, and an integer or float32 attribute comes back a float (the quantization weight
    ignored a float32 step on the fast path)."""
    ds = convert_to_si(_ds())                                    # all SI now: the fast path
    bad = ds.copy()
    bad["h"] = bad["h"].copy()
    bad["h"].attrs["sensor_bias"] = "n/a"
    with pytest.raises(FlightDataError, match=r"attribute h\.sensor_bias = 'n/a' is text"):
        convert_to_si(bad)
    step = ds.copy()
    step["h"] = step["h"].copy()
    step["h"].attrs["sensor_quantization"] = np.float32(30.48)
    assert type(convert_to_si(step)["h"].attrs["sensor_quantization"]) is float
