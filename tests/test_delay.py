"""Time delay of a channel, ``z(t_k) = y(t_k - tau)``: noiseless recovery, sign, and noise.

A delay is identifiable only where the data, not the forcing prior, pin the delayed
channel's model. Air data see the wind, so these records give the wind exactly (known
inputs without a sigma): with estimated winds and no wind channel a delay on alpha trades
against the vertical wind, which only alpha sees (docs/estimation.md, "Time delays").
"""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation import EstimationConfig, build_problem, estimate, example_config
from testbed.estimation.init import initial_guess
from testbed.estimation.measurement import CHANNELS
from testbed.sensors import models
from testbed.synthetic import kinematic_truth

WINDS = ("wind_n", "wind_e", "wind_d")
CHANNELS_FIT = ("phi", "theta", "psi", "ax", "ay", "az", "range", "bearing", "h", "tas", "alpha", "beta")
# pinned weights (the Q rule would re-tune DEFAULT_FORCING): the numbers below were measured with these
FORCING = {**example_config(4).forcing, "phi": 1e-4, "theta": 1e-5, "psi": 1e-5, "north": 3.3e-2,
           "east": 3.3e-2, "h": 2.2e-2, "wind_n": 1.7e-2, "wind_e": 1.7e-2, "wind_d": 3.0e-5}


@pytest.fixture(scope="module")
def turn():
    # a 45-deg-bank turn: alpha moves by ~1.2 deg in each load-factor ramp, enough for the
    # alpha delay to be determined to ~0.045 s at 5 Hz with 1e-3 rad weights
    return kinematic_truth(bank_deg=45.0)


@pytest.fixture(scope="module")
def flight():
    from testbed.sim.fly import fly_cached
    return fly_cached()


def _record(truth, channel, tau, step, noise_seed=None):
    """Samples every ``step`` truth instants; ``channel`` delayed by ``tau`` (either sign)
    by linear interpolation of the truth grid; winds exact known inputs (no sigma).

    The interpolation error ``dt^2/8 |y''|`` of the 20 Hz truth is < 1e-6 rad (alpha), far
    below everything tested here.
    """
    ds = truth[list(CHANNELS_FIT) + list(WINDS)].isel(time=slice(0, None, step))
    t = truth.time.values
    for c in CHANNELS_FIT:
        ds[c].attrs["sigma"] = 1e-3 if CHANNELS[c] in ("angle", "angular_rate") else 0.05
    for w in WINDS:
        ds[w].attrs.pop("sigma", None)
    if tau >= 0:  # the sensor model's own delay (linear interpolation on the truth grid)
        z = models.delay_signal(t, truth[channel].values, tau)[::step]
    else:  # a lead, which the sensor model refuses: the same interpolation
        z = np.interp(ds.time.values - tau, t, truth[channel].values)
    ds[channel] = ("time", z, dict(ds[channel].attrs))
    if noise_seed is not None:
        rng = np.random.default_rng(noise_seed)
        for c in CHANNELS_FIT:
            ds[c] = ds[c] + rng.normal(0.0, ds[c].attrs["sigma"], ds.sizes["time"])
            ds[c].attrs.update(truth[c].attrs, sigma=1e-3 if CHANNELS[c] in ("angle", "angular_rate") else 0.05)
    return ds


def _config(channel):
    return EstimationConfig(fit=CHANNELS_FIT, known_inputs=WINDS, delay=(channel,), forcing=FORCING)


