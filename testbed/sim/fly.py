"""Fly a maneuver in JSBSim under the testbed's pilot and return truth per the contract.

JSBSim integrates a rigid aircraft over a round, rotating WGS-84 Earth.  The truth file
states everything in the contract's flat frame: the tangent-plane NED axes at the radar
site (the origin), which are fixed to the Earth.  Positions, velocities, attitude and
winds are rotated exactly into those axes, so that the position, velocity, Euler-rate and
air-data identities hold to integration accuracy.  Two flat-Earth idealisations remain,
and each truth file measures them (attributes ``flat_earth_*``):

* specific force: the flat relation ``f = L (dv/dt - [0, 0, g])`` ignores the Coriolis
  acceleration ``2 Omega x v`` (about 0.03 m s-2 at airliner speed), the centrifugal term
  and the tilt of the local vertical away from the site (``d / R``: 0.27 deg at 30 km).
  ``gravity`` is the constant g that fits the record best (least squares on the down axis).
* body rates: ``p, q, r`` are the rates relative to the Earth (the rates of the Euler
  angles); a gyro reads the inertial rates, which differ by Earth rate (7.3e-5 rad s-1).
  Those are recorded as ``p_inertial, q_inertial, r_inertial``.
"""
from __future__ import annotations

import hashlib
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

import testbed
from testbed import frames
from testbed.config import ConfigError
from testbed.io.atomic import output_problem
from testbed.io import read_flight_data, write_flight_data
from testbed.sim import jsbsim_adapter as jsb
from testbed.sim.maneuver import AIRCRAFT_DIR, DEG, Maneuver, load_maneuver, phase_at
from testbed.sim.pilot import Pilot, load_pilot_gains
from testbed.sim.wind import wind_at
from testbed.units import KNOT


class FlightError(RuntimeError):
    """The flight could not be completed (trim failed, stall, departure, ground)."""


class CacheError(ConfigError):
    """The truth cache directory cannot be written (``--cache-dir`` or ``$TESTBED_CACHE``)."""


_IDX = {name: i for i, name in enumerate(jsb.STATE_NAMES)}


# what the pilot and the envelope checks read at the pilot rate
_PILOT_STATE = ("phi", "theta", "psi", "p", "q", "r", "tas", "alpha", "beta", "v_down", "fz_total",
                "mass", "alt", "h_agl")


def _with_derived(s: dict) -> dict:
    s["hdot"] = -s["v_down"]
    s["az"] = s["fz_total"] / s["mass"]
    return s


def initial_position(m: Maneuver) -> tuple:
    """Geodetic (lat, lon, alt) of the start: north/east in the site's tangent plane, the
    altitude above the ellipsoid.  The point lies lower in the tangent plane than its
    altitude by the curvature drop (about d^2 / 2R, 70 m at 30 km); solved by iteration."""
    up = m.altitude - m.origin_alt
    for _ in range(4):
        lat, lon, alt = frames.geodetic_from_ned(m.north, m.east, up, m.origin_lat, m.origin_lon, m.origin_alt)
        up -= alt - m.altitude
    return lat, lon, m.altitude


def _describe(s: dict) -> str:
    return (f"h={s['alt']:.0f} m, tas={s['tas']:.1f} m/s, alpha={s['alpha'] / DEG:.1f} deg, "
            f"beta={s['beta'] / DEG:.1f} deg, phi={s['phi'] / DEG:.1f} deg, theta={s['theta'] / DEG:.1f} deg, "
            f"p,q,r=({s['p'] / DEG:.1f}, {s['q'] / DEG:.1f}, {s['r'] / DEG:.1f}) deg/s")


