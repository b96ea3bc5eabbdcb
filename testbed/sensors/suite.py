"""Sensor suites: what is measured, and how badly. Config objects and TOML loading.

A sensors file (TOML) lists channels -- any variable of the flight-data contract -- and the
errors of each. Layout (every key optional unless noted)::

    name = "my-suite"                   # recorded in the measurement file
    description = "what this suite is"
    example = 1                         # the paper's example (Table 1) it reproduces, or -1

    [site]                              # the radar site, for range/bearing (and positions)
    relative_to = "origin"              # "origin": north/east below are in the truth's frame;
    north = 0.0                         #   "track_center": offsets from the centre of the
    east = 0.0                          #   horizontal track's bounding box (the turn) [m]
    up = 0.0                            # site height on the truth's altitude (h) datum [m]

    [defaults]                          # unit-free channel keys shared by all channels
    rate = 1.0

    [channels.alpha]                    # one table per channel (at least one channel)
    units = "deg"                       # unit of sigma, bias, quantization and drift
    sigma = 0.1                         # white noise, 1-sigma (or sigma_percent)
    sigma_percent = 0.5                 # ... as % of the channel's range over the record
    bias = 0.5                          # constant bias
    drift = 0.01                        # random-walk bias, units per sqrt(s)
    scale_factor = 0.02                 # s in (1 + s) * true
    time_constant = 0.1                 # first-order lag [s]
    delay = 0.05                        # pure time delay [s]
    quantization = 0.01                 # quantization step
    rate = 1.0                          # sampling rate [Hz] (default: every truth instant)
    phase = 0.0                         # first sample this long after the record start [s]
    hold = false                        # repeat the last sample at later output instants
    dropout_probability = 0.01          # a gap starts at a sample with this probability
    dropout_mean_gap = 3.0              # mean gap length [samples], >= 1
    location = [12.0, 0.0, 0.5]         # sensor position from the c.g., body axes [m]

Values are converted to SI here (``units`` through :func:`testbed.units.to_si`); every
unknown key, wrong type or out-of-range value is a :class:`SensorConfigError` naming the
file and the dotted key (``channels.alpha.sigma``). Checks that need the truth (a channel
the truth lacks, a rate above the truth rate) are made by :func:`testbed.sensors.sense.sense`
with the same kind of message.

Presets: :data:`PRESETS` names the paper's five measurement sets, shipped as
``testbed/sensors/presets/<name>.toml``; :func:`load_suite` takes a preset name or a path.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path

from testbed.config import ConfigError, Table
from testbed.io import VARIABLES
from testbed.units import parse_unit, to_si, unknown_unit_hint

__all__ = [
    "SensorConfigError",
    "ChannelSpec",
    "RadarSite",
    "SensorSuite",
    "PRESETS",
    "CHANNEL_NAMES",
    "LOCATED_CHANNELS",
    "preset_text",
    "parse_suite",
    "load_suite",
]

#: The paper's five measurement sets (Table 1), shipped as presets.
PRESETS = ("example1", "example2", "example3", "example4", "example5")

#: What a radar site's north/east are measured from.
SITE_REFERENCES = ("origin", "track_center")

#: Variables a channel may measure: the contract's table (not ``time``, nor the derived
#: ``wind_speed``/``wind_from`` of estimate files).
CHANNEL_NAMES = tuple(v for v in VARIABLES if v not in ("time", "wind_speed", "wind_from"))

# Channels whose reading depends on where the sensor sits on the airframe; for the
# others (rates, attitude: the same everywhere on a rigid body) a location is recorded
# but changes nothing. Winds are the air mass's velocity, not a reading of the aircraft.
LOCATED_CHANNELS = frozenset({"ax", "ay", "az", "tas", "alpha", "beta", "north", "east", "h",
                              "range", "bearing", "vn", "ve", "vd"})
_NO_LOCATION = frozenset({"wind_n", "wind_e", "wind_d"})

# Keys of a channel table that are in the channel's units (converted by `units`).
_UNIT_KEYS = ("sigma", "bias", "drift", "quantization")

#: A non-SI unit a user might mean, per dimension (for the missing-units message).
_UNIT_EXAMPLE = {"angle": "deg", "velocity": "kt", "length": "ft", "acceleration": "g", "angular_rate": "deg/s"}
# Keys that [defaults] may set: those that mean the same for every channel.
_DEFAULT_KEYS = ("sigma_percent", "scale_factor", "time_constant", "delay", "rate", "phase",
                 "hold", "dropout_probability", "dropout_mean_gap")


class SensorConfigError(ConfigError):
    """A sensor suite (file or object) has a wrong key or value, or does not fit the truth.

    The message names the file and the dotted key, e.g.
    ``sensors.toml: channels.alpha.sigma: expected a value >= 0, got -0.1``.
    """


def _number_ok(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class ChannelSpec:
    """Errors of one measured channel, in SI (angles in rad).

    Attributes
    ----------
    name : str
        Contract variable measured (``"ax"``, ``"alpha"``, ``"range"`` ...).
    sigma : float
        White-noise 1-sigma, ``>= 0``. [channel units]
    sigma_percent : float or None
        If set, the noise 1-sigma is this percent of the peak-to-peak range of the channel's
        true reading over the record (resolved by ``sense``); excludes ``sigma``. [%]
    bias : float
        Constant bias. [channel units]
    drift : float
        Random-walk bias intensity, ``>= 0``. [channel units per sqrt(s)]
    scale_factor : float
        ``s`` in ``(1 + s) * true``, ``> -1``. [1]
    time_constant : float
        First-order lag, ``>= 0``. [s]
    delay : float
        Pure time delay, ``>= 0``. [s]
    quantization : float
        Quantization step, ``>= 0`` (0: none). [channel units]
    rate : float or None
        Sampling rate, ``> 0``; None: every truth instant. [Hz]
    phase : float
        First sample instant after the record start, ``0 <= phase < 1 / rate``. [s]
    hold : bool
        Sample-and-hold recorder: between its own samples the channel repeats its last
        sample at the output instants (instead of NaN). A sample lost in a dropout stays
        NaN until the next sample.
    dropout_probability : float
        Probability that a gap starts at a sample, ``0 <= p < 1``.
    dropout_mean_gap : float
        Mean gap length, ``>= 1``. [samples]
    location : tuple of 3 float, or None
        Sensor position relative to the c.g., body axes (x fwd, y right, z down). [m]
    units : str or None
        Unit the file gave ``sigma``/``bias``/``drift``/``quantization`` in (for the record).
    source : str
        File (or object) the spec came from, for error messages.
    keys : dict
        Dotted key each field came from (``"channels.alpha.rate"`` or ``"defaults.rate"``).
    """

    name: str
    sigma: float = 0.0
    sigma_percent: float | None = None
    bias: float = 0.0
    drift: float = 0.0
    scale_factor: float = 0.0
    time_constant: float = 0.0
    delay: float = 0.0
    quantization: float = 0.0
    rate: float | None = None
    phase: float = 0.0
    hold: bool = False
    dropout_probability: float = 0.0
    dropout_mean_gap: float = 1.0
    location: tuple[float, float, float] | None = None
    units: str | None = None
    source: str = field(default="<ChannelSpec>", compare=False)
    keys: dict = field(default_factory=dict, compare=False, repr=False)

    def key(self, attr: str) -> str:
        """Dotted key of field ``attr`` for error messages."""
        return self.keys.get(attr, f"channels.{self.name}.{attr}")

    def _fail(self, attr: str, problem: str):
        raise SensorConfigError(self.source, self.key(attr), problem)

    def __post_init__(self):
        if self.name not in CHANNEL_NAMES:
            raise SensorConfigError(self.source, f"channels.{self.name}",
                                    f"not a variable of the flight-data contract; expected one of "
                                    f"{', '.join(CHANNEL_NAMES)}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("name", "units", "source", "keys", "hold", "location"):
                continue
            if value is None and f.name in ("sigma_percent", "rate"):
                continue
            if not _number_ok(value):
                self._fail(f.name, f"expected a finite number, got {value!r}")
        for attr in ("sigma", "drift", "time_constant", "delay", "quantization", "phase"):
            if getattr(self, attr) < 0:
                self._fail(attr, f"expected a value >= 0, got {getattr(self, attr)!r}")
        if self.sigma_percent is not None:
            if self.sigma_percent < 0:
                self._fail("sigma_percent", f"expected a value >= 0, got {self.sigma_percent!r}")
            if self.sigma != 0:
                self._fail("sigma_percent", "give either sigma or sigma_percent, not both")
        if not self.scale_factor > -1:
            self._fail("scale_factor", f"expected a value > -1 (a gain 1 + s > 0), got {self.scale_factor!r}")
        if self.units is not None and not self.keys and any(getattr(self, k) for k in _UNIT_KEYS):
            # built in code: the values are SI, and units only records a file's unit (an alpha
            # "sigma=0.1, units='deg'" applied 0.1 rad, 5.7 deg, without a word)
            unit = parse_unit(self.units)
            if unit is None or unit.dimension != VARIABLES[self.name].dimension or unit.factor != 1.0 or unit.offset:
                self._fail("units", f"{self.units!r}: a ChannelSpec built in code takes sigma, bias, drift and "
                                    f"quantization in SI ({VARIABLES[self.name].units} for {self.name}); convert "
                                    "them with testbed.units.to_si, or write a sensors file, where 'units' "
                                    "converts them")
        if self.rate is not None:
            if not self.rate > 0:
                self._fail("rate", f"expected a positive rate in Hz, got {self.rate!r}")
            if self.phase >= 1.0 / self.rate:
                self._fail("phase", f"expected a phase below the sampling period 1/rate = "
                                    f"{1.0 / self.rate:g} s, got {self.phase!r}")
        elif self.phase != 0:
            self._fail("phase", "a phase needs a rate")
        if not 0 <= self.dropout_probability < 1:
            self._fail("dropout_probability", f"expected a value in [0, 1), got {self.dropout_probability!r}")
        if not self.dropout_mean_gap >= 1:
            self._fail("dropout_mean_gap", f"expected a mean gap of at least 1 sample, got {self.dropout_mean_gap!r}")
        if not isinstance(self.hold, bool):
            self._fail("hold", f"expected true or false, got {self.hold!r}")
        if self.location is not None:
            loc = tuple(self.location)
            if len(loc) != 3 or not all(_number_ok(v) for v in loc):
                self._fail("location", f"expected [x, y, z] body-axis metres, got {self.location!r}")
            if self.name in _NO_LOCATION:
                self._fail("location", "a wind channel is the air mass's velocity, not a reading "
                                       "taken at a place on the airframe; remove the location")
            object.__setattr__(self, "location", tuple(float(v) for v in loc))


@dataclass(frozen=True)
class RadarSite:
    """Where the radar is.

    Attributes
    ----------
    north, east : float
        Site position [m]: in the truth's frame (``relative_to="origin"``) or as an offset
        from the centre of the bounding box of the truth's horizontal track
        (``"track_center"``: a preset can put its radar 30 km from whatever turn it is
        given, wherever the truth's origin is).
    up : float
        Site height on the truth's altitude datum (``h``). [m]
    relative_to : {"origin", "track_center"}
    """

    north: float = 0.0
    east: float = 0.0
    up: float = 0.0
    relative_to: str = "origin"
    source: str = field(default="<RadarSite>", compare=False)

    def __post_init__(self):
        for attr in ("north", "east", "up"):
            if not _number_ok(getattr(self, attr)):
                raise SensorConfigError(self.source, f"site.{attr}",
                                        f"expected a finite number of metres, got {getattr(self, attr)!r}")
        if self.relative_to not in SITE_REFERENCES:
            raise SensorConfigError(self.source, "site.relative_to",
                                    f"expected one of {', '.join(SITE_REFERENCES)}, got {self.relative_to!r}")

    @property
    def at_origin(self) -> bool:
        """True when the site is the truth frame's origin (positions need no shift)."""
        return self.relative_to == "origin" and self.north == 0 and self.east == 0 and self.up == 0


@dataclass(frozen=True)
class SensorSuite:
    """A set of channels and a radar site.

    Attributes
    ----------
    channels : tuple of ChannelSpec
        In file order; names unique.
    site : RadarSite
    name : str
    description : str
    example : int
        The paper's example (1-5) this suite reproduces, or -1.
    source : str
        File path, ``"preset example1"``, or ``"<SensorSuite>"``.
    text : str
        The TOML text it was read from ("" when built in code).
    """

    channels: tuple[ChannelSpec, ...]
    site: RadarSite = RadarSite()
    name: str = "custom"
    description: str = ""
    example: int = -1
    source: str = "<SensorSuite>"
    text: str = field(default="", repr=False)

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(self.channels))
        if not self.channels:
            raise SensorConfigError(self.source, "channels", "expected at least one channel")
        seen = set()
        for ch in self.channels:
            if not isinstance(ch, ChannelSpec):
                raise SensorConfigError(self.source, "channels", f"expected ChannelSpec objects, got {ch!r}")
            if ch.name in seen:
                raise SensorConfigError(self.source, f"channels.{ch.name}", "channel listed twice")
            seen.add(ch.name)
        if isinstance(self.example, bool) or not isinstance(self.example, int) or \
                self.example not in (-1, 1, 2, 3, 4, 5):
            raise SensorConfigError(self.source, "example", f"expected 1..5 or -1, got {self.example!r}")

    @property
    def names(self) -> tuple[str, ...]:
        """Channel names in order."""
        return tuple(ch.name for ch in self.channels)

    def channel(self, name: str) -> ChannelSpec:
        """The channel measuring ``name`` (KeyError if none)."""
        for ch in self.channels:
            if ch.name == name:
                return ch
        raise KeyError(name)


