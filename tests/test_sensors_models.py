"""Hand-derived and statistical checks of the pure sensor error models (testbed.sensors.models).

Statistical tolerances: every check is a two-sided interval at a false-alarm rate of
1e-6 (z = 4.89), from the exact chi-square / binomial / normal law of the statistic. The
seeds are fixed, so the tests are deterministic; the intervals are wide enough that they
would pass for essentially any seed, and narrow enough that a factor error (sqrt(dt)
instead of dt, variance instead of sigma, a wrong gap-length law) falls far outside.
"""

import numpy as np
import pytest
from scipy import stats

from testbed import frames
from testbed.sensors import models

ALPHA = 1e-6
Z = stats.norm.isf(ALPHA / 2)  # 4.89


def chi2_sigma_interval(n):
    """Interval of s/sigma, s^2 = mean of n squared N(0, sigma^2) values (known mean)."""
    lo, hi = stats.chi2.ppf([ALPHA / 2, 1 - ALPHA / 2], n)
    return np.sqrt(lo / n), np.sqrt(hi / n)


def rng(seed=1, name="x", comp="noise"):
    return models.channel_stream(seed, name, comp)


# ---------------------------------------------------------------------------- sampling
def test_sample_indices_rate_and_phase_on_a_20hz_grid():
    t = np.arange(0, 180.0001, 0.05)  # 3601 instants
    np.testing.assert_array_equal(models.sample_indices(t, 1.0, 0.0), np.arange(0, 3601, 20))
    # phase 0.25 s = 5 grid steps; the last sample 179.25 s is the last one before 180 s.
    idx = models.sample_indices(t, 1.0, 0.25)
    np.testing.assert_array_equal(idx, np.arange(5, 3601, 20))
    np.testing.assert_allclose(t[idx][[0, -1]], [0.25, 179.25])
    # 0.1 Hz radar: 0, 10, ..., 180 s -> 19 samples.
    np.testing.assert_allclose(t[models.sample_indices(t, 0.1)], np.arange(0, 181, 10.0), atol=1e-9)
    # At the grid rate every instant; rate None likewise.
    np.testing.assert_array_equal(models.sample_indices(t, 20.0), np.arange(3601))
    np.testing.assert_array_equal(models.sample_indices(t, None), np.arange(3601))


def test_sample_indices_snap_a_rate_that_does_not_divide_the_grid():
    # 3 Hz on a 20 Hz grid: ideal instants k/3 s snap to the nearest 0.05 s -> jitter <= 0.025 s.
    t = np.arange(0, 10.0001, 0.05)
    idx = models.sample_indices(t, 3.0)
    ideal = np.arange(idx.size) / 3.0
    assert idx.size == 31  # 0 .. 10 s inclusive
    assert np.max(np.abs(t[idx] - ideal)) <= 0.025 + 1e-12
    assert np.all(np.diff(idx) > 0)


def test_hold_indices():
    pos = models.hold_indices([2, 5, 9], [0, 2, 3, 5, 8, 9, 11])
    np.testing.assert_array_equal(pos, [-1, 0, 0, 1, 1, 2, 2])


