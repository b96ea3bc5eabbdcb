"""Quaternion attitude model (testbed.estimation.quaternion): pitch through +-90 deg.

Layers: SO(3) Jacobians and the time-varying error transition against finite differences;
the SMACK step with time-varying Phi_k, E_k against a dense least-squares solve of the same
linearized problem; noiseless data of an analytic loop give back the truth; the JSBSim F-16
loop within 1 deg; the Euler model refuses the loop; the rising turn agrees with the Euler model.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import xarray as xr

from testbed import frames
from testbed.estimation import api, estimate, example_config
from testbed.estimation.config import EstimationConfigError
from testbed.estimation.quaternion import (LOOP_FORCING, ROT, attitude_error, backward_pass,
                                           build_quaternion_problem, estimate_quaternion, euler_errors,
                                           forward_pass, left_jacobian_inverse, right_jacobian,
                                           transitions, _info, _qexp, _qmul)
from testbed.estimation.quaternion_init import initial_guess, wahba
from testbed.estimation.smack import solve_initial_step
from testbed.io import validate_flight_data

DEG = np.pi / 180.0
EX5 = ("ax", "ay", "az", "p", "q", "r", "range", "bearing", "h")
EX4 = ("ax", "ay", "az", "phi", "theta", "psi", "range", "bearing", "h")
SIGMA = {"ax": 0.1, "ay": 0.1, "az": 0.1, "p": 0.1 * DEG, "q": 0.1 * DEG, "r": 0.1 * DEG,
         "range": 10.0, "bearing": 0.01 * DEG, "h": 3.0, "phi": 0.1 * DEG, "theta": 0.1 * DEG,
         "psi": 0.1 * DEG, "tas": 0.5, "alpha": 0.1 * DEG, "beta": 0.1 * DEG}
UNITS = {"ax": "m s-2", "ay": "m s-2", "az": "m s-2", "p": "rad s-1", "q": "rad s-1", "r": "rad s-1",
         "range": "m", "bearing": "rad", "h": "m", "phi": "rad", "theta": "rad", "psi": "rad",
         "tas": "m s-1", "alpha": "rad", "beta": "rad", "wind_n": "m s-1", "wind_e": "m s-1",
         "wind_d": "m s-1"}


def analytic_loop(rate=10.0, duration=36.0, V=200.0, omega=0.15, heading=30 * DEG, wind=(5.0, -3.0, 0.0),
                  t_shift=0.0):
    """Exact truth of a vertical circle flown at constant speed and pitch rate (alpha = 0 in still air).

    Flight-path angle = pitch = ``omega t``; it passes +90 deg at 10.5 s and -90 deg at 31.4 s.
    Position ``n0 + R sin(g) [cos h, sin h]``, ``h0 + R (1 - cos g)``, ``R = V / omega``;
    body rates ``[0, omega, 0]``; every channel from :mod:`testbed.frames`.
    """
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    g = omega * (t + t_shift)         # t_shift: the flight's state t_shift later (a delay: negative)
    R = V / omega
    q = _qmul(frames.quat_from_euler(0.0, 0.0, heading)[None, :], _qexp(np.stack([0 * g, g, 0 * g], 1)))
    L = frames.dcm_from_quat(q)
    ch, sh = np.cos(heading), np.sin(heading)
    north, east, h = 20000.0 + R * np.sin(g) * ch, 15000.0 + R * np.sin(g) * sh, 3000.0 + R * (1 - np.cos(g))
    v = V * np.stack([np.cos(g) * ch, np.cos(g) * sh, -np.sin(g)], 1)
    a = V * omega * np.stack([-np.sin(g) * ch, -np.sin(g) * sh, -np.cos(g)], 1)
    f = frames.specific_force_body(L, a)
    w = np.broadcast_to(np.asarray(wind, float), v.shape)
    tas, alpha, beta = frames.air_data_from_body_velocity(frames.body_air_velocity(L, v, w))
    phi, theta, psi = frames.euler_from_quat(q)
    rng, brg = frames.radar_range_bearing(north, east, h)
    z = np.zeros_like(t)
    vals = {"ax": f[:, 0], "ay": f[:, 1], "az": f[:, 2], "p": z, "q": z + omega, "r": z, "range": rng,
            "bearing": brg, "h": h, "phi": phi, "theta": theta, "psi": psi, "tas": tas, "alpha": alpha,
            "beta": beta, "wind_n": w[:, 0], "wind_e": w[:, 1], "wind_d": w[:, 2]}
    return t, vals, q


def loop_measurements(channels, delays=None, **kw):
    """Noiseless measurement record of :func:`analytic_loop` (sigma attrs are the weights);
    ``delays`` {channel: tau}: that channel reads the flight ``tau`` seconds late (exactly)."""
    t, vals, q = analytic_loop(**kw)
    delays = delays or {}
    late = {c: analytic_loop(t_shift=-tau, **kw)[1][c] for c, tau in delays.items()}
    data = {c: ("time", late.get(c, vals[c]), {"units": UNITS[c], **({"sigma": SIGMA[c]} if c in SIGMA else {})})
            for c in tuple(channels) + ("wind_n", "wind_e", "wind_d")}
    ds = xr.Dataset(data, coords={"time": ("time", t, {"units": "s"})}, attrs={"kind": "measurements"})
    return ds, q


def config(fit, **forcing):
    f = dict(example_config(5).forcing)
    f.update(LOOP_FORCING)
    f.update(forcing)
    return example_config(5).with_(fit=tuple(fit), forcing=f, example=-1, source="<test>")


def quats(ds):
    return np.stack([ds[c].values for c in ("qw", "qx", "qy", "qz")], 1)


# -- SO(3) ------------------------------------------------------------------------------------
def test_right_jacobian_and_left_inverse_match_finite_differences():
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(5, 3))
    # angles below pi, where Log is the inverse of Exp (and one in the small-angle series)
    for rv in axes / np.linalg.norm(axes, axis=1, keepdims=True) * [[0.3], [1.0], [2.5], [1e-5], [0.05]]:
        Jr, Jli = right_jacobian(rv), left_jacobian_inverse(rv)
        eps = 1e-7
        for i in range(3):
            dv = np.zeros(3)
            dv[i] = eps
            # Exp(rv + d) = Exp(rv) Exp(Jr d)
            col = frames.rotation_vector_from_quat(_qmul(frames.quat_conjugate(_qexp(rv)), _qexp(rv + dv))) / eps
            np.testing.assert_allclose(col, Jr[:, i], atol=2e-6)
            # Log(Exp(d) Exp(rv)) = rv + Jl^-1 d
            col = (frames.rotation_vector_from_quat(_qmul(_qexp(dv), _qexp(rv))) - rv) / eps
            np.testing.assert_allclose(col, Jli[:, i], atol=2e-6)  # forward difference: O(eps) error


def test_wahba_recovers_a_rotation():
    rng = np.random.default_rng(0)
    L0 = frames.dcm_ned_to_body(0.3, -1.2, 2.5)
    u = rng.normal(size=(20, 3))
    y = u @ L0 + np.array([1.0, -2.0, 3.0])  # rows: L0' u_k + c
    np.testing.assert_allclose(wahba(u, y), L0, atol=1e-12)


def test_euler_errors_use_the_defined_combination_at_the_vertical():
    # Nose up, (phi, psi) = (10, 30) deg and (190, 210) deg are different angles of nearly the same
    # attitude only through phi - psi: the same -20 deg. Errors: 0 there; a wrapped 360 deg is 0 too.
    th = np.array([89.9, 10.0]) * DEG
    est = (np.array([190.0, 359.5]) * DEG, th, np.array([210.0, 0.0]) * DEG)
    tru = (np.array([10.0, -0.5]) * DEG, th, np.array([30.0, 0.0]) * DEG)
    e = euler_errors(est, tru)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    # and the rotation angle agrees that the first pair is one attitude (to 0.2 deg, from the 0.1 deg offset)
    q1, q2 = frames.quat_from_euler(*(a[0] for a in est)), frames.quat_from_euler(*(a[0] for a in tru))
    assert attitude_error(q1, q2) < 0.2 * DEG


# -- linearization --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_problem():
    meas, _ = loop_measurements(EX4 + ("tas", "alpha", "beta"), rate=2.0, duration=20.0)
    qp = build_quaternion_problem(meas, config(EX4 + ("tas", "alpha", "beta")))
    q0, x0, d, _ = initial_guess(qp)
    return qp, q0, x0, d


def test_error_transition_and_jacobian_match_finite_differences(small_problem):
    qp, q0, x0, d = small_problem
    Q, X, rho = qp.propagate(q0, x0, d)
    Phi, E = transitions(qp, rho)
    rng = np.random.default_rng(1)
    eps = 1e-6
    dx0 = rng.normal(size=qp.n) * eps
    dd = rng.normal(size=d.shape) * eps
    q0p = _qmul(q0, _qexp(dx0[qp.rot]))
    Qp, Xp, _ = qp.propagate(q0p, x0 + dx0, d + dd)
    lin = np.empty((qp.N, qp.n))
    lin[0] = dx0
    for k in range(qp.N - 1):
        lin[k + 1] = Phi[k] @ lin[k] + E[k] @ dd[k]
    act = Xp - X
    act[:, qp.rot] = frames.rotation_vector_from_quat(_qmul(frames.quat_conjugate(Q), Qp))
    # second-order remainder ~ |dx|^2: far below 1e-3 of the first-order term, per state
    scale = np.abs(lin).max(axis=0)
    assert np.all(np.abs(act - lin).max(axis=0) <= 1e-3 * scale), np.abs(act - lin).max(axis=0) / scale
    # measurement Jacobian: the remainder is second order (it falls 10x per decade of eps,
    # checked by hand); the position states grow as t^3 along the record, so a small eps
    eps = 1e-8
    dx0 = rng.normal(size=qp.n) * eps
    Qp, Xp, _ = qp.propagate(_qmul(q0, _qexp(dx0[qp.rot])), x0 + dx0, d + rng.normal(size=d.shape) * eps)
    act = Xp - X
    act[:, qp.rot] = frames.rotation_vector_from_quat(_qmul(frames.quat_conjugate(Q), Qp))
    r0, H = qp.linearize(Q, X)
    r1, _ = qp.linearize(Qp, Xp, jacobian=False)
    pred = np.einsum("kmi,ki->km", H, act)
    scale = np.abs(pred).max(axis=0)
    assert np.all(np.abs((r0 - r1) - pred).max(axis=0) <= 1e-3 * scale + 1e-12)


def test_smack_step_equals_dense_gauss_newton_step(small_problem):
    """The time-varying backward / forward recursion solves the linearized problem exactly."""
    qp, q0, x0, d = small_problem
    Q, X, rho = qp.propagate(q0, x0, d)
    Phi, E = transitions(qp, rho)
    Y, yv = _info(qp, Q, X)
    M0, a0, K, kappa, _ = backward_pass(qp, Y, yv, Phi, E, d)
    dx0 = solve_initial_step(qp.P0_inv + M0, qp.P0_inv @ (x0 - qp.x0_prior) + a0)
    dX, dd = forward_pass(qp, dx0, d, K, kappa, Phi, E)
    # dense: unknowns z = [dx0 (n), dd (N-1, nd)]; residual blocks r_k - H_k dx_k and C^-1 (d + dd)
    n, nd, N = qp.n, qp.nd, qp.N
    nz = n + (N - 1) * nd
    T = np.zeros((N, n, nz))                       # dx_k = T_k z
    T[0, :, :n] = np.eye(n)
    for k in range(N - 1):
        T[k + 1] = Phi[k] @ T[k]
        T[k + 1, :, n + k * nd:n + (k + 1) * nd] += E[k]
    r, H = qp.linearize(Q, X)
    A = [np.einsum("kmi,kiz->kmz", H, T).reshape(-1, nz)]
    b = [r.reshape(-1)]
    Ci = np.stack([qp._disc[i][3] for i in qp._inv])
    Fz = np.zeros((N - 1, nd, nz))
    for k in range(N - 1):
        Fz[k, :, n + k * nd:n + (k + 1) * nd] = Ci[k]
    A.append(Fz.reshape(-1, nz))
    b.append(-np.einsum("kij,kj->ki", Ci, d).reshape(-1))
    z, *_ = np.linalg.lstsq(np.vstack(A), np.concatenate(b), rcond=None)
    ref = np.concatenate([dx0, dd.reshape(-1)])
    # the attitude rows of dx0 are absolute (rad) and the problem is well conditioned: 1e-6 relative
    np.testing.assert_allclose(ref, z, atol=1e-6 * np.abs(z).max())


@pytest.fixture(scope="module")
def irregular_problem():
    """Irregular steps (1 and 1.5 s), a gap in the air data, a broken attitude triple."""
    chans = EX4 + ("tas", "alpha", "beta")
    meas, _ = loop_measurements(chans, rate=2.0, duration=20.0)
    meas = meas.isel(time=np.r_[0:20, 21:41:3])
    meas["tas"][5:8] = np.nan
    meas["psi"][3] = np.nan
    qp = build_quaternion_problem(meas, config(chans))
    q0, x0, d, _ = initial_guess(qp)
    return qp, q0, x0, d


@pytest.mark.parametrize("case", ["small_problem", "irregular_problem"])
def test_chunked_passes_equal_the_single_block(case, request, monkeypatch):
    """The solver, the smoothed covariance, the likelihood and the initial information
    processed in chunks (memory O(CHUNK n^2), re-linearizing a chunk when a pass reaches it)
    give what one block gives: the same arithmetic, regrouped."""
    from testbed.estimation import quaternion as qmod, smack

    qp, q0, x0, d = request.getfixturevalue(case)  # 41 / 27 samples
    one = qmod.solve(qp, q0, x0, d)
    P1 = qmod.smoothed_covariance(qp, one)
    nll1 = qmod.negative_log_likelihood(qp, one)
    A1, Ad1 = qmod.initial_information(qp, q0, x0, d, deterministic=True)
    monkeypatch.setattr(smack, "CHUNK", 6)         # the solver's first chunk and the covariance's last are short
    many = qmod.solve(qp, q0, x0, d)
    chunks = []
    Pm = np.empty_like(P1)
    qmod.smoothed_covariance(qp, one, consumer=lambda k0, k1, P: (chunks.append(k1 - k0), Pm.__setitem__(
        slice(k0, k1), P)))
    assert len(chunks) == -(-qp.N // 6) and max(chunks) == 6 and sum(chunks) == qp.N
    assert one.iterations == many.iterations
    np.testing.assert_allclose(many.cost_history, one.cost_history, rtol=1e-10)
    np.testing.assert_allclose(many.Q, one.Q, rtol=0, atol=1e-10)
    sd1, sdm = np.sqrt(np.einsum("kii->ki", P1)), np.sqrt(np.einsum("kii->ki", Pm))
    np.testing.assert_allclose(sdm, sd1, rtol=1e-8)
    np.testing.assert_allclose(Pm / (sd1[:, :, None] * sd1[:, None, :]), P1 / (sd1[:, :, None] * sd1[:, None, :]),
                               rtol=0, atol=1e-9)
    assert qmod.negative_log_likelihood(qp, one) == pytest.approx(nll1, rel=1e-12)
    A, Ad = qmod.initial_information(qp, q0, x0, d, deterministic=True)
    np.testing.assert_allclose(A, A1, rtol=1e-10, atol=1e-10 * np.abs(A1).max())
    np.testing.assert_allclose(Ad, Ad1, rtol=1e-10, atol=1e-10 * np.abs(Ad1).max())


# -- noiseless data give back the truth ----------------------------------------------------------------
@pytest.mark.parametrize("fit", [EX5, EX4, EX4 + ("tas", "alpha", "beta")], ids=["ex5", "ex4", "ex4+air"])
def test_noiseless_analytic_loop_gives_back_the_truth(fit):
    meas, q_true = loop_measurements(fit, rate=10.0)
    # Zero noise: what is left is the forcing the cubic position chains need to fly a circle,
    # traded against the data at the preset sigmas. It shrinks as the position weight grows or the
    # sigmas shrink (ex5, deg: 9e-3 at q = 3, 2e-4 at q = 300, 3e-5 with sigmas / 100), so it is
    # that trade-off and not a bias; at q = 300 it is 500x below the sigmas.
    res = estimate_quaternion(meas, config(fit, north=300.0, east=300.0, h=300.0))
    assert res.success, res.message
    err = attitude_error(quats(res.dataset), q_true)
    assert np.degrees(err.max()) < 1e-3, np.degrees(err.max())
    assert res.dataset.attrs["attitude"] == "quaternion"


# -- JSBSim F-16 loop -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def loop_truth():
    from testbed.sim.fly import fly_cached
    return fly_cached("f16_loop")


def _suite(example, rate):
    from testbed.sensors import load_suite
    s = load_suite(f"example{example}")
    return dataclasses.replace(s, channels=tuple(dataclasses.replace(c, rate=rate) for c in s.channels))


def _loop_errors(truth, ds):
    tr = truth.interp(time=ds.time.values)
    q_true = np.stack([tr[c].values for c in ("qw", "qx", "qy", "qz")], 1)
    rot = attitude_error(quats(ds), q_true)
    eul = euler_errors((ds.phi.values, ds.theta.values, ds.psi.values),
                       (tr.phi.values, tr.theta.values, tr.psi.values))
    return rot, eul, tr


@pytest.mark.slow
@pytest.mark.parametrize("example,rate", [(5, 10.0), (4, 10.0), (4, 1.0), (1, 1.0)])
def test_loop_quaternion_within_one_degree(loop_truth, example, rate):
    from testbed.sensors import sense
    meas = sense(loop_truth, _suite(example, rate), seed=1)
    cfg = example_config(example)
    cfg = cfg.with_(forcing={**cfg.forcing, **LOOP_FORCING})
    res = estimate_quaternion(meas, cfg)
    assert res.success, res.message
    ds = res.dataset
    rot, eul, tr = _loop_errors(loop_truth, ds)
    assert np.degrees(np.abs(tr.theta.values).max()) > (89.0 if rate > 1 else 85.0)  # it is the loop
    # The bound: 1 deg throughout. Measured (seed 1): rotation 0.24 / 0.26 / 0.34 / 0.31 deg.
    assert np.degrees(rot.max()) < 1.0
    assert np.degrees(np.abs(eul).max()) < 1.0
    validate_flight_data(ds, "quaternion estimate")
    np.testing.assert_allclose(np.linalg.norm(quats(ds), axis=1), 1.0, atol=1e-12)
    assert np.all(ds.qw.values >= 0)
    if example == 5:
        # without attitude measurements the phi / psi sigmas near the vertical are large
        # (1/cos theta): honest, not a failure. (Measured Euler angles pin that direction.)
        k = int(np.argmax(np.abs(tr.theta.values)))
        assert ds.phi_sigma.values[k] > 3 * ds.theta_sigma.values[k]


@pytest.mark.slow
def test_loop_quaternion_at_one_hertz_strapdown_is_coarse_but_reported(loop_truth):
    """Example 5 at 1 Hz cannot resolve the 0.25 s pitch-rate step at loop entry (0 -> 6 deg/s):
    the error is ~2.6 deg, the sigma ~1 deg. Pinned so a change is noticed (see docs)."""
    from testbed.sensors import sense
    meas = sense(loop_truth, _suite(5, 1.0), seed=1)
    cfg = example_config(5)
    res = estimate_quaternion(meas, cfg.with_(forcing={**cfg.forcing, **LOOP_FORCING, "north": 10.0,
                                                       "east": 10.0, "h": 10.0}))
    assert res.success
    rot, _, _ = _loop_errors(loop_truth, res.dataset)
    assert np.degrees(rot.max()) < 4.0
    assert (rot / res.dataset.attitude_error_sigma.values).max() < 6.0


@pytest.mark.slow
@pytest.mark.parametrize("rate", [1.0, 10.0])
def test_euler_model_refuses_the_loop_strapdown(loop_truth, rate):
    from testbed.sensors import sense
    meas = sense(loop_truth, _suite(5, rate), seed=1)
    res = estimate(meas, example=5)
    # refused either before iterating (pitch beyond the Euler limit) or after (the fit's
    # residuals are hundreds of times their variance): never a silent wrong answer
    assert not res.success
    assert "quaternion" in res.message
    assert res.dataset is None or res.dataset.attrs["converged"] == 0


@pytest.mark.slow
def test_euler_model_with_measured_angles_is_not_silently_wrong(loop_truth):
    from testbed.sensors import sense
    meas = sense(loop_truth, _suite(4, 1.0), seed=1)
    res = estimate(meas, example=4)
    if res.success:
        ds = res.dataset
        tr = loop_truth.interp(time=ds.time.values)
        q_est = frames.quat_from_euler(ds.phi.values, ds.theta.values, ds.psi.values)
        q_true = np.stack([tr[c].values for c in ("qw", "qx", "qy", "qz")], 1)
        assert np.degrees(attitude_error(q_est, q_true).max()) < 1.0
    else:
        assert "quaternion" in res.message


# -- rising turn: consistent with the Euler model --------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("example", [1, 5])
def test_rising_turn_matches_euler_model(example):
    from testbed.sensors import load_suite, sense
    from testbed.sim.fly import fly_cached
    truth = fly_cached()
    meas = sense(truth, load_suite(f"example{example}"), seed=1)
    ref = estimate(meas, example=example)
    res = estimate_quaternion(meas, example_config(example))
    assert ref.success and res.success, (ref.message, res.message)
    tr = truth.interp(time=meas.time.values)
    rms = []
    for ds in (ref.dataset, res.dataset):
        e = euler_errors((ds.phi.values, ds.theta.values, ds.psi.values), (tr.phi.values, tr.theta.values, tr.psi.values))
        rms.append(np.sqrt(np.mean(e ** 2, axis=0)))
    # Same config, but the weights mean Euler-angle jerk in one model and body-axis angular jerk
    # in the other (tuned for the former), so not the same J'. Measured RMS (deg), Euler vs quaternion:
    # ex1 [0.069 0.120 0.045] vs [0.069 0.152 0.078]; ex5 [0.150 0.263 0.367] vs [0.154 0.302 0.450].
    assert np.all(rms[1] < 1.5 * rms[0] + 0.05 * DEG), (np.degrees(rms[0]), np.degrees(rms[1]))
    # and the fits are of the same quality: J' within 30 %
    assert abs(res.cost_history[-1] - ref.cost_history[-1]) < 0.3 * ref.cost_history[-1]


# -- configuration errors ----------------------------------------------------------------------------
def test_unsupported_configurations_are_refused():
    meas, _ = loop_measurements(EX4, rate=2.0, duration=10.0)
    with pytest.raises(EstimationConfigError, match=r"parameters.delay.*Euler-angle channels"):
        build_quaternion_problem(meas, config(EX4).with_(delay=("psi",)))
    with pytest.raises(EstimationConfigError, match="smack"):
        estimate_quaternion(meas, config(EX4).with_(method="iekf-rts"))


def test_euler_angle_parameter_columns_match_finite_differences():
    """Bias / scale-factor states of the Euler-angle channels enter the attitude-measurement
    residual through the corrected angles (z - b) / (1 + s): their Jacobian columns against
    central differences of the whitened residual (second-order remainder at eps = 1e-6:
    ~1e-10 of the column)."""
    meas, _ = loop_measurements(EX4, rate=2.0, duration=20.0)
    qp = build_quaternion_problem(meas, config(EX4).with_(bias=("phi", "psi"), scale_factor=("theta",)))
    q0, x0, d, _ = initial_guess(qp)
    cols = [qp.model.index(nm) for nm in ("phi_bias", "psi_bias", "theta_scale_factor")]
    x0 = x0.copy()
    x0[cols] = (0.01, -0.02, 0.03)
    Q, X, _ = qp.propagate(q0, x0, d)
    _, H = qp.linearize(Q, X)
    eps = 1e-6
    for c in cols:
        Xp, Xm = X.copy(), X.copy()
        Xp[:, c] += eps
        Xm[:, c] -= eps
        num = -(qp.linearize(Q, Xp, jacobian=False)[0] - qp.linearize(Q, Xm, jacobian=False)[0]) / (2 * eps)
        np.testing.assert_allclose(H[:, :, c], num, atol=1e-6 * np.abs(num).max(), err_msg=qp.names[c])
        assert np.abs(num).max() > 0, qp.names[c]            # the column is not trivially zero


def test_noiseless_loop_gives_back_euler_angle_biases():
    """Through +-90 deg pitch, a heading bias of 2 deg, a roll bias of -0.5 deg and a pitch scale
    factor of 1 % on the measured angles are estimated back from noiseless data (the
    accelerometers and radar fix the attitude; the loop's horizontal acceleration fixes the
    heading). Tolerance: the forcing trade-off of the noiseless loop test (~1e-3 deg)."""
    meas, q_true = loop_measurements(EX4 + ("tas", "alpha", "beta"), rate=10.0)
    meas["psi"] = meas["psi"] + 2.0 * DEG
    meas["phi"] = meas["phi"] - 0.5 * DEG
    meas["theta"] = meas["theta"] * 1.01
    cfg = config(EX4 + ("tas", "alpha", "beta"), north=300.0, east=300.0, h=300.0).with_(
        bias=("phi", "psi"), scale_factor=("theta",))
    res = estimate_quaternion(meas, cfg)
    assert res.success, res.message
    ds = res.dataset
    assert float(ds["psi_bias"]) == pytest.approx(2.0 * DEG, abs=1e-3 * DEG)
    assert float(ds["phi_bias"]) == pytest.approx(-0.5 * DEG, abs=1e-3 * DEG)
    assert float(ds["theta_scale_factor"]) == pytest.approx(0.01, abs=1e-5)
    for nm in ("psi_bias", "phi_bias", "theta_scale_factor"):
        assert 0 < float(ds[f"{nm}_sigma"]) < np.inf, nm
    err = attitude_error(quats(ds), q_true)
    assert np.degrees(err.max()) < 2e-3, np.degrees(err.max())


def test_heading_scale_factor_through_plus_minus_180_deg():
    """A heading scale factor on a turn through +-180 deg heading (sense.py scales the
    continuous heading): the quaternion model, whose angles from the quaternion are wrapped,
    agrees with the Euler model (continuous psi state) and with the applied 2 %, within 3
    sigma; before the measurement was unwrapped it gave -0.1 % and 3.8 deg heading errors."""
    from testbed.sensors import load_suite, sense
    from testbed.synthetic import kinematic_truth

    truth = kinematic_truth(duration=180.0, rate=10.0, heading_deg=90.0)   # heading 90 -> -90 via 180
    suite = load_suite("example4")
    suite = dataclasses.replace(suite, channels=tuple(
        dataclasses.replace(c, scale_factor=0.02, bias=0.0) if c.name == "psi" else c for c in suite.channels))
    meas = sense(truth, suite, seed=2)
    out = {}
    for att in ("euler", "quaternion"):
        res = estimate(meas, example_config(4, attitude=att).with_(scale_factor=("psi",)))
        assert res.success, res.message
        ds = res.dataset
        out[att] = float(ds["psi_scale_factor"]), float(ds["psi_scale_factor_sigma"])
        assert abs(out[att][0] - 0.02) < 3 * out[att][1], (att, out[att])
        err = frames.wrap_angle(ds["psi"].values - truth.interp(time=ds["time"].values)["psi"].values)
        assert np.sqrt(np.mean(err ** 2)) < 0.5 * DEG, att
    # the two attitude models (their attitude chains and forcing differ: body rates against
    # Euler-angle derivatives) agree to a fraction of the sigma (measured: 0.09 sigma)
    assert abs(out["euler"][0] - out["quaternion"][0]) < 0.3 * out["euler"][1]


def test_roll_or_heading_scale_factor_through_the_vertical_is_refused():
    meas, _ = loop_measurements(EX4, rate=2.0, duration=20.0)
    for c in ("phi", "psi"):
        with pytest.raises(EstimationConfigError, match=rf"scale_factor.*{c} is not defined"):
            build_quaternion_problem(meas, config(EX4).with_(scale_factor=(c,)))
    build_quaternion_problem(meas, config(EX4).with_(scale_factor=("theta",), bias=("phi", "psi")))


def test_delayed_channel_columns_match_finite_differences():
    """A delayed channel is read from its sample's state extrapolated over
    ``delta = m dt - tau`` (attitude through the rate chain's rotation): its Jacobian, the
    delay's column included, against central differences of the whitened residuals in the
    error state (rotation errors applied as q (x) exp(dtheta/2)); eps = 1e-6, remainder
    second order (~1e-6 of the largest entry)."""
    fit = EX5 + ("tas", "alpha", "beta")
    meas, _ = loop_measurements(fit, rate=5.0, duration=20.0)
    qp = build_quaternion_problem(meas, config(fit).with_(delay=("ax", "q", "tas", "range")))
    q0, x0, d, _ = initial_guess(qp)
    x0 = x0.copy()
    for c, tau in (("ax", 0.13), ("q", -0.07), ("tas", 0.31), ("range", 0.05)):
        x0[qp.model.index(f"{c}_delay")] = tau
    Q, X, _ = qp.propagate(q0, x0, d)
    qp._shift["tas"] = 2                    # a re-indexed channel too (delta = 2 dt - tau = 0.09 s)
    r0, H = qp.linearize(Q, X)
    rng = np.random.default_rng(5)
    eps = 1e-6
    cols = [qp.channels.index(c) for c in ("ax", "q", "tas", "range")]
    for trial in range(3):
        dx = rng.normal(size=qp.n)
        dx[[qp.model.index(f"{c}_delay") for c in ("ax", "q", "tas", "range")]] *= 0.1
        out = []
        for sgn in (1.0, -1.0):
            Qp = _qmul(Q, _qexp(sgn * eps * np.broadcast_to(dx[qp.rot], (qp.N, 3))))
            Xp = X + sgn * eps * dx
            out.append(qp.linearize(Qp, Xp, jacobian=False)[0])
        num = -(out[0] - out[1]) / (2 * eps)
        pred = H @ dx
        scale = np.abs(num[:, cols]).max()
        np.testing.assert_allclose(pred[:, cols], num[:, cols], atol=1e-5 * scale)


def test_noiseless_loop_gives_back_delays_through_the_vertical():
    """Accelerometer z, airspeed and radar range read the loop 0.15, 0.35 and 0.25 s late
    (exactly: the analytic flight at t - tau), at 10 Hz through +-90 deg pitch. The delays
    come back within their 1-sigma (at the preset weights: 0.016, 0.14, 0.005 s), the channels
    are re-indexed by 2-3 whole samples, J' falls to the undelayed record's (the noiseless
    loop's forcing trade-off, 121.47) to 1e-3, and the attitude error is the undelayed fit's
    (3e-3 deg) where leaving the delays out makes it 0.9 deg."""
    fit = EX5 + ("tas", "alpha", "beta")
    delays = {"az": 0.15, "tas": 0.35, "range": 0.25}
    meas, q_true = loop_measurements(fit, delays=delays, rate=10.0)
    res = estimate_quaternion(meas, config(fit).with_(delay=tuple(delays)))
    assert res.success, res.message
    ds = res.dataset
    for c, tau in delays.items():
        assert abs(float(ds[f"{c}_delay"]) - tau) < float(ds[f"{c}_delay_sigma"]), c
        assert ds[f"{c}_delay"].attrs["units"] == "s"
        # re-indexed by whole samples: the nearest, or its neighbour within the hysteresis
        assert abs(res.problem.delay_shift(c) - tau / 0.1) <= 0.6, c
    clean = estimate_quaternion(loop_measurements(fit, rate=10.0)[0], config(fit))
    assert res.cost_history[-1] == pytest.approx(clean.cost_history[-1], rel=1e-3)
    err = attitude_error(quats(ds), q_true)
    assert np.degrees(err.max()) < 0.01, np.degrees(err.max())
    ref = estimate_quaternion(meas, config(fit))                     # the delays left out
    assert np.degrees(attitude_error(quats(ref.dataset), q_true).max()) > 0.5
    # residuals are on the samples' own times: NaN where a re-indexed channel has no row
    assert np.isnan(ds["residual_range"].values[:2]).all() and np.isfinite(ds["residual_range"].values[2:]).all()


def test_whole_sample_delay_search_finds_a_delayed_accelerometer():
    """Accelerometer x 0.2 s late on the loop: the continuous iteration alone stops at
    -0.01 s (its extrapolation over half a step misses the centripetal jerk, 0.2 m/s^2 along
    body x, more than the delay's signal), J' 254; the search over neighbouring whole-sample
    shifts (smack.refine_delay_shifts) re-indexes by 2 samples and gives 0.2 s back, J' at
    the undelayed record's 121 (the noiseless loop's forcing trade-off)."""
    fit = EX5 + ("tas", "alpha", "beta")
    meas, q_true = loop_measurements(fit, delays={"ax": 0.2}, rate=10.0)
    res = estimate_quaternion(meas, config(fit).with_(delay=("ax",)))
    assert res.success, res.message
    assert float(res.dataset["ax_delay"]) == pytest.approx(0.2, abs=float(res.dataset["ax_delay_sigma"]))
    assert res.problem.delay_shift("ax") == 2 and res.solution.delay_moves == 2
    assert "whole-sample delay search" in res.message
    # the file reports every iteration run (first solve and each candidate's), and the cost
    # history of the first solve followed by the kept candidates'
    ds = res.dataset
    assert ds.attrs["iterations"] == res.iterations > len(ds["cost"]) - 1 >= 6
    assert ds["cost"].values[0] > 1e3 and ds["cost"].values[-1] == pytest.approx(res.cost_history[-1])
    assert res.cost_history[-1] < 125.0
    assert np.degrees(attitude_error(quats(res.dataset), q_true).max()) < 0.01


def test_quaternion_fit_gets_the_goodness_of_fit_verdict():
    """The Euler path's verdict (api.goodness_of_fit) on the quaternion path too: a good fit
    reports its 2J'/m; an unmodelled 30 deg heading bias (2J'/m = 117 against the limit of 4;
    10 deg gives 13.5) is a misfit, not a converged answer."""
    meas, _ = loop_measurements(EX4, rate=5.0)
    ok = estimate_quaternion(meas, config(EX4))
    assert ok.success and 0 < ok.dataset.attrs["reduced_chi2"] < 1.0
    meas["psi"] = meas["psi"] + 30.0 * DEG
    # over the top of the loop the noiseless roll is exactly pi, which a record that does not
    # fit (so does not look noiseless) would call frozen: a roll gyro's noise
    meas["phi"] = meas["phi"] + np.random.default_rng(4).normal(0.0, meas["phi"].attrs["sigma"], meas.sizes["time"])
    bad = estimate_quaternion(meas, config(EX4))
    assert not bad.success and "does not describe the data" in bad.message
    assert bad.dataset.attrs["converged"] == 0 and bad.dataset.attrs["reduced_chi2"] > api.MAX_REDUCED_CHI2


def test_rotation_error_state_names_are_in_the_model(small_problem):
    qp = small_problem[0]
    assert [qp.names[i] for i in qp.rot] == list(ROT)
    assert {"p", "q", "r", "p_dot", "q_dot", "r_dot"} <= set(qp.names)


def test_check_works_for_the_quaternion_model_through_the_vertical():
    """--check with the quaternion model on the loop through +-90 deg: a report (no
    iteration), full rank with rates, accelerometers, air data and radar; without the radar
    the position states are named as left out."""
    fit = ("ax", "ay", "az", "p", "q", "r", "tas", "alpha", "beta", "range", "bearing", "h")
    meas, _ = loop_measurements(fit, rate=5.0)
    rep = estimate_quaternion(meas, config(fit), check_only=True)
    assert rep.dataset is None and rep.iterations == 0
    assert rep.success, rep.message                      # full rank
    assert "rot_x" in rep.message and "rank" in rep.message
    fit2 = fit[:9]
    meas2, _ = loop_measurements(fit2, rate=5.0)
    rep2 = estimate_quaternion(meas2, config(fit2), check_only=True)
    assert "left out" in rep2.message and "north" in rep2.message
    # the CLI path: estimate(..., check_only=True) dispatches on the attitude
    rep3 = estimate(meas, config(fit).with_(attitude="quaternion"), check_only=True)
    assert rep3.message == rep.message


def test_ekf_rts_on_the_quaternion_model_through_the_vertical():
    """--method ekf-rts with the quaternion model (quaternion_ekf.py): on the noiseless loop
    through +-90 deg one EKF pass and its RTS smoother come within 2e-6 of SMACK's minimum
    (measured 121.46363 against 121.46350: the EKF linearizes about its own predictions, so
    it cannot be below SMACK's optimum of the same cost) and keep the attitude within 0.05 deg;
    the file says which method made it."""
    fit = ("ax", "ay", "az", "p", "q", "r", "tas", "alpha", "beta", "range", "bearing", "h")
    meas, q_true = loop_measurements(fit, rate=5.0)
    sm = estimate_quaternion(meas, config(fit))
    ek = estimate_quaternion(meas, config(fit).with_(method="ekf-rts"))
    assert sm.success and ek.success, ek.message
    J_s, J_e = sm.cost_history[-1], ek.cost_history[-1]
    assert J_s <= J_e * (1 + 1e-9) and (J_e - J_s) / J_s < 2e-6, (J_s, J_e)
    assert np.degrees(np.abs(attitude_error(ek.solution.Q, q_true))).max() < 0.05
    assert ek.dataset.attrs["method"] == "ekf-rts" and ek.solution.covariance.shape[0] == len(ek.dataset.time)
    with pytest.raises(EstimationConfigError, match="ekf-rts"):
        estimate_quaternion(meas, config(fit).with_(method="iekf-rts"))


def test_iteration_that_runs_out_on_a_heading_seen_by_the_wind_only_says_why():
    """Example-2 channels on a steady wind (the F-16 loop's case): nothing determines the
    heading, J' is nearly flat along it and the iteration runs out. The message names that
    cause; a record that fits the heading does not get it."""
    ex2 = ("ax", "ay", "az", "p", "q", "r", "tas", "alpha", "beta")
    meas, _ = loop_measurements(ex2, rate=2.0, duration=20.0)
    rng = np.random.default_rng(3)
    for c in ex2:
        meas[c] = meas[c] + rng.normal(0.0, meas[c].attrs["sigma"], meas.sizes["time"])
        meas[c].attrs.update(units=UNITS[c], sigma=SIGMA[c])
    cfg = config(ex2).with_(known_inputs=("wind_n", "wind_e", "wind_d"), max_iterations=2, attitude="quaternion")
    res = estimate(meas, cfg)
    assert not res.success and res.iterations == 2
    assert "only the wind's variation along the flight determines the heading" in res.message
    assert res.dataset.attrs["message"].startswith(res.message.split("; note:")[0])
    meas_psi, _ = loop_measurements(ex2 + ("psi",), rate=2.0, duration=20.0)
    res = estimate(meas_psi, config(ex2 + ("psi",)).with_(known_inputs=("wind_n", "wind_e", "wind_d"),
                                                          max_iterations=1, attitude="quaternion"))
    assert not res.success and res.iterations == 1 and "wind's variation" not in res.message


def test_euler_angles_never_sampled_together_start_from_the_rates():
    """phi, theta and psi logged on clocks of their own (never at the same instant): the
    initial guess integrates the rates (it crashed: no complete triple to interpolate), and
    the loop through the vertical converges to the truth."""
    meas, q_true = loop_measurements(EX5 + ("phi", "theta", "psi"), rate=2.0, duration=20.0)
    k = np.arange(meas.sizes["time"])
    for i, a in enumerate(("phi", "theta", "psi")):
        meas[a] = meas[a].where(k % 3 == i)
    res = estimate(meas, config(EX5 + ("phi", "theta", "psi")).with_(attitude="quaternion"))
    assert res.success, res.message
    # noiseless: the attitude comes back to far below the angles' 0.1 deg weights
    assert np.degrees(attitude_error(quats(res.dataset), q_true)).max() < 0.01


@pytest.mark.parametrize("attitude", ["quaternion", "euler"])
def test_heading_that_nothing_sees_is_not_determined(attitude):
    """Accelerometers and rates alone, no air data: turning the whole solution about the
    vertical leaves J' exactly flat, yet the Gauss-Newton covariance gave the heading a
    5 deg sigma (the straight-line model's forcing curvature) and "converged". The verdict
    now says the heading is not determined; with the heading fitted it is a success."""
    imu = ("ax", "ay", "az", "p", "q", "r")
    rng = np.random.default_rng(2)
    if attitude == "quaternion":
        meas, _ = loop_measurements(imu, rate=2.0, duration=20.0)
    else:   # the Euler model away from the vertical: the analytic turn
        from testbed.synthetic import kinematic_truth
        tr = kinematic_truth(duration=80.0, rate=20.0, turn_deg=60.0)
        meas = tr[list(imu) + ["wind_n", "wind_e", "wind_d", "psi"]].isel(time=slice(0, None, 10))
        for c in imu + ("psi",):
            meas[c].attrs["sigma"] = SIGMA[c]
        for w in ("wind_n", "wind_e", "wind_d"):
            meas[w].attrs.pop("sigma", None)
    for c in imu:
        meas[c] = meas[c] + rng.normal(0.0, SIGMA[c], meas.sizes["time"])
        meas[c].attrs.update(units=UNITS[c], sigma=SIGMA[c])
    cfg = config(imu).with_(known_inputs=("wind_n", "wind_e", "wind_d"), attitude=attitude)
    res = estimate(meas, cfg)
    # converged (quaternion) it is "not determined"; one that creeps along the flat heading
    # until its iterations run out (Euler) names it as the likely cause
    assert not res.success and "the heading -- turning the whole solution" in res.message, res.message
    assert res.problem.heading_rotation_rise(res.solution, np.radians(30.0)) < 1e-6
    rep = estimate(meas, cfg, check_only=True)        # --check says so before any iteration
    assert not rep.success and rep.solution.full_rank and "HEADING not determined" in rep.message
    if attitude == "euler":
        res = estimate(meas, cfg.with_(fit=imu + ("psi",)))
        assert res.success, res.message