def _check_limits(m: Maneuver, s: dict, t: float) -> None:
    lim = m.limits
    problems = []
    if not math.isfinite(sum(s.values())):
        problems.append("the state is not finite (JSBSim diverged)")
    elif s["h_agl"] < lim.min_height:
        problems.append(f"hit the ground (height {s['h_agl']:.0f} m < {lim.min_height:.0f} m)")
    elif s["alpha"] > lim.alpha_max or s["alpha"] < lim.alpha_min:
        problems.append(f"stalled (alpha {s['alpha'] / DEG:.1f} deg outside "
                        f"[{lim.alpha_min / DEG:.0f}, {lim.alpha_max / DEG:.0f}] deg)")
    elif abs(s["beta"]) > lim.beta_max:
        problems.append(f"departed (|beta| {abs(s['beta']) / DEG:.1f} deg > {lim.beta_max / DEG:.0f} deg)")
    elif max(abs(s["p"]), abs(s["q"]), abs(s["r"])) > lim.max_rate:
        problems.append(f"departed (body rate above {lim.max_rate / DEG:.0f} deg/s)")
    if problems:
        raise FlightError(f"{m.source}: t = {t:.2f} s: the {m.aircraft} {problems[0]}; state: {_describe(s)}; "
                          "no truth file written")


@dataclass
class RawFlight:
    """What the flight loop records: JSBSim's state at the output instants (SI)."""

    time: np.ndarray  # (n,)
    state: np.ndarray  # (n, len(STATE_NAMES))
    scripted_wind: np.ndarray  # (n, 3) local NED, no turbulence
    wall_time: float
    steps: int


def _model_for(m: Maneuver) -> jsb.FlightModel:
    dt = 1.0 / m.integration_rate
    if jsb.FlightModel.available(m.aircraft, AIRCRAFT_DIR):
        return jsb.FlightModel(m.aircraft, AIRCRAFT_DIR, dt=dt)
    if jsb.FlightModel.available(m.aircraft):
        return jsb.FlightModel(m.aircraft, dt=dt)
    raise FlightError(f"{m.source}: aircraft: no JSBSim model {m.aircraft!r} (stock or under aircraft/); "
                      f"stock models include {', '.join(jsb.stock_aircraft()[:12])}, ...")


def fly_raw(m: Maneuver, progress: bool = False) -> RawFlight:
    """Trim and fly ``m``; JSBSim's own frames, SI.  Raises FlightError."""
    import time as _time

    if not (AIRCRAFT_DIR / f"{m.aircraft}.toml").is_file():
        # named as the maneuver's key, not as the settings file that is not there
        known = sorted(p.stem for p in AIRCRAFT_DIR.glob("*.toml"))
        raise ConfigError(m.source, "aircraft", f"{m.aircraft!r} has no pilot settings ({AIRCRAFT_DIR / m.aircraft}"
                          f".toml); expected one of the tuned aircraft {known}")
    gains = load_pilot_gains(m.aircraft)
    fm = _model_for(m)
    lat, lon, alt = initial_position(m)
    w0 = wind_at(0.0, m.altitude, m.wind)
    ic = jsb.InitialCondition(lat=lat, lon=lon, alt=alt, tas=m.tas, heading=m.heading,
                              flight_path=m.flight_path, wind_ned=tuple(float(x) for x in w0))
    try:
        fm.initialise_trimmed(ic)
    except jsb.JSBSimError as exc:
        raise FlightError(f"{m.source}: initial: {exc} for the {m.aircraft} at altitude {m.altitude:.0f} m, "
                          f"airspeed {m.tas:.1f} m/s; no truth file written") from exc
    tb = m.wind.turbulence
    fm.set_turbulence(tb.model, tb.severity, tb.wind_at_20ft, tb.seed)

    steps_per_output = round(m.integration_rate / m.output_rate)
    steps_per_pilot = round(m.integration_rate / m.pilot_rate)
    n_steps = round(m.duration * m.integration_rate)
    n_out = n_steps // steps_per_output + 1
    state = np.empty((n_out, len(jsb.STATE_NAMES)))
    wind = np.empty((n_out, 3))
    read = fm.reader(_PILOT_STATE)
    s = _with_derived(read())
    pilot = Pilot(m, gains, trim_throttle=fm.controls()["throttle"], trim_theta=s["theta"], trim_psi=s["psi"])
    bar = _progress(n_steps, f"fly {m.name}", progress)
    t0 = _time.perf_counter()
    k_out = 0
    wind_now = None
    dt = 1.0 / m.integration_rate
    for step in range(n_steps + 1):
        t = step * dt
        if step % steps_per_pilot == 0:
            s = _with_derived(read())
            _check_limits(m, s, t)
            wind_now = wind_at(t, s["alt"], m.wind)
            fm.set_wind_ned(*wind_now)
            if step < n_steps:
                fm.set_controls(*pilot.command(phase_at(m, t), s))
        if step % steps_per_output == 0:
            fm.state_into(state[k_out])
            wind[k_out] = wind_now
            k_out += 1
        if step < n_steps:
            try:
                fm.step()
            except jsb.JSBSimError as exc:
                raise FlightError(f"{m.source}: t = {t:.2f} s: {exc}; state: {_describe(s)}") from exc
            if bar is not None and step % 1200 == 0:
                bar.update(min(1200, n_steps - step))
    wall = _time.perf_counter() - t0
    if bar is not None:
        bar.close()
    return RawFlight(time=np.arange(n_out) * (steps_per_output * dt), state=state, scripted_wind=wind,
                     wall_time=wall, steps=n_steps)


