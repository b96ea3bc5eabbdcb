"""Frames, attitude and flight-path geometry: the one place each of these is written.

Conventions (full table in ``docs/nomenclature.md``):

* Inertial frame: flat-Earth NED (x north, y east, z down), origin at the radar site.
  Altitude ``h`` is up, so the NED down coordinate is ``-h``.
* Body frame: x forward, y right wing, z down.
* Euler angles: 3-2-1 sequence, yaw ``psi`` about z, then pitch ``theta`` about the new y,
  then roll ``phi`` about the new x. All angles in radians.
* ``L = dcm_ned_to_body(phi, theta, psi)`` is the NED-to-body direction-cosine matrix:
  ``v_body = L @ v_ned``, ``L = R1(phi) R2(theta) R3(psi)``.
* Quaternion ``q = [qw, qx, qy, qz]`` (scalar first) "NED to body": the Hamilton
  quaternion of the rotation that carries the NED axes onto the body axes. Its active
  rotation matrix ``R(q)`` (``R(q) v = q (x) v (x) q*``) is the body-to-NED matrix ``L.T``,
  so ``dcm_from_quat(q) = R(q).T = L``. Canonical sign: ``qw >= 0``.
* Composition (Hamilton product ``(x)``): if ``a`` takes NED to frame 1 and ``b`` takes
  frame 1 to body, then ``quat_multiply(a, b)`` takes NED to body, and::

      dcm_from_quat(quat_multiply(a, b)) == dcm_from_quat(b) @ dcm_from_quat(a)

  Quaternions chain left to right in the order the rotations are applied; DCMs chain
  right to left. ``quat_from_euler(phi, theta, psi) == q_z(psi) (x) q_y(theta) (x) q_x(phi)``.
* Quaternion kinematics with body rates ``w = [p, q, r]``: ``q_dot = 0.5 q (x) [0, w]``.

Every function is pure and broadcasts over leading dimensions: scalars, ``(n,)`` series,
``(run, n)`` sweeps. Vectors are arrays whose last axis has length 3; matrices end in
``(3, 3)``; quaternions end in ``4``.
"""

from __future__ import annotations

import numpy as np

from testbed.units import G0

__all__ = [
    "G0",
    "WGS84_A",
    "WGS84_F",
    "WGS84_E2",
    "dcm_ned_to_body",
    "euler_from_dcm",
    "quat_from_euler",
    "euler_from_quat",
    "dcm_from_quat",
    "quat_from_dcm",
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_from_rotation_vector",
    "rotation_vector_from_quat",
    "euler_rate_matrix",
    "body_rate_matrix",
    "body_rates_from_euler_rates",
    "euler_rates_from_body_rates",
    "body_air_velocity",
    "air_data_from_body_velocity",
    "body_air_velocity_from_air_data",
    "specific_force_body",
    "radar_range_bearing",
    "wind_speed_direction",
    "wrap_angle",
    "geodetic_to_ecef",
    "ecef_to_ned_matrix",
    "ned_from_geodetic",
    "geodetic_from_ned",
    "local_to_site_rotation",
    "OMEGA_EARTH",
    "earth_rate_ned",
]

#: WGS-84 semi-major axis. [m]
WGS84_A = 6378137.0
#: WGS-84 flattening. [1]
WGS84_F = 1.0 / 298.257223563
#: WGS-84 first eccentricity squared. [1]
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
#: The Earth's rotation rate (WGS-84). [rad s-1]
OMEGA_EARTH = 7.292115e-5

# Below this |cos(theta)| the 3-2-1 Euler angles are at gimbal lock: roll and yaw are no
# longer separable, so euler_from_dcm / euler_from_quat put all of the rotation about the
# vertical into psi and return phi = 0. 1e-12 is ~1e-10 deg from the pole: far below any
# attitude an aircraft or an estimator produces, far above rounding noise (~1e-16).
_GIMBAL_EPS = 1e-12


def _f(x):
    return np.asarray(x, dtype=float)