@pytest.mark.parametrize("tau", [0.2, -0.2, 0.0])
def test_noiseless_alpha_delay_is_recovered_with_its_sign(turn, tau):
    res = estimate(_record(turn, "alpha", tau, step=4), _config("alpha"))
    assert res.success, res.message
    est, sig = float(res.dataset.alpha_delay), float(res.dataset.alpha_delay_sigma)
    # Discretization accuracy of the delayed model h(Phi(-tau) x_k): the Euler chains end at
    # the second derivative, so the backward extrapolation is exact to O(tau^3) for angles
    # and positions but only to O(tau^2) for the velocity (error tau^2/2 * jerk). At the
    # truth's own states this leaves an alpha residual of 4.7e-5 rad whose projection on
    # alpha_dot is +0.4 tau^2 s (+0.016 s at |tau| = 0.2 s, same sign for both signs of tau);
    # the smoother's own fit adds <= 0.003 s (measured at tau = 0). Measured errors:
    # +0.021 s (tau = 0.2), +0.015 s (-0.2), +0.001 s (0). 0.03 s holds them with margin and
    # is 15 % of |tau|: the sign and the size are unambiguous.
    assert abs(est - tau) < 0.03, (est, sig)
    if tau:
        assert np.sign(est) == np.sign(tau)
    # the data, not the forcing prior, decide: a 1-sigma of ~0.045 s
    assert sig < 0.1


@pytest.mark.parametrize("tau", [0.2, -0.2])
def test_noiseless_tas_delay_on_the_jsbsim_flight(flight, tau):
    """The 737 rising turn: airspeed changes by ~10 m/s (climb, power), so a tas delay is
    determined to ~0.025 s at 2 Hz (1-sigma). Noiseless errors measured: +0.003 s (0.2),
    +0.005 s (-0.2); 0.015 s is under one sigma and well above them. (tas depends on the
    velocity, so the O(tau^2) extrapolation error above applies; at 0.2 s it is < 0.005 s
    here because the speed changes slowly.)"""
    res = estimate(_record(flight, "tas", tau, step=10), _config("tas"))
    assert res.success, res.message
    est = float(res.dataset.tas_delay)
    assert abs(est - tau) < 0.015, est
    assert np.sign(est) == np.sign(tau)


def test_tas_delay_with_noise_is_within_three_sigma(flight):
    """White noise at the weights' sigmas (0.05 m/s on tas): the delay's normalized error
    ``(est - tau) / sigma`` stays inside 3. Measured on seeds 1-8: -1.0, 1.7, -0.0, 2.1,
    1.5, 1.5, 2.2, 0.8 (sigma 0.026 s)."""
    tau = 0.2
    z = []
    for seed in (1, 2, 3, 4):
        res = estimate(_record(flight, "tas", tau, step=10, noise_seed=seed), _config("tas").with_(max_iterations=200))
        assert res.success, res.message
        e = res.dataset
        z.append((float(e.tas_delay) - tau) / float(e.tas_delay_sigma))
    assert np.all(np.abs(z) < 3.0), z


def test_alpha_delay_with_noise_does_not_run_off(turn):
    """With noise, the delayed channel re-indexed by whole samples (Problem.update_delay_shifts)
    cannot fit the noise through the second derivatives: before, seeds 2, 4 and 8 of 8 ran
    off to ~1.8 s (J' lower by ~190); now all 8 are within 1.3 sigma of 0.2 s (measured:
    z = +0.06, +0.89, -0.36, +1.15, -0.39, +0.93, -1.26, +0.92)."""
    for seed in (2, 4, 8):
        res = estimate(_record(turn, "alpha", 0.2, step=10, noise_seed=seed), _config("alpha").with_(max_iterations=200))
        assert res.success, res.message
        e = res.dataset
        assert abs(float(e.alpha_delay) - 0.2) < 3 * float(e.alpha_delay_sigma), (seed, float(e.alpha_delay))


@pytest.mark.parametrize("tau", [1.5, -1.5, 3.2])
def test_delay_of_several_samples_is_recovered(turn, tau):
    """Noiseless delays of 3 to 6 sample intervals (0.5 s): the channel is re-indexed by
    round(tau / dt) samples and the rest is a sub-step extrapolation, so the estimate is as
    good as for a short delay (measured: 1.503, -1.497, 3.222 s; 1-sigma 0.07-0.09 s). The
    tolerance is the short-delay one (0.03 s, the discretization's +0.4 tau_sub^2 bias and
    the truth's sampling). The residuals stay on the sample times: the |m| samples whose
    delayed instant lies outside the record carry none."""
    res = estimate(_record(turn, "alpha", tau, step=10), _config("alpha").with_(max_iterations=200))
    assert res.success, res.message
    e = res.dataset
    assert float(e.alpha_delay) == pytest.approx(tau, abs=0.03)
    m = res.problem.delay_shift("alpha")
    assert m == round(tau / 0.5)
    r = e["residual_alpha"].values
    missing = np.flatnonzero(np.isnan(r))
    expect = np.arange(m) if m > 0 else np.arange(len(r) + m, len(r))
    np.testing.assert_array_equal(missing, expect)