def _progress(total: int, desc: str, enabled: bool):
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", file=sys.stderr, leave=False)


def truth_dataset(m: Maneuver, raw: RawFlight) -> xr.Dataset:
    """Express a raw flight in the contract's flat frame (tangent-plane NED at the site)."""
    S = {name: raw.state[:, i] for i, name in enumerate(jsb.STATE_NAMES)}
    lat0, lon0, alt0 = m.origin_lat, m.origin_lon, m.origin_alt
    T = frames.local_to_site_rotation(S["lat"], S["lon"], lat0, lon0)  # local NED -> site NED, (n,3,3)
    ned = frames.ned_from_geodetic(S["lat"], S["lon"], S["alt"], lat0, lon0, alt0)
    v_local = np.stack([S["v_north"], S["v_east"], S["v_down"]], axis=-1)
    v = np.einsum("nij,nj->ni", T, v_local)
    wind_local = np.stack([S["wind_north"], S["wind_east"], S["wind_down"]], axis=-1)
    wind = np.einsum("nij,nj->ni", T, wind_local)
    L_local = frames.dcm_ned_to_body(S["phi"], S["theta"], S["psi"])
    L = np.einsum("nij,nkj->nik", L_local, T)  # body <- local <- site: L_local @ T^T
    phi, theta, psi = frames.euler_from_dcm(L)
    quat = frames.quat_from_euler(phi, theta, psi)
    mass = S["mass"]
    f_body = np.stack([S["fx_total"], S["fy_total"], S["fz_total"]], axis=-1) / mass[:, None]
    north, east, h = ned[:, 0], ned[:, 1], -ned[:, 2]
    rng, brg = frames.radar_range_bearing(north, east, h)

    t = raw.time
    # effective flat-Earth g: least squares of the down axis of dv/dt - L^T f
    accel = np.gradient(v, t, axis=0, edge_order=2)
    gap = accel - np.einsum("nji,nj->ni", L, f_body)
    gravity = float(np.mean(gap[2:-2, 2]))
    resid = np.einsum("nij,nj->ni", L, accel - np.array([0.0, 0.0, gravity])) - f_body
    resid_rms = np.sqrt(np.mean(resid[2:-2] ** 2, axis=0))
    rate_diff = np.stack([S["p_inertial"] - S["p"], S["q_inertial"] - S["q"], S["r_inertial"] - S["r"]], -1)

    def var(x, name, units, long_name, **attrs):
        return (("time",), np.asarray(x, dtype=float), dict(units=units, long_name=long_name, **attrs))

    data = {
        "north": var(north, "north", "m", "position north of the radar site (site tangent plane)"),
        "east": var(east, "east", "m", "position east of the radar site (site tangent plane)"),
        "h": var(h, "h", "m", "height above the radar site's tangent plane"),
        "vn": var(v[:, 0], "vn", "m s-1", "inertial velocity, north"),
        "ve": var(v[:, 1], "ve", "m s-1", "inertial velocity, east"),
        "vd": var(v[:, 2], "vd", "m s-1", "inertial velocity, down"),
        "phi": var(phi, "phi", "rad", "roll angle (3-2-1 Euler, site NED to body)"),
        "theta": var(theta, "theta", "rad", "pitch angle (3-2-1 Euler, site NED to body)"),
        "psi": var(psi, "psi", "rad", "yaw angle (3-2-1 Euler, site NED to body)"),
        "qw": var(quat[:, 0], "qw", "1", "attitude quaternion NED to body, scalar part"),
        "qx": var(quat[:, 1], "qx", "1", "attitude quaternion NED to body, x"),
        "qy": var(quat[:, 2], "qy", "1", "attitude quaternion NED to body, y"),
        "qz": var(quat[:, 3], "qz", "1", "attitude quaternion NED to body, z"),
        "p": var(S["p"], "p", "rad s-1", "body roll rate relative to the Earth"),
        "q": var(S["q"], "q", "rad s-1", "body pitch rate relative to the Earth"),
        "r": var(S["r"], "r", "rad s-1", "body yaw rate relative to the Earth"),
        "p_inertial": var(S["p_inertial"], "p", "rad s-1", "body roll rate relative to inertial space"),
        "q_inertial": var(S["q_inertial"], "q", "rad s-1", "body pitch rate relative to inertial space"),
        "r_inertial": var(S["r_inertial"], "r", "rad s-1", "body yaw rate relative to inertial space"),
        "ax": var(f_body[:, 0], "ax", "m s-2", "specific force at the c.g., body x"),
        "ay": var(f_body[:, 1], "ay", "m s-2", "specific force at the c.g., body y"),
        "az": var(f_body[:, 2], "az", "m s-2", "specific force at the c.g., body z"),
        "tas": var(S["tas"], "tas", "m s-1", "true airspeed"),
        "alpha": var(S["alpha"], "alpha", "rad", "angle of attack atan(w/u)"),
        "beta": var(S["beta"], "beta", "rad", "sideslip angle asin(v/V)"),
        "range": var(rng, "range", "m", "radar slant range"),
        "bearing": var(brg, "bearing", "rad", "radar bearing, clockwise from north"),
        "wind_n": var(wind[:, 0], "wind_n", "m s-1", "wind (air-mass velocity), north"),
        "wind_e": var(wind[:, 1], "wind_e", "m s-1", "wind (air-mass velocity), east"),
        "wind_d": var(wind[:, 2], "wind_d", "m s-1", "wind (air-mass velocity), down"),
        "throttle": var(S["throttle"], "throttle", "1", "throttle position (JSBSim normalised 0..1)"),
        "aileron_cmd": var(S["aileron"], "aileron_cmd", "1", "pilot aileron command (JSBSim normalised)"),
        "elevator_cmd": var(S["elevator"], "elevator_cmd", "1", "pilot elevator command (JSBSim normalised)"),
        "rudder_cmd": var(S["rudder"], "rudder_cmd", "1", "pilot rudder command (JSBSim normalised)"),
        "altitude": var(S["alt"], "altitude", "m", "geodetic altitude above the WGS-84 ellipsoid"),
        "latitude": var(S["lat"] / DEG, "latitude", "degrees_north", "geodetic latitude", standard_name="latitude"),
        "longitude": var(S["lon"] / DEG, "longitude", "degrees_east", "longitude", standard_name="longitude"),
    }
    attrs = {
        "kind": "truth",
        "title": f"Truth: {m.title}",
        "source": (f"aircraft {m.aircraft}; maneuver {m.name} (sha256 {m.digest[:16]}); "
                   f"JSBSim {jsb.JSBSIM_VERSION}; testbed {testbed.__version__}"),
        "aircraft": m.aircraft,
        "maneuver": m.name,
        "maneuver_text": m.text,
        "maneuver_sha256": m.digest,
        "jsbsim_version": jsb.JSBSIM_VERSION,
        "testbed_version": testbed.__version__,
        "integration_rate_hz": m.integration_rate,
        "output_rate_hz": m.output_rate,
        "pilot_rate_hz": m.pilot_rate,
        "gravity": gravity,
        "earth_model": "wgs84",  # JSBSim's round, rotating Earth: the flat relations are approximate
        "origin_lat": lat0 / DEG,
        "origin_lon": lon0 / DEG,
        "origin_alt": alt0,
        "radar_site": "origin",
        "flat_earth_specific_force_residual_rms_m_s2": [float(x) for x in resid_rms],
        "flat_earth_inertial_rate_difference_max_rad_s": float(np.max(np.abs(rate_diff))),
        "flat_earth_altitude_difference_max_m": float(np.max(np.abs(S["alt"] - alt0 - h))),
        "wall_time_s": raw.wall_time,
        "history": "",
    }
    ds = xr.Dataset(data, coords={"time": ("time", t, {"units": "s", "long_name": "time from start of record"})},
                    attrs=attrs)
    return ds