def _matvec(M, v):
    """``M @ v`` for stacks: ``M`` (..., 3, 3), ``v`` (..., 3) -> (..., 3)."""
    return np.matmul(M, _f(v)[..., None])[..., 0]


# --------------------------------------------------------------------------------------
# Euler angles and direction-cosine matrices
# --------------------------------------------------------------------------------------
def dcm_ned_to_body(phi, theta, psi):
    """NED-to-body direction-cosine matrix of 3-2-1 Euler angles.

    Parameters
    ----------
    phi, theta, psi : array_like, broadcastable shapes (...)
        Roll, pitch and yaw (heading). [rad]

    Returns
    -------
    L : ndarray, shape (..., 3, 3)
        ``v_body = L @ v_ned``; ``L = R1(phi) R2(theta) R3(psi)``. [1]
    """
    phi, theta, psi = np.broadcast_arrays(_f(phi), _f(theta), _f(psi))
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    L = np.empty(phi.shape + (3, 3))
    L[..., 0, 0] = ct * cp
    L[..., 0, 1] = ct * sp
    L[..., 0, 2] = -st
    L[..., 1, 0] = sf * st * cp - cf * sp
    L[..., 1, 1] = sf * st * sp + cf * cp
    L[..., 1, 2] = sf * ct
    L[..., 2, 0] = cf * st * cp + sf * sp
    L[..., 2, 1] = cf * st * sp - sf * cp
    L[..., 2, 2] = cf * ct
    return L


def _half_open(angle):
    """``angle`` (from atan2) with -pi replaced by pi: in (-pi, pi]."""
    return np.where(angle <= -np.pi, np.pi, angle)[()]


def euler_from_dcm(L):
    """3-2-1 Euler angles of a NED-to-body DCM.

    Parameters
    ----------
    L : array_like, shape (..., 3, 3)
        NED-to-body direction-cosine matrix (orthonormal). [1]

    Returns
    -------
    phi : ndarray, shape (...)
        Roll in (-pi, pi]. [rad]
    theta : ndarray, shape (...)
        Pitch in [-pi/2, pi/2]. [rad]
    psi : ndarray, shape (...)
        Yaw in (-pi, pi]. [rad]

    Notes
    -----
    Pitch uses ``atan2(-L13, hypot(L23, L33))``, accurate near +-90 deg where ``asin``
    loses digits. At gimbal lock (``|cos theta| < 1e-12``) roll is set to 0 and the whole
    rotation about the vertical is returned in ``psi``, so the angles still reproduce ``L``.
    """
    L = _f(L)
    theta = np.arctan2(-L[..., 0, 2], np.hypot(L[..., 1, 2], L[..., 2, 2]))
    # atan2 gives -pi for a -0.0 or a -1e-16 sine: (-pi, pi] is promised, so -pi is pi
    phi = _half_open(np.arctan2(L[..., 1, 2], L[..., 2, 2]))
    psi = _half_open(np.arctan2(L[..., 0, 1], L[..., 0, 0]))
    lock = np.hypot(L[..., 0, 0], L[..., 0, 1]) < _GIMBAL_EPS
    if np.any(lock):
        # At theta = +-pi/2 rows 2 give L21 = -sin(psi -+ phi), L22 = cos(psi -+ phi):
        # with phi = 0 this is psi = atan2(-L21, L22) for both signs of theta.
        psi_lock = _half_open(np.arctan2(-L[..., 1, 0], L[..., 1, 1]))
        # np.where gives 0-d arrays for scalar input: back to the scalars the other branch gives
        phi = np.where(lock, 0.0, phi)[()]
        psi = np.where(lock, psi_lock, psi)[()]
    return phi, theta, psi


# --------------------------------------------------------------------------------------
# Quaternions
# --------------------------------------------------------------------------------------
def quat_normalize(q):
    """Unit quaternion with the canonical sign ``qw >= 0``.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Non-zero quaternion ``[qw, qx, qy, qz]``. [1]

    Returns
    -------
    ndarray, shape (..., 4)
        ``q / |q|``, negated where ``qw < 0`` (same rotation). [1]
    """
    q = _f(q)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quat_normalize: expected shape (..., 4), got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("quat_normalize: a zero quaternion has no rotation")
    sign = np.where(q[..., :1] < 0.0, -1.0, 1.0)
    return q * (sign / n)