# ---------------------------------------------------------------------------- delay
def test_delay_integer_steps_is_an_exact_shift():
    t = np.arange(0, 10.0001, 0.1)
    x = np.sin(t) + 0.1 * t**2
    y = models.delay_signal(t, x, 0.3)
    np.testing.assert_allclose(y[3:], x[:-3], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(y[:3], x[0])  # before the record: initial value


def test_delay_of_a_ramp_is_exact_for_any_delay_and_vectorized():
    t = np.arange(0, 10.0001, 0.1)
    x = np.stack([2.0 * t - 1.0, -0.5 * t])  # (2, n)
    d = 0.537
    y = models.delay_signal(t, x, d)
    late = t >= d
    np.testing.assert_allclose(y[0, late], 2.0 * (t[late] - d) - 1.0, atol=1e-12)
    np.testing.assert_allclose(y[1, late], -0.5 * (t[late] - d), atol=1e-12)
    np.testing.assert_allclose(y[:, ~late], x[:, :1] * np.ones((1, (~late).sum())))


# ---------------------------------------------------------------------------- lag
@pytest.mark.parametrize("uniform", [True, False])
def test_lag_of_a_ramp_matches_the_closed_form(uniform):
    # tau y' + y = c t, y(0) = 0  ->  y = c (t - tau + tau exp(-t / tau)). The discretization
    # is exact for inputs linear between grid instants, so agreement is to rounding.
    if uniform:
        t = np.arange(0, 20.0001, 0.05)
    else:
        t = np.cumsum(np.r_[0.0, np.random.default_rng(3).uniform(0.01, 0.2, 200)])
    c, tau = 1.7, 0.8
    y = models.first_order_lag(t, c * t, tau)
    np.testing.assert_allclose(y, c * (t - tau + tau * np.exp(-t / tau)), rtol=0, atol=1e-11)


def test_lag_keeps_a_constant_and_the_steady_sine_response():
    t = np.arange(0, 60.0001, 0.01)
    np.testing.assert_allclose(models.first_order_lag(t, np.full((2, t.size), 3.0), 0.5), 3.0, atol=1e-12)
    w, tau = 2.0, 0.5
    y = models.first_order_lag(t, np.sin(w * t), tau)
    gain, lag = 1 / np.hypot(1, w * tau), np.arctan(w * tau)
    late = t > 10 * tau  # transient exp(-t/tau) < 5e-5 ... and < 1e-8 after 20 tau
    expect = gain * np.sin(w * t - lag) + gain * np.sin(lag) * np.exp(-t / tau)
    # Linear interpolation of a sine between 0.01 s samples: error <= (w dt)^2 / 8 = 5e-5.
    np.testing.assert_allclose(y[late], expect[late], atol=1e-4)


# ---------------------------------------------------------------------------- quantization
def test_quantize_hand_cases_and_error_law():
    np.testing.assert_array_equal(models.quantize([0.24, 0.26, -0.74, 1.0], 0.5), [0.0, 0.5, -0.5, 1.0])
    x = rng().standard_normal(200_000) * 10.0  # varies over many steps
    q = models.quantize(x, 0.3)
    k = q / 0.3
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)
    err = q - x
    assert np.max(np.abs(err)) <= 0.15 + 1e-12
    # Error uniform on [-q/2, q/2]: var q^2/12; the sample variance of N uniforms has
    # sd sqrt((1/80 - 1/144) q^4 / N) (fourth moment q^4/80).
    n, var = err.size, 0.3**2 / 12
    sd = np.sqrt((0.3**4 / 80 - var**2) / n)
    assert abs(np.mean(err**2) - var) < Z * sd
    assert models.quantize(1.234, 0.0) == 1.234


# ---------------------------------------------------------------------------- noise, drift
def test_white_noise_sigma_within_chi_square_interval():
    n = (1000, 181)
    e = models.white_noise(rng(), n, 0.25)
    lo, hi = chi2_sigma_interval(e.size)
    assert lo < np.sqrt(np.mean(e**2)) / 0.25 < hi
    assert abs(e.mean()) < Z * 0.25 / np.sqrt(e.size)


def test_random_walk_increments_and_variance_growth():
    t = np.r_[0.5, np.arange(1.0, 101.0)]  # first sample 0.5 s after the start, then 1 s steps
    s = 0.02
    b = models.random_walk(rng(comp="drift"), t, 0.0, s, runs=2000)
    # Increments normalized by s sqrt(dt) are iid N(0, 1): chi-square on all of them.
    inc = np.diff(np.concatenate([np.zeros((2000, 1)), b], axis=1), axis=1) / (s * np.sqrt(np.diff(np.r_[0.0, t])))
    lo, hi = chi2_sigma_interval(inc.size)
    assert lo < np.sqrt(np.mean(inc**2)) < hi
    # Var b(t) = s^2 t at the end (100 s), across runs: chi-square with 2000 d.o.f.
    lo, hi = chi2_sigma_interval(2000)
    assert lo < np.sqrt(np.mean(b[:, -1] ** 2)) / (s * 10.0) < hi
    # Independent increments: the correlation of successive increments is ~N(0, 1/N).
    r = np.corrcoef(inc[:, 1:].ravel(), inc[:, :-1].ravel())[0, 1]
    assert abs(r) < Z / np.sqrt(inc[:, 1:].size)