# --------------------------------------------------------------------------------------
# TOML
# --------------------------------------------------------------------------------------
_KINDS = {"hold": bool, "location": list, "units": str}


def _channel_value(tab: Table, key: str):
    """Value of channel key ``key`` in ``tab`` (None when absent), type-checked."""
    value = tab.get(key, _KINDS.get(key, float), None)
    if key == "location" and value is not None:
        if len(value) != 3 or not all(_number_ok(v) for v in value):
            raise SensorConfigError(tab.source, tab.key(key), f"expected [x, y, z] body-axis metres, got {value!r}")
        value = tuple(float(v) for v in value)
    return value


def _parse_channel(name: str, tab: Table, defaults: dict, source: str) -> ChannelSpec:
    if name not in CHANNEL_NAMES:
        raise SensorConfigError(source, tab.prefix, f"not a variable of the flight-data contract; "
                                                    f"expected one of {', '.join(CHANNEL_NAMES)}")
    values: dict = {}
    keys: dict = {}
    for key, (value, where) in defaults.items():
        values[key], keys[key] = value, where
    for key in ("units",) + _UNIT_KEYS + _DEFAULT_KEYS + ("location",):
        value = _channel_value(tab, key)
        if value is not None:
            values[key], keys[key] = value, tab.key(key)
    tab.done()
    # A channel's own absolute sigma overrides a suite-wide percent default.
    if "sigma" in values and keys.get("sigma_percent", "").startswith("defaults."):
        del values["sigma_percent"], keys["sigma_percent"]
    units = values.get("units")
    # (a zero needs no unit: sigma = 0 is no noise in any unit)
    stated = [k for k in _UNIT_KEYS if k in values and keys.get(k, "").startswith("channels.") and values[k] != 0]
    if units is not None:
        dimension = VARIABLES[name].dimension
        article = "an" if dimension[0] in "aeiou" else "a"
        unit = parse_unit(units)
        if unit is None or unit.dimension != dimension:
            found = (f"not a known unit{unknown_unit_hint(units)}" if unit is None else
                     f"{'an' if unit.dimension[0] in 'aeiou' else 'a'} {unit.dimension.replace('_', ' ')} unit")
            raise SensorConfigError(source, tab.key("units"), f"{units!r} is {found}; expected {article} "
                                                              f"{dimension} unit for {name}, such as "
                                                              f"{VARIABLES[name].units}")
        for key in _UNIT_KEYS:
            v = values.get(key)
            if key in ("sigma", "drift", "quantization") and isinstance(v, (int, float)) and not isinstance(
                    v, bool) and v < 0:
                # said as written (in SI a -0.01 g read "-0.0980665")
                raise SensorConfigError(source, keys[key], f"expected a value >= 0, got {v!r} {units}")
            if key in values:
                values[key] = float(to_si(values[key], units, dimension=dimension,
                                          name=tab.key(key), source=source))
    spec = ChannelSpec(name=name, source=source, keys=keys, **values)   # its values' own checks first
    if units is None and stated:
        # SI taken silently made an alpha bias of 0.5 a 28.6-deg bias, a tas bias of 5 a 9.7-kt one
        raise SensorConfigError(source, tab.key("units"), (
            f"missing; the {' and '.join(stated)} of {name} {'need' if len(stated) > 1 else 'needs'} a unit: expected "
            f"{'an' if VARIABLES[name].dimension[0] in 'aeiou' else 'a'} {VARIABLES[name].dimension.replace('_', ' ')} "
            f"unit such as {VARIABLES[name].units!r} (SI) or "
            f"{_UNIT_EXAMPLE.get(VARIABLES[name].dimension, VARIABLES[name].units)!r}"))
    return spec


