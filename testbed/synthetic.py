"""Analytic truth for tests: a rising coordinated turn in a sheared, time-varying wind.

:func:`kinematic_truth` builds a ``kind="truth"`` dataset of the flight-data contract
without JSBSim. It is exact by construction rather than by integration of dynamics:

1. The air-relative motion is prescribed by smooth closed-form histories: air-relative
   track ``chi(t)`` (heading of the air velocity) turns at the coordinated-turn rate
   ``omega = g tan(bank) / V`` between two ``tanh`` ramps; the air-relative climb rate
   ``hdot_air(t)`` is ``climb_rate`` inside a ``tanh`` window over the same interval; the
   airspeed ``V`` is constant; sideslip is zero. ``gamma = asin(hdot_air / V)``.
2. The wind is ``w(h, t)``: a base vector, a linear shear with altitude (horizontal
   components) and a sinusoidal variation in time. The vertical wind depends on time only,
   so altitude has a closed form: ``h = h0 + int(hdot_air) - int(wind_d)``.
3. Coordination: the wind-axis bank ``mu`` is the closed-form solution of "lateral
   specific force = 0" including the wind's own acceleration,
   ``tan mu = (V chi_dot cos g + w_dot . y1) / (g cos g + V gamma_dot - w_dot . z1)``
   (``y1, z1``: the horizontal-right and "down-ish" axes after yawing by ``chi`` and
   pitching by ``gamma``). With zero sideslip the body y axis is the wind-axis y axis, so
   ``ay`` is zero to rounding (~1e-15 m s-2), not approximately.
4. Angle of attack follows the normal load factor, ``alpha = alpha_1g * n``,
   ``n = -f_zw / g``. Attitude is ``L = R2(alpha) R1(mu) R2(gamma) R3(chi)`` (so pitch is
   alpha + gamma, rotated by the bank), and the body rates are the exact angular velocity
   of that product, ``w_b = R2(a)[R1(mu)[R2(g)[0,0,chi_dot] + [0,g_dot,0]] + [mu_dot,0,0]]
   + [0,a_dot,0]``.
5. Inertial velocity ``v = V x_w + w``; acceleration ``V x_w_dot + w_dot`` analytically;
   specific force, air data, radar, quaternion and Euler angles through :mod:`testbed.frames`.
   Horizontal position is the integral of ``v``: 8-point Gauss-Legendre quadrature on each
   sample interval (exact for degree-15 polynomials; with a 0.05 s step and time scales
   >= 2 s its error is below 1e-12 m per step), summed.

All time derivatives come from a small truncated-Taylor "jet" arithmetic (values and
first/second derivatives carried through every operation), so ``mu_dot``, ``alpha_dot``,
``w_dot``, ``w_ddot`` are exact to rounding, not finite differences.
"""

from __future__ import annotations

from math import comb

import numpy as np
import xarray as xr

from testbed import __version__
from testbed import frames
from testbed.io.flightdata import VARIABLES
from testbed.units import DEG, G0

__all__ = ["kinematic_truth", "TRUTH_VARIABLES"]

#: Variables of the dataset :func:`kinematic_truth` returns (all on ``time``).
TRUTH_VARIABLES = (
    "north", "east", "h", "vn", "ve", "vd", "phi", "theta", "psi", "qw", "qx", "qy", "qz",
    "p", "q", "r", "ax", "ay", "az", "tas", "alpha", "beta", "wind_n", "wind_e", "wind_d",
    "wind_speed", "wind_from", "range", "bearing",
)