def test_random_walk_zero_at_start_time():
    b = models.random_walk(rng(), np.array([0.0, 1.0]), 0.0, 1.0, runs=5)
    np.testing.assert_array_equal(b[:, 0], 0.0)


# ---------------------------------------------------------------------------- dropouts
def test_dropouts_with_unit_gap_are_independent_bernoulli():
    p, runs, m = 0.05, 400, 1000
    lost = models.dropout_mask(rng(comp="a"), rng(comp="b"), runs, m, p, 1.0)
    n = lost.size
    assert abs(lost.mean() - p) < Z * np.sqrt(p * (1 - p) / n)
    # Independence: P(lost and next lost) = p^2. Overlapping pairs share a sample, so
    # Var(mean) = [p^2 (1 - p^2) + 2 (p^3 - p^4)] / N.
    pairs = lost[:, 1:] & lost[:, :-1]
    sd = np.sqrt((p**2 * (1 - p**2) + 2 * (p**3 - p**4)) / pairs.size)
    assert abs(pairs.mean() - p * p) < Z * sd


def test_dropout_gap_length_and_lost_fraction_laws():
    # Gap starts with p per good sample; gap length geometric with mean g. Observed (merged)
    # gaps: mean g / (1 - p); lost fraction g p / (g p + 1 - p) (derivation in the docstring).
    p, g, runs, m = 0.02, 4.0, 200, 5000
    lost = models.dropout_mask(rng(comp="a"), rng(comp="b"), runs, m, p, g)
    frac = g * p / (g * p + 1 - p)
    # Samples within a gap are correlated, so test the mean of the 200 independent per-run
    # fractions against their own spread (t statistic ~ N(0, 1) with 200 runs).
    per_run = lost.mean(axis=1)
    assert abs(per_run.mean() - frac) < Z * per_run.std(ddof=1) / np.sqrt(runs)
    lengths = []
    for row in lost:
        edges = np.diff(np.r_[0, row.astype(int), 0])
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        keep = (starts > 0) & (ends < m)  # gaps cut by the record ends are shorter
        lengths.append((ends - starts)[keep])
    lengths = np.concatenate(lengths)
    mean_obs = g / (1 - p)
    # Merged length = sum of N geometric blocks, N ~ Geometric(1 - p): variance by total variance.
    var_block = (1 - 1 / g) * g * g
    var_obs = var_block / (1 - p) + g * g * p / (1 - p) ** 2
    assert abs(lengths.mean() - mean_obs) < Z * np.sqrt(var_obs / lengths.size)


def test_dropouts_of_a_run_do_not_depend_on_the_number_of_runs():
    a = models.dropout_mask(rng(comp="a"), rng(comp="b"), 3, 100, 0.1, 2.5)
    b = models.dropout_mask(rng(comp="a"), rng(comp="b"), 10, 100, 0.1, 2.5)
    np.testing.assert_array_equal(a, b[:3])


# ---------------------------------------------------------------------------- streams
def test_streams_are_reproducible_and_keyed_on_names():
    a = models.channel_stream(7, "alpha", "noise").standard_normal(5)
    np.testing.assert_array_equal(a, models.channel_stream(7, "alpha", "noise").standard_normal(5))
    for other in (models.channel_stream(8, "alpha", "noise"), models.channel_stream(7, "beta", "noise"),
                  models.channel_stream(7, "alpha", "drift")):
        assert not np.allclose(a, other.standard_normal(5))
    with pytest.raises(ValueError, match="seed"):
        models.channel_stream(-1, "alpha", "noise")


def test_stable_key_does_not_use_the_salted_builtin_hash():
    # A fresh interpreter with a fixed hash seed (this one has a random or different seed):
    # the key must not change, or seeded records would differ between processes.
    import os
    import subprocess
    import sys

    code = "from testbed.sensors.models import stable_key; print(stable_key('alpha'))"
    env = dict(os.environ, PYTHONHASHSEED="12345" if os.environ.get("PYTHONHASHSEED") != "12345" else "54321")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert int(out) == models.stable_key("alpha")


