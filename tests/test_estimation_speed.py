"""Regression of the SMACK estimate against values of the code before the speed work.

The speed changes (single-threaded BLAS inside ``estimate``, leaner backward/forward sweeps)
must leave the estimate unchanged. The reference numbers below were computed by the solver
code of commit 53e776b (before those changes) for the five paper examples on the analytic
rising turn of ``testbed.synthetic`` (180 s at 20 Hz; analytic, so a change of the flight
simulator does not move it), sensors of the example presets with seed 1 (181 samples at
1 Hz), and the forcing weights pinned below (a retuning of DEFAULT_FORCING does not move
them). Example 2 exercised the heading-aware line search (14 iterations).

Example 2 now takes another way to the same optimum: the search along the heading's profile
(``profile.heading_search``; 3x fewer iterations on JSBSim flights, but 17-23 against 14-18
on this analytic turn, whose guess starts within 4-18 deg). Where only the path changed, the
stopping point moves within the stopping rule's reach along the flat valley: J' within
1e-8 relative (and not above the reference by more than its 1e-9), states within 0.01 of
their sigma (measured: J' 9e-11 higher, psi 0.006 sigma away, 23 iterations), iterations at most
EXAMPLE_2_SEARCH_ITERATIONS.

Tolerances: a pure reordering of floating-point operations moves J' by ~1e-13 relative and
the states by far less than 1e-6 of their sigma; a changed iteration path or a different
stopping point would move J' by >= ~1e-9 relative (the convergence test is a 1e-9 relative
fall), so the checks are J' to 1e-9 relative, states to 1e-6 of their 1-sigma, sigmas to
1e-6 relative. The number of iterations must not grow.
"""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation.api import estimate
from testbed.estimation.examples import example_config
from testbed.frames import wrap_angle
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth

#: Forcing weights the reference values were computed with (the DEFAULT_FORCING of 444ffda).
FORCING = {"phi": 3.3e-5, "theta": 2.1e-7, "psi": 2.9e-7, "north": 3.3e-2, "east": 3.3e-2, "h": 2.2e-2,
           "wind_n": 1.7e-2, "wind_e": 1.7e-2, "wind_d": 3.0e-5}

ANGLES = {"phi", "theta", "psi"}

#: Example 2's iterations under the heading search (23 measured).
EXAMPLE_2_SEARCH_ITERATIONS = 27

#: example -> (iterations, converged J', {state: ([x at samples 0, 90, -1], [sigma at same])})
REFERENCE = {
    1: (3, 1278.4494464332142, {'phi': ([0.002917687628448462, 0.5337556793707421, -0.0067395368741673956], [0.0016959520335709064, 0.0012210696338214992, 0.0016939371084506913]), 'psi': ([0.00020527857372298897, 1.602310241450204, 3.1409307127414845], [0.0012570539771545588, 0.0007374783191596571, 0.0012575616972294278]), 'wind_n': ([-5.409570727275784, -4.692075938087986, -4.147032674255939], [0.34884815810731334, 0.20660507878172285, 0.3498913900843893]), 'north': ([-19998.2809765145, -5110.555477484937, -20869.186302902628], [3.0053927270521354, 1.0580431322849841, 2.9134805377644315])}),
    2: (14, 1283.536453474055, {'psi': ([-0.042479531816157934, 1.5545288595959104, 3.0896036472126216], [0.049906889104774546, 0.048666508806146445, 0.04986272003181968]), 'theta': ([0.05401069849356768, 0.07268731460216804, 0.05354535379528121], [0.002846826554830115, 0.0035872302703257673, 0.0028665031177778667]), 'wind_n': ([-5.461639721750899, -4.644963400718591, -4.04213459523331], [0.22745117289239414, 0.17588329073434, 0.22750391231757264])}),
    3: (3, 1126.6233377439094, {'psi': ([0.0005114723665369247, 1.6027299230001741, 3.1409174324713582], [0.001502543289807469, 0.0008283287562857907, 0.0015025432898074685]), 'north': ([-19999.40380072499, -5107.4275057240175, -20869.24107939782], [5.454512891654759, 1.599361627820932, 5.217859768756328]), 'h': ([2998.4248430190414, 3294.589690569116, 3597.739863334141], [2.1631954056234703, 1.0491779442830371, 2.1632954922075203])}),
    4: (3, 1311.215750210932, {'phi': ([0.0029057252141173606, 0.5337505502513822, -0.006739451671813779], [0.0016961885405401109, 0.0012231964086357803, 0.0016962003539317057]), 'theta': ([0.05185202418540738, 0.07339111074051496, 0.052373189867701814], [0.0014815068623138447, 0.0008043556438514115, 0.0014815128869701578]), 'north': ([-19997.80313446619, -5109.101575228971, -20869.384442139188], [3.191539551255661, 1.1079638014987816, 3.0917557977252255])}),
    5: (4, 1295.2411940534184, {'phi': ([0.005921268942667091, 0.5358881572489502, -0.0074203383436017845], [0.006874581825090679, 0.003046812918728063, 0.0072880284401235194]), 'psi': ([-0.0020415409869896095, 1.6103141512893826, -3.1376657322808637], [0.014716229618509553, 0.010039610413114441, 0.014843953690553588]), 'north': ([-20000.190108518596, -5108.556666962459, -20868.74554331035], [4.03835458675679, 1.1713190445799684, 3.9233587118576434])}),
}


