"""Study files: what a sensor-error sweep varies, read strictly, and its grid of points.

A study file (TOML) names the maneuvers, the paper examples, the estimation methods, the
number of noise seeds, and the swept settings (``[[axis]]`` tables). Layout (every key
optional unless noted)::

    name = "radar_rate_noise"           # default: the file's stem
    description = "what this study asks"
    maneuvers = ["rising_turn_180"]     # shipped names, maneuver .toml files or truth .nc files
    examples = [1]                      # paper examples (Table 1), 1..5
    methods = ["smack", "ekf-rts"]      # estimation methods (names in testbed.estimation.api.METHODS)
    sensors = "example1"                # base sensor suite (preset or file) for every example;
                                        #   default: the preset "example{N}" of each example
    seeds = 10                          # noise realizations per point (required)
    first_seed = 0                      # seed numbers are first_seed .. first_seed + seeds - 1
    seeds_per_task = 5                  # seeds estimated by one dask task (default: automatic)
    quantities = ["wind_speed"]         # Table-2 quantities scored (default: the examples' rows)
    score_sigmas = false                # also score the estimators' own 1-sigmas: per quantity the
                                        #   mean over the record of (error / sigma)^2 (``*_nees``;
                                        #   1 if the sigmas are honest). Costs the smoothed
                                        #   covariance of every instant (a sweep normally skips it)
    attitude = "quaternion"             # attitude model of every estimate; default: what each
                                        #   maneuver's [estimation] table asks for (as `testbed
                                        #   run`: f16_loop's quaternion model), else Euler angles

    [[axis]]                            # one swept setting = one dimension of the result
    name = "radar_rate"                 # dimension name (required, an identifier)
    channels = ["range", "bearing"]     # channels it changes, or "all" (required)
    field = "rate"                      # a ChannelSpec field (required): sigma, bias, drift,
                                        #   scale_factor, time_constant, delay, quantization,
                                        #   rate, dropout_probability, dropout_mean_gap
    mode = "set"                        # "set": the value replaces the base suite's;
                                        #   "scale": it multiplies it (noise scale: field sigma)
    units = "deg"                       # unit of set values of sigma/bias/drift/quantization
                                        #   (default: the channel's SI unit; the coordinate's
                                        #   ``units``, none where the channels' SI units differ)
    values = [1.0, 0.5, 0.2, 0.1]       # the grid along this axis (required, distinct)

    [[axis]]                            # measurement sets: channels switched off
    name = "measurement_set"
    [axis.sets]                         # label -> channels removed from the base suite
    full = []
    no_bearing = ["bearing"]

The grid is the product of maneuvers x axes x examples; at each point every method
estimates every seed. Seed ``s`` is the sensor models' master seed at every point (common
random numbers), so two points differ by their settings and not by a new noise draw.

Every problem is a :class:`testbed.config.ConfigError` naming the study file, the dotted key
(``axis[1].values``) and what was expected; a modified suite that the sensor models refuse
(a phase beyond the new sampling period, a negative sigma) is reported at the axis key.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from testbed.config import ConfigError, Table, load_toml
from testbed.metrics import QUANTITIES, TABLE2_ROWS

__all__ = ["Axis", "Study", "Point", "FIELDS", "SI_FIELD_UNITS", "load_study", "parse_study",
           "expand", "apply_settings", "DEFAULT_MANEUVER"]

#: Maneuver flown when a study names none (the paper's rising turn).
DEFAULT_MANEUVER = "rising_turn_180"

#: Channel fields an axis may sweep -> kind: "unit" (in the channel's units), or the fixed
#: SI unit of the field.
FIELDS = {
    "sigma": "unit",
    "bias": "unit",
    "drift": "unit",
    "quantization": "unit",
    "scale_factor": "1",
    "time_constant": "s",
    "delay": "s",
    "rate": "Hz",
    "dropout_probability": "1",
    "dropout_mean_gap": "1",
}
SI_FIELD_UNITS = {k: v for k, v in FIELDS.items() if v != "unit"}

# Reserved dimension names of the result (an axis may not take one); the result's variable
# names are reserved too (testbed.study.store.result_variable_names, checked in _parse_axis).
_RESERVED = ("maneuver", "example", "method", "seed", "time", "run", "iteration")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Axis:
    """One swept setting: a dimension of the result.

    Attributes
    ----------
    name : str
        Dimension name.
    kind : {"field", "sets"}
        ``"field"``: every value sets (or scales) ``field`` of ``channels``; ``"sets"``:
        every value is a label whose channels are switched off.
    channels : tuple of str or None
        Channels changed (None: every channel of the base suite).
    field : str or None
        :class:`~testbed.sensors.suite.ChannelSpec` field (``kind="field"``).
    mode : {"set", "scale"}
    units : str or None
        Unit of the values as written (``"deg"``); the coordinate keeps them.
    values : tuple
        Coordinate values as written: floats (``kind="field"``) or labels (``"sets"``).
    si_values : tuple
        The values in SI per channel dimension, resolved against a suite by
        :func:`apply_settings` (kept as written here; converted there).
    off : dict
        Label -> channels switched off (``kind="sets"``).
    key : str
        Dotted key of the table in the study file (``axis[0]``), for error messages.
    """

    name: str
    kind: str
    values: tuple
    channels: tuple | None = None
    field: str | None = None
    mode: str = "set"
    units: str | None = None
    off: dict = dataclasses.field(default_factory=dict)
    key: str = "axis"

    def describe(self) -> str:
        """One line for tables and figure labels: what the axis changes."""
        if self.kind == "sets":
            return "measurement set (channels switched off)"
        chans = "all channels" if self.channels is None else ", ".join(self.channels)
        if self.mode == "scale":
            return f"{chans}: {self.field}, the base suite's times the value"
        return f"{chans}: {self.field} [{self.unit_label}]"

    @property
    def cf_units(self) -> str | None:
        """CF ``units`` of the coordinate values; None where there is no single unit.

        Set values of sigma/bias/drift/quantization without ``units`` are in the SI unit of
        each channel (:func:`_si_value` leaves them as written): that unit where every channel
        of the axis has the same one (the flight-data contract's ``testbed.io.VARIABLES``,
        which agrees with the estimator's ``_SI[CHANNELS[c]]``), else None -- an axis over
        channels of different units (``"all"``, or alpha and range) has no unit that CF could
        state: a made-up string ("SI", "mixed") is not a UDUNITS unit and "1" would claim it
        dimensionless, so the coordinate gets no ``units`` and a ``comment`` says why."""
        if self.kind == "sets":
            return None
        if self.mode == "scale":
            return "1"
        if FIELDS[self.field] != "unit":
            return FIELDS[self.field]
        if self.units:
            return self.units
        if self.channels is None:  # every channel of the base suite: angles, lengths, rates ...
            return None
        from testbed.io import VARIABLES

        found = {VARIABLES[c].units for c in self.channels}
        return found.pop() if len(found) == 1 else None

    @property
    def unit_label(self) -> str:
        """Unit of the coordinate values, for labels ("" for measurement sets)."""
        if self.kind == "sets":
            return ""
        return self.cf_units or "SI unit of each channel"

    def canonical(self) -> dict:
        """What the axis does, JSON-able (part of each point's content key)."""
        return {"name": self.name, "kind": self.kind, "channels": self.channels, "field": self.field,
                "mode": self.mode, "units": self.units}


@dataclass(frozen=True)
class Study:
    """A parsed study file (see the module docstring for the layout)."""

    name: str
    description: str
    maneuvers: tuple[str, ...]
    examples: tuple[int, ...]
    methods: tuple[str, ...]
    seeds: int
    first_seed: int
    axes: tuple[Axis, ...]
    quantities: tuple[str, ...]
    sensors: str | None = None
    seeds_per_task: int | None = None
    score_sigmas: bool = False
    attitude: str | None = None
    source: str = "<study>"
    text: str = field(default="", repr=False)
    base_dir: Path = field(default=Path("."), repr=False)

    @property
    def seed_values(self) -> tuple[int, ...]:
        """Seed numbers of the study."""
        return tuple(range(self.first_seed, self.first_seed + self.seeds))

    def with_seeds(self, seeds: int) -> "Study":
        """The same study with ``seeds`` seeds (the CLI's ``--seeds``)."""
        if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
            raise ConfigError(self.source, "seeds", f"expected a positive integer, got {seeds!r}")
        if self.first_seed + seeds - 1 > MAX_SEED:
            raise ConfigError(self.source, "seeds", f"first_seed {self.first_seed} + {seeds} seeds goes beyond the "
                                                    f"largest seed {MAX_SEED}")
        return dataclasses.replace(self, seeds=seeds)

    @property
    def dims(self) -> tuple[str, ...]:
        """Dimensions of the result, outermost first."""
        return ("maneuver", *(a.name for a in self.axes), "example", "method", "seed")


@dataclass(frozen=True)
class Point:
    """One point of the grid: a maneuver, one value per axis, an example.

    Attributes
    ----------
    index : tuple of int
        Position along (maneuver, axes..., example) of the result.
    maneuver : str
        Label of the maneuver (the ``maneuver`` coordinate).
    example : int
    settings : dict
        Axis name -> coordinate value.
    suite : SensorSuite
        The base suite with this point's settings applied.
    key : str
        Content key: changes whenever the truth, the suite, the settings or the scored
        quantities change, so a stored chunk is never reused for something else.
    """

    index: tuple
    maneuver: str
    example: int
    settings: dict
    suite: object
    key: str


def _str_list(t: Table, name: str, default, kind=str) -> tuple:
    raw = t.get(name, list, default)
    for i, v in enumerate(raw):
        ok = isinstance(v, kind) and not (kind is int and isinstance(v, bool))
        if not ok:
            what = "an integer" if kind is int else "a string"
            raise ConfigError(t.source, f"{t.key(name)}[{i}]", f"expected {what}, got {v!r}")
    if not raw:
        raise ConfigError(t.source, t.key(name), "expected a non-empty array")
    if len(set(raw)) != len(raw):
        raise ConfigError(t.source, t.key(name), f"values must be distinct, got {raw!r}")
    return tuple(raw)


def _parse_axis(t: Table, used: set) -> Axis:
    from testbed.sensors.suite import CHANNEL_NAMES

    name = t.get("name", str)
    if not _NAME_RE.match(name):
        raise ConfigError(t.source, t.key("name"), f"expected an identifier (letters, digits, _), got {name!r}")
    from .store import ESTIMATE_VARIABLES, result_variable_names

    if name in _RESERVED or name in used or name in result_variable_names():
        if name in _RESERVED:
            why = "reserved for the result (a dimension)"
        elif name in used:
            why = "used by another axis"
        else:  # the coordinate would collide with the variable when the result is combined
            what = "a per-estimate" if name in ESTIMATE_VARIABLES else "a scored"
            why = f"reserved for the result ({what} variable of that name)"
        raise ConfigError(t.source, t.key("name"), f"{name!r} is {why}; choose another name")
    if t.has("sets"):
        sets_tab = t.table("sets")
        off = {}
        for label in sets_tab.data:
            chans = sets_tab.get(label, list)
            for i, c in enumerate(chans):
                if c not in CHANNEL_NAMES:
                    raise ConfigError(t.source, f"{sets_tab.key(label)}[{i}]",
                                      f"expected a channel of the flight-data contract, got {c!r}")
                if c in chans[:i]:
                    raise ConfigError(t.source, f"{sets_tab.key(label)}[{i}]",
                                      f"channel {c!r} is listed twice; expected each channel once")
            off[label] = tuple(chans)
        sets_tab.done()
        if not off:
            raise ConfigError(t.source, t.key("sets"), "expected at least one measurement set")
        t.done()
        return Axis(name=name, kind="sets", values=tuple(off), off=off, key=t.prefix)
    fld = t.get("field", str, choices=set(FIELDS))
    mode = t.get("mode", str, "set", choices={"set", "scale"})
    raw_channels = t.data.get("channels")
    if raw_channels == "all":
        t.get("channels", str)
        channels = None
    else:
        if not isinstance(raw_channels, list):
            t.get("channels", list)  # missing or wrong type: the standard message
        channels = _str_list(t, "channels", ...)
        for i, c in enumerate(channels):
            if c not in CHANNEL_NAMES:
                raise ConfigError(t.source, f"{t.key('channels')}[{i}]",
                                  f"expected a channel of the flight-data contract or \"all\", got {c!r}")
    units = t.get("units", str, None)
    if units is not None and (mode == "scale" or FIELDS[fld] != "unit"):
        raise ConfigError(t.source, t.key("units"),
                          f"a unit applies to set values of sigma, bias, drift or quantization; "
                          f"{fld} with mode {mode!r} is in {'1 (a factor)' if mode == 'scale' else FIELDS[fld]}")
    raw = t.get("values", list)
    values = []
    for i, v in enumerate(raw):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(t.source, f"{t.key('values')}[{i}]", f"expected a finite number, got {v!r}")
        values.append(float(v))
    if not values:
        raise ConfigError(t.source, t.key("values"), "expected a non-empty array of numbers")
    if len(set(values)) != len(values):
        raise ConfigError(t.source, t.key("values"), f"values must be distinct, got {raw!r}")
    t.done()
    return Axis(name=name, kind="field", values=tuple(values), channels=channels, field=fld, mode=mode,
                units=units, key=t.prefix)


def parse_study(data: dict, *, text: str = "", source: str = "<study>", base_dir: Path | None = None) -> Study:
    """A :class:`Study` from a parsed TOML table; every problem is a ConfigError."""
    from testbed.estimation.api import METHODS  # the registry, not a fixed list of names

    t = Table(data, source)
    base = Path(base_dir) if base_dir is not None else (Path(source).parent if source.endswith(".toml")
                                                       else Path("."))
    name = t.get("name", str, Path(source).stem if source.endswith(".toml") else "study")
    if not _NAME_RE.match(name.replace("-", "_")):
        raise ConfigError(source, "name", f"expected letters, digits, '-' and '_' only, got {name!r}")
    description = t.get("description", str, "")
    maneuvers = _str_list(t, "maneuvers", [DEFAULT_MANEUVER])
    labels = [maneuver_label(m) for m in maneuvers]
    if len(set(labels)) != len(labels):
        raise ConfigError(source, "maneuvers", f"two entries have the same name {labels!r}; the "
                                               "maneuver coordinate needs distinct file stems")
    examples = _str_list(t, "examples", [1], kind=int)
    for i, ex in enumerate(examples):
        if ex not in TABLE2_ROWS:
            raise ConfigError(source, f"examples[{i}]", f"expected a paper example 1..5, got {ex!r}")
    methods = _str_list(t, "methods", ["smack"])
    for i, m in enumerate(methods):
        if m not in METHODS:
            raise ConfigError(source, f"methods[{i}]", f"unknown method {m!r}; expected one of "
                                                       f"{list(METHODS)} (testbed.estimation.api.METHODS)")
    sensors = t.get("sensors", str, None)
    seeds = t.get("seeds", int, positive=True)
    first_seed = t.get("first_seed", int, 0, minimum=0)
    if first_seed + seeds - 1 > MAX_SEED:
        # the result stores seeds as int64 and the sensors' generator takes them as such
        raise ConfigError(source, "first_seed", f"{first_seed} + {seeds} seeds goes beyond the largest seed "
                                                f"{MAX_SEED} (2**63 - 1); expected a smaller first_seed")
    seeds_per_task = t.get("seeds_per_task", int, None, positive=True)
    default_q = tuple(dict.fromkeys(q for ex in examples for q in TABLE2_ROWS[ex]))
    quantities = _str_list(t, "quantities", list(default_q))
    for i, q in enumerate(quantities):
        if q not in QUANTITIES:
            raise ConfigError(source, f"quantities[{i}]", f"expected one of {list(QUANTITIES)}, got {q!r}")
    score_sigmas = t.get("score_sigmas", bool, False)
    from testbed.estimation.config import ATTITUDE_MODELS

    attitude = t.get("attitude", str, None, choices=ATTITUDE_MODELS)
    axes = []
    used: set = set()
    for tab in t.tables("axis"):
        ax = _parse_axis(tab, used)
        used.add(ax.name)
        axes.append(ax)
    t.done()
    return Study(name=name, description=description, maneuvers=maneuvers, examples=examples,
                 methods=methods, seeds=seeds, first_seed=first_seed, axes=tuple(axes),
                 quantities=quantities, sensors=sensors, seeds_per_task=seeds_per_task,
                 score_sigmas=score_sigmas, attitude=attitude, source=source, text=text, base_dir=base)


def load_study(path: str | Path) -> Study:
    """Read and validate a study file (ConfigError naming the file and key)."""
    data, text = load_toml(path)
    return parse_study(data, text=text, source=str(path), base_dir=Path(path).resolve().parent)


# --------------------------------------------------------------------------------------
# Grid
# --------------------------------------------------------------------------------------
def _resolve_path(study: Study, spec: str) -> str:
    """A relative file name in the study is relative to the study file's directory."""
    p = Path(spec)
    if not p.is_absolute() and (p.suffix in (".toml", ".nc")) and (study.base_dir / p).is_file():
        return str(study.base_dir / p)
    return spec


def base_suite(study: Study, example: int):
    """The sensor suite the settings of ``example`` start from."""
    from testbed.sensors.suite import SensorConfigError, load_suite

    spec = _resolve_path(study, study.sensors) if study.sensors else f"example{example}"
    try:
        return load_suite(spec)
    except SensorConfigError as exc:
        raise ConfigError(study.source, "sensors", str(exc)) from None


def _si_value(axis: Axis, channel: str, value: float, source: str) -> float:
    from testbed.errors import FlightDataError
    from testbed.io import VARIABLES
    from testbed.units import to_si

    if axis.mode == "scale" or FIELDS[axis.field] != "unit" or axis.units is None:
        return value
    dim = VARIABLES[channel].dimension
    try:
        return float(to_si(value, axis.units, dimension=dim, name=f"{axis.key}.units", source=source))
    except FlightDataError as exc:
        raise ConfigError(source, f"{axis.key}.units",
                          f"{axis.units!r} does not fit channel {channel!r} ({dim}): {exc}") from None


def apply_settings(suite, study: Study, settings: dict):
    """``suite`` with each axis's value of ``settings`` applied (a new SensorSuite).

    Raises ConfigError at the axis's key when a channel is absent from the suite or the
    sensor models refuse the changed value.
    """
    from testbed.sensors.suite import SensorConfigError

    channels = {ch.name: ch for ch in suite.channels}
    order = [ch.name for ch in suite.channels]
    for axis in study.axes:
        value = settings[axis.name]
        if axis.kind == "sets":
            for c in axis.off[value]:
                if c not in channels:
                    raise ConfigError(study.source, f"{axis.key}.sets.{value}",
                                      f"channel {c!r} is not in the sensors {suite.source}")
                channels.pop(c)
                order.remove(c)
            if not channels:
                raise ConfigError(study.source, f"{axis.key}.sets.{value}", "switches off every channel")
            continue
        targets = order if axis.channels is None else axis.channels
        for c in targets:
            if c not in channels:
                raise ConfigError(study.source, f"{axis.key}.channels",
                                  f"channel {c!r} is not in the sensors {suite.source} (it has "
                                  f"{', '.join(order)})")
            ch = channels[c]
            fld = axis.field
            if fld == "sigma" and ch.sigma_percent is not None:
                fld = "sigma_percent"  # a noise given as % of range scales/sets as such
            if axis.mode == "scale":
                old = getattr(ch, fld)
                if old is None:
                    raise ConfigError(study.source, f"{axis.key}.mode",
                                      f"channel {c!r} has no {fld} to scale (it samples every truth "
                                      "instant); use mode = \"set\"")
                if old == 0 and all(getattr(channels[o], fld, None) in (0, None) for o in targets if o in channels):
                    # every value would give the same suite: a sweep of identical points
                    raise ConfigError(study.source, f"{axis.key}.mode",
                                      f"the {fld} of {', '.join(targets)} is 0 in the sensors {suite.source}, so "
                                      "scaling it changes nothing; use mode = \"set\" with the values wanted")
                new = old * value
            else:
                new = _si_value(axis, c, value, study.source)
            try:
                channels[c] = dataclasses.replace(ch, **{fld: new})
            except SensorConfigError as exc:
                raise ConfigError(study.source, f"{axis.key}.values",
                                  f"{axis.name} = {value:g} is refused for channel {c!r}: {exc.problem}") from None
    desc = ", ".join(f"{k}={v}" for k, v in settings.items())
    return dataclasses.replace(suite, channels=tuple(channels[c] for c in order),
                               description=f"{suite.description} [study {study.name}: {desc}]".strip())


#: Package paths (relative to ``testbed/``) whose code cannot change a sweep's numbers: the
#: reports are made from the files afterwards.
_PRESENTATION_CODE = ("report/", "study/report.py")


#: The largest seed number (the result's ``seed`` coordinate is int64).
MAX_SEED = 2 ** 63 - 1


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """Content key of the code that makes a sweep's numbers: the testbed package's Python
    source (all but the reports) and the versions of the numerical libraries under it.

    Part of every point key, so a sweep resumed after the code changed (an upgrade, an
    edit) recomputes instead of mixing estimates of two codes in one result; a worker of an
    external cluster whose code differs from the client's is refused
    (:func:`testbed.study.engine.run_study`)."""
    import jsbsim
    import numpy
    import scipy

    import testbed

    root = Path(testbed.__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel.startswith(_PRESENTATION_CODE):
            continue
        h.update(rel.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(f"numpy {numpy.__version__} scipy {scipy.__version__} jsbsim {jsbsim.__version__}".encode())
    return h.hexdigest()[:16]


def _suite_fingerprint(suite) -> str:
    """Content of a suite as JSON text (what the sensor models see)."""
    chans = []
    for ch in suite.channels:
        d = {f.name: getattr(ch, f.name) for f in dataclasses.fields(ch) if f.compare}
        chans.append(d)
    site = {f.name: getattr(suite.site, f.name) for f in dataclasses.fields(suite.site) if f.compare}
    return json.dumps({"channels": chans, "site": site, "example": suite.example}, sort_keys=True, default=repr)


def expand(study: Study, truth_keys: dict[str, str]) -> list[Point]:
    """Every point of the grid, outermost dimension first.

    Parameters
    ----------
    study : Study
    truth_keys : dict
        Maneuver label -> content key of its truth (from :func:`testbed.study.tasks.resolve_truth`).
    """
    bases = {ex: base_suite(study, ex) for ex in study.examples}
    points = []
    axis_ranges = [range(len(a.values)) for a in study.axes]
    for im, man in enumerate(study.maneuvers):
        label = maneuver_label(man)
        for combo in itertools.product(*axis_ranges):
            settings = {a.name: a.values[i] for a, i in zip(study.axes, combo)}
            for ie, ex in enumerate(study.examples):
                suite = apply_settings(bases[ex], study, settings)
                h = hashlib.sha256()
                content = {"truth": truth_keys[label], "example": ex, "quantities": list(study.quantities),
                           "axes": [a.canonical() for a in study.axes], "settings": settings,
                           "code": code_fingerprint()}
                if study.score_sigmas:  # (absent otherwise: the chunks of earlier sweeps keep their keys)
                    content["score_sigmas"] = True
                if study.attitude is not None:
                    content["attitude"] = study.attitude
                h.update(json.dumps(content, sort_keys=True, default=repr).encode())
                h.update(_suite_fingerprint(suite).encode())
                points.append(Point(index=(im, *combo, ie), maneuver=label, example=ex,
                                    settings=settings, suite=suite, key=h.hexdigest()[:20]))
    return points


def maneuver_label(spec: str) -> str:
    """Coordinate label of a maneuver entry: the shipped name or the file's stem."""
    return Path(spec).stem if spec.endswith((".toml", ".nc")) else spec
