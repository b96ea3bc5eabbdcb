"""Maneuver files (TOML): parse, validate, and hold them as plain frozen dataclasses.

Keys carry their unit in their name (``altitude_m``, ``airspeed_kt``, ``heading_deg``);
inside, everything is SI and radians.  See ``maneuvers/rising_turn_180.toml`` for a
commented example of every table.
"""
from __future__ import annotations

import difflib
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

from testbed.config import ConfigError, Table, load_toml
from testbed.units import KNOT

DEG = math.pi / 180.0

PROJECT_ROOT = Path(__file__).resolve().parents[2]
MANEUVER_DIR = PROJECT_ROOT / "maneuvers"
AIRCRAFT_DIR = PROJECT_ROOT / "aircraft"
DEFAULT_MANEUVER = MANEUVER_DIR / "rising_turn_180.toml"

LATERAL_MODES = ("bank", "heading", "turn", "roll_rate")
VERTICAL_MODES = ("climb_rate", "flight_path", "pitch", "alpha", "pitch_rate", "load_factor")
SPEED_MODES = ("airspeed", "throttle")


@dataclass(frozen=True)
class Gust:
    """A discrete (1 - cos) gust added to the scripted wind.

    start, length : float  Onset time and total length. [s]
    north, east, up : float  Peak gust velocity of the air mass. [m s-1]
    """

    start: float
    length: float
    north: float = 0.0
    east: float = 0.0
    up: float = 0.0


@dataclass(frozen=True)
class Turbulence:
    """JSBSim's own turbulence (MIL-F-8785C Dryden forms, or Tustin)."""

    model: str = "none"
    severity: int = 3
    wind_at_20ft: float = 15.0 * KNOT
    seed: int = 1


@dataclass(frozen=True)
class WindScript:
    """Scripted wind: steady, sheared with altitude, varying in time, plus gusts.

    speed : float  Horizontal speed at ``reference_altitude`` and t = 0. [m s-1]
    wind_from : float  Direction the wind blows from, clockwise from north. [rad]
    up : float  Vertical air velocity, up positive. [m s-1]
    reference_altitude : float  Altitude of ``speed`` and ``wind_from``. [m]
    speed_shear, from_shear : float  d/dh of speed [s-1] and direction [rad m-1].
    speed_rate, from_rate : float  d/dt of speed [m s-2] and direction [rad s-1].
    """

    speed: float = 0.0
    wind_from: float = 0.0
    up: float = 0.0
    reference_altitude: float = 0.0
    speed_shear: float = 0.0
    from_shear: float = 0.0
    speed_rate: float = 0.0
    from_rate: float = 0.0
    gusts: tuple = ()
    turbulence: Turbulence = field(default_factory=Turbulence)


@dataclass(frozen=True)
class Phase:
    """One phase of the pilot's task: one lateral, one vertical and one speed target.

    lateral : (mode, value)  mode in LATERAL_MODES; bank [rad], heading [rad],
        turn [rad] (relative, flown at ``bank``), roll_rate [rad s-1].
    vertical : (mode, value)  climb_rate [m s-1], flight_path [rad], pitch [rad],
        alpha [rad], pitch_rate [rad s-1], load_factor [].
    speed : (mode, value)  airspeed (true) [m s-1] or throttle [].
    bank : float  Bank of a ``turn`` and limit of ``heading`` mode. [rad]
    """

    name: str
    duration: float
    lateral: tuple
    vertical: tuple
    speed: tuple
    bank: float = 30.0 * DEG


@dataclass(frozen=True)
class Limits:
    """Flight-envelope checks: crossing one ends the flight with a FlightError."""

    alpha_max: float = 15.0 * DEG
    alpha_min: float = -10.0 * DEG
    beta_max: float = 10.0 * DEG
    min_height: float = 150.0  # m above ground
    max_rate: float = 2.0  # rad s-1, any body axis