@pytest.fixture(scope="module")
def truth():
    return kinematic_truth(duration=180.0, rate=20.0)


@pytest.mark.parametrize("example", sorted(REFERENCE))
def test_estimate_unchanged_by_speed_work(truth, example):
    iterations, cost, states = REFERENCE[example]
    meas = sense(truth, load_suite(f"example{example}"), seed=1)
    res = estimate(meas, example_config(example, forcing=FORCING))
    assert res.success, res.message
    searched = example == 2
    assert bool(res.dataset.attrs.get("heading_search")) == searched
    assert res.iterations <= (EXAMPLE_2_SEARCH_ITERATIONS if searched else iterations)
    if searched:
        assert abs(res.cost_history[-1] - cost) <= 1e-8 * cost
        assert res.cost_history[-1] <= cost * (1 + 1e-9)
    else:
        assert res.cost_history[-1] == pytest.approx(cost, rel=1e-9)
    state_tol = 1e-2 if searched else 1e-6
    ds = res.dataset
    for name, (ref, ref_sigma) in states.items():
        got = ds[name].values[[0, 90, -1]]
        sigma = ds[f"{name}_sigma"].values[[0, 90, -1]]
        diff = got - np.asarray(ref)
        if name in ANGLES:
            diff = wrap_angle(diff)
        assert np.all(np.abs(diff) <= state_tol * np.asarray(ref_sigma)), (name, diff, ref_sigma)
        if res.solution.heading_profile is not None:
            # example 2: the heading's profile likelihood widens the covariance by a rank-one
            # term (estimation/profile.py, added after the reference): sigmas can only grow
            assert np.all(sigma >= np.asarray(ref_sigma) * (1 - 1e-6)), name
        else:
            np.testing.assert_allclose(sigma, ref_sigma, rtol=1e-6, err_msg=name)


def test_blas_limited_inside_estimate_and_restored(truth, monkeypatch):
    """BLAS runs on one thread during an estimate and gets its thread count back after."""
    from threadpoolctl import threadpool_info

    from testbed.estimation import api

    before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    seen = []
    original = api._estimate_one

    def spy(*args, **kw):
        seen.extend(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
        return original(*args, **kw)

    meas = sense(truth, load_suite("example3"), seed=1)
    monkeypatch.setattr(api, "_estimate_one", spy)
    estimate(meas, example_config(3, forcing=FORCING))
    assert seen and all(n == 1 for n in seen)
    assert [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"] == before


def test_blas_limit_is_shared_by_nested_estimates():
    """Nested (or concurrent) estimates keep one thread until the outermost one leaves."""
    from threadpoolctl import threadpool_info

    from testbed.estimation.api import _single_threaded_blas

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    before = blas_threads()
    with _single_threaded_blas():
        with _single_threaded_blas():
            assert all(n == 1 for n in blas_threads())
        assert all(n == 1 for n in blas_threads())  # the inner exit must not restore yet
    assert blas_threads() == before
