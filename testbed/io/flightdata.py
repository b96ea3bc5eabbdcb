"""The flight-data file contract (``../shared/spec/flight-data.md``): read, validate, write.

* :data:`VARIABLES` -- every variable the contract names (plus the derived ``wind_speed``
  and ``wind_from`` of estimate files): dimension, SI unit, ``long_name``, CF
  ``standard_name`` where CF has one whose meaning and sign match ours.
* :func:`read_flight_data` -- open a NetCDF file, check it, convert every known variable to
  SI float64 and load it into memory (the file is closed on return).
* :func:`write_flight_data` -- CF-1.8 global attributes, history line, atomic write.
* :func:`validate_flight_data` / :func:`convert_to_si` -- the same checks on an in-memory
  dataset (e.g. one built by a converter in feet and knots).

Besides the names in :data:`VARIABLES`, these derived names are "known" and are checked
and converted with the dimension of their base variable ``X``: ``X_sigma``,
``residual_X``, ``X_bias``; ``X_scale_factor`` is dimensionless and ``X_delay`` is a time
(and ``<any known>_sigma`` again). Every other variable is passed through untouched.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import NamedTuple

import numpy as np
import xarray as xr

from testbed.errors import FlightDataError
from testbed.io.atomic import atomic_path
from testbed.units import SI_UNITS, normalize_unit, to_si

__all__ = [
    "FlightDataError",
    "VariableSpec",
    "VARIABLES",
    "KINDS",
    "CONVERTED_ATTRS",
    "mask_outside_valid_range",
    "global_number",
    "variable_spec",
    "read_flight_data",
    "write_flight_data",
    "write_netcdf_atomic",
    "validate_flight_data",
    "convert_to_si",
    "time_seconds",
    "record_summary",
    "summaries_match",
]

#: Allowed values of the global ``kind`` attribute.
KINDS = ("truth", "measurements", "estimate")

#: Per-variable attributes in the variable's own unit, converted along with it.
CONVERTED_ATTRS = ("sigma", "sensor_bias", "sensor_drift", "sensor_quantization", "valid_min", "valid_max",
                   "valid_range", "actual_range")


class VariableSpec(NamedTuple):
    """What the contract says about one variable."""

    dimension: str
    """Physical dimension, a key of :data:`testbed.units.SI_UNITS`."""
    units: str
    """SI unit string written to files."""
    long_name: str
    standard_name: str | None
    """CF standard name, or None where CF has none with our meaning and sign."""


def _spec(dimension, long_name, standard_name=None):
    return VariableSpec(dimension, SI_UNITS[dimension], long_name, standard_name)


#: Contract variables: name -> :class:`VariableSpec`.
VARIABLES: dict[str, VariableSpec] = {
    "time": _spec("time", "time from the start of the record", "time"),
    "ax": _spec("acceleration", "specific force, body x axis (forward)"),
    "ay": _spec("acceleration", "specific force, body y axis (right)"),
    "az": _spec("acceleration", "specific force, body z axis (down)"),
    "p": _spec("angular_rate", "body roll rate"),
    "q": _spec("angular_rate", "body pitch rate"),
    "r": _spec("angular_rate", "body yaw rate"),
    "phi": _spec("angle", "roll angle (3-2-1 Euler)", "platform_roll"),
    "theta": _spec("angle", "pitch angle (3-2-1 Euler)", "platform_pitch"),
    "psi": _spec("angle", "yaw angle, heading (3-2-1 Euler)", "platform_yaw"),
    "tas": _spec("velocity", "true airspeed", "platform_speed_wrt_air"),
    "alpha": _spec("angle", "angle of attack, atan(w/u)"),
    "beta": _spec("angle", "sideslip angle, asin(v/V)"),
    "range": _spec("length", "radar slant range"),
    "bearing": _spec("angle", "radar bearing, clockwise from north"),
    "h": _spec("length", "altitude above the reference point, up"),
    "north": _spec("length", "position north of the reference point"),
    "east": _spec("length", "position east of the reference point"),
    "vn": _spec("velocity", "inertial velocity, north"),
    "ve": _spec("velocity", "inertial velocity, east"),
    "vd": _spec("velocity", "inertial velocity, down"),
    "wind_n": _spec("velocity", "wind (air-mass velocity), north", "northward_wind"),
    "wind_e": _spec("velocity", "wind (air-mass velocity), east", "eastward_wind"),
    "wind_d": _spec("velocity", "wind (air-mass velocity), down"),
    "qw": _spec("dimensionless", "attitude quaternion NED-to-body, scalar part"),
    "qx": _spec("dimensionless", "attitude quaternion NED-to-body, x part"),
    "qy": _spec("dimensionless", "attitude quaternion NED-to-body, y part"),
    "qz": _spec("dimensionless", "attitude quaternion NED-to-body, z part"),
    # Derived, carried by estimates: hypot(wind_n, wind_e) and atan2(-wind_e, -wind_n).
    "wind_speed": _spec("velocity", "horizontal wind speed", "wind_speed"),
    "wind_from": _spec("angle", "direction the wind blows from, clockwise from north",
                       "wind_from_direction"),
}


def variable_spec(name: str) -> VariableSpec | None:
    """Spec of a contract variable or of a derived name (``X_sigma``, ``residual_X``,
    ``X_bias``, ``X_scale_factor``, ``X_delay``); ``None`` for an unknown variable."""
    if name in VARIABLES:
        return VARIABLES[name]
    if name.endswith("_sigma"):
        base = variable_spec(name[: -len("_sigma")])
        return None if base is None else base._replace(long_name=f"1-sigma of {base.long_name}",
                                                        standard_name=None)
    if name.startswith("residual_") and name[len("residual_"):] in VARIABLES:
        b = VARIABLES[name[len("residual_"):]]
        return b._replace(long_name=f"residual (measured minus model) of {b.long_name}", standard_name=None)
    for suffix, dim in (("_bias", None), ("_scale_factor", "dimensionless"), ("_delay", "time")):
        stem = name[: -len(suffix)]
        if name.endswith(suffix) and stem in VARIABLES and stem != "time":
            b = VARIABLES[stem]
            d = b.dimension if dim is None else dim
            return _spec(d, f"{suffix[1:].replace('_', ' ')} of {b.long_name}")
    return None


def record_summary(ds: xr.Dataset, channels) -> str:
    """A fingerprint of a record's ``channels`` (SI) and ``time``, robust to rounding: per
    variable the count of finite samples, their mean and their RMS, as JSON. An estimate file
    records the summary of the record it was made from, so that an estimate of another record
    with the same example, method and span is told apart (:func:`summaries_match`); the same
    record written in other units, or its time axis rounded, still matches."""
    import json

    out = {}
    for c in ["time", *channels]:
        v = np.asarray(ds[c].values, np.float64).ravel()
        v = v[np.isfinite(v)]
        out[str(c)] = [int(v.size), float(np.mean(v)) if v.size else 0.0,
                       float(np.sqrt(np.mean(v * v))) if v.size else 0.0]
    return json.dumps(out, separators=(",", ":"))


def summaries_match(a: str, b: str, rtol: float = 1e-6) -> bool:
    """Whether two :func:`record_summary` strings describe the same record: the same
    variables and counts, means and RMS equal to ``rtol`` of the RMS (plus 1e-9 absolute)."""
    import json

    try:
        sa, sb = json.loads(a), json.loads(b)
    except (TypeError, ValueError):
        return False
    if set(sa) != set(sb):
        return False
    for k in sa:
        (na, ma, ra), (nb, mb, rb) = sa[k], sb[k]
        tol = rtol * max(abs(ra), abs(rb)) + 1e-9
        if na != nb or abs(ma - mb) > tol or abs(ra - rb) > tol:
            return False
    return True


def time_seconds(t: xr.DataArray, source: str = "<dataset>") -> tuple[np.ndarray, str | None]:
    """A ``time`` variable as float seconds, and its origin.

    Parameters
    ----------
    t : xarray.DataArray
        Numbers with a time ``units`` attribute (``"s"``, ``"ms"``, CF's ``"seconds since
        <epoch>"``), or numpy ``datetime64`` instants (what ``xarray.open_dataset`` decodes a
        CF time into) or ``timedelta64`` durations.
    source : str
        Where it came from, for error messages.

    Returns
    -------
    seconds : ndarray of float64, shape (n,)
        From the epoch of ``"... since <epoch>"``; from the first instant for ``datetime64``
        (float64 seconds from 1970 would keep only ~0.2 us); as given otherwise.
    origin : str or None
        The epoch (``"2026-01-01 00:00:00"``) or, for ``datetime64``, the first instant in ISO
        8601; None for plain durations.

    Raises
    ------
    FlightDataError
        No or a wrong unit, a non-numeric, complex or boolean type, or NaT / non-finite values.
    """
    values = np.asarray(t.values)
    if np.issubdtype(values.dtype, np.datetime64) or np.issubdtype(values.dtype, np.timedelta64):
        if values.size and np.any(np.isnat(values)):
            raise FlightDataError(f"{source}: variable 'time' has NaT (missing) instants; expected every instant")
        origin = None
        if np.issubdtype(values.dtype, np.datetime64):
            first = values.ravel()[0] if values.size else np.datetime64("1970-01-01T00:00:00", "ns")
            origin = str(np.datetime_as_string(first, unit="auto"))
            values = values - first
        return values.astype("timedelta64[ns]").astype(np.int64).astype(np.float64) * 1e-9, origin
    if values.dtype == bool or not np.issubdtype(values.dtype, np.number) or np.issubdtype(
            values.dtype, np.complexfloating):
        raise FlightDataError(f"{source}: variable 'time' has dtype {values.dtype}; expected float seconds "
                              "(units 's' or 'seconds since <epoch>') or datetime64 instants")
    units = t.attrs.get("units")
    origin = None
    if isinstance(units, str) and " since " in units:
        # "seconds since <epoch>" (CF): seconds from the epoch; the epoch is kept as time_origin
        units, origin = (part.strip() for part in units.split(" since ", 1))
    return to_si(values, units, dimension="time", name="time", source=source), origin


def _check_time(ds: xr.Dataset, source: str) -> xr.Variable:
    """The checked ``time`` as a Variable in seconds (``time_origin`` where it has one)."""
    if "time" not in ds.variables:
        raise FlightDataError(f"{source}: no 'time' coordinate; expected a 1-D float64 'time' in s")
    t = ds["time"]
    if t.dims != ("time",):
        raise FlightDataError(f"{source}: variable 'time' has dims {t.dims}; expected ('time',)")
    values, origin = time_seconds(t, source)
    if values.size and not np.all(np.isfinite(values)):
        raise FlightDataError(f"{source}: variable 'time' has NaN or infinite values; expected finite s")
    if values.size > 1:
        bad = np.flatnonzero(np.diff(values) <= 0)
        if bad.size:
            i = int(bad[0])
            raise FlightDataError(f"{source}: variable 'time' is not strictly increasing "
                                  f"(index {i + 1}: {float(values[i + 1]):.10g} s after {float(values[i]):.10g} s)")
    attrs = dict(t.attrs, units="s")
    if origin:
        attrs["time_origin"] = origin
    return xr.Variable("time", values, attrs)


#: Numeric global attributes and their units: text or a non-finite value is refused.
NUMERIC_GLOBALS = {"origin_lat": "degrees", "origin_lon": "degrees", "origin_alt": "m", "gravity": "m s-2",
                   "truth_origin_lat": "degrees", "truth_origin_lon": "degrees", "truth_origin_alt": "m"}


def _outside_valid_as_missing(values, attrs):
    """CF's valid range (``valid_min``, ``valid_max``, ``valid_range``, already in SI): values
    outside it are missing (a recorder's -9999 sentinel), not data to fit."""
    lo, hi = -np.inf, np.inf
    if "valid_range" in attrs:
        vr = np.ravel(attrs["valid_range"])
        if vr.size == 2:
            lo, hi = float(vr[0]), float(vr[1])
    lo = float(attrs.get("valid_min", lo))
    hi = float(attrs.get("valid_max", hi))
    if not (np.isfinite(lo) or np.isfinite(hi)) or values.dtype == bool:
        return values
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where((values < lo) | (values > hi), np.nan, values)


def _in_packed_units(value, encoding: dict) -> bool:
    """Whether a valid bound of a packed variable is in packed units. NetCDF's convention (as
    netCDF-Java and the NUG read it): a bound of the packed data's type is packed, one of a
    floating type where the packed data are integers is in the unpacked (physical) units."""
    packed = encoding.get("dtype")
    kind = np.asarray(value).dtype
    if packed is None:
        return True
    packed = np.dtype(packed)
    if kind == packed:
        return True
    return not (np.issubdtype(kind, np.floating) and np.issubdtype(packed, np.integer))


def _unpacked_valid_bounds(attrs: dict, encoding: dict) -> dict:
    """``attrs`` with CF's valid bounds unpacked (``v * scale_factor + add_offset``) when the
    variable was packed and the bounds are in packed units (:func:`_in_packed_units`); the
    values were unpacked on reading."""
    sf, ao = encoding.get("scale_factor"), encoding.get("add_offset")
    if sf is None and ao is None:
        return attrs
    attrs = dict(attrs)
    for a in ("valid_min", "valid_max", "valid_range"):
        if a in attrs and not isinstance(attrs[a], (str, bytes)) and _in_packed_units(attrs[a], encoding):
            attrs[a] = np.asarray(attrs[a], float) * (1.0 if sf is None else float(sf)) + (
                0.0 if ao is None else float(ao))
    return attrs


def mask_outside_valid_range(var: xr.DataArray) -> np.ndarray:
    """The values of ``var`` (float) with those outside CF's valid range NaN, the bounds in
    the variable's own units (unpacked for a packed variable)."""
    return _outside_valid_as_missing(np.asarray(var.values, float),
                                     _unpacked_valid_bounds(var.attrs, var.encoding))


def global_number(name: str, value, source: str) -> float:
    """A numeric global attribute (:data:`NUMERIC_GLOBALS`) as float; text, a boolean, an
    array or a non-finite value is refused naming ``source`` and the attribute."""
    out = np.nan
    if not isinstance(value, (str, bytes, bool, np.bool_)) and np.ndim(value) == 0:
        try:
            out = float(value)
        except (TypeError, ValueError):
            pass
    if not np.isfinite(out):
        raise FlightDataError(f"{source}: global attribute {name} = {value!r}; expected a finite number "
                              f"({NUMERIC_GLOBALS[name]})")
    return out


def _check_numeric_globals(ds: xr.Dataset, source: str) -> None:
    for name in NUMERIC_GLOBALS:
        if name in ds.attrs:
            global_number(name, ds.attrs[name], source)


def _check_kind(ds: xr.Dataset, source: str, kind: str | None) -> None:
    found = ds.attrs.get("kind")
    if found is not None and found not in KINDS:
        raise FlightDataError(f"{source}: global attribute 'kind' is {found!r}; expected one of {KINDS}")
    if kind is not None:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS} or None, got {kind!r}")
        if found != kind:
            raise FlightDataError(f"{source}: global attribute 'kind' is {found!r}; expected {kind!r}")