def fly(maneuver: Maneuver | str | Path | None = None, progress: bool = False) -> xr.Dataset:
    """Fly a maneuver (object, path, shipped name, or the default) and return its truth; the
    targets the pilot did not reach are in its ``pilot_notes`` attribute (:func:`pilot_notes`)."""
    m = maneuver if isinstance(maneuver, Maneuver) else load_maneuver(maneuver)
    ds = truth_dataset(m, fly_raw(m, progress=progress))
    notes = pilot_notes(m, ds)
    if notes:
        ds.attrs["pilot_notes"] = "; ".join(notes)
    return ds


#: How far from its target a phase may end before the truth says so: over the last quarter of
#: the phase (at least its last 2 s), the mean of the tracked quantity; for rate targets the
#: mean over the phase against the target. Wider than the pilot's settling on the shipped
#: maneuvers (their misses are all below half of these).
TARGET_TOLERANCE = {"airspeed": 5.0 * KNOT, "bank": 3.0 * DEG, "heading": 5.0 * DEG, "turn": 5.0 * DEG,
                    "climb_rate": 1.0, "flight_path": 1.0 * DEG, "pitch": 1.0 * DEG, "alpha": 1.0 * DEG,
                    "load_factor": 0.25}
#: A rate target (roll_rate, pitch_rate) flown on average below this fraction of itself is missed.
RATE_TARGET_FRACTION = 0.8