def test_delayed_channel_sees_the_known_wind_at_t_minus_tau(turn):
    """The known wind enters a delayed air-data channel at t - tau (not at t), and the
    delay partial carries the wind-rate term: finite differences agree."""
    ds = _record(turn, "alpha", 0.0, step=20)
    pb = build_problem(ds, _config("alpha").with_(delay=("alpha", "tas", "beta")))
    _, _, X = initial_guess(pb)
    sl = slice(30, 40)
    for nm, v in (("alpha_delay", 0.7), ("tas_delay", -0.4), ("beta_delay", 0.3)):
        X[:, pb.names.index(nm)] = v
    _, H = pb.predict(X, sl, jacobian=True)
    for nm in ("alpha_delay", "tas_delay", "beta_delay"):
        j = pb.names.index(nm)
        h = 1e-6
        Xp, Xm = X.copy(), X.copy()
        Xp[:, j] += h
        Xm[:, j] -= h
        fd = (pb.predict(Xp, sl)[0] - pb.predict(Xm, sl)[0]) / (2 * h)
        # central differences: h^2 truncation and 1e-16/h rounding, far below 1e-6 relative
        np.testing.assert_allclose(H[:, :, j], fd, rtol=1e-6, atol=1e-6 * (1 + np.abs(fd).max()), err_msg=nm)
    # the wind the delayed channel sees is the input at t - tau
    tq = pb.t[sl] - 0.7
    w, wdot = pb.wind_input_at(tq)
    for i, c in enumerate(WINDS):
        np.testing.assert_allclose(w[:, i], np.interp(tq, pb.t, pb.wind_input[:, i]), atol=1e-12)


def test_a_delay_that_cycles_between_indexings_ends_with_a_clear_message(turn):
    """A tas delay on the 45-deg turn, where tas is constant (peak to peak 2e-13 m/s): the
    delay has no signal at all, only what extrapolating over a fraction of a step changes
    with the noise (seed 3, at the stated sigmas), so under each whole-sample indexing its
    best value lies in another's window. The iteration used to re-index back and forth until
    max_iterations ("J' still falling" with a negative fall); now a shift is entered at most
    twice per solve, the whole-sample search re-solves the shifts the delay asks for, and as
    none is consistent the estimate is NOT converged and says why (its Gauss-Newton sigma,
    0.02-0.09 s on such records, is not to be believed: there is nothing to determine). The
    re-solves show it: the delay moves by several of its sigmas (8.3 here) between
    indexings while J' stays flat, so the message names the missing signal."""
    ds = _record(turn, "tas", 0.0, step=4)
    rng = np.random.default_rng(3)
    for c in CHANNELS_FIT:
        a = dict(ds[c].attrs)
        ds[c] = ds[c] + rng.normal(0.0, a["sigma"], ds.sizes["time"])
        ds[c].attrs.update(a)
    res = estimate(ds, _config("tas"))
    assert not res.success
    assert "the delay of tas is not determined by its channel's signal" in res.message, res.message
    assert res.dataset.attrs["converged"] == 0


def test_regular_grid_of_jittered_clocks_with_missing_samples():
    """The grid the whole-sample re-indexing works on: a clock jittered by up to 20 % of a
    step, over thousands of samples (where the median interval alone drifts by whole steps),
    with samples missing; float32 times; not a clock jittered beyond a quarter step."""
    from testbed.estimation.problem import _regular_grid

    rng = np.random.default_rng(1)
    k = np.sort(rng.choice(np.arange(20000), 18000, replace=False))
    t = 100.0 + 0.01 * k + rng.uniform(-0.002, 0.002, k.size)
    step, grid = _regular_grid(t)
    assert step == pytest.approx(0.01, rel=1e-5)
    np.testing.assert_array_equal(grid, k - k[0])
    step32, grid32 = _regular_grid(np.float32(345600.0) + np.float32(0.1) * np.arange(3000, dtype=np.float32))
    assert step32 == pytest.approx(0.1, rel=1e-4) and grid32[-1] == 2999
    assert _regular_grid(0.01 * np.arange(2000) + rng.uniform(-0.003, 0.003, 2000))[0] is None