def parse_suite(text: str, source: str = "<string>") -> SensorSuite:
    """A :class:`SensorSuite` from TOML text.

    Parameters
    ----------
    text : str
        Sensors file contents (layout in the module docstring).
    source : str
        File name for error messages.

    Raises
    ------
    SensorConfigError
        Invalid TOML, unknown key, wrong type or value; names ``source`` and the key.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SensorConfigError(source, "", f"not valid TOML ({exc})") from None
    try:
        return _suite_from_table(data, source, text)
    except SensorConfigError:
        raise
    except ConfigError as exc:  # from testbed.config.Table: same message, this module's type
        raise SensorConfigError(exc.source, exc.key, exc.problem) from None


def _suite_from_table(data: dict, source: str, text: str) -> SensorSuite:
    top = Table(data, source)
    name = top.get("name", str, Path(source).stem if source.endswith(".toml") else "custom")
    description = top.get("description", str, "")
    example = top.get("example", int, -1, choices={-1, 1, 2, 3, 4, 5})
    site_tab = top.table("site", {})
    site = RadarSite(north=site_tab.get("north", float, 0.0), east=site_tab.get("east", float, 0.0),
                     up=site_tab.get("up", float, 0.0),
                     relative_to=site_tab.get("relative_to", str, "origin", choices=set(SITE_REFERENCES)),
                     source=source)
    site_tab.done()
    def_tab = top.table("defaults", {})
    defaults = {}
    for key in _DEFAULT_KEYS:
        value = _channel_value(def_tab, key)
        if value is not None:
            defaults[key] = (value, def_tab.key(key))
    for key in def_tab.data:
        if key not in _DEFAULT_KEYS:
            problem = (f"'{key}' is in each channel's own units; set it per channel" if key in _UNIT_KEYS + ("units",)
                       else "'location' is a sensor's own place (body axes, m); set it per channel"
                       if key == "location" else "unknown key")
            raise SensorConfigError(source, def_tab.key(key), f"{problem}; [defaults] may set "
                                                              f"{', '.join(_DEFAULT_KEYS)}")
    ch_tab = top.table("channels")
    channels = []
    for ch_name in ch_tab.data:
        channels.append(_parse_channel(ch_name, ch_tab.table(ch_name), defaults, source))
    ch_tab.done()
    top.done()
    return SensorSuite(channels=tuple(channels), site=site, name=name, description=description,
                       example=example, source=source, text=text)


def preset_text(name: str) -> str:
    """TOML text of preset ``name`` (one of :data:`PRESETS`)."""
    if name not in PRESETS:
        raise SensorConfigError(f"preset {name!r}", "", f"unknown preset; expected one of {', '.join(PRESETS)}")
    return resources.files("testbed.sensors").joinpath("presets", f"{name}.toml").read_text(encoding="utf-8")


def load_suite(spec: str | Path) -> SensorSuite:
    """A sensor suite from a preset name (``"example1"`` ...) or a sensors-file path.

    An existing file of that name wins over a preset, so a local ``example1`` file is read.

    Raises
    ------
    SensorConfigError
        Neither a preset nor a readable file, or the file is invalid.
    """
    path = Path(spec)
    if str(spec) in PRESETS and not path.is_file():
        return parse_suite(preset_text(str(spec)), source=f"preset {spec}")
    if not path.is_file():
        raise SensorConfigError(str(spec), "", f"no such sensors file, and not a preset "
                                               f"(presets: {', '.join(PRESETS)})")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SensorConfigError(str(spec), "", f"cannot read file ({exc.strerror or exc})") from None
    return parse_suite(text, source=str(path))