def pilot_notes(m: Maneuver, ds: xr.Dataset) -> list[str]:
    """The targets a flown maneuver missed, phase by phase, and phases that do not add up to
    the flight's duration: a pilot that cannot hold a target (a 60-deg bank at 390 kt losing
    speed at full throttle, a roll rate flown at 60 %) flies on, and the truth is a flight,
    only not the one the file asked for. Pure: the maneuver and its truth in, text out."""
    t = ds["time"].values
    g = float(ds.attrs.get("gravity", 9.80665))
    hdot = np.gradient(ds["altitude"].values, t)
    series = {
        "airspeed": ds["tas"].values, "bank": ds["phi"].values, "heading": ds["psi"].values,
        "climb_rate": hdot, "pitch": ds["theta"].values,
        "alpha": ds["alpha"].values, "load_factor": -ds["az"].values / g,
        # the pilot's own definition (pilot.py): the climb rate as a fraction of airspeed, hdot = V sin(gamma)
        "flight_path": np.arcsin(np.clip(hdot / np.maximum(ds["tas"].values, 1.0), -1.0, 1.0)),
        "roll_rate": ds["p"].values, "pitch_rate": ds["q"].values,
    }
    units = {"airspeed": (1.0 / KNOT, "kt"), "climb_rate": (1.0, "m/s"), "load_factor": (1.0, "g"),
             "roll_rate": (1.0 / DEG, "deg/s"), "pitch_rate": (1.0 / DEG, "deg/s")}
    notes = []
    start = 0.0
    for i, ph in enumerate(m.phases):
        end = t[-1] if i == len(m.phases) - 1 else min(start + ph.duration, t[-1])
        if end <= start:
            break
        if start + ph.duration > m.duration + 1e-6:
            # cut off by duration_s: the flight ended, the pilot missed nothing (noted below)
            start += ph.duration
            continue
        tail = (t >= max(start, min(start + 0.75 * (end - start), end - 2.0))) & (t <= end)
        whole = (t >= start) & (t <= end)
        for mode, target in (ph.lateral, ph.vertical, ph.speed):
            if mode == "throttle" or not whole.any():
                continue
            factor, unit = units.get(mode, (1.0 / DEG, "deg"))
            if mode in ("roll_rate", "pitch_rate"):
                got = float(np.mean(series[mode][whole]))
                missed = target != 0 and got / target < RATE_TARGET_FRACTION
            elif mode == "turn":
                psi = np.unwrap(series["heading"][whole])
                got = float(psi[-1] - psi[0])
                missed = abs(got - target) > TARGET_TOLERANCE["turn"]
            elif mode == "heading":
                got = float(series["heading"][whole][-1])
                missed = abs(float(frames.wrap_angle(got - target))) > TARGET_TOLERANCE["heading"]
            else:
                got = float(np.mean(series[mode][tail]))
                missed = abs(got - target) > TARGET_TOLERANCE[mode]
            if missed:
                notes.append(f"phase[{i}] ({ph.name}, {start:.0f}-{end:.0f} s): {mode.replace('_', ' ')} target "
                             f"{target * factor:.4g} {unit}, flown {got * factor:.4g} {unit}"
                             + (" (mean over the phase)" if mode in ("roll_rate", "pitch_rate") else
                                " (at the phase's end)" if mode in ("turn", "heading") else
                                " (mean over the phase's last quarter)"))
        start += ph.duration
    planned = sum(ph.duration for ph in m.phases)
    if abs(planned - m.duration) > 1e-6:
        notes.append(f"the phases take {planned:g} s and the flight duration_s is {m.duration:g} s: "
                     + ("the flight ends inside the phases" if planned > m.duration else
                        "the last phase is flown to the end"))
    return notes