def _convert(ds: xr.Dataset, source: str, convert: bool) -> dict:
    """The known variables of ``ds`` checked and (``convert``) as SI Variables, by name."""
    out = {}
    for name, var in ds.data_vars.items():
        spec = variable_spec(str(name))
        if spec is None:
            continue
        if name in VARIABLES and "time" in ds.dims and "time" not in var.dims:
            raise FlightDataError(f"{source}: variable {name!r} has dims {var.dims}; expected the 'time' "
                                  "dimension (optionally after sweep dimensions such as 'run')")
        if name in VARIABLES and "time" in var.dims and var.dims[-1] != "time":
            raise FlightDataError(f"{source}: variable {name!r} has dims {var.dims}; 'time' must be the "
                                  "last dimension (sweep dimensions such as 'run' go in front)")
        if var.dtype == bool or not np.issubdtype(var.dtype, np.number) or np.issubdtype(
                var.dtype, np.complexfloating):
            # a complex value's imaginary part would be dropped without a word, a boolean read as 0/1
            raise FlightDataError(f"{source}: variable {name!r} has dtype {var.dtype}; expected real numbers")
        unit = var.attrs.get("units")
        values = to_si(var.values, unit, dimension=spec.dimension, name=str(name), source=source)
        attrs = _unpacked_valid_bounds(dict(var.attrs), var.encoding)
        attrs.pop("units_in_file", None)     # set below from this file's own unit, never carried over
        for a in CONVERTED_ATTRS:
            if a in attrs:
                if isinstance(attrs[a], (str, bytes)):
                    # a number written as text ("0.5") is a writer's mistake, not a value to guess at
                    raise FlightDataError(f"{source}: attribute {name}.{a} = {attrs[a]!r} is text; expected a "
                                          f"number in the variable's units ({unit})")
                written = attrs[a]
                if a == "sigma" and np.size(written) != 1:
                    raise FlightDataError(f"{source}: variable {name!r} has sigma {np.asarray(written).tolist()!r} "
                                          f"{unit}; expected one positive number (the 1-sigma noise of every sample)")
                attrs[a] = to_si(attrs[a], unit, dimension=spec.dimension, name=f"{name}.{a}", source=source)
                if attrs[a].ndim == 0:
                    attrs[a] = float(attrs[a])
                if a == "sigma" and np.any(~(np.asarray(attrs[a], float) >= 0)):
                    # said in the file's own unit (in SI a -0.3 deg read "-0.00523599 rad")
                    shown = np.asarray(written).tolist()          # -0.3, not np.float64(-0.3)
                    raise FlightDataError(f"{source}: variable {name!r} has sigma {shown!r} {unit}; expected a "
                                          "positive number (the 1-sigma noise of every sample)")
        for a, dim in (("sensor_scale_factor", "dimensionless"), ("sensor_delay", "time")):
            if a in attrs:
                try:
                    attrs[a] = float(np.asarray(attrs[a], dtype=np.float64))
                except (TypeError, ValueError):
                    raise FlightDataError(f"{source}: attribute {name}.{a} = {attrs[a]!r}; expected a number "
                                          f"({SI_UNITS[dim]})") from None
        if convert:
            before = int(np.count_nonzero(np.isfinite(values)))
            values = _outside_valid_as_missing(values, attrs)
            dropped = before - int(np.count_nonzero(np.isfinite(values)))
            if dropped:
                # for the estimate's note: the samples a valid range took out (a sentinel, or a
                # range too tight for the flight: both worth knowing)
                attrs["samples_outside_valid_range"] = dropped
            if normalize_unit(str(unit)) != normalize_unit(spec.units):
                # the unit the file wrote it in, for checks of values as written (a logger's -9999 ft
                # is -3047.75 m: the estimate's sentinel note did not see it in SI)
                attrs["units_in_file"] = str(unit)
            attrs["units"] = spec.units
            out[name] = xr.Variable(var.dims, values, attrs)   # fresh: no stale on-disk encoding
    return out