@dataclass(frozen=True)
class Maneuver:
    """A parsed maneuver file (SI)."""

    name: str
    title: str
    aircraft: str
    duration: float
    output_rate: float
    integration_rate: float
    pilot_rate: float
    origin_lat: float
    origin_lon: float
    origin_alt: float
    north: float
    east: float
    altitude: float
    tas: float
    heading: float
    flight_path: float
    wind: WindScript
    phases: tuple
    limits: Limits
    text: str = field(repr=False, default="")
    source: str = ""
    #: How ``testbed run`` estimates this maneuver's examples (the ``[estimation]`` table):
    #: the attitude model (None: the examples' Euler angles) and forcing weights that
    #: override the examples' (an aggressive maneuver needs its own Q).
    estimation_attitude: str | None = None
    estimation_forcing: dict = field(default_factory=dict)

    @property
    def digest(self) -> str:
        """SHA-256 of the maneuver text: the cache key (with the versions)."""
        return hashlib.sha256(self.text.encode("utf-8")).hexdigest()


def resolve_maneuver(name_or_path: str | Path | None) -> Path:
    """A path, or the name of a shipped maneuver (``rising_turn_180``), or the default."""
    if name_or_path is None:
        return DEFAULT_MANEUVER
    p = Path(name_or_path)
    if p.is_file():
        return p
    shipped = MANEUVER_DIR / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
    if shipped.is_file():
        return shipped
    known = sorted(x.stem for x in MANEUVER_DIR.glob("*.toml"))
    raise ConfigError(str(name_or_path), "", f"no such maneuver file; shipped maneuvers are {known}")


#: The shortest flight: a second, and enough output steps for the truth's derivatives. [s]
MIN_DURATION_S = 1.0
MIN_OUTPUT_STEPS = 8


def _one_of(t: Table, modes: tuple, units: dict, what: str, required: bool = True):
    present = [m for m in modes if t.has(m + units[m][0])]
    if len(present) > 1:
        raise ConfigError(t.source, t.key(present[1] + units[present[1]][0]),
                          f"only one {what} target per phase; already have {present[0] + units[present[0]][0]}")
    if not present:
        if required:
            names = [m + units[m][0] for m in modes]
            # a misspelt target is the likely cause: name it (climb_rte_m_s said only "missing")
            stray = [k for k in t.data if difflib.get_close_matches(k, names, n=1, cutoff=0.75)]
            hint = f" ({stray[0]!r} is not one: did you mean {difflib.get_close_matches(stray[0], names, n=1, cutoff=0.75)[0]!r}?)" if stray else ""
            raise ConfigError(t.source, t.prefix, f"missing a {what} target: one of {names}{hint}")
        return None
    mode = present[0]
    suffix, factor = units[mode]
    return mode, t.get(mode + suffix, float) * factor


_LATERAL_UNITS = {"bank": ("_deg", DEG), "heading": ("_deg", DEG), "turn": ("_deg", DEG),
                  "roll_rate": ("_deg_s", DEG)}
_VERTICAL_UNITS = {"climb_rate": ("_m_s", 1.0), "flight_path": ("_deg", DEG), "pitch": ("_deg", DEG),
                   "alpha": ("_deg", DEG), "pitch_rate": ("_deg_s", DEG), "load_factor": ("", 1.0)}
_SPEED_UNITS = {"airspeed": ("_kt", KNOT), "throttle": ("", 1.0)}


