"""Measurement models h(x) of every contract channel, with analytic partials (paper Eqs. 15-20).

All nonlinearity of the estimation problem lives here. Each channel is a function of a few
kinematic primitives of the state history -- the NED-to-body DCM ``L`` and its partials
with respect to the attitude coordinates, body rates ``omega`` and their derivative,
inertial position, velocity and acceleration, and the wind -- and is built from them by
the chain rule. The primitives come from an attitude model (:class:`EulerKinematics`
here, the quaternion model in :mod:`.quaternion`), so the channel functions are shared.

Partials are kept as ``{state name: ndarray (N, k)}`` dictionaries: each channel depends
on a handful of states, and a state that the model does not carry simply never appears.

Sensor locations (``geometry``): an air-data boom at ``r_air`` (body axes, from the c.g.)
sees ``uvw + omega x r_air``; an accelerometer at ``r_acc`` reads
``f + omega_dot x r_acc + omega x (omega x r_acc)``.

Earth model of the specific force (``geometry.earth``): the paper's flat relation
``f = L (a - [0, 0, g])``, or, when the record states where its frame sits on the Earth
(:class:`EarthModel`), the relation in the rotating site frame::

    f = L (a + 2 Omega x v - g(h) u_down(north, east))

``Omega`` the Earth rate in site NED axes, ``u_down`` the local vertical at the aircraft in
site axes (tilted by north/R_M, east/R_N away from the site's), ``g(h)`` WGS-84 normal
gravity at the site latitude with the free-air decrease with height. Both terms are known
functions of the states, so they add partials on velocity and position only. A model
without position states (no position channel, e.g. example 2) evaluates the vertical at
the site and takes the record's ``gravity`` as the magnitude: the tilt of the vertical is
then a modelling error (it is a rotation of the whole problem, which such data cannot see).
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np

from testbed import frames
from testbed.units import SI_UNITS

__all__ = [
    "CHANNELS",
    "ANGLE_CHANNELS",
    "Geometry",
    "Quantity",
    "EulerKinematics",
    "channel_value",
    "state_unit",
    "channel_states",
    "EarthModel",
    "OMEGA_EARTH",
]

#: Earth rotation rate (WGS-84). [rad s-1]
OMEGA_EARTH = frames.OMEGA_EARTH
#: WGS-84 normal gravity at the equator and Somigliana's constant, and m = w^2 a^2 b / GM.
_GAMMA_E, _SOMIGLIANA_K, _M_WGS84 = 9.7803253359, 0.00193185265241, 0.00344978600308

#: Channels the measurement model can fit, with their SI unit and the contract dimension.
CHANNELS = {
    "phi": "angle", "theta": "angle", "psi": "angle",
    "p": "angular_rate", "q": "angular_rate", "r": "angular_rate",
    "ax": "acceleration", "ay": "acceleration", "az": "acceleration",
    "tas": "velocity", "alpha": "angle", "beta": "angle",
    "range": "length", "bearing": "angle", "h": "length",
    "north": "length", "east": "length",
    "vn": "velocity", "ve": "velocity", "vd": "velocity",
    "wind_n": "velocity", "wind_e": "velocity", "wind_d": "velocity",
    "wind_speed": "velocity", "wind_from": "angle",
}
#: Channels whose residuals are wrapped to [-pi, pi).
ANGLE_CHANNELS = frozenset(k for k, v in CHANNELS.items() if v == "angle")


@dataclass(frozen=True)
class EarthModel:
    """Known rotating, round-Earth terms of the specific force in the tangent-plane site frame.

    Attributes
    ----------
    omega_ned : ndarray, shape (3,)
        Earth rate in site NED axes, ``OMEGA_EARTH [cos lat0, 0, -sin lat0]``. [rad s-1]
    radius_north, radius_east : float
        Radii of curvature of the local vertical's tilt per metre north / east (meridian
        and prime-vertical radii at the site plus its altitude). [m]
    gamma0 : float
        Normal gravity on the ellipsoid at the site latitude (Somigliana). [m s-2]
    free_air : tuple of 2 float
        ``g(H) = gamma0 (1 - c1 H + c2 H^2)``, H the height above the ellipsoid. [m-1, m-2]
    origin_alt : float
        Height of the tangent point (the frame's origin) above the ellipsoid. [m]
    site_offset : tuple of 3 float
        Where the record's positions are measured from (its radar site), as north, east, up
        of the tangent point's frame (a sensors file's moved site: ``radar_site_north``,
        ``_east``, ``_up``); the vertical's tilt and the height are the aircraft's from the
        tangent point: ``north + site_offset[0]`` ..., ``H = origin_alt + h + site_offset[2]``
        (a site moved 50 km biased roll and pitch by -0.145 / -0.051 deg without it). [m]
    """

    omega_ned: np.ndarray
    radius_north: float
    radius_east: float
    gamma0: float
    free_air: tuple
    origin_alt: float
    site_offset: tuple = (0.0, 0.0, 0.0)

    @classmethod
    def at_site(cls, lat0: float, origin_alt: float = 0.0, site_offset=(0.0, 0.0, 0.0)) -> "EarthModel":
        """The Earth model of a tangent frame at geodetic latitude ``lat0`` [rad], height
        ``origin_alt`` [m], for positions measured from ``site_offset`` in it [m]."""
        sl2 = np.sin(lat0) ** 2
        w = 1.0 - frames.WGS84_E2 * sl2
        N = frames.WGS84_A / np.sqrt(w)
        M = frames.WGS84_A * (1.0 - frames.WGS84_E2) / w ** 1.5
        gamma0 = _GAMMA_E * (1.0 + _SOMIGLIANA_K * sl2) / np.sqrt(w)
        f = frames.WGS84_F
        c1 = 2.0 / frames.WGS84_A * (1.0 + f + _M_WGS84 - 2.0 * f * sl2)
        c2 = 3.0 / frames.WGS84_A ** 2
        return cls(omega_ned=frames.earth_rate_ned(lat0),
                   radius_north=float(M + origin_alt), radius_east=float(N + origin_alt),
                   gamma0=float(gamma0), free_air=(float(c1), float(c2)), origin_alt=float(origin_alt),
                   site_offset=tuple(float(x) for x in site_offset))

    def gravity(self, h):
        """Normal gravity ``g`` and ``dg/dh`` at height ``h`` above the site. [m s-2], [s-2]"""
        H = self.origin_alt + self.site_offset[2] + np.asarray(h, float)
        c1, c2 = self.free_air
        return self.gamma0 * (1.0 - c1 * H + c2 * H * H), self.gamma0 * (-c1 + 2.0 * c2 * H)

    def gravity_vector(self, north, east, h, g_fixed=None):
        """Gravity in site NED axes at the aircraft and its partials.

        ``g_fixed`` replaces normal gravity's magnitude (height unknown: ``d_h`` is then 0).

        Returns
        -------
        g_ned : ndarray, shape (N, 3)
        d_north, d_east, d_h : ndarray, shape (N, 3)
            Partials of ``g_ned``. [s-2]
        """
        north, east, h = (np.asarray(x, float) for x in (north, east, h))
        north, east = north + self.site_offset[0], east + self.site_offset[1]     # from the tangent point
        s = np.stack([-north / self.radius_north, -east / self.radius_east, np.ones_like(north)], 1)
        rho = np.sqrt(np.einsum("ni,ni->n", s, s))
        u = s / rho[:, None]
        g, dg = self.gravity(h)
        if g_fixed is not None:
            g, dg = np.full_like(g, g_fixed), np.zeros_like(dg)
        # du/dx = (I - u u') ds/dx / rho, with ds/dnorth = -e1/R_M, ds/deast = -e2/R_N
        def du(col, R):
            ds = np.zeros_like(s)
            ds[:, col] = -1.0 / R
            return (ds - u * np.einsum("ni,ni->n", u, ds)[:, None]) / rho[:, None]
        return (g[:, None] * u, g[:, None] * du(0, self.radius_north), g[:, None] * du(1, self.radius_east),
                dg[:, None] * u)


@dataclass(frozen=True)
class Geometry:
    """Known sensor locations and the gravity of the specific-force relation.

    Attributes
    ----------
    r_air : ndarray, shape (3,)
        Air-data sensor (vanes, pitot) position from the c.g., body axes. [m]
    r_acc : ndarray, shape (3,)
        Accelerometer position from the c.g., body axes. [m]
    gravity : float
        g of the flat relation ``f = L (a - [0, 0, g])``. [m s-2]
    earth : EarthModel or None
        Rotating round-Earth terms of the specific force (None: the flat relation).
    """

    r_air: np.ndarray = field(default_factory=lambda: np.zeros(3))
    r_acc: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gravity: float = frames.G0
    earth: EarthModel | None = None

    def at_cg(self) -> "Geometry":
        """The same gravity and Earth model with both sensors at the c.g.: the aircraft's own
        air data and specific force, which the estimate reports (the contract's quantities;
        the sensors' own are the residuals' model)."""
        return dataclasses.replace(self, r_air=np.zeros(3), r_acc=np.zeros(3))


class Quantity:
    """A vector quantity over time and its partials: ``val`` (N, k), ``jac`` {state: (N, k)}."""

    __slots__ = ("val", "jac")

    def __init__(self, val, jac):
        self.val, self.jac = val, jac

    def comp(self, i: int) -> "Quantity":
        return Quantity(self.val[:, i], {s: d[:, i] for s, d in self.jac.items()})


def _add_jac(*jacs):
    out = {}
    for jac in jacs:
        for s, d in jac.items():
            out[s] = out[s] + d if s in out else d
    return out


def _skew(v):
    """[v x] for a stack (N, 3) or a single vector (3,)."""
    v = np.asarray(v, float)
    S = np.zeros(v.shape + (3,))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _mv(A, v):
    return np.einsum("nij,nj->ni", A, v)


def _rotate(L, dL, vec: Quantity) -> Quantity:
    """``L @ vec`` with partials through both the attitude (``dL``) and ``vec``."""
    jac = {s: _mv(dLs, vec.val) for s, dLs in dL.items()}
    jac = _add_jac(jac, {s: _mv(L, d) for s, d in vec.jac.items()})
    return Quantity(_mv(L, vec.val), jac)


def _cross_const(omega: Quantity, r: np.ndarray) -> Quantity:
    """``omega x r`` for a constant body vector r."""
    R = -_skew(r)  # omega x r = -[r x] omega
    return Quantity(omega.val @ R.T, {s: d @ R.T for s, d in omega.jac.items()})


def _centripetal(omega: Quantity, r: np.ndarray) -> Quantity:
    """``omega x (omega x r) = omega (omega . r) - r |omega|^2`` and its partials."""
    w = omega.val
    wr = w @ r
    val = w * wr[:, None] - r[None, :] * np.einsum("ni,ni->n", w, w)[:, None]
    if not omega.jac:
        return Quantity(val, {})
    # d/dw = w r' + (w . r) I - 2 r w'
    J = (w[:, :, None] * r[None, None, :] + wr[:, None, None] * np.eye(3)[None]
         - 2.0 * r[None, :, None] * w[:, None, :])
    return Quantity(val, {s: _mv(J, d) for s, d in omega.jac.items()})


class EulerKinematics:
    """Kinematic primitives of the Euler state model along a state history.

    Parameters
    ----------
    X : ndarray, shape (N, n)
        State history.
    names : list of str, length n
        State names (layout of :func:`testbed.estimation.state_models.build_euler_model`).
    wind_input : ndarray, shape (N, 3), optional
        Known winds ``[wind_n, wind_e, wind_d]`` when they are not states. [m s-1]
    partials : bool
        False: values only, every ``Quantity.jac`` empty (the cost of a trial step needs no
        Jacobian; the values are computed by the same expressions either way).
    input_partials : bool
        With ``wind_input``: also carry the partials with respect to the known winds, under
        the names ``wind_n``, ``wind_e``, ``wind_d`` (which are then not states). A delayed
        channel needs them: the wind it sees is the input at ``t - tau``, so its partial
        on ``tau`` has a wind-rate term (:meth:`testbed.estimation.problem.Problem.predict`).
    """

    def __init__(self, X, names, wind_input=None, partials=True, input_partials=False):
        self.X = np.asarray(X, float)
        self.N = self.X.shape[0]
        self.idx = {s: i for i, s in enumerate(names)}
        self.wind_input = wind_input
        self.partials = partials
        self.input_partials = input_partials
        self._memo = {}

    def has(self, name):
        return name in self.idx

    def s(self, name):
        i = self.idx.get(name)
        return self.X[:, i] if i is not None else np.zeros(self.N)

    def _linear_vec(self, names, signs) -> Quantity:
        val = np.stack([sg * self.s(nm) for nm, sg in zip(names, signs)], axis=1)
        jac = {}
        for i, (nm, sg) in enumerate(zip(names, signs)):
            if self.partials and nm is not None and self.has(nm):
                d = np.zeros((self.N, 3))
                d[:, i] = sg
                jac[nm] = d
        return Quantity(val, jac)

    # -- attitude -------------------------------------------------------------------------
    def dcm(self):
        """``L`` (N, 3, 3) and ``{attitude state: dL (N, 3, 3)}``."""
        if "dcm" not in self._memo:
            phi, theta, psi = self.s("phi"), self.s("theta"), self.s("psi")
            L = frames.dcm_ned_to_body(phi, theta, psi)
            if not self.partials:
                self._memo["dcm"] = (L, {})
                return self._memo["dcm"]
            e1 = _skew(np.array([1.0, 0.0, 0.0]))
            e3 = _skew(np.array([0.0, 0.0, 1.0]))
            # L = R1(phi) R2(theta) R3(psi); dRi/da = -[ei x] Ri gives the partials below.
            r1e2 = np.stack([np.zeros(self.N), np.cos(phi), -np.sin(phi)], axis=1)
            dL = {"phi": -np.einsum("ij,njk->nik", e1, L),
                  "theta": -np.einsum("nij,njk->nik", _skew(r1e2), L),
                  "psi": -np.einsum("nij,jk->nik", L, e3)}
            self._memo["dcm"] = (L, {k: v for k, v in dL.items() if self.has(k)})
        return self._memo["dcm"]

    def omega(self) -> Quantity:
        """Body rates ``[p, q, r]`` from Euler angles and rates (Eq. 15)."""
        if "omega" in self._memo:
            return self._memo["omega"]
        ph, th = self.s("phi"), self.s("theta")
        phd, thd, psd = self.s("phi_dot"), self.s("theta_dot"), self.s("psi_dot")
        cf, sf, ct, st = np.cos(ph), np.sin(ph), np.cos(th), np.sin(th)
        p, q, r = frames.body_rates_from_euler_rates(ph, th, phd, thd, psd)
        if not self.partials:
            self._memo["omega"] = Quantity(np.stack([p, q, r], 1), {})
            return self._memo["omega"]
        z = np.zeros(self.N)
        jac = {
            "phi": np.stack([z, -thd * sf + psd * cf * ct, -thd * cf - psd * sf * ct], 1),
            "theta": np.stack([-psd * ct, -psd * sf * st, -psd * cf * st], 1),
            "phi_dot": np.stack([z + 1.0, z, z], 1),
            "theta_dot": np.stack([z, cf, -sf], 1),
            "psi_dot": np.stack([-st, sf * ct, cf * ct], 1),
        }
        out = Quantity(np.stack([p, q, r], 1), {k: v for k, v in jac.items() if self.has(k)})
        self._memo["omega"] = out
        return out

    def omega_dot(self) -> Quantity:
        """Body angular acceleration, the time derivative of Eq. 15."""
        if "omega_dot" in self._memo:
            return self._memo["omega_dot"]
        ph, th = self.s("phi"), self.s("theta")
        a, b, c = self.s("phi_dot"), self.s("theta_dot"), self.s("psi_dot")
        A, B, C = self.s("phi_ddot"), self.s("theta_ddot"), self.s("psi_ddot")
        cf, sf, ct, st = np.cos(ph), np.sin(ph), np.cos(th), np.sin(th)
        pd = A - C * st - c * b * ct
        qd = B * cf - b * a * sf + C * sf * ct + c * a * cf * ct - c * b * sf * st
        rd = -B * sf - b * a * cf + C * cf * ct - c * a * sf * ct - c * b * cf * st
        if not self.partials:
            self._memo["omega_dot"] = Quantity(np.stack([pd, qd, rd], 1), {})
            return self._memo["omega_dot"]
        z = np.zeros(self.N)
        jac = {
            "phi": np.stack([z,
                             -B * sf - b * a * cf + C * cf * ct - c * a * sf * ct - c * b * cf * st,
                             -B * cf + b * a * sf - C * sf * ct - c * a * cf * ct + c * b * sf * st], 1),
            "theta": np.stack([-C * ct + c * b * st,
                               -C * sf * st - c * a * cf * st - c * b * sf * ct,
                               -C * cf * st + c * a * sf * st - c * b * cf * ct], 1),
            "phi_dot": np.stack([z, -b * sf + c * cf * ct, -b * cf - c * sf * ct], 1),
            "theta_dot": np.stack([-c * ct, -a * sf - c * sf * st, -a * cf - c * cf * st], 1),
            "psi_dot": np.stack([-b * ct, a * cf * ct - b * sf * st, -a * sf * ct - b * cf * st], 1),
            "phi_ddot": np.stack([z + 1.0, z, z], 1),
            "theta_ddot": np.stack([z, cf, -sf], 1),
            "psi_ddot": np.stack([-st, sf * ct, cf * ct], 1),
        }
        out = Quantity(np.stack([pd, qd, rd], 1), {k: v for k, v in jac.items() if self.has(k)})
        self._memo["omega_dot"] = out
        return out

    # -- translation ------------------------------------------------------------------------
    def position(self) -> Quantity:
        return self._linear_vec(("north", "east", "h"), (1.0, 1.0, 1.0))

    def velocity_ned(self) -> Quantity:
        return self._linear_vec(("north_dot", "east_dot", "h_dot"), (1.0, 1.0, -1.0))

    def accel_ned(self) -> Quantity:
        return self._linear_vec(("north_ddot", "east_ddot", "h_ddot"), (1.0, 1.0, -1.0))

    def wind(self) -> Quantity:
        if self.wind_input is not None:
            jac = {}
            if self.partials and self.input_partials:
                eye = np.eye(3)
                jac = {w: np.broadcast_to(eye[i], (self.N, 3)) for i, w in enumerate(("wind_n", "wind_e", "wind_d"))}
            return Quantity(np.asarray(self.wind_input, float), jac)
        return self._linear_vec(("wind_n", "wind_e", "wind_d"), (1.0, 1.0, 1.0))


def _air_velocity(k, geometry: Geometry) -> Quantity:
    if "uvw" in k._memo:
        return k._memo["uvw"]
    v, w = k.velocity_ned(), k.wind()
    rel = Quantity(v.val - w.val, _add_jac(v.jac, {s: -d for s, d in w.jac.items()}))
    L, dL = k.dcm()
    uvw = _rotate(L, dL, rel)
    if np.any(geometry.r_air):
        lever = _cross_const(k.omega(), geometry.r_air)
        uvw = Quantity(uvw.val + lever.val, _add_jac(uvw.jac, lever.jac))
    k._memo["uvw"] = uvw
    return uvw


def _specific_force(k, geometry: Geometry) -> Quantity:
    if "f" in k._memo:
        return k._memo["f"]
    a = k.accel_ned()
    if geometry.earth is None:
        a = Quantity(a.val - np.array([0.0, 0.0, geometry.gravity]), a.jac)
    else:
        # a + 2 Omega x v - g(h) u_down(north, east): the Coriolis term through the velocity
        # states, the tilted, height-dependent gravity through the position states.
        em = geometry.earth
        v = k.velocity_ned()
        C = 2.0 * _skew(em.omega_ned)
        pos = k.position()
        # Without a height state (no altitude channel: example 2) the magnitude is the
        # record's effective g; without north/east states the vertical is the site's.
        g_ned, dgn, dge, dgh = em.gravity_vector(pos.val[:, 0], pos.val[:, 1], pos.val[:, 2],
                                                 None if k.has("h") else geometry.gravity)
        jac = _add_jac(a.jac, {s: d @ C.T for s, d in v.jac.items()})
        extra = {}
        for col, dg in enumerate((dgn, dge, dgh)):
            for s, d in pos.jac.items():
                if np.any(d[:, col]):
                    extra[s] = extra[s] - dg * d[:, col:col + 1] if s in extra else -dg * d[:, col:col + 1]
        a = Quantity(a.val + v.val @ C.T - g_ned, _add_jac(jac, extra))
    L, dL = k.dcm()
    f = _rotate(L, dL, a)
    if np.any(geometry.r_acc):
        t1 = _cross_const(k.omega_dot(), geometry.r_acc)
        t2 = _centripetal(k.omega(), geometry.r_acc)
        f = Quantity(f.val + t1.val + t2.val, _add_jac(f.jac, t1.jac, t2.jac))
    k._memo["f"] = f
    return f


def _gyro_rates(k, geometry: Geometry) -> Quantity:
    """What rate gyros read: the body rates relative to the site frame and, on the rotating
    Earth (``geometry.earth``), the Earth's rotation in body axes, ``omega + L Omega_ned``
    (7.3e-5 rad/s at most; left out of the model it would be a 0.004-deg/s bias, which
    integrates to 0.7 deg of attitude over 180 s)."""
    if "gyro" in k._memo:
        return k._memo["gyro"]
    w = k.omega()
    if geometry.earth is not None:
        L, dL = k.dcm()
        earth = _rotate(L, dL, Quantity(np.broadcast_to(geometry.earth.omega_ned, (k.N, 3)), {}))
        w = Quantity(w.val + earth.val, _add_jac(w.jac, earth.jac))
    k._memo["gyro"] = w
    return w


def _one(k, name):
    z = np.zeros(k.N)
    return Quantity(k.s(name), {name: z + 1.0} if k.has(name) and getattr(k, "partials", True) else {})


def channel_value(name: str, k, geometry: Geometry | None = None) -> Quantity:
    """Model value of one channel and its partials.

    Parameters
    ----------
    name : str
        A key of :data:`CHANNELS`.
    k : EulerKinematics (or another attitude model's kinematics)
        Primitives of the state history.
    geometry : Geometry
        Sensor locations and gravity.

    Returns
    -------
    Quantity
        ``val`` shape (N,) in SI; ``jac`` {state: (N,)}.
    """
    geometry = geometry or Geometry()
    if name in ("phi", "theta", "psi"):
        if hasattr(k, "euler"):
            return k.euler(name)
        return _one(k, name)
    if name in ("p", "q", "r"):
        return _gyro_rates(k, geometry).comp("pqr".index(name))
    if name in ("ax", "ay", "az"):
        return _specific_force(k, geometry).comp(("ax", "ay", "az").index(name))
    if name in ("tas", "alpha", "beta"):
        uvw = _air_velocity(k, geometry)
        u, v, w = uvw.val[:, 0], uvw.val[:, 1], uvw.val[:, 2]
        tas, alpha, beta = frames.air_data_from_body_velocity(uvw.val)
        if name == "tas":
            g = uvw.val / tas[:, None]
        elif name == "alpha":
            uw2 = u * u + w * w
            g = np.stack([-w / uw2, np.zeros_like(u), u / uw2], 1)
            return Quantity(alpha, {s: np.einsum("ni,ni->n", g, d) for s, d in uvw.jac.items()})
        else:
            uw = np.sqrt(u * u + w * w)
            V2 = tas * tas
            g = np.stack([-v * u / (V2 * uw), uw / V2, -v * w / (V2 * uw)], 1)
        val = tas if name == "tas" else beta
        return Quantity(val, {s: np.einsum("ni,ni->n", g, d) for s, d in uvw.jac.items()})
    if name in ("range", "bearing"):
        pos = k.position()
        n, e, h = pos.val[:, 0], pos.val[:, 1], pos.val[:, 2]
        rng, brg = frames.radar_range_bearing(n, e, h)
        if name == "range":
            g = pos.val / rng[:, None]
            val = rng
        else:
            ne2 = n * n + e * e
            g = np.stack([-e / ne2, n / ne2, np.zeros_like(n)], 1)
            val = brg
        return Quantity(val, {s: np.einsum("ni,ni->n", g, d) for s, d in pos.jac.items()})
    if name in ("h", "north", "east"):
        return _one(k, name)
    if name in ("vn", "ve", "vd"):
        return k.velocity_ned().comp(("vn", "ve", "vd").index(name))
    if name in ("wind_n", "wind_e", "wind_d"):
        return k.wind().comp(("wind_n", "wind_e", "wind_d").index(name))
    if name in ("wind_speed", "wind_from"):
        wq = k.wind()
        wn, we = wq.val[:, 0], wq.val[:, 1]
        spd, frm = frames.wind_speed_direction(wn, we, "from")
        r2 = wn * wn + we * we
        if name == "wind_speed":
            g = np.stack([wn / spd, we / spd, np.zeros_like(wn)], 1)
            val = spd
        else:
            g = np.stack([-we / r2, wn / r2, np.zeros_like(wn)], 1)
            val = frm
        return Quantity(val, {s: np.einsum("ni,ni->n", g, d) for s, d in wq.jac.items()})
    raise KeyError(f"no measurement model for channel {name!r}; known: {sorted(CHANNELS)}")


def state_unit(name: str) -> str:
    """The SI unit of a state or parameter of the estimator (``phi`` rad, ``north_dot`` m s-1,
    ``wind_n`` m s-1, ``alpha_bias`` rad, ``tas_scale_factor`` 1, ``beta_delay`` s)."""
    if name.endswith("_scale_factor"):
        return "1"
    if name.endswith("_delay"):
        return "s"
    if name.endswith("_bias"):
        base = name[:-len("_bias")]
        return SI_UNITS[CHANNELS[base]] if base in CHANNELS else ""
    order = 2 if name.endswith("_ddot") else 1 if name.endswith("_dot") else 0
    base = name[:-5] if order == 2 else name[:-4] if order == 1 else name
    if base.startswith("wind"):
        return ("m s-1", "m s-2", "m s-3")[order]
    if base in ("phi", "theta", "psi", "p", "q", "r") or base.startswith("rot_"):
        order += 1 if base in ("p", "q", "r") else 0          # a rate chain starts at the rate
        return ("rad", "rad s-1", "rad s-2", "rad s-3")[order]
    if base in ("north", "east", "h"):
        return ("m", "m s-1", "m s-2")[order]
    return ""


def channel_states(name: str, names) -> set:
    """States of ``names`` that channel ``name`` depends on (structurally), by probing.

    Evaluates the channel at a generic state (all states 0.1 + index / 100, so no partial
    vanishes by accident) and returns the states with a non-zero partial.
    """
    return set(_channel_states(name, tuple(names)))


@functools.lru_cache(maxsize=512)
def _channel_states(name: str, names: tuple) -> frozenset:
    # memoized: the probe costs ~0.1 ms and an estimate asks it ~40 times with the same names
    names = list(names)
    X = (0.1 + np.arange(len(names)) / 100.0)[None, :].repeat(2, axis=0)
    k = EulerKinematics(X, names, wind_input=None if "wind_n" in names else np.full((2, 3), 0.3))
    g = Geometry(r_air=np.array([1.0, 0.2, 0.1]), r_acc=np.array([0.5, 0.1, 0.2]))
    q = channel_value(name, k, g)
    return frozenset(s for s, d in q.jac.items() if np.any(d != 0))