_VALID_ATTRS = ("valid_min", "valid_max", "valid_range")


def _already_si(ds: xr.Dataset) -> bool:
    """Whether every known variable is float64 in its SI unit with no valid range to apply
    and ``time`` float64 in s (a truth or record as read, or as the testbed makes it)."""
    t = ds["time"]
    if t.dtype != np.float64 or t.attrs.get("units") != "s":
        return False
    for name, var in ds.data_vars.items():
        spec = variable_spec(str(name))
        if spec is None:
            continue
        attrs = var.attrs
        if (var.dtype != np.float64 or attrs.get("units") != spec.units or any(a in attrs for a in _VALID_ATTRS)
                or var.encoding.get("scale_factor") is not None or var.encoding.get("add_offset") is not None):
            return False
        if name in VARIABLES and "time" in ds.dims and (not var.dims or var.dims[-1] != "time"):
            return False                     # the full check names the problem
        for a in CONVERTED_ATTRS + ("sensor_scale_factor", "sensor_delay"):
            # what the full path leaves as a float (np.float64 is one): a text, an integer or a
            # float32 attribute takes the full path (refused, or converted to float there)
            v = attrs.get(a)
            if v is not None and not (isinstance(v, float) or (isinstance(v, np.ndarray) and v.dtype == np.float64)):
                return False
        if "sigma" in attrs:
            sig = np.asarray(attrs["sigma"])
            if sig.size != 1 or not float(sig.reshape(())) >= 0:
                return False                 # the full check says what is wrong with it
    return True