def quat_from_euler(phi, theta, psi):
    """NED-to-body quaternion of 3-2-1 Euler angles.

    Parameters
    ----------
    phi, theta, psi : array_like, broadcastable shapes (...)
        Roll, pitch, yaw. [rad]

    Returns
    -------
    q : ndarray, shape (..., 4)
        ``[qw, qx, qy, qz] = q_z(psi) (x) q_y(theta) (x) q_x(phi)``, unit, ``qw >= 0``. [1]
    """
    phi, theta, psi = np.broadcast_arrays(_f(phi), _f(theta), _f(psi))
    cf, sf = np.cos(phi / 2), np.sin(phi / 2)
    ct, st = np.cos(theta / 2), np.sin(theta / 2)
    cp, sp = np.cos(psi / 2), np.sin(psi / 2)
    q = np.stack(
        [
            cf * ct * cp + sf * st * sp,
            sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp,
            cf * ct * sp - sf * st * cp,
        ],
        axis=-1,
    )
    return np.where(q[..., :1] < 0.0, -q, q)


def dcm_from_quat(q):
    """NED-to-body DCM of a NED-to-body quaternion.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        ``[qw, qx, qy, qz]``, non-zero; it is normalised here, so a slightly
        non-unit quaternion (integration drift) still gives an orthonormal ``L``. [1]

    Returns
    -------
    L : ndarray, shape (..., 3, 3)
        ``v_body = L @ v_ned``; equals ``dcm_ned_to_body(*euler_from_quat(q))``. [1]
    """
    q = _f(q)
    n2 = np.sum(q * q, axis=-1)
    w, x, y, z = (q[..., i] for i in range(4))
    s = 2.0 / n2
    L = np.empty(q.shape[:-1] + (3, 3))
    # L is the transpose of the active rotation matrix R(q) (body-to-NED).
    L[..., 0, 0] = 1.0 - s * (y * y + z * z)
    L[..., 0, 1] = s * (x * y + w * z)
    L[..., 0, 2] = s * (x * z - w * y)
    L[..., 1, 0] = s * (x * y - w * z)
    L[..., 1, 1] = 1.0 - s * (x * x + z * z)
    L[..., 1, 2] = s * (y * z + w * x)
    L[..., 2, 0] = s * (x * z + w * y)
    L[..., 2, 1] = s * (y * z - w * x)
    L[..., 2, 2] = 1.0 - s * (x * x + y * y)
    return L


def quat_from_dcm(L):
    """NED-to-body quaternion of a NED-to-body DCM (Shepperd's method).

    Parameters
    ----------
    L : array_like, shape (..., 3, 3)
        Orthonormal NED-to-body DCM. [1]

    Returns
    -------
    q : ndarray, shape (..., 4)
        Unit quaternion, ``qw >= 0``. [1]

    Notes
    -----
    Each element is recovered from the largest of ``qw^2, qx^2, qy^2, qz^2`` so that no
    division by a small number occurs (accurate for every rotation, including 180 deg).
    """
    L = _f(L)
    m00, m01, m02 = L[..., 0, 0], L[..., 0, 1], L[..., 0, 2]
    m10, m11, m12 = L[..., 1, 0], L[..., 1, 1], L[..., 1, 2]
    m20, m21, m22 = L[..., 2, 0], L[..., 2, 1], L[..., 2, 2]
    # 4 q_i^2 from the diagonal; the off-diagonal sums/differences give 4 q_i q_j.
    d = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=-1,
    )
    k = np.argmax(d, axis=-1)
    wx, wy, wz = m12 - m21, m20 - m02, m01 - m10  # 4 qw qx, 4 qw qy, 4 qw qz
    xy, xz, yz = m01 + m10, m02 + m20, m12 + m21  # 4 qx qy, 4 qx qz, 4 qy qz
    cand = np.stack(
        [
            np.stack([d[..., 0], wx, wy, wz], -1),
            np.stack([wx, d[..., 1], xy, xz], -1),
            np.stack([wy, xy, d[..., 2], yz], -1),
            np.stack([wz, xz, yz, d[..., 3]], -1),
        ],
        axis=-2,
    )
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(q)