def _record_at(turn, times, tau):
    """Noiseless samples of the turn at ``times`` (any clock), alpha ``tau`` late, winds exact."""
    ds = turn[list(CHANNELS_FIT) + list(WINDS)].interp(time=times)
    for c in CHANNELS_FIT:
        ds[c].attrs.update(turn[c].attrs, sigma=1e-3 if CHANNELS[c] in ("angle", "angular_rate") else 0.05)
    for w in WINDS:
        ds[w].attrs.update(turn[w].attrs)
        ds[w].attrs.pop("sigma", None)
    ds["alpha"] = ("time", np.interp(times - tau, turn.time.values, turn["alpha"].values), dict(ds["alpha"].attrs))
    return ds


def test_delay_on_a_jittered_clock_with_missing_samples(turn):
    """A 2 Hz record whose sample times jitter by up to 20 % of a step and lose 10 % of
    the samples: re-indexed on its grid, each delayed sample read at its own time, the
    delay of several samples comes back as on a uniform clock (same tolerance as
    test_delay_of_several_samples_is_recovered)."""
    tau = 1.5
    rng = np.random.default_rng(4)
    k = np.sort(rng.choice(np.arange(1, 359), 320, replace=False))
    res = estimate(_record_at(turn, 0.5 * k + rng.uniform(-0.1, 0.1, k.size), tau),
                   _config("alpha").with_(max_iterations=200))
    assert res.success, res.message
    assert res.problem.uniform_step == pytest.approx(0.5, rel=1e-3)
    assert float(res.dataset.alpha_delay) == pytest.approx(tau, abs=0.03)
    assert res.problem.delay_shift("alpha") == 3
    # and with a 30 s dropout: its rows (problem.fill_gaps) are the grid's missing points, so
    # the record stays on its grid and the delay keeps its re-indexing (review: filled at a
    # median step, the record left the grid and the delay was refused as off-grid)
    keep = (k < 150) | (k > 210)
    res = estimate(_record_at(turn, (0.5 * k + rng.uniform(-0.1, 0.1, k.size))[keep], tau),
                   _config("alpha").with_(max_iterations=200))
    assert res.success, res.message
    assert "without measurements inserted in" in res.message
    assert res.problem.uniform_step == pytest.approx(0.5, rel=1e-3)
    assert float(res.dataset.alpha_delay) == pytest.approx(tau, abs=0.03)


def _off_grid_record(turn, tau, seed=4):
    """The 2 Hz turn on a clock jittered by +-40 % of a step: on no regular grid
    (:data:`~testbed.estimation.problem.GRID_JITTER` is a quarter step), alpha ``tau`` late."""
    rng = np.random.default_rng(seed)
    return _record_at(turn, 0.5 * np.arange(1, 359) + rng.uniform(-0.2, 0.2, 358), tau)


