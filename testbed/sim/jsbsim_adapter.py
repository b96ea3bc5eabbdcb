"""The one place that speaks JSBSim: property names, feet, knots, slugs and pounds.

Everything that crosses this module's boundary is SI (m, s, rad, kg) and the Earth frames
JSBSim itself uses (geodetic position, local NED at the aircraft).  The conversion of
those to the contract's flat frame is done in :mod:`testbed.sim.fly` with
:mod:`testbed.frames`.
"""
from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import jsbsim

FOOT = 0.3048  # m, exact
KNOT = 1852.0 / 3600.0  # m s-1, exact
POUND_FORCE = 4.4482216152605  # N, exact
SLUG = 14.593902937206364  # kg (lbf s^2 / ft)

JSBSIM_VERSION = jsbsim.__version__

# Turbulence models of FGWinds, by the names a maneuver file uses.
TURBULENCE_TYPES = {"none": 0, "milspec": 3, "tustin": 4}

# State read every recorded step: name -> (property, factor to SI).
_STATE = {
    "lat": ("position/lat-geod-rad", 1.0),
    "lon": ("position/long-gc-rad", 1.0),
    "alt": ("position/geod-alt-ft", FOOT),
    "v_north": ("velocities/v-north-fps", FOOT),
    "v_east": ("velocities/v-east-fps", FOOT),
    "v_down": ("velocities/v-down-fps", FOOT),
    "phi": ("attitude/phi-rad", 1.0),
    "theta": ("attitude/theta-rad", 1.0),
    "psi": ("attitude/psi-rad", 1.0),
    # body rates relative to the Earth (the contract's flat frame is Earth-fixed)
    "p": ("velocities/p-rad_sec", 1.0),
    "q": ("velocities/q-rad_sec", 1.0),
    "r": ("velocities/r-rad_sec", 1.0),
    # body rates relative to inertial space (what a rate gyro reads)
    "p_inertial": ("velocities/pi-rad_sec", 1.0),
    "q_inertial": ("velocities/qi-rad_sec", 1.0),
    "r_inertial": ("velocities/ri-rad_sec", 1.0),
    "fx_total": ("forces/fbx-total-lbs", POUND_FORCE),
    "fy_total": ("forces/fby-total-lbs", POUND_FORCE),
    "fz_total": ("forces/fbz-total-lbs", POUND_FORCE),
    "fx_weight": ("forces/fbx-weight-lbs", POUND_FORCE),
    "fy_weight": ("forces/fby-weight-lbs", POUND_FORCE),
    "fz_weight": ("forces/fbz-weight-lbs", POUND_FORCE),
    "mass": ("inertia/mass-slugs", SLUG),
    "gravity": ("accelerations/gravity-ft_sec2", FOOT),
    "tas": ("velocities/vt-fps", FOOT),
    "alpha": ("aero/alpha-rad", 1.0),
    "beta": ("aero/beta-rad", 1.0),
    "wind_north": ("atmosphere/total-wind-north-fps", FOOT),
    "wind_east": ("atmosphere/total-wind-east-fps", FOOT),
    "wind_down": ("atmosphere/total-wind-down-fps", FOOT),
    "h_agl": ("position/h-agl-ft", FOOT),
    "qbar": ("aero/qbar-psf", POUND_FORCE / FOOT**2),
    "time": ("simulation/sim-time-sec", 1.0),
    "throttle": ("fcs/throttle-pos-norm", 1.0),
    "aileron": ("fcs/aileron-cmd-norm", 1.0),
    "elevator": ("fcs/elevator-cmd-norm", 1.0),
    "rudder": ("fcs/rudder-cmd-norm", 1.0),
}
STATE_NAMES = tuple(_STATE)

_CONTROLS = {
    "aileron": "fcs/aileron-cmd-norm",
    "elevator": "fcs/elevator-cmd-norm",
    "rudder": "fcs/rudder-cmd-norm",
}


class JSBSimError(RuntimeError):
    """JSBSim refused a model, an initial condition or a trim."""


@dataclass(frozen=True)
class InitialCondition:
    """Initial state handed to JSBSim, SI.

    lat, lon : float  Geodetic latitude and longitude. [rad]
    alt : float  Geodetic altitude. [m]
    tas : float  True airspeed. [m s-1]
    heading : float  True heading psi. [rad]
    flight_path : float  Flight-path angle gamma, up positive. [rad]
    wind_ned : tuple  Steady wind at t = 0 in local NED. [m s-1]
    """

    lat: float
    lon: float
    alt: float
    tas: float
    heading: float
    flight_path: float = 0.0
    wind_ned: tuple = (0.0, 0.0, 0.0)


# <input port=...> opens listening sockets; <output name=... type=...> (with attributes,
# unlike the FCS components' plain <output>) writes files or sends UDP.
_NETWORK_IO = re.compile(r"<(input|output)\s+[^>]*?(/>|>.*?</\1>)", re.S)