def convert_to_si(ds: xr.Dataset, source: str = "<dataset>", kind: str | None = None) -> xr.Dataset:
    """Check a dataset against the contract and return a copy with every known variable in SI.

    Parameters
    ----------
    ds : xarray.Dataset
        Flight data in any units of the right dimensions.
    source : str
        Where it came from, for error messages.
    kind : {"truth", "measurements", "estimate"}, optional
        If given, the global attribute ``kind`` must equal it.

    Returns
    -------
    xarray.Dataset
        Known variables as float64 in SI (``units`` rewritten to the SI string, ``sigma``,
        ``sensor_bias``, ``valid_*`` attributes converted with them); ``time`` float64 s;
        unknown variables and global attributes unchanged.

    Raises
    ------
    FlightDataError
        The first violation found, naming ``source`` and the variable.
    """
    _check_kind(ds, source, kind)
    _check_numeric_globals(ds, source)
    time = _check_time(ds, source)
    if _already_si(ds):
        return ds.copy(deep=False)           # what read_flight_data returns: nothing to convert
    out = _convert(ds, source, convert=True)
    # one new Dataset (two assigns cost three times as much in xarray's merge machinery)
    data = {k: out.get(k, v.variable) for k, v in ds.data_vars.items()}
    coords = {k: v.variable for k, v in ds.coords.items()}
    (coords if "time" not in ds.data_vars else data)["time"] = time
    new = xr.Dataset(data, coords=coords, attrs=dict(ds.attrs))
    new.encoding = dict(ds.encoding)
    return new


