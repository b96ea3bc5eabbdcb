"""Sensor error models: pure, vectorized functions from true signals to sensor readings.

Every function here is pure (arrays in, arrays out, no I/O, no module state). Signals are
arrays whose LAST axis is time: ``(n,)`` for one record, ``(runs, n)`` for a stack of
realizations; deterministic models broadcast over any leading dimensions. Random models
take a :class:`numpy.random.Generator` (see :func:`channel_stream`) and draw ONE array per
call, so realization ``k`` of a ``(K, n)`` draw is the same for every ``K > k``.

The error chain that :func:`testbed.sensors.sense.sense` builds from these pieces is, for a
channel with true reading ``x(t)`` at the sensor's location::

    y(t_k) = Q[ (1 + s) * lag_tau(x)(t_k - delay) + bias + drift(t_k) + noise_k ]

sampled at the channel's instants ``t_k`` and set to NaN in dropouts, with ``Q`` the
quantizer. Without lag, drift and quantization this is the contract's
``measured(t) = (1 + s) * true(t - delay) + bias + noise``.
"""

from __future__ import annotations

import hashlib

import numpy as np
from scipy.signal import lfilter

__all__ = [
    "stable_key",
    "channel_stream",
    "sample_indices",
    "delay_signal",
    "first_order_lag",
    "scale_and_bias",
    "white_noise",
    "random_walk",
    "quantize",
    "dropout_mask",
    "hold_indices",
    "sigma_from_percent_of_range",
    "angular_acceleration",
    "specific_force_at",
    "air_velocity_at",
    "point_offset_ned",
]

# Relative tolerance on time comparisons (sample instants against the truth grid, grid
# uniformity). Truth grids are built as k * dt in float64, whose rounding error is ~1e-16
# relative; 1e-9 is far above that and far below any physical time step.
_TIME_RTOL = 1e-9


# --------------------------------------------------------------------------------------
# Random streams
# --------------------------------------------------------------------------------------
def stable_key(text: str) -> int:
    """A 64-bit integer fixed by ``text`` alone (BLAKE2b), the same on every run and machine.

    Python's ``hash`` is salted per process, so it cannot key reproducible random streams.
    """
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")


