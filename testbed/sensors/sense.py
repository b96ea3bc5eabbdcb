"""``testbed sense``: measurement records from truth.

:func:`sense` turns a truth dataset into a measurement dataset (``kind="measurements"``)
with the channels of a :class:`~testbed.sensors.suite.SensorSuite`. For each channel:

1. the true reading at the sensor's location (lever arms from the body rates and their
   derivative; positions, range and bearing relative to the radar site);
2. the deterministic errors on the truth grid: pure delay, first-order lag, scale factor,
   constant bias -- computed once and shared by every realization;
3. the random errors at the channel's sample instants, one independent stream per channel
   and component (``channel_stream(seed, name, component)``): random-walk drift, white
   noise, then quantization and dropouts (NaN).

The measurement time axis is the union of all channels' sample instants, which lie on the
truth's grid; a channel is NaN at the instants where it has no sample (a 0.1 Hz radar in
a 1 Hz record), or repeats its last sample if it is a sample-and-hold channel.

Frames and the radar site
-------------------------
The contract puts the origin at the radar site: ``range = sqrt(north^2 + east^2 + h^2)``,
``bearing = atan2(east, north)``. So that the measurement file satisfies it, every position
in the file (``north``, ``east``, ``h`` channels) is expressed relative to the site:
``north_file = north_truth - site_north``, likewise east, and ``h_file = h_truth - site_up``.
With the default site (the truth's origin, ``up = 0``) nothing moves and the truth's
``origin_lat/lon/alt`` are carried over; otherwise the file records the site in the
truth's frame as ``radar_site_north/east/up`` and carries the truth's origin as
``truth_origin_lat/lon/alt``. Velocities, winds, attitude and air data do not depend on
the origin.

Recorded errors
---------------
Per variable (SI, the variable's units): ``sigma`` (white noise applied; quantization
adds ``step^2/12`` of variance on top), ``sensor_bias``, ``sensor_scale_factor``,
``sensor_delay`` in the contract's sense ``measured(t) = (1 + s) true(t - delay) + bias +
noise``; and ``sensor_time_constant``, ``sensor_drift`` (units per sqrt(s)),
``sensor_quantization``, ``sensor_rate`` [Hz], ``sensor_phase`` [s], ``sensor_hold``
(0/1), ``sensor_dropout_probability``, ``sensor_dropout_mean_gap`` [samples], and
``sensor_location`` ([x, y, z] body axes, m) when the channel has one,
``sigma_percent_of_range`` when sigma was given that way.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys

import numpy as np
import xarray as xr

from testbed import frames
from testbed.config import ConfigError
from testbed.errors import FlightDataError
from testbed.io import VARIABLES, convert_to_si, read_flight_data, write_flight_data
from testbed.sensors import models
from testbed.sensors.suite import ChannelSpec, SensorConfigError, SensorSuite, load_suite, PRESETS

__all__ = ["sense", "add_parser", "run", "main", "CIRCULAR_CHANNELS", "truth_rate", "rate_above_truth"]

#: Angles that wrap: processed unwrapped, written on the truth's branch (measured minus
#: true is always in [-pi, pi)).
CIRCULAR_CHANNELS = frozenset({"phi", "psi", "bearing"})

# A rate may exceed the truth rate by this relative amount (rounding of 1 / median step).
_RATE_RTOL = 1e-9


class _Truth:
    """Truth arrays and the derived quantities the channels need, computed once."""

    def __init__(self, ds: xr.Dataset, source: str, suite: SensorSuite):
        self.ds, self.source, self.suite = ds, source, suite
        self.time = np.asarray(ds["time"].values, dtype=float)
        self._cache: dict = {}

    def has(self, *names: str) -> bool:
        return all(n in self.ds.data_vars for n in names)

    def get(self, name: str, key: str, why: str = "") -> np.ndarray:
        """Truth variable ``name`` as (n,) float; a missing one is an error at ``key``."""
        if name not in self.ds.data_vars:
            need = f" (needed {why})" if why else ""
            raise SensorConfigError(self.suite.source, key,
                                    f"the truth {self.source} has no variable {name!r}{need}")
        var = self.ds[name]
        if var.dims != ("time",):
            raise SensorConfigError(self.suite.source, key,
                                    f"truth variable {name!r} of {self.source} has dims {var.dims}; "
                                    "expected a single record on ('time',)")
        return np.asarray(var.values, dtype=float)

    def omega(self, key: str) -> np.ndarray:
        if "omega" not in self._cache:
            self._cache["omega"] = np.stack([self.get(c, key, "for the lever arm") for c in "pqr"], axis=-1)
        return self._cache["omega"]

    def omega_dot(self, key: str) -> np.ndarray:
        if "omega_dot" not in self._cache:
            self._cache["omega_dot"] = models.angular_acceleration(self.time, self.omega(key))
        return self._cache["omega_dot"]

    def dcm(self, key: str) -> np.ndarray:
        if "L" not in self._cache:
            if self.has("phi", "theta", "psi"):
                L = frames.dcm_ned_to_body(*(self.get(c, key) for c in ("phi", "theta", "psi")))
            elif self.has("qw", "qx", "qy", "qz"):
                L = frames.dcm_from_quat(np.stack([self.get(c, key) for c in ("qw", "qx", "qy", "qz")], -1))
            else:
                self.get("phi", key, "(or qw, qx, qy, qz) for the attitude of the lever arm")
            self._cache["L"] = L
        return self._cache["L"]

    def round_earth_lat(self) -> float | None:
        """The truth's site latitude [deg] where it states a round, rotating Earth
        (``origin_lat``, and no ``earth_model = "flat"``: the estimator's rule), else None."""
        attrs = self.ds.attrs
        lat = attrs.get("origin_lat")
        if lat is None or str(attrs.get("earth_model", "")).strip().lower() == "flat":
            return None
        return float(lat)

    def site_ned(self) -> tuple[float, float, float]:
        """Radar site (north, east, up) in the truth's frame."""
        site = self.suite.site
        if site.relative_to == "track_center":
            why = "for a site placed relative to the track"
            north = self.get("north", "site.relative_to", why)
            east = self.get("east", "site.relative_to", why)
            n0 = 0.5 * (north.min() + north.max())
            e0 = 0.5 * (east.min() + east.max())
            return n0 + site.north, e0 + site.east, site.up
        return site.north, site.east, site.up

    def position_at(self, ch: ChannelSpec) -> np.ndarray:
        """(n, 3) north, east, h of the sensor (c.g. + lever arm) relative to the site."""
        key = f"channels.{ch.name}"
        pos = np.stack([self.get(c, key, "for positions relative to the radar site")
                        for c in ("north", "east", "h")], axis=-1)
        if ch.location is not None:
            d = models.point_offset_ned(self.dcm(key), ch.location)
            pos = pos + d * np.array([1.0, 1.0, -1.0])  # NED down offset -> h up
        return pos - np.asarray(self.site_ned())

    def reading(self, ch: ChannelSpec) -> np.ndarray:
        """True reading (n,) of channel ``ch`` at its location and in the file's frame."""
        name, loc, key = ch.name, ch.location, f"channels.{ch.name}"
        if name in ("ax", "ay", "az") and loc is not None:
            f = np.stack([self.get(c, key, "for the accelerometer lever arm") for c in ("ax", "ay", "az")], -1)
            f = models.specific_force_at(f, self.omega(key), self.omega_dot(key), loc)
            return f[:, "xyz".index(name[1])]
        if name in ("tas", "alpha", "beta") and loc is not None:
            uvw = frames.body_air_velocity_from_air_data(
                *(self.get(c, key, "for the air-data lever arm") for c in ("tas", "alpha", "beta")))
            air = frames.air_data_from_body_velocity(models.air_velocity_at(uvw, self.omega(key), loc))
            return air[("tas", "alpha", "beta").index(name)]
        if name in ("north", "east", "h"):
            return self.position_at(ch)[:, ("north", "east", "h").index(name)]
        if name in ("range", "bearing"):
            if not self.has("north", "east", "h") and self.suite.site.at_origin and loc is None:
                return self.get(name, key)  # truth made at the site; nothing to recompute
            pos = self.position_at(ch)
            rng, brg = frames.radar_range_bearing(pos[:, 0], pos[:, 1], pos[:, 2])
            return rng if name == "range" else brg
        if name in ("vn", "ve", "vd") and loc is not None:
            v = np.stack([self.get(c, key) for c in ("vn", "ve", "vd")], -1)
            L = self.dcm(key)
            w_cross_r = np.cross(self.omega(key), np.broadcast_to(loc, v.shape))
            v = v + models.point_offset_ned(L, w_cross_r)
            return v[:, ("vn", "ve", "vd").index(name)]
        if name in ("p", "q", "r") and self.has(f"{name}_inertial"):
            # a gyro reads the rate relative to inertial space: the Earth-relative rate plus the
            # Earth's rotation in body axes (JSBSim's truth carries both; up to 0.004 deg/s apart)
            return self.get(f"{name}_inertial", key)
        if name in ("p", "q", "r") and self.round_earth_lat() is not None:
            # a round-Earth truth with only the Earth-relative rates: add the Earth's rotation
            # (site NED axes, rotated to body), as the estimator's round-Earth model expects
            omega = frames.earth_rate_ned(np.radians(self.round_earth_lat()))
            earth = np.einsum("nij,j->ni", self.dcm(key), omega)
            return self.get(name, key) + earth[:, "pqr".index(name)]
        return self.get(name, key)  # rates, attitude, winds: the same anywhere on the airframe


def truth_rate(time: np.ndarray, source: str) -> float:
    """The sample rate of a truth record (1 / its median interval). [Hz]"""
    time = np.asarray(time, float)
    if time.ndim != 1 or time.size < 2:
        raise FlightDataError(f"{source}: 'time' must be 1-D with at least 2 instants, got shape {time.shape}")
    # to 12 digits: a 20-Hz clock read 20.000000000001137 Hz in every channel's sensor_rate
    return float(f"{1.0 / float(np.median(np.diff(time))):.12g}")


def rate_above_truth(rate: float | None, truth_hz: float) -> bool:
    """Whether a sensor rate is above the truth's (which it cannot sample from)."""
    return rate is not None and rate > truth_hz * (1.0 + _RATE_RTOL)


def _channel_attrs(ch: ChannelSpec, sigma: float, truth_rate: float) -> dict:
    spec = VARIABLES[ch.name]
    attrs = {
        "units": spec.units,
        "long_name": f"measured {spec.long_name}",
        "sigma": sigma,
        "sensor_bias": ch.bias,
        "sensor_scale_factor": ch.scale_factor,
        "sensor_delay": ch.delay,
        "sensor_time_constant": ch.time_constant,
        "sensor_drift": ch.drift,
        "sensor_quantization": ch.quantization,
        "sensor_rate": ch.rate if ch.rate is not None else truth_rate,
        "sensor_phase": ch.phase,
        "sensor_hold": int(ch.hold),
        "sensor_dropout_probability": ch.dropout_probability,
        "sensor_dropout_mean_gap": ch.dropout_mean_gap,
    }
    if spec.standard_name is not None:
        attrs["standard_name"] = spec.standard_name
    if ch.location is not None:
        attrs["sensor_location"] = np.asarray(ch.location, dtype=float)
    if ch.sigma_percent is not None:
        attrs["sigma_percent_of_range"] = ch.sigma_percent
    return attrs


def suite_key(ch: ChannelSpec) -> str:
    """The sensors file's table of channel ``ch``, for messages."""
    return f"{ch.source}: channels.{ch.name}"


def _measure_channel(truth: _Truth, ch: ChannelSpec, seed: int, runs: int):
    """(sample indices (m,), values (runs, m), resolved sigma) of one channel."""
    t = truth.time
    x = truth.reading(ch)
    bad = ~np.isfinite(x)
    if bad.any():
        # a lag or delay spreads one NaN over the rest of the record (2301 of 2401 samples lost,
        # exit 0): a truth is complete, or it is not a truth
        raise FlightDataError(f"{truth.source}: the truth of channel {ch.name!r} ({suite_key(ch)}) has {int(bad.sum())} "
                              f"non-finite value(s), the first at t = {t[np.argmax(bad)]:.6g} s; expected a complete "
                              "truth record (cut the record, or fill the gap, before sensing it)")
    circular = ch.name in CIRCULAR_CHANNELS
    x_proc = np.unwrap(x) if circular else x
    sigma = (models.sigma_from_percent_of_range(x_proc, ch.sigma_percent)
             if ch.sigma_percent is not None else ch.sigma)
    idx = models.sample_indices(t, ch.rate, ch.phase)
    # Deterministic part, once on the truth grid: the physics the sensor imposes.
    y = models.first_order_lag(t, models.delay_signal(t, x_proc, ch.delay), ch.time_constant)
    y = models.scale_and_bias(y[idx], ch.scale_factor, ch.bias)
    # Random part, per realization, each from its own stream.
    m = idx.size
    values = np.broadcast_to(y, (runs, m))
    if ch.drift > 0:
        values = values + models.random_walk(models.channel_stream(seed, ch.name, "drift"),
                                             t[idx], t[0], ch.drift, runs)
    if sigma > 0:
        values = values + models.white_noise(models.channel_stream(seed, ch.name, "noise"), (runs, m), sigma)
    values = np.array(values, dtype=float)  # own, writable copy
    if circular:
        # the error about the truth's own value
        values = x[idx] + frames.wrap_angle(values - x_proc[idx])
    values = models.quantize(values, ch.quantization)
    if circular:
        # the reading in [-pi, pi) (frames.wrap_angle), after the quantizer too (a 2-deg bias took
        # a heading of 180.4 deg to 182.4; a 7-deg step, 179 to 182); readings already inside are
        # left as they are (wrapping them again moved 1 ulp)
        outside = ~((values >= -np.pi) & (values < np.pi)) & np.isfinite(values)
        values[outside] = frames.wrap_angle(values[outside])
    if ch.dropout_probability > 0:
        lost = models.dropout_mask(models.channel_stream(seed, ch.name, "dropout_start"),
                                   models.channel_stream(seed, ch.name, "dropout_length"),
                                   runs, m, ch.dropout_probability, ch.dropout_mean_gap)
        values[lost] = np.nan
    return idx, values, float(sigma)


def sense(truth: xr.Dataset, suite: SensorSuite, *, seed: int = 0, runs: int | None = None,
          truth_source: str | None = None) -> xr.Dataset:
    """Measurement records of ``suite`` from ``truth``.

    Parameters
    ----------
    truth : xarray.Dataset
        Truth in SI (as :func:`testbed.io.read_flight_data` returns it): contract variables
        on ``time`` (a single record). It must hold every variable the channels read
        (``range``/``bearing`` may be derived from ``north``/``east``/``h``; lever arms need
        ``p``, ``q``, ``r``, position lever arms the attitude).
    suite : SensorSuite
        Channels and radar site.
    seed : int
        Non-negative master seed. Same seed, same suite, same truth: same measurements.
    runs : int or None
        None: one record on ``time``. K >= 1: K independent realizations on
        ``("run", "time")``; realization k does not depend on K.
    truth_source : str, optional
        Name of the truth for messages and attributes (default: its file, if known).

    Returns
    -------
    xarray.Dataset
        ``kind="measurements"``: one variable per channel, NaN where it has no sample;
        applied errors as attributes (module docstring); global attributes ``sensors``,
        ``sensors_config`` (the TOML), ``seed``, ``realizations``, ``example``, radar site.

    Raises
    ------
    SensorConfigError
        A channel the truth lacks, a rate above the truth rate, a delay not shorter than the
        record; names the sensors file,
        the key and the truth.
    ValueError
        Bad ``seed`` or ``runs``.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"sense: seed must be a non-negative integer, got {seed!r}")
    if runs is not None and (isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1):
        raise ValueError(f"sense: runs must be a positive integer or None, got {runs!r}")
    source = truth_source or str(truth.encoding.get("source", "<truth dataset>"))
    # the contract's units at the edge: a truth in degrees and knots (or a datetime64 time)
    # was read as radians and m/s, and the record labelled so
    truth = convert_to_si(truth, source)
    tr = _Truth(truth, source, suite)
    truth_hz = truth_rate(tr.time, source)
    duration = float(tr.time[-1] - tr.time[0])
    for ch in suite.channels:
        if rate_above_truth(ch.rate, truth_hz):
            raise SensorConfigError(suite.source, ch.key("rate"),
                                    f"{ch.rate:g} Hz is above the truth rate {truth_hz:g} Hz of {source}; "
                                    "a sensor cannot sample faster than the truth it reads")
        if ch.delay >= duration:
            # every sample would read the truth's first instant: a constant record, not a delay
            raise SensorConfigError(suite.source, ch.key("delay"),
                                    f"{ch.delay:g} s is not shorter than the {duration:g}-s record of {source}; "
                                    "a delayed channel would show only the record's first instant")
    k = 1 if runs is None else int(runs)
    measured = [(ch, *_measure_channel(tr, ch, int(seed), k)) for ch in suite.channels]
    out_idx = np.unique(np.concatenate([idx for _, idx, _, _ in measured]))
    dims = ("time",) if runs is None else ("run", "time")
    data_vars = {}
    for ch, idx, values, sigma in measured:
        if ch.hold:
            pos = models.hold_indices(idx, out_idx)
            arr = np.where(pos >= 0, values[:, np.maximum(pos, 0)], np.nan)
        else:
            arr = np.full((k, out_idx.size), np.nan)
            arr[:, np.searchsorted(out_idx, idx)] = values
        data_vars[ch.name] = (dims, arr[0] if runs is None else arr, _channel_attrs(ch, sigma, truth_hz))
    time_attrs = {"units": "s", "long_name": "time from the start of the record", "standard_name": "time"}
    origin = truth["time"].attrs.get("time_origin")
    if origin:
        # the truth's clock (its times are seconds since it): the record and its estimates keep
        # it, so that they are scored against the truth on one clock (testbed.metrics)
        time_attrs.update(time_origin=origin, long_name=f"time since {origin}")
    coords = {"time": ("time", tr.time[out_idx], time_attrs)}
    if runs is not None:
        coords["run"] = ("run", np.arange(k), {"long_name": "realization of the measurement errors"})
    ds = xr.Dataset(data_vars, coords=coords, attrs=_global_attrs(truth, tr, suite, int(seed), k))
    return ds


def _global_attrs(truth: xr.Dataset, tr: _Truth, suite: SensorSuite, seed: int, k: int) -> dict:
    ta = truth.attrs
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    prev = str(ta.get("history", "")).rstrip("\n")
    line = f"{now} testbed sense: sensors={suite.name} seed={seed} realizations={k} truth={tr.source}"
    attrs = {
        "Conventions": "CF-1.8",
        "featureType": "trajectory",
        "title": f"measurements ({suite.name}) of: {ta.get('title', tr.source)}",
        "history": (prev + "\n" if prev else "") + line,
        "source": f"{ta.get('source', tr.source)}; sensor models: testbed.sensors ({suite.name})",
        "kind": "measurements",
        "gravity": float(ta.get("gravity", frames.G0)),
        **({"earth_model": ta["earth_model"]} if "earth_model" in ta else {}),
        "sensors": suite.name,
        "sensors_source": suite.source,
        "sensors_description": suite.description,
        "sensors_config": suite.text,
        "seed": seed,
        "realizations": k,
        "example": suite.example,
        "truth_source": tr.source,
    }
    if suite.site.at_origin:
        attrs["position_reference"] = "truth origin (the radar site)"
        for a in ("origin_lat", "origin_lon", "origin_alt"):
            if a in ta:
                attrs[a] = ta[a]
    else:
        north, east, up = tr.site_ned()
        attrs["position_reference"] = ("radar site: north/east/h in this file are the truth's minus "
                                       "radar_site_north/east/up")
        attrs["radar_site_north"], attrs["radar_site_east"], attrs["radar_site_up"] = (
            float(north), float(east), float(up))
        for a in ("origin_lat", "origin_lon", "origin_alt"):
            if a in ta:
                attrs[f"truth_{a}"] = ta[a]
    return attrs


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def _add_arguments(p: argparse.ArgumentParser) -> None:
    from testbed.cli import nonnegative_int, positive_int

    p.add_argument("truth", help="truth file (NetCDF, kind=truth)")
    p.add_argument("--sensors", required=True, metavar="SENSORS",
                   help=f"preset ({', '.join(PRESETS)}) or path of a sensors TOML file")
    p.add_argument("-o", "--output", required=True, metavar="MEAS", help="measurement file to write (NetCDF)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="master random seed (default 0)")
    p.add_argument("--runs", type=positive_int, default=None, metavar="K",
                   help="draw K independent realizations on a 'run' dimension (default: one record)")


_DESCRIPTION = ("Turn a truth file into measurement records: sample, delay, lag, scale, bias, drift, noise, "
                "quantize and drop out each channel of a sensor suite.")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sense`` verb to an argparse ``subparsers`` object (sets ``func=run``)."""
    p = subparsers.add_parser("sense", help="measurement records from truth", description=_DESCRIPTION)
    _add_arguments(p)
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``testbed sense`` with parsed arguments; 0 on success, 2 on bad input."""
    from testbed.cli import check_output

    try:
        check_output(args.output, inputs=(args.truth,))          # before any work
        suite = load_suite(args.sensors)
        truth = read_flight_data(args.truth, kind="truth")
        meas = sense(truth, suite, seed=args.seed, runs=args.runs, truth_source=str(args.truth))
        path = write_flight_data(meas, args.output)
    except (ConfigError, FlightDataError) as exc:
        print(f"testbed sense: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"testbed sense: error: {args.output}: cannot write ({exc.strerror or exc})", file=sys.stderr)
        return 2
    k = meas.attrs["realizations"]
    print(f"{path}: {len(suite.channels)} channels ({', '.join(suite.names)}), "
          f"{meas.sizes['time']} instants, {k} realization{'s' if k != 1 else ''}, seed {args.seed}")
    return 0


def main(argv=None) -> int:
    """Entry point: ``python -m testbed.sensors.sense TRUTH --sensors S -o MEAS`` (``testbed sense``)."""
    from testbed.cli import verb_main

    return verb_main("sense", argv)


if __name__ == "__main__":
    raise SystemExit(main())