def test_a_delay_beyond_a_step_off_any_grid_is_not_a_converged_answer(turn):
    """Off any regular grid a delayed channel is not re-indexed: its model extrapolates the
    state over the whole delay. Within a step of the channel's clock that is the model
    meant (0.2 s here: recovered); beyond it the solution is marked not converged, saying
    why and what to do (a user's multi-clock record gave an alpha delay of -8 s, its bias 4
    sigma off, at a J' above the true delay's, reported converged). The rule also refuses
    this noiseless record's correct 1.5 s (SMACK recovers 1.49 s): it cannot tell the two
    apart, and the message's remedy (one regular grid) serves both."""
    near = estimate(_off_grid_record(turn, 0.2), _config("alpha").with_(max_iterations=200))
    assert near.problem.uniform_step is None
    assert near.success, near.message
    assert float(near.dataset.alpha_delay) == pytest.approx(0.2, abs=0.03)
    far = estimate(_off_grid_record(turn, 1.5), _config("alpha").with_(max_iterations=200))
    assert not far.success and far.dataset.attrs["converged"] == 0
    assert "the delay of alpha" in far.message and "on no regular grid" in far.message, far.message
    # every method's model is the same extrapolation (review: EKF-RTS gave 2.77 +- 0.15 s,
    # 8.7 sigma off, as a success)
    ekf = estimate(_off_grid_record(turn, 1.5), _config("alpha"), method="ekf-rts")
    assert not ekf.success and "on no regular grid" in ekf.message, ekf.message
    # a delay fixed by its prior (known to a tenth of a step) cannot trade with a bias: not
    # refused (a user's known 0.25 s was, with the advice to fix it, which it was)
    fixed = _config("alpha").with_(max_iterations=200, prior_sigma={"alpha_delay": 0.01},
                                   prior_mean={"alpha_delay": 1.5})
    known = estimate(_off_grid_record(turn, 1.5), fixed)
    assert "on no regular grid" not in known.message, known.message
    assert float(known.dataset.alpha_delay) == pytest.approx(1.5, abs=0.02)


def test_iterations_used_up_while_reindexing_say_so():
    """J' moves with a delayed channel's whole-sample re-indexing (it may rise there): an
    iteration that runs out while re-indexing does not call J' still falling alone."""
    from testbed.estimation.smack import RAN_OUT, ran_out_message

    hist = [5e8, 2202.0, 2053.0, 2202.0, 2053.0]
    plain = ran_out_message(50, hist, 0)
    assert plain.startswith(RAN_OUT) and "re-indexed" not in plain
    msg = ran_out_message(50, hist, 24)
    # the range is the iterations' (a user read "J' 7769.59 to 2.16137e+11": the initial guess's J')
    assert msg.startswith(RAN_OUT) and "re-indexed 24 time(s)" in msg and "between 2053 and 2202 over the last 4" in msg


def test_delay_search_rules_on_a_stubbed_resolve(turn):
    """The rules of smack.refine_delay_shifts with the re-solve stubbed:

    * a delay left outside its indexing's window whose re-solves fit worse and stay outside
      theirs: "does not settle" when its sigma is under a step; accepted, saying so, when
      its sigma exceeds a step (the neighbouring indexings are then within its
      uncertainty), after a single re-solve (a long high-rate record spent ~700 s on five);
    * a re-solve that fits as well with the delay 3 sigmas away: not determined by the
      channel's signal (a flat profile: the no-signal case)."""
    import dataclasses

    from testbed.estimation.smack import refine_delay_shifts

    res = estimate(_record(turn, "alpha", 0.2, step=10, noise_seed=2), _config("alpha").with_(max_iterations=200))
    assert res.success
    pb, sol = res.problem, res.solution
    idl, dt = dict(pb.delayed)["alpha"], pb.uniform_step
    m0 = pb.delay_shift("alpha")
    calls = []

    def worse(s, x0, by=50.0):
        """Outside the window of the indexing tried (1.5 steps off), J' ``by`` higher."""
        calls.append(x0[idl])
        out = dataclasses.replace(s, x0=s.x0.copy(), cost_history=[s.cost_history[-1] + by], iterations=3)
        out.x0[idl] = (pb.delay_shift("alpha") + 1.5) * dt
        return out

    def flat(s, x0):
        """As good a fit with the delay 3 sigmas (of 0.01 s) away."""
        out = dataclasses.replace(s, x0=s.x0.copy(), cost_history=[s.cost_history[-1]], iterations=3)
        out.x0[idl] += 0.03
        return out

    def run(resolve, sigma):
        pb.set_delay_shift("alpha", m0 + 2)                 # the delay now 2 steps outside its window
        s = dataclasses.replace(sol, converged=True, message="converged", cost_history=list(sol.cost_history))
        calls.clear()
        return refine_delay_shifts(pb, s, resolve, delay_sigma=lambda _: {"alpha": sigma})

    narrow = run(worse, 0.2 * dt)
    assert not narrow.converged and "does not settle" in narrow.message, narrow.message
    wide = run(worse, 3.0 * dt)            # 2.5 steps off: within half a step and a sigma
    assert wide.converged, wide.message
    assert "its sigma exceeds a step, so the indexing is within its uncertainty" in wide.message
    assert len(calls) == 1
    # far outside its window (8.5 steps), a wide sigma does not make the indexing fine
    pb.set_delay_shift("alpha", m0)
    far = dataclasses.replace(sol, converged=True, message="converged", cost_history=list(sol.cost_history))
    pb.set_delay_shift("alpha", m0 + 9)
    far_res = refine_delay_shifts(pb, far, lambda s_, x0: worse(s_, x0, by=1e4),   # (the samples it drops
                                  delay_sigma=lambda _: {"alpha": 2.0 * dt})          # must not make it "better")
    assert not far_res.converged and "does not settle" in far_res.message, far_res.message
    no_signal = run(flat, 0.01)
    assert not no_signal.converged and "not determined by its channel's signal" in no_signal.message
    pb.set_delay_shift("alpha", m0)