# ---------------------------------------------------------------------------- lever arms
def test_accelerometer_forward_of_cg_in_a_yawing_aircraft():
    # omega = (0, 0, r), r_dot, sensor at (l, 0, 0):
    #   omega x (omega x r) = (-r^2 l, 0, 0)  (centripetal, toward the axis)
    #   omega_dot x r       = (0, r_dot l, 0)
    r_rate, r_dot, l = 0.2, 0.05, 10.0
    f = models.specific_force_at([0.0, 0.0, -9.8], [0, 0, r_rate], [0, 0, r_dot], [l, 0, 0])
    np.testing.assert_allclose(f, [-r_rate**2 * l, r_dot * l, -9.8], atol=1e-15)


def test_accelerometer_below_cg_in_a_rolling_aircraft():
    # omega = (p, 0, 0), sensor at (0, 0, z): omega x r = (0, -p z, 0);
    # omega x (omega x r) = (0, 0, -p^2 z); p_dot x r = (0, -p_dot z, 0).
    p, p_dot, z = 0.5, 0.3, 2.0
    f = models.specific_force_at(np.zeros((4, 3)), np.tile([p, 0, 0], (4, 1)), np.tile([p_dot, 0, 0], (4, 1)),
                                 [0, 0, z])
    np.testing.assert_allclose(f, np.tile([0, -p_dot * z, -p * p * z], (4, 1)), atol=1e-15)


def test_nose_boom_vane_reads_less_alpha_in_a_pull_up():
    # Pitch rate q, boom at (l, 0, 0): omega x r = (0, 0, -q l), so the vane's w is w - q l and
    # alpha_vane = atan2(w - q l, u) ~ alpha - q l / V (the classic boom correction).
    V, alpha, q, l = 100.0, 0.08, 0.1, 8.0
    uvw = frames.body_air_velocity_from_air_data(V, alpha, 0.0)
    tas, a_vane, b_vane = frames.air_data_from_body_velocity(models.air_velocity_at(uvw, [0, q, 0], [l, 0, 0]))
    u, w = V * np.cos(alpha), V * np.sin(alpha)
    np.testing.assert_allclose(a_vane, np.arctan2(w - q * l, u), atol=1e-15)
    np.testing.assert_allclose(tas, np.hypot(u, w - q * l), atol=1e-12)
    assert b_vane == 0.0
    # Yaw rate with a forward boom: sideslip at the vane beta ~ + r l / V (v grows by r l).
    _, _, b = frames.air_data_from_body_velocity(models.air_velocity_at(uvw, [0, 0, 0.05], [l, 0, 0]))
    np.testing.assert_allclose(b, np.arcsin(0.05 * l / np.sqrt(V**2 + (0.05 * l) ** 2)), atol=1e-15)


def test_air_data_inverse_round_trip():
    tas, a, b = np.array([50.0, 230.0]), np.array([0.1, -0.05]), np.array([0.02, -0.3])
    back = frames.air_data_from_body_velocity(frames.body_air_velocity_from_air_data(tas, a, b))
    np.testing.assert_allclose(np.stack(back), np.stack([tas, a, b]), atol=1e-13)


def test_point_offset_of_a_nose_sensor_heading_east_pitched_up():
    # Heading east (psi = 90 deg), pitch 30 deg: body x points east and up.
    L = frames.dcm_ned_to_body(0.0, np.radians(30), np.radians(90))
    d = models.point_offset_ned(L, [10.0, 0, 0])
    np.testing.assert_allclose(d, [0.0, 10 * np.cos(np.radians(30)), -10 * np.sin(np.radians(30))], atol=1e-12)


def test_angular_acceleration_of_quadratic_rates_is_exact():
    t = np.linspace(0, 5, 51)
    omega = np.stack([0.1 * t**2, 0.3 * t, np.full_like(t, 0.2)], axis=-1)
    np.testing.assert_allclose(models.angular_acceleration(t, omega),
                               np.stack([0.2 * t, np.full_like(t, 0.3), np.zeros_like(t)], axis=-1), atol=1e-12)


def test_sigma_from_percent_of_range():
    assert models.sigma_from_percent_of_range([3.0, -1.0, np.nan, 1.0], 2.0) == pytest.approx(0.08)