def _phase(t: Table, index: int) -> Phase:
    name = t.get("name", str, f"phase {index + 1}")
    duration = t.get("duration_s", float, positive=True)
    # a turn has both turn_deg and bank_deg; bank_deg alone is a bank hold
    has_turn = t.has("turn_deg") or t.has("heading_deg")
    lat_modes = tuple(m for m in LATERAL_MODES if not (has_turn and m == "bank"))
    lateral = _one_of(t, lat_modes, _LATERAL_UNITS, "lateral")
    bank = 30.0 * DEG
    if has_turn:
        bank = t.get("bank_deg", float, 30.0, positive=True, maximum=80.0) * DEG
    elif lateral[0] == "bank" and abs(lateral[1]) > 80.0 * DEG:
        # the same limit as a turn's bank (a hold at 89 deg was flown into the ground)
        raise ConfigError(t.source, t.key("bank_deg"), f"expected a bank of at most 80 deg either way, got "
                          f"{lateral[1] / DEG:g}")
    vertical = _one_of(t, VERTICAL_MODES, _VERTICAL_UNITS, "vertical")
    speed = _one_of(t, SPEED_MODES, _SPEED_UNITS, "speed")
    if speed[0] == "throttle" and not 0.0 <= speed[1] <= 1.0:
        raise ConfigError(t.source, t.key("throttle"), f"expected 0..1, got {speed[1]}")
    if speed[0] == "airspeed" and speed[1] <= 0:
        raise ConfigError(t.source, t.key("airspeed_kt"), f"expected a positive airspeed, got {speed[1] / KNOT}")
    t.done()
    return Phase(name=name, duration=duration, lateral=lateral, vertical=vertical, speed=speed, bank=bank)


def _wind(t: Table) -> WindScript:
    gusts = []
    for g in t.tables("gust"):
        gusts.append(Gust(start=g.get("start_s", float, minimum=0.0), length=g.get("length_s", float, positive=True),
                          north=g.get("north_m_s", float, 0.0), east=g.get("east_m_s", float, 0.0),
                          up=g.get("up_m_s", float, 0.0)))
        g.done()
    turbulence = Turbulence()
    if t.has("turbulence"):
        tt = t.table("turbulence")
        turbulence = Turbulence(model=tt.get("model", str, choices=("none", "milspec", "tustin")),
                                severity=tt.get("severity", int, 3, minimum=1, maximum=7),
                                wind_at_20ft=tt.get("wind_at_20ft_kt", float, 15.0, minimum=0.0) * KNOT,
                                seed=tt.get("seed", int, 1, minimum=0))
        tt.done()
    w = WindScript(
        speed=t.get("speed_kt", float, 0.0, minimum=0.0) * KNOT,
        wind_from=t.get("from_deg", float, 0.0) * DEG,
        up=t.get("up_m_s", float, 0.0),
        reference_altitude=t.get("reference_altitude_m", float, 0.0),
        speed_shear=t.get("speed_shear_kt_per_km", float, 0.0) * KNOT / 1000.0,
        from_shear=t.get("from_shear_deg_per_km", float, 0.0) * DEG / 1000.0,
        speed_rate=t.get("speed_rate_kt_per_min", float, 0.0) * KNOT / 60.0,
        from_rate=t.get("from_rate_deg_per_min", float, 0.0) * DEG / 60.0,
        gusts=tuple(gusts), turbulence=turbulence)
    t.done()
    return w


def load_maneuver(path: str | Path | None = None) -> Maneuver:
    """Read and validate a maneuver file (a path or a shipped maneuver's name)."""
    path = resolve_maneuver(path)
    data, text = load_toml(path)
    return parse_maneuver(data, text=text, source=str(path))