# -- cache -------------------------------------------------------------------------------
def cache_key(m: Maneuver) -> str:
    """Content key: maneuver text, the pilot settings, JSBSim's and the testbed's versions,
    and the source of the truth generator itself (so a changed pilot or frame conversion
    never serves a stale truth)."""
    h = hashlib.sha256()
    h.update(m.text.encode())
    gains = AIRCRAFT_DIR / f"{m.aircraft}.toml"
    if gains.is_file():
        h.update(gains.read_bytes())
    h.update(jsb.JSBSIM_VERSION.encode())
    h.update(testbed.__version__.encode())
    for src in sorted(Path(__file__).parent.glob("*.py")) + [Path(frames.__file__)]:
        h.update(src.read_bytes())
    return h.hexdigest()


def default_cache_dir() -> Path:
    env = os.environ.get("TESTBED_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "testbed" / "truth"


def fly_cached(maneuver: Maneuver | str | Path | None = None, cache_dir: Path | None = None,
               progress: bool = False) -> xr.Dataset:
    """:func:`fly`, but each maneuver content is flown once per cache directory.

    Raises
    ------
    CacheError
        On a cache miss, before flying, when the cache directory cannot be written (a
        read-only cache that holds the maneuver is fine).
    """
    m = maneuver if isinstance(maneuver, Maneuver) else load_maneuver(maneuver)
    given = cache_dir is not None
    cache_dir = Path(cache_dir) if given else default_cache_dir()
    path = cache_dir / f"{m.name}-{cache_key(m)[:24]}.nc"
    if path.is_file():
        return read_flight_data(path, kind="truth")
    problem = output_problem(cache_dir, directory=True)
    if problem:  # found now, not after a flight of a minute
        what = "--cache-dir" if given else ("$TESTBED_CACHE" if os.environ.get("TESTBED_CACHE") else
                                            "the default truth cache")
        raise CacheError(str(cache_dir), "", f"cannot hold the truth cache ({what}): {problem}; expected a "
                                             "directory this process can write")
    ds = fly(m, progress=progress)
    write_flight_data(ds, path)           # creates the cache directory (atomic_path)
    return ds