def euler_from_quat(q):
    """3-2-1 Euler angles of a NED-to-body quaternion.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        ``[qw, qx, qy, qz]``, non-zero (normalised here). [1]

    Returns
    -------
    phi, theta, psi : ndarray, shape (...)
        Roll, pitch, yaw with the ranges and gimbal-lock rule of :func:`euler_from_dcm`. [rad]
    """
    return euler_from_dcm(dcm_from_quat(q))


def quat_multiply(q1, q2):
    """Hamilton product ``q1 (x) q2`` (scalar first).

    Parameters
    ----------
    q1, q2 : array_like, broadcastable shapes (..., 4)
        Quaternions ``[w, x, y, z]``. [1]

    Returns
    -------
    ndarray, shape (..., 4)
        The product, not renormalised or sign-canonicalised. With NED-to-body
        quaternions, ``dcm_from_quat(quat_multiply(a, b)) == dcm_from_quat(b) @
        dcm_from_quat(a)`` (``a`` applied first). [1]
    """
    q1, q2 = _f(q1), _f(q2)
    w1, x1, y1, z1 = (q1[..., i] for i in range(4))
    w2, x2, y2, z2 = (q2[..., i] for i in range(4))
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(q):
    """Conjugate ``[w, -x, -y, -z]``; the inverse of a unit quaternion (body-to-NED).

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Quaternion. [1]

    Returns
    -------
    ndarray, shape (..., 4)
    """
    q = _f(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_from_rotation_vector(rv):
    """Unit quaternion of a rotation vector (axis times angle, right-handed).

    Parameters
    ----------
    rv : array_like, shape (..., 3)
        Rotation by ``|rv|`` about ``rv / |rv|``. [rad]

    Returns
    -------
    q : ndarray, shape (..., 4)
        ``[cos(a/2), sin(a/2) rv/a]`` with ``a = |rv|``, sign-canonicalised to
        ``qw >= 0`` (for ``a > pi`` that is the same rotation by ``2 pi - a`` the other
        way). Same convention as :func:`quat_from_euler`:
        ``quat_from_rotation_vector([phi, 0, 0]) == quat_from_euler(phi, 0, 0)``.
        Exact at ``rv = 0`` (series for small angles). [1]
    """
    rv = _f(rv)
    a = np.linalg.norm(rv, axis=-1)
    small = a < 1e-4
    a_safe = np.where(small, 1.0, a)
    # sin(a/2)/a = 1/2 - a^2/48 + ...; truncation error a^4/3840 < 3e-20 for a < 1e-4.
    k = np.where(small, 0.5 - a * a / 48.0, np.sin(a_safe / 2) / a_safe)
    q = np.concatenate([np.cos(a / 2)[..., None], rv * k[..., None]], axis=-1)
    return np.where(q[..., :1] < 0.0, -q, q)


def rotation_vector_from_quat(q):
    """Rotation vector of a quaternion (inverse of :func:`quat_from_rotation_vector`).

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Non-zero quaternion (normalised and sign-canonicalised here). [1]

    Returns
    -------
    rv : ndarray, shape (..., 3)
        Axis times angle, angle in [0, pi]. [rad]
    """
    q = quat_normalize(q)
    w, v = q[..., 0], q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    small = s < 1e-4
    s_safe = np.where(small, 1.0, s)
    # angle/s = 2 atan2(s, w)/s = (2/w) (1 - s^2/(3 w^2) + ...) with w ~ 1 when s is small.
    k = np.where(small, (2.0 / w) * (1.0 - s * s / (3.0 * w * w)), 2.0 * np.arctan2(s, w) / s_safe)
    return v * k[..., None]


# --------------------------------------------------------------------------------------
# Euler kinematics
# --------------------------------------------------------------------------------------
def body_rate_matrix(phi, theta):
    """Matrix ``E`` with ``[p, q, r] = E @ [phi_dot, theta_dot, psi_dot]``.

    Parameters
    ----------
    phi, theta : array_like, broadcastable shapes (...)
        Roll, pitch. [rad]

    Returns
    -------
    E : ndarray, shape (..., 3, 3)
        ``[[1, 0, -sin th], [0, cos ph, sin ph cos th], [0, -sin ph, cos ph cos th]]``. [1]
    """
    phi, theta = np.broadcast_arrays(_f(phi), _f(theta))
    cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    E = np.zeros(phi.shape + (3, 3))
    E[..., 0, 0] = 1.0
    E[..., 0, 2] = -st
    E[..., 1, 1] = cf
    E[..., 1, 2] = sf * ct
    E[..., 2, 1] = -sf
    E[..., 2, 2] = cf * ct
    return E


def euler_rate_matrix(phi, theta):
    """Matrix ``H`` with ``[phi_dot, theta_dot, psi_dot] = H @ [p, q, r]``; ``H = E^-1``.

    Parameters
    ----------
    phi, theta : array_like, broadcastable shapes (...)
        Roll, pitch; ``cos(theta) != 0``. [rad]

    Returns
    -------
    H : ndarray, shape (..., 3, 3)
        ``[[1, sin ph tan th, cos ph tan th], [0, cos ph, -sin ph],
        [0, sin ph / cos th, cos ph / cos th]]``. Singular at ``theta = +-pi/2``. [1]
    """
    phi, theta = np.broadcast_arrays(_f(phi), _f(theta))
    cf, sf, ct, tt = np.cos(phi), np.sin(phi), np.cos(theta), np.tan(theta)
    H = np.zeros(phi.shape + (3, 3))
    H[..., 0, 0] = 1.0
    H[..., 0, 1] = sf * tt
    H[..., 0, 2] = cf * tt
    H[..., 1, 1] = cf
    H[..., 1, 2] = -sf
    H[..., 2, 1] = sf / ct
    H[..., 2, 2] = cf / ct
    return H


def body_rates_from_euler_rates(phi, theta, phi_dot, theta_dot, psi_dot):
    """Body angular rates from Euler-angle rates (3-2-1).

    Parameters
    ----------
    phi, theta : array_like, shape (...)
        Roll, pitch. [rad]
    phi_dot, theta_dot, psi_dot : array_like, shape (...)
        Euler-angle rates. [rad s-1]

    Returns
    -------
    p, q, r : ndarray, shape (...)
        Body-axis roll, pitch, yaw rates of body relative to NED. [rad s-1]
        ``p = phi_dot - psi_dot sin th``; ``q = theta_dot cos ph + psi_dot sin ph cos th``;
        ``r = -theta_dot sin ph + psi_dot cos ph cos th``.
    """
    phi, theta = _f(phi), _f(theta)
    phi_dot, theta_dot, psi_dot = _f(phi_dot), _f(theta_dot), _f(psi_dot)
    cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    p = phi_dot - psi_dot * st
    q = theta_dot * cf + psi_dot * sf * ct
    r = -theta_dot * sf + psi_dot * cf * ct
    return p, q, r


def euler_rates_from_body_rates(phi, theta, p, q, r):
    """Euler-angle rates from body angular rates (3-2-1); inverse of the above.

    Parameters
    ----------
    phi, theta : array_like, shape (...)
        Roll, pitch; ``cos(theta) != 0``. [rad]
    p, q, r : array_like, shape (...)
        Body rates. [rad s-1]

    Returns
    -------
    phi_dot, theta_dot, psi_dot : ndarray, shape (...)
        [rad s-1]. ``phi_dot = p + (q sin ph + r cos ph) tan th``;
        ``theta_dot = q cos ph - r sin ph``; ``psi_dot = (q sin ph + r cos ph) / cos th``.
    """
    phi, theta = _f(phi), _f(theta)
    p, q, r = _f(p), _f(q), _f(r)
    cf, sf, ct = np.cos(phi), np.sin(phi), np.cos(theta)
    qr = q * sf + r * cf
    psi_dot = qr / ct
    phi_dot = p + psi_dot * np.sin(theta)
    theta_dot = q * cf - r * sf
    return phi_dot, theta_dot, psi_dot


# --------------------------------------------------------------------------------------
# Air data, specific force, radar, wind
# --------------------------------------------------------------------------------------
def body_air_velocity(L, v_ned, wind_ned):
    """Velocity relative to the air mass, in body axes.

    Parameters
    ----------
    L : array_like, shape (..., 3, 3)
        NED-to-body DCM. [1]
    v_ned : array_like, shape (..., 3)
        Inertial velocity ``[vn, ve, vd]``. [m s-1]
    wind_ned : array_like, shape (..., 3)
        Air-mass velocity ``[wind_n, wind_e, wind_d]`` (down positive). [m s-1]

    Returns
    -------
    uvw : ndarray, shape (..., 3)
        ``L @ (v_ned - wind_ned)``. [m s-1]
    """
    return _matvec(L, _f(v_ned) - _f(wind_ned))


def air_data_from_body_velocity(uvw):
    """True airspeed, angle of attack and sideslip of the body-axis air velocity.

    Parameters
    ----------
    uvw : array_like, shape (..., 3)
        Air-relative velocity in body axes ``[u, v, w]``. [m s-1]

    Returns
    -------
    tas : ndarray, shape (...)
        ``|uvw|``. [m s-1]
    alpha : ndarray, shape (...)
        ``atan2(w, u)``, positive nose up relative to the airflow. [rad]
    beta : ndarray, shape (...)
        ``asin(v / tas)``, positive with the relative wind from the right; 0 where
        ``tas == 0``. [rad]
    """
    uvw = _f(uvw)
    u, v, w = uvw[..., 0], uvw[..., 1], uvw[..., 2]
    tas = np.sqrt(u * u + v * v + w * w)
    alpha = np.arctan2(w, u)
    ratio = np.divide(v, tas, out=np.zeros_like(tas), where=tas > 0)
    beta = np.arcsin(np.clip(ratio, -1.0, 1.0))
    return tas, alpha, beta


def body_air_velocity_from_air_data(tas, alpha, beta):
    """Body-axis air velocity ``[u, v, w]`` of airspeed, angle of attack and sideslip.

    The inverse of :func:`air_data_from_body_velocity`:
    ``u = V cos(alpha) cos(beta)``, ``v = V sin(beta)``, ``w = V sin(alpha) cos(beta)``.

    Parameters
    ----------
    tas, alpha, beta : array_like, shape (...)
        [m s-1], [rad], [rad]

    Returns
    -------
    uvw : ndarray, shape (..., 3) [m s-1]
    """
    tas, alpha, beta = _f(tas), _f(alpha), _f(beta)
    cb = np.cos(beta)
    return np.stack([tas * np.cos(alpha) * cb, tas * np.sin(beta), tas * np.sin(alpha) * cb], axis=-1)


def specific_force_body(L, accel_ned, gravity=G0):
    """Specific force (accelerometer reading at the c.g.) in body axes, flat Earth.

    Parameters
    ----------
    L : array_like, shape (..., 3, 3)
        NED-to-body DCM. [1]
    accel_ned : array_like, shape (..., 3)
        Inertial acceleration ``[n_dd, e_dd, d_dd]``. [m s-2]
    gravity : float or array_like, shape (...), optional
        Gravity magnitude, acting along +down. [m s-2]

    Returns
    -------
    f : ndarray, shape (..., 3)
        ``L @ (accel_ned - [0, 0, g])``; about ``[0, 0, -g]`` in level flight. [m s-2]
    """
    a = np.array(accel_ned, dtype=float, copy=True)
    a[..., 2] = a[..., 2] - _f(gravity)
    return _matvec(L, a)


def radar_range_bearing(north, east, h):
    """Slant range and bearing from a radar at the origin.

    Parameters
    ----------
    north, east : array_like, shape (...)
        Position relative to the radar site. [m]
    h : array_like, shape (...)
        Altitude above the radar site, up positive. [m]

    Returns
    -------
    range : ndarray, shape (...)
        ``sqrt(north^2 + east^2 + h^2)``. [m]
    bearing : ndarray, shape (...)
        ``atan2(east, north)``, clockwise from north, in (-pi, pi]. [rad]
    """
    north, east, h = _f(north), _f(east), _f(h)
    # a -0.0 east (due south) gave -pi: (-pi, pi] is promised
    return np.sqrt(north * north + east * east + h * h), _half_open(np.arctan2(east, north))


def wind_speed_direction(wind_n, wind_e, convention="from"):
    """Horizontal wind speed and direction.

    Parameters
    ----------
    wind_n, wind_e : array_like, shape (...)
        Air-mass velocity, north and east components (where the air goes). [m s-1]
    convention : {"from", "to"}
        ``"from"``: direction the wind blows FROM (met/pilot convention),
        ``atan2(-wind_e, -wind_n)``; ``"to"``: direction it blows toward,
        ``atan2(wind_e, wind_n)``.

    Returns
    -------
    speed : ndarray, shape (...)
        ``hypot(wind_n, wind_e)``. [m s-1]
    direction : ndarray, shape (...)
        Clockwise from north, in (-pi, pi]. A wind blowing toward the east
        (``wind_e > 0``, "westerly") is FROM -pi/2 (= 270 deg). [rad]
    """
    wind_n, wind_e = _f(wind_n), _f(wind_e)
    speed = np.hypot(wind_n, wind_e)
    if convention == "from":
        # "+ 0.0" turns -0.0 into +0.0 so a pure northerly/southerly flow gives +pi, not -pi.
        direction = np.arctan2(-wind_e + 0.0, -wind_n + 0.0)
    elif convention == "to":
        direction = np.arctan2(wind_e + 0.0, wind_n + 0.0)
    else:
        raise ValueError(f"wind_speed_direction: convention must be 'from' or 'to', got {convention!r}")
    return speed, direction


def wrap_angle(a):
    """Wrap angles to [-pi, pi).

    Parameters
    ----------
    a : array_like, shape (...)
        Angle. [rad]

    Returns
    -------
    ndarray, shape (...)
        ``a + 2 pi k`` in [-pi, pi). [rad]
    """
    w = np.mod(_f(a) + np.pi, 2.0 * np.pi) - np.pi
    # np.mod of a tiny negative number can round to exactly 2 pi, giving +pi.
    return np.where(w >= np.pi, w - 2.0 * np.pi, w)


# --------------------------------------------------------------------------------------
# Geodetic (WGS-84)
# --------------------------------------------------------------------------------------
def geodetic_to_ecef(lat, lon, alt):
    """Earth-centred Earth-fixed position of a WGS-84 geodetic point.

    Parameters
    ----------
    lat, lon : array_like, broadcastable shapes (...)
        Geodetic latitude and longitude. [rad]
    alt : array_like, shape (...)
        Height above the WGS-84 ellipsoid. [m]

    Returns
    -------
    ndarray, shape (..., 3)
        ``[x, y, z]`` ECEF. [m]
    """
    lat, lon, alt = np.broadcast_arrays(_f(lat), _f(lon), _f(alt))
    sl, cl = np.sin(lat), np.cos(lat)
    N = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)  # prime-vertical radius of curvature
    return np.stack(
        [(N + alt) * cl * np.cos(lon), (N + alt) * cl * np.sin(lon), (N * (1.0 - WGS84_E2) + alt) * sl],
        axis=-1,
    )