def validate_flight_data(ds: xr.Dataset, source: str = "<dataset>", kind: str | None = None) -> None:
    """Raise :class:`FlightDataError` unless ``ds`` follows the contract (no conversion).

    Checks: ``time`` present, 1-D, numeric, finite, strictly increasing, with a time unit;
    every known variable numeric, with a ``units`` attribute of its dimension, contract
    variables on the ``time`` dimension (last); ``kind`` one of :data:`KINDS` (and equal to
    ``kind`` if given).
    """
    _check_kind(ds, source, kind)
    _check_numeric_globals(ds, source)
    _check_time(ds, source)
    _convert(ds, source, convert=False)


def read_flight_data(path, kind: str | None = None) -> xr.Dataset:
    """Read a flight-data NetCDF file into memory, checked and in SI.

    Parameters
    ----------
    path : str or os.PathLike
        NetCDF-4 (or classic NetCDF) file following the contract.
    kind : {"truth", "measurements", "estimate"}, optional
        Required value of the global ``kind`` attribute.

    Returns
    -------
    xarray.Dataset
        Fully loaded (the file is closed), see :func:`convert_to_si`. Times are not
        CF-decoded: ``time`` stays float seconds.

    Raises
    ------
    FlightDataError
        Missing or unreadable file, or any contract violation; the message names the file.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise FlightDataError(f"{source}: no such file")
    try:
        ds = xr.load_dataset(path, decode_times=False, decode_timedelta=False)
    except Exception as exc:  # netCDF4/h5py/scipy raise OSError, ValueError, KeyError... by backend
        raise FlightDataError(f"{source}: not a readable NetCDF file ({type(exc).__name__}: {exc})") from None
    if "time" not in ds.variables and not ds.data_vars:
        groups = _group_names(path)
        if groups:
            raise FlightDataError(f"{source}: no variables in the root group, only group(s) {groups}; the contract "
                                  "expects 'time' and the channels in the root group (move them there, e.g. "
                                  "xarray.open_dataset(path, group=...).to_netcdf(new_path))")
    return convert_to_si(ds, source=source, kind=kind)


def _group_names(path) -> list:
    """Names of a NetCDF-4 file's top-level groups ([] if none or unreadable)."""
    try:
        import netCDF4

        with netCDF4.Dataset(path) as nc:
            return sorted(nc.groups)
    except Exception:  # noqa: BLE001 -- only a hint for an error message
        return []


