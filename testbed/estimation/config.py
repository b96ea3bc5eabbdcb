"""Estimation configuration: what is fitted, what is known, what is estimated, and how.

An estimation file (TOML) states, for any measurement set::

    attitude = "euler"            # or "quaternion"
    method = "smack"              # or "ekf-rts", "iekf-rts" (a key of api.METHODS)
    earth_model = "auto"          # specific force: "auto" (round, rotating Earth when the
                                  # file has origin_lat), "round" (require it), "flat" (paper)

    [channels]
    fit = ["ax", "ay", "az", "p", "q", "r", "tas", "alpha", "beta", "range", "bearing", "h"]
    known_inputs = ["wind_n", "wind_e", "wind_d"]   # measured winds taken as known

    [parameters]                  # constant instrument errors appended to the state
    bias = ["alpha", "beta"]
    scale_factor = ["tas"]
    delay = []

    [forcing]                     # Q: spectral density of each unknown forcing function
    attitude = 1e-6               # (rad s-3)^2 s, all three Euler axes (or phi = ..., ...)
    position = 1e-2               # (m s-3)^2 s, north, east, h (or north = ...)
    wind = 1e-2                   # (m s-2)^2 s, wind_n, wind_e, wind_d (or wind_n = ...)

    [prior]                       # P0: a-priori 1-sigma of initial states; absent = none
    sigma = { psi = 0.5 }
    mean = { psi = 0.0 }

    [measurement_sigma]           # 1-sigma of a channel, SI: overrides the file's `sigma`
    tas = 0.5

    [geometry]                    # sensor positions from the c.g., body axes, m (x fwd, y right, z down);
    air_data_position = [8.0, 0.0, 0.0]       # absent: the file's `sensor_location`, else the c.g.
    accelerometer_position = [0.0, 0.0, 0.0]

    [stopping]
    max_iterations = 50
    rel_tol = 1e-9                # stop when J' falls by less than rel_tol * J'

All values SI. Errors are :class:`EstimationConfigError` naming the file and the key.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from testbed.config import ConfigError, Table, load_toml

from .measurement import CHANNELS
from .state_models import ATTITUDE_AXES, POSITION_AXES, WIND_STATES

__all__ = ["EstimationConfigError", "EstimationConfig", "load_config", "config_from_dict",
           "config_to_toml", "DEFAULT_FORCING", "DEFAULT_FORCING_PROVENANCE"]

#: Default forcing weights (spectral densities) per chain head, from the Q rule of
#: docs/estimation.md (maximum marginal likelihood, :func:`.tuning.tune_forcing`) on the
#: unscored JSBSim tuning flight; provenance in :data:`DEFAULT_FORCING_PROVENANCE`.
DEFAULT_FORCING = {
    "phi": 3.1e-5, "theta": 1.4e-7, "psi": 2.7e-7,      # (rad s-3)^2 s
    "north": 3.3e-2, "east": 3.3e-2, "h": 2.2e-2,       # (m s-3)^2 s
    "wind_n": 2.4e-2, "wind_e": 2.4e-2, "wind_d": 3.6e-2,  # (m s-2)^2 s
}
#: Where :data:`DEFAULT_FORCING` came from (re-run the rule when the model changes).
DEFAULT_FORCING_PROVENANCE = {
    "rule": "maximum marginal likelihood (Laplace) of the linearized smoother over log10 q, "
            "testbed.estimation.tuning.tune_forcing, groups ISOTROPIC_GROUPS (north=east, "
            "wind_n=wind_e), Nelder-Mead to convergence (restarted once from its result), "
            "values rounded to 2 digits",
    "date": "2026-12-14",
    "maneuver": "maneuvers/tuning_turn.toml (737, rising 150-deg left turn, 25 deg bank, two "
                "1-cos gusts: 1.0 m/s down at 70 s over 12 s and 2.2 m/s up at 118 s over 14 s; "
                "other site/wind/gusts than the scored rising_turn_180; never scored)",
    "sensors": "preset example1 (all chains observed: Euler angles, accelerations, radar, air data)",
    "seeds": (1000, 1001),
    "earth_model": "auto (round, rotating Earth)",
    "nll": 4493.24,  # at the rounded values (4493.21 at the optimum)
    "previous": "tuning flight with the 70-s gust only: wind_d 3.0e-5, wind_n=wind_e 1.7e-2, "
                "phi 3.3e-5, theta 2.1e-7, psi 2.9e-7 (nll 4473.02)",
}
KNOWN_INPUTS = frozenset(WIND_STATES)
METHOD_NAMES = ("smack", "ekf-rts", "iekf-rts")


def _method_names() -> tuple:
    """The methods an estimation file may name: the built-in ones and any registered in
    :data:`testbed.estimation.api.METHODS` (a function added there was accepted by
    ``estimate(method=...)`` and refused in a file)."""
    from .api import METHODS

    return tuple(dict.fromkeys(METHOD_NAMES + tuple(METHODS)))
ATTITUDE_MODELS = ("euler", "quaternion")
EARTH_MODELS = ("auto", "round", "flat")


class EstimationConfigError(ConfigError):
    """An estimation configuration (file or dict) is wrong; names the source and the key."""


@dataclass(frozen=True)
class EstimationConfig:
    """Everything that defines one estimation problem besides the measurements.

    Attributes
    ----------
    fit : tuple of str
        Channels fitted in the least-squares cost (contract names).
    known_inputs : tuple of str
        Channels taken as known inputs (the winds); winds not known are estimated states.
    bias, scale_factor, delay : tuple of str
        Channels whose constant bias / scale factor / time delay is estimated. A delayed
        channel's sample at ``t_k`` is the true reading at ``t_k - tau``,
        ``z(t_k) = y(t_k - tau)`` (``tau > 0``: a lag), the sensor models' convention.
    forcing : dict
        Spectral density of the forcing of each chain head (``phi`` ... ``wind_d``).
    attitude : {"euler", "quaternion"}
    method : str
        A key of :data:`testbed.estimation.api.METHODS` ("smack", "ekf-rts", "iekf-rts", or one
        registered there).
    prior_sigma, prior_mean : dict
        A-priori 1-sigma and mean of initial states / parameters (P0); a state not named
        has zero a-priori information (P0^-1 = 0).
    measurement_sigma : dict
        1-sigma of channels, overriding the file variable's ``sigma`` attribute (or standing
        in where it has none). [SI]
    air_data_position, accelerometer_position : tuple of 3 float or None
        Sensor positions from the c.g., body axes. [m] None: not stated; the estimate
        then takes the measurement file's ``sensor_location`` of the fitted channels, or
        the c.g. (``problem.resolve_geometry``).
    forcing_dof : float or None
        Degrees of freedom of the Student-t (heavy-tailed) forcing functions, estimated by EM
        (:mod:`.robust`); None: the Gaussian forcing of Eq. 9 (``[forcing_model]`` table).
    max_iterations : int
    rel_tol : float
    earth_model : {"auto", "round", "flat"}
        Specific-force model: "flat" is the paper's ``f = L (a - [0, 0, g])`` with the file's
        ``gravity``; "round" adds the Coriolis term, the tilt of the local vertical and
        normal gravity at the site (needs the file's ``origin_lat``); "auto" is "round" when
        the file has ``origin_lat``, else "flat".
    example : int
        Paper example number, or -1.
    estimated : tuple of str
        Quantities the configuration is meant to estimate (reporting only).
    source : str
        Where the configuration came from (file path or ``"--example N"``).
    """

    fit: tuple
    known_inputs: tuple = ()
    bias: tuple = ()
    scale_factor: tuple = ()
    delay: tuple = ()
    forcing: dict = field(default_factory=lambda: dict(DEFAULT_FORCING))
    attitude: str = "euler"
    method: str = "smack"
    prior_sigma: dict = field(default_factory=dict)
    prior_mean: dict = field(default_factory=dict)
    measurement_sigma: dict = field(default_factory=dict)
    air_data_position: tuple | None = None
    accelerometer_position: tuple | None = None
    forcing_dof: float | None = None
    max_iterations: int = 50
    rel_tol: float = 1e-9
    earth_model: str = "auto"
    example: int = -1
    estimated: tuple = ()
    source: str = "<config>"

    @property
    def winds_known(self) -> bool:
        return set(WIND_STATES) <= set(self.known_inputs)

    @property
    def parameter_names(self) -> list:
        return ([f"{c}_bias" for c in self.bias] + [f"{c}_scale_factor" for c in self.scale_factor]
                + [f"{c}_delay" for c in self.delay])

    def with_(self, **kw) -> "EstimationConfig":
        return replace(self, **kw)


def _names(t: Table, key: str, allowed, default=(), fitted=False):
    raw = t.get(key, list, list(default))
    for i, v in enumerate(raw):
        if fitted and isinstance(v, str) and v in CHANNELS and v not in allowed:
            raise EstimationConfigError(t.source, f"{t.key(key)}[{i}]", (
                f"{v!r} is not in channels.fit: an instrument error is estimated only for a fitted channel "
                f"(fitted: {sorted(allowed)})"))
        if not isinstance(v, str) or v not in allowed:
            raise EstimationConfigError(t.source, f"{t.key(key)}[{i}]",
                                        f"expected one of {sorted(allowed)}, got {v!r}")
    if len(set(raw)) != len(raw):
        raise EstimationConfigError(t.source, t.key(key), f"duplicate entries in {raw}")
    return tuple(raw)


def _vec3(t: Table, key: str):
    if key not in t.data:
        return None                      # not stated: the measurement file's sensor_location, else the c.g.
    raw = t.get(key, list, [0.0, 0.0, 0.0])
    if len(raw) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                for v in raw):
        raise EstimationConfigError(t.source, t.key(key), f"expected 3 finite numbers [x, y, z] in m, got {raw!r}")
    return tuple(float(v) for v in raw)


#: Name suffixes of the constant parameters appended to the states (``alpha_bias``, ...).
PARAMETER_SUFFIXES = ("_bias", "_scale_factor", "_delay")


def is_parameter(name: str) -> bool:
    """Whether a state name is a constant parameter (a bias, scale factor or delay)."""
    return str(name).endswith(PARAMETER_SUFFIXES)


def _float_map(t: Table, allowed, positive=True):
    out = {}
    for k in list(t.data):
        if k not in allowed:
            for kind, listed in (("_bias", "bias"), ("_scale_factor", "scale_factor"), ("_delay", "delay")):
                if str(k).endswith(kind) and str(k)[:-len(kind)] in CHANNELS:
                    raise EstimationConfigError(t.source, t.key(k), (
                        f"{k} is not estimated: a-priori information is for estimated states and parameters; "
                        f"list {str(k)[:-len(kind)]!r} in parameters.{listed} to estimate it"))
            raise EstimationConfigError(t.source, t.key(k), f"unknown name; expected one of {sorted(allowed)}")
        out[k] = t.get(k, float, positive=positive)
    t.done()
    return out


def forcing_overrides(fo: Table) -> dict:
    """The forcing weights a ``[forcing]`` table sets: groups (``attitude``, ``position``,
    ``wind``) first, then single chain heads (``phi`` ... ``wind_d``), which override them;
    positive, finite numbers; any other key is refused. Also the ``[estimation.forcing]``
    table of a maneuver file."""
    forcing = {}
    groups = {"attitude": ATTITUDE_AXES, "position": POSITION_AXES, "wind": WIND_STATES}
    for gname, heads in groups.items():
        if fo.has(gname):
            v = fo.get(gname, float, positive=True)
            forcing.update({h: v for h in heads})
    for h in DEFAULT_FORCING:
        if fo.has(h):
            forcing[h] = fo.get(h, float, positive=True)
    fo.done()
    return forcing


def config_from_dict(data: dict, source: str = "<config>") -> EstimationConfig:
    """Validate a parsed TOML table into an :class:`EstimationConfig`."""
    try:
        top = Table(data, source)
        attitude = top.get("attitude", str, "euler", choices=ATTITUDE_MODELS)
        method = top.get("method", str, "smack", choices=_method_names())
        example = top.get("example", int, -1)
        if example != -1 and not 1 <= example <= 5:
            raise EstimationConfigError(source, "example", f"expected a paper example 1..5 (or -1: none), "
                                        f"got {example}")
        earth_model = top.get("earth_model", str, "auto", choices=EARTH_MODELS)
        ch = top.table("channels")
        fit = _names(ch, "fit", CHANNELS)
        known = _names(ch, "known_inputs", KNOWN_INPUTS)
        estimated = _names(ch, "estimated", set(CHANNELS) | set(KNOWN_INPUTS))
        ch.done()
        if not fit:
            raise EstimationConfigError(source, "channels.fit", "expected at least one channel to fit")
        if known and set(known) != KNOWN_INPUTS:
            raise EstimationConfigError(source, "channels.known_inputs",
                                        f"winds are known as a set: expected all of {sorted(KNOWN_INPUTS)}")
        both = set(fit) & set(known)
        if both:
            raise EstimationConfigError(source, "channels.known_inputs",
                                        f"{sorted(both)} both fitted and known inputs")
        par = top.table("parameters", {})
        bias = _names(par, "bias", fit, fitted=True)
        scale = _names(par, "scale_factor", fit, fitted=True)
        delay = _names(par, "delay", fit, fitted=True)
        par.done()
        forcing = {**DEFAULT_FORCING, **forcing_overrides(top.table("forcing", {}))}
        forcing_dof = _forcing_model(top.table("forcing_model", {}), attitude, method)
        pr = top.table("prior", {})
        allowed_prior = set(ATTITUDE_AXES) | {f"{a}_dot" for a in ATTITUDE_AXES + POSITION_AXES} \
            | {f"{a}_ddot" for a in ATTITUDE_AXES + POSITION_AXES} | set(POSITION_AXES) | set(WIND_STATES) \
            | {f"{c}_bias" for c in bias} | {f"{c}_scale_factor" for c in scale} | {f"{c}_delay" for c in delay}
        prior_sigma = _float_map(pr.table("sigma", {}), allowed_prior)
        prior_mean = _float_map(pr.table("mean", {}), allowed_prior, positive=False)
        pr.done()
        ms_tab = top.table("measurement_sigma", {})
        for k in ms_tab.data:
            if k in CHANNELS and k not in fit and k not in known:
                # a sigma of a channel the fit does not use weighs nothing: most likely a typo
                raise EstimationConfigError(ms_tab.source, ms_tab.key(k), (
                    f"{k!r} is neither fitted nor a known input, so its sigma would weigh nothing; fitted: "
                    f"{list(fit)}" + (f", known inputs: {list(known)}" if known else "")))
        ms = _float_map(ms_tab, CHANNELS)
        geo = top.table("geometry", {})
        r_air = _vec3(geo, "air_data_position")
        r_acc = _vec3(geo, "accelerometer_position")
        geo.done()
        st = top.table("stopping", {})
        max_it = st.get("max_iterations", int, 50, minimum=1)
        rel_tol = st.get("rel_tol", float, 1e-9, positive=True)
        st.done()
        top.done()
    except EstimationConfigError:
        raise
    except ConfigError as exc:
        raise EstimationConfigError(exc.source, exc.key, exc.problem) from None
    return EstimationConfig(fit=fit, known_inputs=known, bias=bias, scale_factor=scale, delay=delay,
                            forcing=forcing, attitude=attitude, method=method,
                            prior_sigma=prior_sigma, prior_mean=prior_mean, measurement_sigma=ms,
                            air_data_position=r_air, accelerometer_position=r_acc,
                            max_iterations=max_it, rel_tol=rel_tol, example=example, earth_model=earth_model,
                            estimated=estimated, source=str(source), forcing_dof=forcing_dof)


#: Forcing-function distributions of the ``[forcing_model]`` table.
FORCING_DISTRIBUTIONS = ("gaussian", "student-t")


def _forcing_model(t: Table, attitude: str, method: str):
    """``forcing_dof`` of a ``[forcing_model]`` table: ``distribution = "gaussian"`` (Eq. 9,
    the default) or ``"student-t"`` with ``dof`` (> 0; default :data:`.robust.DEFAULT_DOF`)."""
    from .robust import DEFAULT_DOF

    dist = t.get("distribution", str, "gaussian", choices=FORCING_DISTRIBUTIONS)
    if dist == "gaussian":
        if t.has("dof"):
            raise EstimationConfigError(t.source, t.key("dof"), 'degrees of freedom are for distribution = '
                                        '"student-t"; the Gaussian forcing has none')
        t.done()
        return None
    dof = t.get("dof", float, DEFAULT_DOF, positive=True)
    t.done()
    if attitude != "euler" or method != "smack":
        raise EstimationConfigError(t.source, t.key("distribution"), (
            'the Student-t forcing is estimated with method = "smack" and attitude = "euler"; got '
            f"method = {method!r}, attitude = {attitude!r}"))
    return float(dof)


def load_config(path: str | Path) -> EstimationConfig:
    """Read and validate an estimation TOML file."""
    try:
        data, _ = load_toml(path)
    except ConfigError as exc:
        raise EstimationConfigError(exc.source, exc.key, exc.problem) from None
    return config_from_dict(data, str(path))


def _toml_value(v):
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def config_to_toml(cfg: EstimationConfig) -> str:
    """The configuration as TOML text that :func:`load_config` reads back to the same value."""
    lines = [f"attitude = {_toml_value(cfg.attitude)}", f"method = {_toml_value(cfg.method)}",
             f"example = {cfg.example}", f"earth_model = {_toml_value(cfg.earth_model)}", "", "[channels]", f"fit = {_toml_value(list(cfg.fit))}",
             f"known_inputs = {_toml_value(list(cfg.known_inputs))}",
             f"estimated = {_toml_value(list(cfg.estimated))}", "", "[parameters]",
             f"bias = {_toml_value(list(cfg.bias))}", f"scale_factor = {_toml_value(list(cfg.scale_factor))}",
             f"delay = {_toml_value(list(cfg.delay))}", "", "[forcing]"]
    lines += [f"{k} = {float(v)!r}" for k, v in cfg.forcing.items()]
    if cfg.forcing_dof is not None:
        lines += ["", "[forcing_model]", 'distribution = "student-t"', f"dof = {float(cfg.forcing_dof)!r}"]
    lines += ["", "[prior]", f"sigma = {_toml_value(cfg.prior_sigma)}", f"mean = {_toml_value(cfg.prior_mean)}",
              "", "[measurement_sigma]"]
    lines += [f"{k} = {float(v)!r}" for k, v in cfg.measurement_sigma.items()]
    lines += ["", "[geometry]"] + [f"{k} = {_toml_value(list(v))}" for k, v in (
        ("air_data_position", cfg.air_data_position), ("accelerometer_position", cfg.accelerometer_position))
        if v is not None]
    lines += ["", "[stopping]", f"max_iterations = {cfg.max_iterations}", f"rel_tol = {float(cfg.rel_tol)!r}", ""]
    return "\n".join(lines)