def ecef_to_ned_matrix(lat0, lon0):
    """Rotation from ECEF axes to the local NED axes at a geodetic point.

    Parameters
    ----------
    lat0, lon0 : array_like, broadcastable shapes (...)
        Geodetic latitude and longitude of the local origin. [rad]

    Returns
    -------
    C : ndarray, shape (..., 3, 3)
        ``v_ned = C @ v_ecef``. [1]
    """
    lat0, lon0 = np.broadcast_arrays(_f(lat0), _f(lon0))
    sl, cl, so, co = np.sin(lat0), np.cos(lat0), np.sin(lon0), np.cos(lon0)
    C = np.empty(lat0.shape + (3, 3))
    C[..., 0, 0], C[..., 0, 1], C[..., 0, 2] = -sl * co, -sl * so, cl
    C[..., 1, 0], C[..., 1, 1], C[..., 1, 2] = -so, co, 0.0
    C[..., 2, 0], C[..., 2, 1], C[..., 2, 2] = -cl * co, -cl * so, -sl
    return C


def ned_from_geodetic(lat, lon, alt, lat0, lon0, alt0):
    """Local NED coordinates of geodetic points relative to a geodetic origin.

    Parameters
    ----------
    lat, lon : array_like, shape (...)
        Geodetic latitude, longitude of the points. [rad]
    alt : array_like, shape (...)
        Height above the ellipsoid. [m]
    lat0, lon0, alt0 : float or array_like broadcastable to (...)
        The origin (e.g. the radar site). [rad, rad, m]

    Returns
    -------
    ndarray, shape (..., 3)
        ``[north, east, down]`` in the tangent plane at the origin (exact ellipsoid
        geometry, no flat-Earth approximation); altitude above the origin's tangent plane
        is ``-down``, which differs from ``alt - alt0`` by Earth curvature,
        about ``d^2 / (2 R)`` (7.8 m at 10 km range). [m]
    """
    d = geodetic_to_ecef(lat, lon, alt) - geodetic_to_ecef(lat0, lon0, alt0)
    return _matvec(ecef_to_ned_matrix(lat0, lon0), d)