def _history_line() -> str:
    from testbed import __version__

    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return f"{now} testbed {__version__}: write_flight_data"


def _netcdf_attrs(attrs: dict, where: str, source: str) -> dict:
    out = {}
    for k, v in attrs.items():
        if isinstance(v, (bool, np.bool_)):
            v = int(v)  # NetCDF has no boolean attribute type
        elif v is None:
            raise FlightDataError(f"{source}: attribute {where}{k} is None; NetCDF cannot store it")
        out[k] = v
    return out


def write_flight_data(ds: xr.Dataset, path) -> Path:
    """Write a dataset as a contract file, atomically.

    The dataset is validated first; global attributes ``Conventions = "CF-1.8"`` and
    ``featureType = "trajectory"`` are set and a line is appended to ``history``; variables
    of :data:`VARIABLES` without ``long_name`` / ``standard_name`` get the contract's. The
    file is written to a temporary file in the same directory and moved into place with
    :func:`os.replace`, so ``path`` is either the old file or the complete new one, never
    a partial write. ``ds`` itself is not modified.

    Parameters
    ----------
    ds : xarray.Dataset
        Flight data (any units the contract accepts; normally SI).
    path : str or os.PathLike
        Destination; missing parent directories are created (:func:`~testbed.io.atomic.atomic_path`).

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    path = Path(path)
    source = str(path)
    validate_flight_data(ds, source=source)
    out = ds.copy(deep=False)
    attrs = dict(ds.attrs)
    attrs["Conventions"] = "CF-1.8"
    attrs["featureType"] = "trajectory"
    prev = str(attrs.get("history", "")).rstrip("\n")
    attrs["history"] = (prev + "\n" if prev else "") + _history_line()
    out.attrs = _netcdf_attrs(attrs, "", source)
    for name in out.variables:
        var = out[name]
        a = dict(var.attrs)
        # the unit a file that was read had: not this file's (its values are written as they are)
        a.pop("units_in_file", None)
        spec = VARIABLES.get(str(name))
        if spec is not None:
            a.setdefault("long_name", spec.long_name)
            if spec.standard_name is not None:
                a.setdefault("standard_name", spec.standard_name)
        out[name].attrs = _netcdf_attrs(a, f"{name}.", source)
    for name in out.coords:
        # CF (2.5.1): no _FillValue on a coordinate variable (xarray adds NaN to float ones)
        out[name].encoding["_FillValue"] = None
    return write_netcdf_atomic(out, path)


def write_netcdf_atomic(ds: xr.Dataset, path) -> Path:
    """Write ``ds`` as NetCDF-4 to a temporary file beside ``path``, then rename it.

    A reader never sees a half-written file, and an interrupted write leaves none behind.
    No contract checks: :func:`write_flight_data` is the writer of flight-data files.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        ds.to_netcdf(tmp, format="NETCDF4", engine="netcdf4")
    return path