def test_no_fine_grid_for_channels_at_rates_of_their_own():
    """20 Hz with 8 Hz shares a 40 Hz grid, but re-indexed by one of its steps a delayed
    20 Hz channel lands where it has no samples (review: 480 of 2401 kept, "converged"), and a
    10 Hz record with one timestamp 35 ms late gave a 30 Hz grid on which alpha kept none:
    such records stay off-grid (their delays extrapolated), a 10 + 5 Hz one keeps its grid."""
    from testbed.estimation.problem import _regular_grid

    def union(fast, slow):
        return np.union1d(np.round(np.arange(0, 60 + 1e-9, 1 / fast), 9), np.round(np.arange(0, 60 + 1e-9, 1 / slow), 9))

    assert _regular_grid(union(20, 8))[0] is None
    assert _regular_grid(union(10, 5))[0] == pytest.approx(0.1)
    glitch = np.arange(0, 120, 0.1)
    glitch[500] += 0.035
    assert _regular_grid(glitch)[0] is None


def test_airspeed_and_sideslip_delays_need_the_horizontal_wind(turn):
    """With the winds estimated and no horizontal wind channel fitted, the wind's history
    absorbs a tas or beta delay (a user's 0.25 s came back 1.3-2.7 s, 10 sigmas off,
    "converged"): refused, naming the fixes; allowed with the winds known, with a wind
    channel fitted, or with the delay fixed by an a-priori sigma; an alpha delay is allowed."""
    from testbed.estimation.config import EstimationConfigError

    ds = _record(turn, "tas", 0.2, 10)
    estimated = EstimationConfig(fit=CHANNELS_FIT, delay=("tas", "beta"), forcing=FORCING, source="est.toml")
    with pytest.raises(EstimationConfigError, match=r"est\.toml: parameters\.delay: the delay of tas and beta cannot "
                                                    r"be estimated with the winds estimated .*known_inputs.*"
                                                    r"a-priori sigma"):
        build_problem(ds, estimated)
    build_problem(ds, estimated.with_(known_inputs=WINDS))
    build_problem(ds, estimated.with_(prior_sigma={"tas_delay": 0.01, "beta_delay": 0.01}))
    with pytest.raises(EstimationConfigError, match=r"the delay of tas cannot"):     # a loose prior fixes nothing
        build_problem(ds, estimated.with_(prior_sigma={"tas_delay": 10.0, "beta_delay": 0.01}))
    build_problem(ds, estimated.with_(delay=("alpha",)))
    with_wind = ds.assign(wind_speed=np.hypot(ds["wind_n"], ds["wind_e"]))
    with_wind["wind_speed"].attrs.update(units="m s-1", sigma=0.5)
    build_problem(with_wind, estimated.with_(fit=CHANNELS_FIT + ("wind_speed",)))