def geodetic_from_ned(north: float, east: float, up: float, lat0: float, lon0: float, alt0: float):
    """Geodetic point whose tangent-plane coordinates at the origin are (north, east, up).

    The inverse of :func:`ned_from_geodetic` (with ``up = -down``); scalars. [m, rad]

    Solved by fixed-point iteration on :func:`ned_from_geodetic` (converges to
    < 1 mm in three steps for points within a few hundred km).
    """
    R = WGS84_A
    lat = lat0 + north / R
    lon = lon0 + east / (R * np.cos(lat0))
    alt = alt0 + up
    for _ in range(6):
        n, e, d = ned_from_geodetic(lat, lon, alt, lat0, lon0, alt0)
        lat += (north - n) / R
        lon += (east - e) / (R * np.cos(lat))
        alt += (up + d)
    return float(lat), float(lon), float(alt)


def earth_rate_ned(lat):
    """The Earth's rotation in the NED axes at geodetic latitude ``lat``.

    Parameters
    ----------
    lat : array_like, shape (...)
        Geodetic latitude. [rad]

    Returns
    -------
    ndarray, shape (..., 3)
        ``OMEGA_EARTH [cos lat, 0, -sin lat]``. [rad s-1]
    """
    lat = _f(lat)
    return OMEGA_EARTH * np.stack([np.cos(lat), np.zeros_like(lat), -np.sin(lat)], -1)


def local_to_site_rotation(lat, lon, lat0, lon0):
    """Rotation from the local NED axes at points (lat, lon) to the NED axes at a site.

    Parameters
    ----------
    lat, lon : array_like, shape (...)
        Geodetic latitude and longitude of the points. [rad]
    lat0, lon0 : float
        The site (the flat frame's origin). [rad]

    Returns
    -------
    T : ndarray, shape (..., 3, 3)
        ``v_site = T @ v_local``; a body DCM becomes ``L_site = L_local @ T^T``. [1]
    """
    C0 = ecef_to_ned_matrix(lat0, lon0)
    Cl = ecef_to_ned_matrix(lat, lon)
    return np.einsum("...ij,...kj->...ik", C0, Cl)