def parse_maneuver(data: dict, *, text: str = "", source: str = "<maneuver>") -> Maneuver:
    """Validate a parsed maneuver table; every problem is a ConfigError naming the key."""
    t = Table(data, source)
    title = t.get("title", str)
    aircraft = t.get("aircraft", str)
    duration = t.get("duration_s", float, positive=True)
    output_rate = t.get("output_rate_hz", float, 20.0, positive=True)
    integration_rate = t.get("integration_rate_hz", float, 120.0, positive=True)
    pilot_rate = t.get("pilot_rate_hz", float, 60.0, positive=True)
    shortest = max(MIN_DURATION_S, MIN_OUTPUT_STEPS / output_rate)
    if duration < shortest:
        # a 0.01-s flight ended in a numpy traceback, a 0.15-s one (4 instants) in gravity = nan
        raise ConfigError(source, "duration_s", f"expected at least {shortest:g} s (1 s and {MIN_OUTPUT_STEPS} "
                          f"output steps at output_rate_hz = {output_rate:g}), got {duration:g}")
    for key, rate in (("output_rate_hz", output_rate), ("pilot_rate_hz", pilot_rate)):
        ratio = integration_rate / rate
        if rate > integration_rate or abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(source, key, f"expected a whole fraction of integration_rate_hz "
                              f"({integration_rate:g} Hz), got {rate:g}")
    site = t.table("radar_site")
    origin = (site.get("lat_deg", float, minimum=-89.0, maximum=89.0) * DEG,
              site.get("lon_deg", float, minimum=-180.0, maximum=360.0) * DEG,
              site.get("alt_m", float, 0.0))
    site.done()
    ini = t.table("initial")
    initial = dict(north=ini.get("north_m", float), east=ini.get("east_m", float),
                   altitude=ini.get("altitude_m", float),
                   tas=ini.get("airspeed_kt", float, positive=True) * KNOT,
                   heading=ini.get("heading_deg", float) * DEG,
                   flight_path=ini.get("flight_path_deg", float, 0.0, minimum=-30.0, maximum=30.0) * DEG)
    ini.done()
    wind = _wind(t.table("wind", {}))
    lim = t.table("limits", {})
    d = Limits()
    limits = Limits(alpha_max=lim.get("alpha_max_deg", float, d.alpha_max / DEG) * DEG,
                    alpha_min=lim.get("alpha_min_deg", float, d.alpha_min / DEG) * DEG,
                    beta_max=lim.get("beta_max_deg", float, d.beta_max / DEG, positive=True) * DEG,
                    min_height=lim.get("min_height_m", float, d.min_height),
                    max_rate=lim.get("max_rate_deg_s", float, d.max_rate / DEG, positive=True) * DEG)
    lim.done()
    if not limits.alpha_min < limits.alpha_max:
        raise ConfigError(source, "limits.alpha_max_deg", f"expected above limits.alpha_min_deg "
                          f"({limits.alpha_min / DEG:g}), got {limits.alpha_max / DEG:g}")
    phases = tuple(_phase(p, i) for i, p in enumerate(t.tables("phase")))
    if not phases:
        near = [k for k in t.data if k != "phase" and k.rstrip("s").lower() == "phase"]
        hint = f" (the file has [[{near[0]}]]: the table is called [[phase]])" if near else ""
        raise ConfigError(source, "phase", f"missing; expected at least one [[phase]] table{hint}")
    est_attitude, est_forcing = _estimation(t.table("estimation", {}))
    t.done()
    name = Path(source).stem if source and not source.startswith("<") else "maneuver"
    return Maneuver(name=name, title=title, aircraft=aircraft, duration=duration, output_rate=output_rate,
                    integration_rate=integration_rate, pilot_rate=pilot_rate,
                    origin_lat=origin[0], origin_lon=origin[1], origin_alt=origin[2],
                    wind=wind, phases=phases, limits=limits, text=text, source=source,
                    estimation_attitude=est_attitude, estimation_forcing=est_forcing, **initial)


def _estimation(e: Table) -> tuple:
    """The ``[estimation]`` table: ``attitude`` and ``[estimation.forcing]`` (the keys of an
    estimation file's ``[forcing]``, :func:`testbed.estimation.config.forcing_overrides`)."""
    from testbed.estimation.config import ATTITUDE_MODELS, forcing_overrides

    attitude = e.get("attitude", str, None, choices=ATTITUDE_MODELS)
    forcing = forcing_overrides(e.table("forcing", {}))
    e.done()
    return attitude, forcing


def phase_at(maneuver: Maneuver, t: float) -> int:
    """Index of the phase flown at time ``t`` (the last phase runs to the end)."""
    end = 0.0
    for i, ph in enumerate(maneuver.phases):
        end += ph.duration
        if t < end:
            return i
    return len(maneuver.phases) - 1