def _without_network_input(aircraft: str) -> Path | None:
    """A copy of a stock aircraft whose ``<input port=...>`` and ``<output ...>`` are removed.

    Some stock models (the 737 among them) open TCP/UDP listening sockets when loaded;
    others (the C172x) write CSV files beside JSBSim.  A testbed process must not listen
    on the network nor write outside its output, and parallel workers would fight over
    the port, so such a model is loaded from a copy without them (made once per
    JSBSim version in the cache directory; returns its parent folder, or None when the
    stock model has no such element).
    """
    stock = Path(jsbsim.get_default_root_dir()) / "aircraft" / aircraft
    xml = stock / f"{aircraft}.xml"
    text = xml.read_text(encoding="utf-8", errors="replace")
    if not _NETWORK_IO.search(text):
        return None
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "testbed" / "aircraft" / JSBSIM_VERSION
    target = base / aircraft
    if not (target / f"{aircraft}.xml").is_file():
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=base, prefix=f".{aircraft}-"))
        shutil.copytree(stock, tmp, dirs_exist_ok=True)
        (tmp / f"{aircraft}.xml").write_text(_NETWORK_IO.sub("", text), encoding="utf-8")
        try:
            os.replace(tmp, target)  # atomic: concurrent workers either win or find it done
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
    return base


def _quiet_jsbsim():
    # JSBSim prints its banner to stdout; silence it at the source.
    jsbsim.FGJSBBase().debug_lvl = 0