# --------------------------------------------------------------------------------------
# Jets: truncated Taylor arithmetic with derivatives d[k] = d^k x / dt^k (k <= order).
# --------------------------------------------------------------------------------------
class _Jet:
    __slots__ = ("d",)
    __array_ufunc__ = None  # so ndarray (op) _Jet defers to _Jet's reflected operators

    def __init__(self, d):
        self.d = [np.asarray(x, dtype=float) for x in d]

    @property
    def order(self):
        return len(self.d) - 1

    @property
    def v(self):
        return self.d[0]

    def lower(self):  # same quantity, one order less
        return _Jet(self.d[:-1])

    def shift(self):  # its time derivative, one order less
        return _Jet(self.d[1:])

    def _lift(self, other):
        if isinstance(other, _Jet):
            return other
        z = np.zeros_like(self.d[0])
        return _Jet([np.asarray(other, dtype=float)] + [z] * self.order)

    def __add__(self, o):
        o = self._lift(o)
        return _Jet([a + b for a, b in zip(self.d, o.d)])

    __radd__ = __add__

    def __neg__(self):
        return _Jet([-a for a in self.d])

    def __sub__(self, o):
        return self + (-self._lift(o))

    def __rsub__(self, o):
        return self._lift(o) - self

    def __mul__(self, o):
        if not isinstance(o, _Jet):
            return _Jet([a * o for a in self.d])
        return _Jet([sum(comb(n, k) * self.d[k] * o.d[n - k] for k in range(n + 1))
                     for n in range(min(self.order, o.order) + 1)])

    __rmul__ = __mul__

    def __truediv__(self, o):
        if not isinstance(o, _Jet):
            return _Jet([a / o for a in self.d])
        return self * _recip(o)

    def __rtruediv__(self, o):
        return self._lift(o) * _recip(self)


def _chain(a, f0, fprime):
    """Jet of f(a) from f(a0) and a rule for the jet of f'(a) (one order lower)."""
    if a.order == 0:
        return _Jet([f0])
    return _Jet([f0] + (fprime(a.lower()) * a.shift()).d)


def _recip(a):
    return _chain(a, 1.0 / a.v, lambda b: -(_recip(b) * _recip(b)))


def _sin(a):
    return _chain(a, np.sin(a.v), _cos)


def _cos(a):
    return _chain(a, np.cos(a.v), lambda b: -_sin(b))


def _tanh(a):
    return _chain(a, np.tanh(a.v), lambda b: 1.0 - _tanh(b) * _tanh(b))


def _logcosh(a):
    x = np.abs(a.v)  # log cosh x = |x| + log(1 + exp(-2|x|)) - log 2, no overflow
    return _chain(a, x + np.log1p(np.exp(-2.0 * x)) - np.log(2.0), _tanh)


def _sqrt(a):
    return _chain(a, np.sqrt(a.v), lambda b: 0.5 * _recip(_sqrt(b)))


def _asin(a):
    return _chain(a, np.arcsin(a.v), lambda b: _recip(_sqrt(1.0 - b * b)))


def _atan2(y, x):
    if y.order == 0:
        return _Jet([np.arctan2(y.v, x.v)])
    yl, xl = y.lower(), x.lower()
    rate = (xl * y.shift() - yl * x.shift()) / (xl * xl + yl * yl)
    return _Jet([np.arctan2(y.v, x.v)] + rate.d)


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


# --------------------------------------------------------------------------------------
# The prescribed motion
# --------------------------------------------------------------------------------------
def _window_integral(t, t1, t2, tau):
    """Jet of int W dt, W = (tanh((t-t1)/tau) - tanh((t-t2)/tau)) / 2 (0 -> 1 -> 0 window).

    ``t`` may be a float (returns a float: the constant of integration at t0)."""
    if not isinstance(t, _Jet):
        return float(_window_integral(_Jet([t]), t1, t2, tau).v)
    return 0.5 * tau * (_logcosh((t - t1) / tau) - _logcosh((t - t2) / tau))


def _motion(t, P):
    """Jets of the prescribed quantities at times ``t`` (a jet of t, order N).

    Returns chi, gamma, h, wind (3 jets), all of order N.
    """
    t0 = P["t0"]
    # Track: chi = chi0 + omega * (int W - int W at 0).
    chi = P["chi0"] + P["omega"] * (_window_integral(t, P["t1"], P["t2"], P["tau_turn"])
                                    - _window_integral(t0, P["t1"], P["t2"], P["tau_turn"]))
    win = 0.5 * (_tanh((t - P["t1"]) / P["tau_climb"]) - _tanh((t - P["t2"]) / P["tau_climb"]))
    hdot_air = P["climb_rate"] * win
    gamma = _asin(hdot_air / P["tas"])
    # Vertical wind wd0 + ad sin(k t): its integral is closed form.
    k = P["wind_k"]
    wd = P["wind"][2] + P["wind_amp"][2] * _sin(k * t)
    int_wd = P["wind"][2] * t + P["wind_amp"][2] / k * (1.0 - _cos(k * t))
    int_climb = P["climb_rate"] * (_window_integral(t, P["t1"], P["t2"], P["tau_climb"])
                                   - _window_integral(t0, P["t1"], P["t2"], P["tau_climb"]))
    h = P["h0"] + int_climb - int_wd  # h(0) = h0 since int_wd(0) = 0 and int_climb(0) = 0
    dh = h - P["h0"]
    wn = P["wind"][0] + P["shear"][0] * dh + P["wind_amp"][0] * _sin(k * t + P["wind_phase"][0])
    we = P["wind"][1] + P["shear"][1] * dh + P["wind_amp"][1] * _sin(k * t + P["wind_phase"][1])
    return chi, gamma, h, (wn, we, wd)