def channel_stream(seed: int, channel: str, component: str) -> np.random.Generator:
    """The random stream of one error component of one channel.

    Parameters
    ----------
    seed : int
        Non-negative master seed of the measurement record.
    channel : str
        Channel (contract variable) name, e.g. ``"alpha"``.
    component : str
        Error component, e.g. ``"noise"``, ``"drift"``, ``"dropout_start"``.

    Returns
    -------
    numpy.random.Generator
        PCG64 generator seeded by ``SeedSequence(seed, spawn_key=(key(channel),
        key(component)))``: streams of different channels or components are independent,
        and adding, removing or reordering channels changes no other channel's stream.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    ss = np.random.SeedSequence(int(seed), spawn_key=(stable_key(channel), stable_key(component)))
    return np.random.Generator(np.random.PCG64(ss))


# --------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------
def sample_indices(time, rate=None, phase=0.0):
    """Indices of a sampler's instants on a truth time grid.

    The ideal instants are ``time[0] + phase + k / rate`` (k = 0, 1, ...) up to
    ``time[-1]``; each is snapped to the NEAREST grid instant, so a rate that does not
    divide the grid rate samples with a jitter of at most half a grid step (the recorded
    time of each sample is the grid instant, and so is the value).

    Parameters
    ----------
    time : array_like, shape (n,)
        Strictly increasing truth instants. [s]
    rate : float or None
        Sampling rate, at most the grid rate; None samples every grid instant. [Hz]
    phase : float
        Delay of the first sample after ``time[0]``, ``>= 0``. [s]

    Returns
    -------
    idx : ndarray of int, shape (m,)
        Strictly increasing indices into ``time``.
    """
    time = np.asarray(time, dtype=float)
    n = time.size
    if rate is None:
        if phase:
            raise ValueError("sample_indices: a phase needs a rate")
        return np.arange(n)
    if not rate > 0:
        raise ValueError(f"sample_indices: rate must be > 0, got {rate!r}")
    span = time[-1] - time[0] - phase
    if span < -_TIME_RTOL * max(abs(time[-1]), 1.0):
        return np.zeros(0, dtype=int)
    count = int(np.floor(span * rate * (1.0 + _TIME_RTOL) + _TIME_RTOL)) + 1
    ideal = time[0] + phase + np.arange(count) / rate
    right = np.clip(np.searchsorted(time, ideal), 1, n - 1)
    left = right - 1
    idx = np.where(ideal - time[left] <= time[right] - ideal, left, right)
    return np.unique(idx)


def hold_indices(sample_idx, out_idx):
    """For each output instant, the position of the latest sample at or before it.

    Parameters
    ----------
    sample_idx : array_like of int, shape (m,)
        Grid indices of a channel's samples, increasing.
    out_idx : array_like of int, shape (N,)
        Grid indices of the output time axis, increasing.

    Returns
    -------
    pos : ndarray of int, shape (N,)
        Position in ``sample_idx`` of the sample a sample-and-hold recorder shows at each
        output instant; ``-1`` before the first sample.
    """
    return np.searchsorted(np.asarray(sample_idx), np.asarray(out_idx), side="right") - 1


# --------------------------------------------------------------------------------------
# Deterministic error models
# --------------------------------------------------------------------------------------
def delay_signal(time, x, delay):
    """Pure time delay: ``y(t) = x(t - delay)``, linear interpolation on the grid.

    A transport delay, not a lag (:func:`first_order_lag` is the lag): a channel sampled at
    ``t_k`` reads ``x(t_k - delay)``, the convention the estimation's ``{channel}_delay``
    recovers. Linear interpolation of a grid of step ``dt`` errs by at most
    ``dt^2/8 |x''|`` (1e-6 rad on the 20 Hz truths' alpha).

    Parameters
    ----------
    time : array_like, shape (n,)
        Strictly increasing instants. [s]
    x : array_like, shape (..., n)
        Signal on ``time``.
    delay : float
        Delay, ``>= 0``. [s]

    Returns
    -------
    y : ndarray, shape (..., n)
        Delayed signal. Before ``time[0] + delay`` the sensor shows ``x(time[0])`` (it sat at
        the initial condition before the record began). Exact for an integer number of grid
        steps and for signals linear between grid instants.
    """
    time = np.asarray(time, dtype=float)
    x = np.asarray(x, dtype=float)
    if delay < 0:
        raise ValueError(f"delay_signal: delay must be >= 0, got {delay!r}")
    if delay == 0 or time.size < 2:
        return x.copy()
    tq = time - delay
    i = np.clip(np.searchsorted(time, tq, side="right") - 1, 0, time.size - 2)
    w = np.clip((tq - time[i]) / (time[i + 1] - time[i]), 0.0, 1.0)
    return x[..., i] * (1.0 - w) + x[..., i + 1] * w


def first_order_lag(time, x, time_constant):
    """First-order lag ``tau * y' + y = x``, discretized exactly on the grid.

    The input is taken as linear between grid instants (the same interpolation as
    :func:`delay_signal`); for such an input the recursion below is the exact solution:
    with ``a = exp(-dt / tau)`` and ``b = 1 - tau * (1 - a) / dt``::

        y[k+1] = a * y[k] + (1 - a - b) * x[k] + b * x[k+1]

    Parameters
    ----------
    time : array_like, shape (n,)
        Strictly increasing instants. [s]
    x : array_like, shape (..., n)
        Input signal.
    time_constant : float
        ``tau >= 0``; 0 returns the input. [s]

    Returns
    -------
    y : ndarray, shape (..., n)
        Sensor output, starting in steady state: ``y[0] = x[0]``.
    """
    time = np.asarray(time, dtype=float)
    x = np.asarray(x, dtype=float)
    tau = float(time_constant)
    if tau < 0:
        raise ValueError(f"first_order_lag: time constant must be >= 0, got {tau!r}")
    if tau == 0 or time.size < 2:
        return x.copy()
    dt = np.diff(time)
    one_minus_a = -np.expm1(-dt / tau)  # 1 - a without cancellation when dt << tau
    a = 1.0 - one_minus_a
    b = 1.0 - tau * one_minus_a / dt
    if np.allclose(dt, dt[0], rtol=_TIME_RTOL, atol=0.0):
        a0, b0 = a[0], b[0]
        zi = (1.0 - b0) * x[..., :1]  # steady state at x[0]
        y, _ = lfilter([b0, 1.0 - a0 - b0], [1.0, -a0], x, axis=-1, zi=zi)
        return y
    # Non-uniform grid: the same recursion with per-step coefficients.
    y = np.empty_like(x)
    y[..., 0] = x[..., 0]
    for k in range(dt.size):
        y[..., k + 1] = a[k] * y[..., k] + (1.0 - a[k] - b[k]) * x[..., k] + b[k] * x[..., k + 1]
    return y


def scale_and_bias(x, scale_factor=0.0, bias=0.0):
    """``(1 + scale_factor) * x + bias``: the contract's scale-factor and bias errors."""
    return (1.0 + scale_factor) * np.asarray(x, dtype=float) + bias


def quantize(x, step):
    """Round to the nearest multiple of ``step`` (mid-tread quantizer); ``step = 0`` is none.

    For an input that varies over many steps the error is uniform on
    ``[-step/2, step/2]``, variance ``step**2 / 12``.
    """
    x = np.asarray(x, dtype=float)
    if step < 0:
        raise ValueError(f"quantize: step must be >= 0, got {step!r}")
    if step == 0:
        return x.copy()
    return step * np.round(x / step)


def sigma_from_percent_of_range(x, percent):
    """Absolute 1-sigma of ``percent`` % of the peak-to-peak range of ``x`` (NaN ignored)."""
    x = np.asarray(x, dtype=float)
    return float(percent) / 100.0 * float(np.nanmax(x) - np.nanmin(x))


# --------------------------------------------------------------------------------------
# Random error models
# --------------------------------------------------------------------------------------
def white_noise(rng, shape, sigma):
    """Gaussian white noise, zero mean, standard deviation ``sigma``, one draw of ``shape``."""
    if sigma < 0:
        raise ValueError(f"white_noise: sigma must be >= 0, got {sigma!r}")
    return sigma * rng.standard_normal(shape)


def random_walk(rng, sample_times, start_time, intensity, runs=1):
    """Random-walk (drifting) bias at the sample instants, zero at ``start_time``.

    ``b(t)`` is a Wiener process of intensity ``sigma_rw``: independent Gaussian increments
    with ``Var[b(t2) - b(t1)] = sigma_rw**2 * (t2 - t1)``.

    Parameters
    ----------
    rng : numpy.random.Generator
    sample_times : array_like, shape (m,)
        Increasing instants, all ``>= start_time``. [s]
    start_time : float
        Instant where the drift is zero (start of the record). [s]
    intensity : float
        ``sigma_rw >= 0``, in signal units per sqrt(s).
    runs : int
        Number of independent realizations.

    Returns
    -------
    b : ndarray, shape (runs, m)
    """
    if intensity < 0:
        raise ValueError(f"random_walk: intensity must be >= 0, got {intensity!r}")
    t = np.asarray(sample_times, dtype=float)
    dt = np.diff(np.concatenate([[float(start_time)], t]))
    steps = rng.standard_normal((runs, t.size)) * (intensity * np.sqrt(dt))
    return np.cumsum(steps, axis=-1)


def dropout_mask(rng_start, rng_length, runs, m, probability, mean_gap=1.0):
    """Random gaps in a sample sequence (True = sample lost).

    Model: every sample that is not inside a gap starts a gap with probability
    ``probability`` (that sample is lost); a gap lasts a geometric number of samples with
    mean ``mean_gap`` (>= 1): it goes on to the next sample with probability
    ``1 - 1/mean_gap``. A gap may start on the sample right after another one ends, so
    observed (merged) gaps have mean length ``mean_gap / (1 - probability)`` and the
    long-run fraction lost is ``mean_gap * p / (mean_gap * p + 1 - p)``. With
    ``mean_gap = 1`` samples are lost independently with probability ``p``.

    Parameters
    ----------
    rng_start, rng_length : numpy.random.Generator
        Streams for the good-run lengths and the gap lengths (separate so that changing
        ``mean_gap`` does not move where gaps start).
    runs, m : int
        Output shape ``(runs, m)``.
    probability : float
        ``0 <= p < 1``.
    mean_gap : float
        Mean gap length, ``>= 1``. [samples]

    Returns
    -------
    lost : ndarray of bool, shape (runs, m)
    """
    p = float(probability)
    if not 0.0 <= p < 1.0:
        raise ValueError(f"dropout_mask: probability must be in [0, 1), got {probability!r}")
    if not mean_gap >= 1.0:
        raise ValueError(f"dropout_mask: mean gap must be >= 1 sample, got {mean_gap!r}")
    if p == 0.0 or m == 0:
        return np.zeros((runs, m), dtype=bool)
    # Each (good run, gap) cycle covers at least one sample, so m cycles always reach the end.
    # Geometric variates by inversion of uniforms in (0, 1]: one uniform each, so the
    # realizations do not depend on how many runs are drawn.
    u_good = 1.0 - rng_start.random((runs, m))
    good = np.floor(np.log(u_good) / np.log1p(-p)).astype(np.int64)  # P(G=k) = (1-p)^k p
    if mean_gap == 1.0:
        gap = np.ones((runs, m), dtype=np.int64)
    else:
        u_gap = 1.0 - rng_length.random((runs, m))
        gap = 1 + np.floor(np.log(u_gap) / np.log1p(-1.0 / mean_gap)).astype(np.int64)
    end = np.cumsum(good + gap, axis=-1)
    start = end - gap
    # +1 where a gap starts, -1 where it ends; the running sum is 1 inside a gap.
    rows = np.arange(runs)[:, None] * (m + 1)
    marks = np.bincount((rows + np.minimum(start, m)).ravel(), minlength=runs * (m + 1))
    marks -= np.bincount((rows + np.minimum(end, m)).ravel(), minlength=runs * (m + 1))
    return np.cumsum(marks.reshape(runs, m + 1)[:, :m], axis=-1) > 0


# --------------------------------------------------------------------------------------
# Sensor location (lever arms)
# --------------------------------------------------------------------------------------
def angular_acceleration(time, omega):
    """Body angular acceleration by differentiating the body rates.

    Parameters
    ----------
    time : array_like, shape (n,)
        Instants. [s]
    omega : array_like, shape (n, 3)
        Body rates ``[p, q, r]``. [rad s-1]

    Returns
    -------
    omega_dot : ndarray, shape (n, 3)
        Second-order central differences (second-order one-sided at the ends). [rad s-2]
    """
    return np.gradient(np.asarray(omega, dtype=float), np.asarray(time, dtype=float),
                       axis=0, edge_order=2)


def specific_force_at(f_cg, omega, omega_dot, r):
    """Specific force an accelerometer reads at body position ``r`` from the c.g.

    ``f_r = f_cg + omega_dot x r + omega x (omega x r)`` (rigid body).

    Parameters
    ----------
    f_cg : array_like, shape (..., 3)
        Specific force at the c.g., body axes. [m s-2]
    omega, omega_dot : array_like, shape (..., 3)
        Body rates and their derivative. [rad s-1], [rad s-2]
    r : array_like, shape (3,)
        Sensor position relative to the c.g., body axes. [m]

    Returns
    -------
    f_r : ndarray, shape (..., 3) [m s-2]
    """
    omega = np.asarray(omega, dtype=float)
    r = np.broadcast_to(np.asarray(r, dtype=float), omega.shape)
    return (np.asarray(f_cg, dtype=float) + np.cross(omega_dot, r)
            + np.cross(omega, np.cross(omega, r)))


def air_velocity_at(uvw_cg, omega, r):
    """Air velocity, body axes, at body position ``r``: ``uvw_cg + omega x r``.

    A vane or pitot at ``r`` moves at ``v_cg + omega x r``; in an air mass that is uniform
    over the airframe it reads the air data of this velocity. [m s-1]
    """
    omega = np.asarray(omega, dtype=float)
    r = np.broadcast_to(np.asarray(r, dtype=float), omega.shape)
    return np.asarray(uvw_cg, dtype=float) + np.cross(omega, r)


def point_offset_ned(L, r):
    """NED offset ``L.T @ r`` of body position ``r`` from the c.g.

    Parameters
    ----------
    L : array_like, shape (..., 3, 3)
        NED-to-body DCM.
    r : array_like, shape (3,) or (..., 3)
        Body-axis vector. [m] (or [m s-1] for a velocity)

    Returns
    -------
    ndarray, shape (..., 3)
        ``[d_north, d_east, d_down]``.
    """
    return np.einsum("...ji,...j->...i", np.asarray(L, dtype=float), np.asarray(r, dtype=float))
