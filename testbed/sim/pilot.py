"""The closed-loop pilot: bank/heading, climb/flight-path/pitch/alpha, airspeed, coordination.

A pilot is a small state machine of PI(D) loops run at the maneuver's pilot rate.  Its
gains live per aircraft in ``aircraft/<name>.toml`` (table ``[pilot]``).  The loops, all in
SI and radians, with efforts in JSBSim's normalised command units (positive effort ->
positive body rate; see :meth:`FlightModel.set_controls`):

* roll:  phi_cmd from the lateral target (slewed at ``roll_rate_limit``);
  effort = bank_kp*(phi_cmd - phi) + bank_ki*int(phi_cmd - phi) - roll_kd*p.
  ``roll_rate`` mode (used through the vertical, where phi and psi are undefined) holds
  p at its target with roll_kd.
* yaw (coordination): effort = beta_kp*beta + beta_ki*int(beta) - yaw_kd*(r - r_turn),
  r_turn = g sin(phi) cos(theta) / V, the yaw rate of a coordinated turn.
* pitch: a vertical target becomes theta_cmd (climb rate / flight path through a PI on
  hdot), then effort = theta_kp*(theta_cmd - theta) + theta_ki*int(...) - pitch_kd*(q - q_turn);
  ``alpha`` and ``pitch_rate`` modes close on alpha or q instead; ``load_factor`` on the
  normal specific force.
* throttle: trim + speed_kp*(V_cmd - V) + speed_ki*int(V_cmd - V), clipped to 0..1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

from testbed.config import ConfigError, Table, load_toml
from testbed.sim.maneuver import AIRCRAFT_DIR, DEG, Maneuver, Phase
from testbed.units import G0


@dataclass(frozen=True)
class PilotGains:
    """Gains of the pilot's loops for one aircraft (efforts per SI unit)."""

    bank_kp: float = 1.5  # per rad
    bank_ki: float = 0.1  # per rad s
    roll_kd: float = 0.6  # per rad s-1
    roll_rate_limit: float = 4.0 * DEG  # rad s-1, slew of the bank command
    heading_kp: float = 1.2  # rad of bank per rad of heading error
    turn_lead: float = 8.0 * DEG  # rad of heading before the target where roll-out starts
    beta_kp: float = 2.0  # per rad
    beta_ki: float = 1.0  # per rad s
    yaw_kd: float = 1.0  # per rad s-1
    climb_kp: float = 0.004  # rad of pitch per m s-1
    climb_ki: float = 0.002  # rad of pitch per m
    theta_kp: float = 4.0  # per rad
    theta_ki: float = 1.0  # per rad s
    pitch_kd: float = 2.0  # per rad s-1
    alpha_kp: float = 4.0  # per rad
    alpha_ki: float = 2.0  # per rad s
    pitch_rate_kp: float = 3.0  # per rad s-1
    pitch_rate_ki: float = 2.0  # per rad
    load_factor_kp: float = 0.05  # per g
    load_factor_ki: float = 0.1  # per g s
    speed_kp: float = 0.05  # per m s-1
    speed_ki: float = 0.01  # per m
    effort_limit: float = 1.0  # |effort| clip, JSBSim normalised


def load_pilot_gains(aircraft: str, directory: Path = AIRCRAFT_DIR) -> PilotGains:
    """Pilot gains of ``aircraft`` from ``aircraft/<aircraft>.toml`` (refused if absent)."""
    path = Path(directory) / f"{aircraft}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in Path(directory).glob("*.toml"))
        raise ConfigError(path, "", f"no pilot settings for aircraft {aircraft!r}; tuned aircraft are {known}")
    data, _ = load_toml(path)
    t = Table(data, path)
    t.get("aircraft", str)
    t.get("description", str, "")
    p = t.table("pilot")
    values = {}
    for f in fields(PilotGains):
        unit_key = f.name + "_deg_s" if f.name == "roll_rate_limit" else f.name + "_deg" if f.name == "turn_lead" else f.name
        scale = DEG if unit_key.endswith(("_deg", "_deg_s")) else 1.0
        values[f.name] = p.get(unit_key, float, f.default / scale) * scale
    p.done()
    t.done()
    return PilotGains(**values)