def _air_velocity_ned(chi, gamma, V):
    cg = np.cos(gamma)
    return np.stack([V * cg * np.cos(chi), V * cg * np.sin(chi), -V * np.sin(gamma)], axis=-1)


def _gauss_legendre_cumulative(t, P, nodes=8):
    """Horizontal position by Gauss-Legendre quadrature of the velocity on each interval."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    a, b = t[:-1, None], t[1:, None]
    tn = 0.5 * (b - a) * x[None, :] + 0.5 * (a + b)
    chi, gamma, _, wind = _motion(_Jet([tn]), P)
    va = _air_velocity_ned(chi.v, gamma.v, P["tas"])
    vn = va[..., 0] + wind[0].v
    ve = va[..., 1] + wind[1].v
    half = 0.5 * (b - a)[:, 0]
    dn = half * (vn @ w)
    de = half * (ve @ w)
    north = P["north0"] + np.concatenate([[0.0], np.cumsum(dn)])
    east = P["east0"] + np.concatenate([[0.0], np.cumsum(de)])
    return north, east


def kinematic_truth(
    duration: float = 180.0,
    rate: float = 20.0,
    *,
    bank_deg: float = 30.0,
    turn_deg: float = 180.0,
    climb_rate: float = 5.0,
    tas: float = 230.0,
    heading_deg: float = 0.0,
    alpha_1g_deg: float = 3.0,
    start=(-20000.0, 15000.0, 3000.0),
    wind=(-6.0, 9.0, 0.2),
    wind_shear=(0.004, -0.006),
    wind_amplitude=(1.5, 1.0, 0.3),
    wind_period: float = 60.0,
    roll_time_constant: float = 2.0,
    climb_time_constant: float = 4.0,
    origin=(37.415, -122.049, 0.0),
    gravity: float = G0,
) -> xr.Dataset:
    """Analytic, exactly consistent truth record of a rising coordinated turn in wind.

    Parameters
    ----------
    duration : float
        Record length. [s]
    rate : float
        Sample rate. [Hz]
    bank_deg : float
        Nominal bank angle; sets the turn rate ``omega = g tan(bank) / tas``. The actual
        bank differs slightly (climb, wind acceleration, alpha). [deg]
    turn_deg : float
        Air-relative track change; positive turns right (clockwise). [deg]
    climb_rate : float
        Air-relative climb rate during the turn. [m s-1]
    tas : float
        True airspeed, constant. [m s-1]
    heading_deg : float
        Initial air-relative track (= heading; zero sideslip). [deg]
    alpha_1g_deg : float
        Angle of attack at 1 g; ``alpha = alpha_1g * n``. [deg]
    start : (float, float, float)
        Initial ``north, east, h`` relative to the radar site (the origin). [m]
    wind : (float, float, float)
        Wind ``(wind_n, wind_e, wind_d)`` at the start altitude, time-mean. [m s-1]
    wind_shear : (float, float)
        ``d wind_n / dh``, ``d wind_e / dh``. [s-1]
    wind_amplitude : (float, float, float)
        Amplitudes of the sinusoidal time variation of each wind component. [m s-1]
    wind_period : float
        Period of that variation. [s]
    roll_time_constant, climb_time_constant : float
        ``tau`` of the ``tanh`` ramps of the turn rate and of the climb rate (10-90 % in
        ``2.2 tau``). [s]
    origin : (float, float, float)
        Geodetic origin written to the ``origin_lat``, ``origin_lon`` [deg] and
        ``origin_alt`` [m] attributes (metadata only: the truth is flat-Earth).
    gravity : float
        ``g`` of the specific-force relation, written to the ``gravity`` attribute. [m s-2]

    Returns
    -------
    xarray.Dataset
        ``kind="truth"``: :data:`TRUTH_VARIABLES` on ``time`` (float64 s), SI units.

    Raises
    ------
    ValueError
        If the turn (``turn_deg / omega`` plus the ramps) does not fit in ``duration``, or
        the climb rate is not below the airspeed.

    Notes
    -----
    Exactness (measured on the defaults, see tests/test_synthetic.py): ``ay`` and ``beta``
    are zero to ~1e-14; ``alpha``, ``tas`` and the specific force satisfy the contract's
    algebraic relations to rounding; ``north``/``east`` are the integrals of ``vn``/``ve``
    to ~1e-9 m, ``h`` of ``-vd`` in closed form; ``p, q, r`` are the exact angular velocity
    of the attitude. Runs in a few ms for 180 s at 20 Hz.
    """
    n = int(np.floor(duration * rate + 1e-9)) + 1
    if n < 2:
        raise ValueError(f"kinematic_truth: duration {duration} s at {rate} Hz gives fewer than 2 samples")
    t = np.arange(n) / rate
    omega = gravity * np.tan(bank_deg * DEG) / tas * np.sign(turn_deg)
    if abs(climb_rate) >= tas:
        raise ValueError(f"kinematic_truth: climb_rate {climb_rate} m/s must be below tas {tas} m/s")
    t_turn = abs(turn_deg * DEG / omega) if omega != 0 else 0.0
    margin = 3.0 * max(roll_time_constant, climb_time_constant)
    if t_turn + 2 * margin > t[-1]:
        raise ValueError(f"kinematic_truth: a {turn_deg} deg turn at {bank_deg} deg bank and {tas} m/s "
                         f"takes {t_turn:.1f} s; with {margin:.0f} s ramps each side it needs "
                         f"duration >= {t_turn + 2 * margin:.1f} s, got {duration} s")
    t1 = 0.5 * (t[-1] - t_turn)
    k = 2.0 * np.pi / wind_period
    P = dict(
        t0=0.0, t1=t1, t2=t1 + t_turn, tau_turn=float(roll_time_constant),
        tau_climb=float(climb_time_constant), omega=omega, chi0=heading_deg * DEG,
        climb_rate=float(climb_rate), tas=float(tas), h0=float(start[2]),
        north0=float(start[0]), east0=float(start[1]),
        wind=tuple(map(float, wind)), shear=tuple(map(float, wind_shear)),
        wind_amp=tuple(map(float, wind_amplitude)), wind_k=k, wind_phase=(0.0, 1.0),
    )
    V, g = float(tas), float(gravity)

    # Order-2 jets of the prescribed motion at the sample times.
    chi2, gam2, h2, wind2 = _motion(_Jet([t, np.ones_like(t), np.zeros_like(t)]), P)
    chi, gam = chi2.lower(), gam2.lower()              # (x, x_dot)
    chi_dot, gam_dot = chi2.shift(), gam2.shift()      # (x_dot, x_ddot)
    w_dot = [c.shift() for c in wind2]                 # (w_dot, w_ddot)

    cg, sg, cc, sc = _cos(gam), _sin(gam), _cos(chi), _sin(chi)
    y1 = (-sc, cc, 0.0 * cc)
    z1 = (sg * cc, sg * sc, cg)
    # Zero lateral specific force, wind acceleration included (module docstring, step 3).
    mu = _atan2(V * chi_dot * cg + _dot(w_dot, y1), g * cg + V * gam_dot - _dot(w_dot, z1))
    cm, sm = _cos(mu), _sin(mu)
    z_w = tuple(-sm * a + cm * b for a, b in zip(y1, z1))
    f_zw = -V * (chi_dot * cg * sm + gam_dot * cm) + _dot(w_dot, z_w) - g * cg * cm
    alpha = (alpha_1g_deg * DEG) * (-f_zw / g)

    # Attitude and its exact angular velocity.
    chi_v, gam_v, mu_v, al_v = chi.v, gam.v, mu.v, alpha.v
    L = frames.dcm_ned_to_body(0.0, al_v, 0.0) @ frames.dcm_ned_to_body(mu_v, gam_v, chi_v)
    a0, a1, a2 = -np.sin(gam_v) * chi.d[1], gam.d[1], np.cos(gam_v) * chi.d[1]
    b0 = a0 + mu.d[1]
    b1 = np.cos(mu_v) * a1 + np.sin(mu_v) * a2
    b2 = -np.sin(mu_v) * a1 + np.cos(mu_v) * a2
    ca, sa = np.cos(al_v), np.sin(al_v)
    p = ca * b0 - sa * b2
    q = b1 + alpha.d[1]
    r = sa * b0 + ca * b2

    # Velocity, acceleration, position.
    wind_ned = np.stack([c.v for c in wind2], axis=-1)
    v_ned = _air_velocity_ned(chi_v, gam_v, V) + wind_ned
    cgv, sgv, ccv, scv = np.cos(gam_v), np.sin(gam_v), np.cos(chi_v), np.sin(chi_v)
    y1v = np.stack([-scv, ccv, np.zeros_like(ccv)], axis=-1)
    z1v = np.stack([sgv * ccv, sgv * scv, cgv], axis=-1)
    x_w_dot = (chi.d[1] * cgv)[:, None] * y1v - gam.d[1][:, None] * z1v
    accel_ned = V * x_w_dot + np.stack([c.d[0] for c in w_dot], axis=-1)
    north, east = _gauss_legendre_cumulative(t, P)
    h = h2.v

    f = frames.specific_force_body(L, accel_ned, gravity=g)
    tas_, alpha_, beta_ = frames.air_data_from_body_velocity(frames.body_air_velocity(L, v_ned, wind_ned))
    phi, theta, psi = frames.euler_from_dcm(L)
    quat = frames.quat_from_dcm(L)
    rng, bearing = frames.radar_range_bearing(north, east, h)
    wspd, wfrom = frames.wind_speed_direction(wind_ned[:, 0], wind_ned[:, 1])

    values = dict(
        north=north, east=east, h=h, vn=v_ned[:, 0], ve=v_ned[:, 1], vd=v_ned[:, 2],
        phi=phi, theta=theta, psi=psi, qw=quat[:, 0], qx=quat[:, 1], qy=quat[:, 2], qz=quat[:, 3],
        p=p, q=q, r=r, ax=f[:, 0], ay=f[:, 1], az=f[:, 2], tas=tas_, alpha=alpha_, beta=beta_,
        wind_n=wind_ned[:, 0], wind_e=wind_ned[:, 1], wind_d=wind_ned[:, 2],
        wind_speed=wspd, wind_from=wfrom, range=rng, bearing=bearing,
    )
    data_vars = {}
    for name in TRUTH_VARIABLES:
        spec = VARIABLES[name]
        attrs = {"units": spec.units, "long_name": spec.long_name}
        if spec.standard_name:
            attrs["standard_name"] = spec.standard_name
        data_vars[name] = ("time", np.asarray(values[name], dtype=np.float64), attrs)
    time_attrs = {"units": "s", "long_name": VARIABLES["time"].long_name, "standard_name": "time"}
    return xr.Dataset(
        data_vars,
        coords={"time": ("time", t, time_attrs)},
        attrs={
            "Conventions": "CF-1.8",
            "featureType": "trajectory",
            "kind": "truth",
            "title": f"Synthetic rising coordinated turn: {turn_deg:g} deg at {bank_deg:g} deg bank, "
                     f"{tas:g} m/s, climb {climb_rate:g} m/s, sheared wind",
            "source": f"testbed {__version__} testbed.synthetic.kinematic_truth (analytic kinematics, "
                      "no aircraft model)",
            "history": "created by testbed.synthetic.kinematic_truth",
            "gravity": g,
            "earth_model": "flat",  # the contract's relations hold exactly: no Earth terms
            "origin_lat": float(origin[0]),
            "origin_lon": float(origin[1]),
            "origin_alt": float(origin[2]),
        },
    )