class FlightModel:
    """A JSBSim aircraft with SI accessors.  Not picklable (neither is FGFDMExec)."""

    def __init__(self, aircraft: str, aircraft_dir: str | os.PathLike | None = None,
                 dt: float = 1.0 / 120.0):
        _quiet_jsbsim()
        root = jsbsim.get_default_root_dir()
        self.fdm = jsbsim.FGFDMExec(root)
        self.fdm.set_debug_level(0)
        if aircraft_dir is None:
            aircraft_dir = _without_network_input(aircraft)
        if aircraft_dir is not None:
            # an aircraft of the testbed's own: JSBSim looks for <dir>/<name>/<name>.xml
            self.fdm.set_aircraft_path(str(Path(aircraft_dir)))
            self.fdm.set_engine_path(str(Path(root) / "engine"))
            self.fdm.set_systems_path(str(Path(root) / "systems"))
        if not self.fdm.load_model(aircraft):
            raise JSBSimError(f"JSBSim could not load aircraft model {aircraft!r}")
        self.aircraft = aircraft
        self.fdm.set_dt(dt)
        self.dt = dt
        pm = self.fdm.get_property_manager()
        missing = [p for p, _ in _STATE.values() if not pm.hasNode(p)]
        if missing:
            raise JSBSimError(f"aircraft {aircraft!r} lacks JSBSim properties {missing}")
        self._nodes = [(pm.get_node(p), f) for p, f in _STATE.values()]
        self._controls = {k: pm.get_node(p) for k, p in _CONTROLS.items()}
        self._n_engines = int(self.fdm.get_propulsion().get_num_engines())
        self._throttle = [pm.get_node(f"fcs/throttle-cmd-norm[{i}]", True) for i in range(self._n_engines)]
        self._wind = [pm.get_node(p) for p in ("atmosphere/wind-north-fps", "atmosphere/wind-east-fps",
                                               "atmosphere/wind-down-fps")]

    @staticmethod
    def available(aircraft: str, aircraft_dir: str | os.PathLike | None = None) -> bool:
        """True if JSBSim's own aircraft folder (or ``aircraft_dir``) holds ``aircraft``."""
        base = Path(aircraft_dir) if aircraft_dir is not None else Path(jsbsim.get_default_root_dir()) / "aircraft"
        return (base / aircraft / f"{aircraft}.xml").is_file()

    # -- set-up ----------------------------------------------------------------------------
    def initialise_trimmed(self, ic: InitialCondition) -> None:
        """Start trimmed (longitudinal trim, JSBSim mode 1), wings level, in the wind.

        JSBSim's trim runs the initial condition again and so zeroes the wind, and its
        initial condition does not crab into a wind given through the atmosphere.  So the
        aircraft is trimmed in still air first; then it is re-initialised with the same
        attitude and AIR-relative velocity, its ground velocity shifted by the wind, and the
        trimmed controls restored: t = 0 starts in trim with no sideslip transient.
        Raises JSBSimError when JSBSim refuses the condition or the trim fails.
        """
        f = self.fdm
        f["ic/lat-geod-rad"] = ic.lat
        f["ic/long-gc-rad"] = ic.lon
        f["ic/h-sl-ft"] = ic.alt / FOOT
        f["ic/psi-true-rad"] = ic.heading
        # airspeed before the flight-path angle: JSBSim's ic/vt-fps resets gamma to level
        # (a helper's 5 deg initial climb started level, without a word)
        f["ic/vt-fps"] = ic.tas / FOOT
        f["ic/gamma-rad"] = ic.flight_path
        self.set_wind_ned(0.0, 0.0, 0.0)
        if not f.run_ic():
            raise JSBSimError("JSBSim rejected the initial condition")
        f["propulsion/set-running"] = -1
        try:
            f.do_trim(1)
        except Exception as exc:  # jsbsim.TrimFailureError and friends
            raise JSBSimError(f"JSBSim trim failed: {exc}") from exc
        keep = ["fcs/pitch-trim-cmd-norm", "fcs/elevator-cmd-norm", "fcs/aileron-cmd-norm",
                "fcs/rudder-cmd-norm", "fcs/roll-trim-cmd-norm", "fcs/yaw-trim-cmd-norm"]
        keep += [f"fcs/throttle-cmd-norm[{i}]" for i in range(self._n_engines)]
        controls = {k: f[k] for k in keep}
        attitude = (f["attitude/phi-rad"], f["attitude/theta-rad"], f["attitude/psi-rad"])
        v_air = (f["velocities/v-north-fps"], f["velocities/v-east-fps"], f["velocities/v-down-fps"])
        w = [x / FOOT for x in ic.wind_ned]
        f["ic/phi-rad"], f["ic/theta-rad"], f["ic/psi-true-rad"] = attitude
        f["ic/vn-fps"], f["ic/ve-fps"], f["ic/vd-fps"] = (v_air[0] + w[0], v_air[1] + w[1], v_air[2] + w[2])
        f["ic/p-rad_sec"] = f["ic/q-rad_sec"] = f["ic/r-rad_sec"] = 0.0
        if not f.run_ic():
            raise JSBSimError("JSBSim rejected the initial condition in wind")
        for k, v in controls.items():
            f[k] = v
        self.set_wind_ned(*ic.wind_ned)
        # JSBSim's derived air data are computed from the wind only when a step runs: one
        # step in trim makes the first recorded state consistent (t = 0 is after it).
        self.step()

    def set_turbulence(self, model: str, severity: int, wind_at_20ft: float, seed: int) -> None:
        """JSBSim's MIL-F-8785C / Tustin turbulence with its own random seed.

        severity : int  Probability-of-exceedance index 1..7 of MIL-F-8785C. []
        wind_at_20ft : float  Wind speed at 20 ft AGL (sets low-altitude intensity). [m s-1]
        """
        f = self.fdm
        f["atmosphere/randomseed"] = int(seed)
        f["simulation/randomseed"] = int(seed)
        f["atmosphere/turb-type"] = TURBULENCE_TYPES[model]
        if model != "none":
            f["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = wind_at_20ft / FOOT
            f["atmosphere/turbulence/milspec/severity"] = int(severity)

    # -- every step ----------------------------------------------------------------------
    def set_wind_ned(self, north: float, east: float, down: float) -> None:
        """Steady (scripted) wind in local NED, SI; turbulence is added by JSBSim."""
        for node, v in zip(self._wind, (north, east, down)):
            node.set_double_value(v / FOOT)

    def set_controls(self, roll: float, pitch: float, yaw: float, throttle: float) -> None:
        """Pilot commands as normalised efforts, each positive toward a positive body rate.

        roll, pitch, yaw : float  -1..1; positive gives positive p, q, r respectively. []
        throttle : float  0..1 on every engine. []

        JSBSim's stock models share one sign convention (measured on the 737, MD-11, F-16
        and C172x: aileron + gives p +, elevator + gives q -, rudder + gives r -), mapped here.
        """
        self._controls["aileron"].set_double_value(roll)
        self._controls["elevator"].set_double_value(-pitch)
        self._controls["rudder"].set_double_value(-yaw)
        for node in self._throttle:
            node.set_double_value(throttle)

    def controls(self) -> dict:
        """Current commands, including JSBSim's pitch trim after a trim."""
        f = self.fdm
        return {"aileron": f["fcs/aileron-cmd-norm"], "elevator": f["fcs/elevator-cmd-norm"],
                "rudder": f["fcs/rudder-cmd-norm"], "pitch_trim": f["fcs/pitch-trim-cmd-norm"],
                "throttle": self._throttle[0].get_double_value() if self._throttle else 0.0}

    def step(self) -> None:
        if not self.fdm.run():
            raise JSBSimError("JSBSim stopped the run")

    def state(self) -> np.ndarray:
        """The state vector named by :data:`STATE_NAMES`, SI."""
        return np.array([n.get_double_value() * f for n, f in self._nodes])

    def reader(self, names) -> "callable":
        """A function returning a dict of the named state values (SI): cheap per call."""
        nodes = [(name, *self._nodes[STATE_NAMES.index(name)]) for name in names]

        def read() -> dict:
            return {name: node.get_double_value() * factor for name, node, factor in nodes}

        return read

    def state_into(self, out: np.ndarray) -> None:
        """Fill ``out`` (shape (len(STATE_NAMES),)) with the state, SI, without allocating."""
        for i, (n, f) in enumerate(self._nodes):
            out[i] = n.get_double_value() * f


def stock_aircraft() -> list[str]:
    """Names of the aircraft shipped with the installed JSBSim."""
    base = Path(jsbsim.get_default_root_dir()) / "aircraft"
    return sorted(p.name for p in base.iterdir() if (p / f"{p.name}.xml").is_file())