def _clip(x: float, lim: float) -> float:
    return -lim if x < -lim else lim if x > lim else x


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Pilot:
    """Flies the maneuver's phases.  Call :meth:`command` at the pilot rate.

    The pilot's integrators start from the trimmed state, so that a trimmed aircraft on a
    phase that asks for the trimmed condition receives no step at t = 0.
    """

    def __init__(self, maneuver: Maneuver, gains: PilotGains, trim_throttle: float, trim_theta: float,
                 trim_psi: float):
        self.m, self.k = maneuver, gains
        self.dt = 1.0 / maneuver.pilot_rate
        self.throttle0 = trim_throttle
        self.phase_index = -1
        self.phi_cmd = 0.0
        self.i_bank = self.i_beta = self.i_theta = self.i_alpha = self.i_q = self.i_nz = 0.0
        self.i_speed = 0.0
        self.i_climb = 0.0
        self.theta_ref = trim_theta
        self.psi_unwrapped = trim_psi
        self.psi_last = trim_psi
        self.turn_target = trim_psi
        self.pitch_effort0 = 0.0

    def _enter(self, phase: Phase, s) -> None:
        if phase.lateral[0] == "turn":
            self.turn_target = self.psi_unwrapped + phase.lateral[1]
        elif phase.lateral[0] == "heading":
            self.turn_target = self.psi_unwrapped + _wrap(phase.lateral[1] - s["psi"])
        # the pitch reference restarts from the current pitch so a new target is no step
        self.theta_ref = s["theta"] - self.k.climb_ki * self.i_climb
        self.i_q = self.i_alpha = self.i_nz = 0.0

    def command(self, phase_index: int, s: dict) -> tuple:
        """Efforts (roll, pitch, yaw, throttle) for the state ``s`` (SI values by name)."""
        k, dt = self.k, self.dt
        phase = self.m.phases[phase_index]
        dpsi = _wrap(s["psi"] - self.psi_last)
        # heading is only meaningful away from the vertical; there it is held, not followed
        if abs(s["theta"]) < 80.0 * DEG:
            self.psi_unwrapped += dpsi
        self.psi_last = s["psi"]
        if phase_index != self.phase_index:
            self.phase_index = phase_index
            self._enter(phase, s)
        phi, theta, V = s["phi"], s["theta"], max(s["tas"], 1.0)

        # --- lateral
        mode, value = phase.lateral
        if mode == "roll_rate":
            roll = k.roll_kd * (value - s["p"]) * 2.0
            self.phi_cmd = phi
        else:
            if mode == "bank":
                target = value
            else:  # turn / heading: bank toward the target heading, roll out on it
                remaining = self.turn_target - self.psi_unwrapped
                if abs(remaining) > k.turn_lead:
                    target = math.copysign(phase.bank, remaining)
                else:
                    target = _clip(k.heading_kp * remaining * phase.bank / k.turn_lead, phase.bank)
            step = k.roll_rate_limit * dt
            self.phi_cmd += _clip(target - self.phi_cmd, step)
            err = self.phi_cmd - phi
            self.i_bank = _clip(self.i_bank + err * dt, 0.3 / max(k.bank_ki, 1e-9))
            roll = k.bank_kp * err + k.bank_ki * self.i_bank - k.roll_kd * s["p"]

        # --- yaw: coordination
        beta = s["beta"]
        r_turn = G0 * math.sin(phi) * math.cos(theta) / V
        self.i_beta = _clip(self.i_beta + beta * dt, 0.5 / max(k.beta_ki, 1e-9))
        yaw = k.beta_kp * beta + k.beta_ki * self.i_beta - k.yaw_kd * (s["r"] - r_turn)

        # --- longitudinal
        mode, value = phase.vertical
        q_turn = G0 * math.sin(phi) ** 2 * math.cos(theta) / (V * max(math.cos(phi), 0.2))
        if mode in ("climb_rate", "flight_path", "pitch"):
            if mode == "pitch":
                theta_cmd = value
            else:
                hdot_cmd = value if mode == "climb_rate" else V * math.sin(value)
                e = hdot_cmd - s["hdot"]
                self.i_climb = _clip(self.i_climb + e * dt, 0.3 / max(k.climb_ki, 1e-9))
                theta_cmd = self.theta_ref + k.climb_kp * e + k.climb_ki * self.i_climb
            err = theta_cmd - theta
            self.i_theta = _clip(self.i_theta + err * dt, 0.5 / max(k.theta_ki, 1e-9))
            pitch = k.theta_kp * err + k.theta_ki * self.i_theta - k.pitch_kd * (s["q"] - q_turn)
        elif mode == "alpha":
            err = value - s["alpha"]
            self.i_alpha = _clip(self.i_alpha + err * dt, 1.0 / max(k.alpha_ki, 1e-9))
            pitch = k.alpha_kp * err + k.alpha_ki * self.i_alpha - k.pitch_kd * s["q"] + k.theta_ki * self.i_theta
        elif mode == "pitch_rate":
            err = value - s["q"]
            self.i_q = _clip(self.i_q + err * dt, 1.0 / max(k.pitch_rate_ki, 1e-9))
            pitch = k.pitch_rate_kp * err + k.pitch_rate_ki * self.i_q + k.theta_ki * self.i_theta
        else:  # load_factor: normal specific force -az/g
            err = value - (-s["az"] / G0)
            self.i_nz = _clip(self.i_nz + err * dt, 1.0 / max(k.load_factor_ki, 1e-9))
            pitch = k.load_factor_kp * err + k.load_factor_ki * self.i_nz + k.theta_ki * self.i_theta

        # --- speed
        mode, value = phase.speed
        if mode == "throttle":
            throttle = value
        else:
            e = value - s["tas"]
            self.i_speed = _clip(self.i_speed + e * dt, 1.0 / max(k.speed_ki, 1e-9))
            throttle = self.throttle0 + k.speed_kp * e + k.speed_ki * self.i_speed
        lim = k.effort_limit
        return (_clip(roll, lim), _clip(pitch, lim), _clip(yaw, lim), min(max(throttle, 0.0), 1.0))
