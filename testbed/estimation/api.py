"""Front door of the estimator: ``estimate()`` (scipy ``solve_ivp``-like), METHODS, the CLI verb.

    result = estimate(meas, example=1)                  # paper example 1 (Table 1)
    result = estimate(meas, "my_case.toml")            # any measurement set
    result.dataset.to_netcdf(...); result.success; result.message; result.cost_history

``METHODS`` maps a method name to a callable ``method(problem, x0, d, check=None) -> solution`` where the
solution has ``x0, d, X, cost_history, converged, message, iterations`` (and optionally
``covariance`` (N, n, n) and ``unresolved``); another engineer registers ``"ekf-rts"``.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import xarray as xr
from threadpoolctl import ThreadpoolController


from .config import (ATTITUDE_MODELS, EstimationConfig, EstimationConfigError, config_from_dict,
                     is_parameter, load_config)
from .examples import example_config
from .init import initial_guess
from .tuning import MAX_TUNING_SAMPLES
from .observability import check_observability
from .output import estimate_dataset
from .problem import build_problem, misfit_window
from .measurement import CHANNELS
from .state_models import WIND_STATES
from testbed.errors import FlightDataError
from testbed.units import SI_UNITS
from . import smack
from .smack import SmackSolution
from .profile import heading_profile, heading_search, needs_heading_profile

__all__ = ["METHODS", "EstimateResult", "estimate", "resolve_config", "euler_singularity", "goodness_of_fit",
           "add_parser", "run", "main", "EULER_PITCH_LIMIT"]

#: Above this |theta| the Euler-angle state model is declared invalid (Eq. 15 degenerates at
#: 90 deg: psi_dot and phi_dot grow as 1/cos(theta)). 85 deg leaves a margin of ~11x in
#: 1/cos; the quaternion attitude model has no such limit.
EULER_PITCH_LIMIT = np.radians(85.0)

_BLAS = {"controller": None, "limiter": None, "depth": 0}
_BLAS_LOCK = threading.Lock()


@contextlib.contextmanager
def _single_threaded_blas():
    """Context manager limiting BLAS to one thread for the duration of an estimate.

    The estimator's linear algebra is on 20-30 state matrices, where a threaded BLAS only
    adds synchronization (on the loaded 2-core test machine a 6x6 ``expm`` took 12 ms with
    OpenBLAS threads vs 0.02 ms single-threaded; a whole estimate 220 ms vs 60 ms). A sweep
    parallelizes over records instead. The BLAS thread count is process-wide, so concurrent
    or nested estimates share one limit: the first to enter sets it, the last to leave
    restores the original. The controller is built once (listing the loaded libraries takes
    ~1 ms); limiting and restoring through it takes ~20 us.
    """
    with _BLAS_LOCK:
        if _BLAS["depth"] == 0:
            if _BLAS["controller"] is None:
                _BLAS["controller"] = ThreadpoolController()
            _BLAS["limiter"] = _BLAS["controller"].limit(limits=1, user_api="blas")
        _BLAS["depth"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS["depth"] -= 1
            if _BLAS["depth"] == 0:
                _BLAS["limiter"].restore_original_limits()
                _BLAS["limiter"] = None


def _smack_method(problem, x0, d, check=None):
    """SMACK until J' stops falling; where only the wind's variation determines the heading
    (and no channel is re-indexed by a delay), by way of the search along the heading's
    profile (:func:`.profile.heading_search`: the same optimum, 3x fewer iterations on JSBSim
    flights)."""
    cfg = problem.config
    report = {}
    # (the Student-t forcing, whose scales the search would not see, is refused on such records)
    if needs_heading_profile(problem) and not problem.delayed:
        sol = heading_search(problem, x0, d, max_iterations=cfg.max_iterations, rel_tol=cfg.rel_tol, check=check,
                             report=report)
        if sol is not None:
            return sol
    plain = smack.solve(problem, x0, d, max_iterations=cfg.max_iterations, rel_tol=cfg.rel_tol, check=check)
    if report.get("spent"):
        # said, with the work it cost (not counted in the plain iteration's iterations)
        plain.heading_search_note = (f"the search along the heading's profile gave up after {report['spent']} "
                                     f"iterations ({report['why']}); plain SMACK from the guess")
    return plain


def _ekf_rts_method(problem, x0, d, check=None):
    """The paper's alternative: one extended-Kalman-filter pass and its RTS smoother.

    Linearized about the filter's own predictions and not iterated -- the "much-used"
    method the paper compares SMACK with, an approximate solution of the two-point
    boundary-value problem. It is converged if one Gauss-Newton step from it moves no state
    by more than ``ekf_rts.ONE_PASS_MAX_SHIFT`` of its sigmas (:func:`.ekf_rts.judge_one_pass`:
    else the pass is not at the minimum of the cost it reports); the verdict's checks still
    apply.
    """
    from . import ekf_rts

    sol = ekf_rts.solve(problem, x0, d, max_iterations=1, rel_tol=problem.config.rel_tol, check=check)
    if sol.converged:          # the pass completed with a finite J' and passed the check
        sol.message = f"one EKF-RTS pass (not iterated): J' = {sol.cost_history[-1]:.6g}"
        # is the pass at the minimum of its J'? Gauss-Newton steps from it tell
        ekf_rts.judge_one_pass(problem, sol, lambda k: smack.solve(
            problem, sol.x0, sol.d, max_iterations=k, rel_tol=problem.config.rel_tol, check=check))
    return sol


def _iterated_ekf_rts_method(problem, x0, d, check=None):
    """EKF-RTS relinearized about its own smoothed trajectory until J' stops falling: a
    Gauss-Newton iteration on the same cost as SMACK, hence the same minimum."""
    from . import ekf_rts

    return ekf_rts.solve(problem, x0, d, max_iterations=problem.config.max_iterations,
                         rel_tol=problem.config.rel_tol, check=check)


METHODS = {"smack": _smack_method, "ekf-rts": _ekf_rts_method, "iekf-rts": _iterated_ekf_rts_method}


@dataclass
class EstimateResult:
    """What :func:`estimate` returns.

    Attributes
    ----------
    dataset : xarray.Dataset or None
        Estimate per the file contract (None if the problem could not be solved at all).
    success : bool
        Converged (every run, for a multi-run record).
    message : str
    iterations : int or list of int
    cost_history : list of float (or list of lists, per run)
    config : EstimationConfig
    problem : Problem or None
        The discretized problem (single record), e.g. for a reference solver.
    solution : object or None
    wall_time_s : float
    extra : dict
        ``solve_time_s``: the method's own time (the iteration, without building the
        problem, the initial guess and the output); ``results``: per run, for a
        multi-run record.
    """

    dataset: xr.Dataset | None
    success: bool
    message: str
    iterations: object
    cost_history: list
    config: EstimationConfig
    problem: object = None
    solution: object = None
    wall_time_s: float = 0.0
    extra: dict = field(default_factory=dict)


def resolve_config(config=None, *, example=None, attitude=None, method=None) -> EstimationConfig:
    """The :class:`EstimationConfig` of a path, a config, or an example number."""
    if (config is None) == (example is None):
        raise EstimationConfigError("<estimate>", "config", "give exactly one of an estimation config "
                                    "(--config) and a paper example (--example N)")
    if example is not None:
        if isinstance(example, bool) or not isinstance(example, (int, np.integer)) or not 1 <= example <= 5:
            # 5.7 ran as 5 and True as 1 (int() of them)
            raise EstimationConfigError("<estimate>", "example", f"expected a paper example 1..5, got {example!r}")
        cfg = example_config(int(example))
    elif isinstance(config, EstimationConfig):
        cfg = config
    elif isinstance(config, dict):
        cfg = config_from_dict(config, "<estimate config dict>")
    elif isinstance(config, (str, os.PathLike)):
        cfg = load_config(config)
    else:
        raise EstimationConfigError("<estimate>", "config", f"expected an estimation file's path, an EstimationConfig "
                                    f"or a dict of an estimation file's tables, got {type(config).__name__} "
                                    f"{config!r} (a paper example is example=N)")
    for name, value, choices in (("attitude", attitude, ATTITUDE_MODELS), ("method", method, tuple(METHODS))):
        if value is not None and value not in choices:
            raise EstimationConfigError("<estimate>", name, f"expected one of {list(choices)}, got {value!r}")
    # an option that overrides the file says so in the source, so that a refusal of its value
    # names the option, not a key the file may not even have
    if attitude is not None and attitude != cfg.attitude:
        cfg = cfg.with_(attitude=attitude, source=f"{cfg.source} with --attitude {attitude}")
    if method is not None and method != cfg.method:
        cfg = cfg.with_(method=method, source=f"{cfg.source} with --method {method}")
    if cfg.forcing_dof is not None and (cfg.method != "smack" or cfg.attitude != "euler"):
        raise EstimationConfigError(cfg.source, "forcing_model.distribution", (
            'the Student-t forcing is estimated with method "smack" and attitude "euler"; got method '
            f"{cfg.method!r}, attitude {cfg.attitude!r}"))
    return cfg


def euler_singularity(problem):
    """A check of a nominal solution: message if pitch comes within 5 deg of +-90 deg."""
    if not problem.model.has("theta"):
        return None
    i = problem.model.index("theta")

    # a measured pitch beyond the limit condemns the Euler model whatever the fit does
    j = problem.channels.index("theta") if "theta" in problem.channels else None
    measured = np.abs(problem.z[:, j]) if j is not None else None

    def check(X):
        th = np.abs(X[:, i])
        k = int(np.argmax(th))
        if th[k] > np.pi and (measured is None or np.nanmax(measured) < EULER_PITCH_LIMIT):
            # no flight through the vertical takes the pitch beyond 180 deg: the solution ran away
            seen = (f"; the measured pitch stays within +-{np.degrees(np.nanmax(measured)):.1f} deg"
                    if measured is not None else "")
            return (f"not converged: the solution diverged -- pitch reaches {np.degrees(X[k, i]):.4g} deg at "
                    f"t = {problem.t[k]:.2f} s{seen}; not the Euler model's singularity at +-90 deg, but an "
                    "estimate that lost the attitude (too little data on it, or a bad initial guess: see --check; "
                    "a one-pass method may lose it where the iterated one does not: --method smack)")
        if th[k] > EULER_PITCH_LIMIT:
            return (f"not converged: the Euler-angle attitude model is singular here -- pitch reaches "
                    f"{np.degrees(X[k, i]):.1f} deg at t = {problem.t[k]:.2f} s (limit +-"
                    f"{np.degrees(EULER_PITCH_LIMIT):.0f} deg); use --attitude quaternion")
        if measured is not None and np.nanmax(measured) > EULER_PITCH_LIMIT:
            k = int(np.nanargmax(measured))
            return (f"not converged: the measured pitch reaches {np.degrees(problem.z[k, j]):.1f} deg at "
                    f"t = {problem.t[k]:.2f} s, where the Euler-angle attitude model is singular (limit +-"
                    f"{np.degrees(EULER_PITCH_LIMIT):.0f} deg); use --attitude quaternion")
        return None
    return check


#: A converged fit whose residuals are this many times their stated variance (2 J' per
#: fitted sample) does not describe the data: wrong model (e.g. Euler angles through the
#: vertical), wrong sigmas, or a wrong local minimum.  A good fit gives about 1 (1.15-1.25
#: for SMACK on the JSBSim flight, whose flat-Earth model error adds the rest; 2.1-3.4 on the
#: MD-11 turbulence and C172x turns, whose turbulence the forcing does not follow); at 4 the
#: residuals are twice their stated sigmas and the estimate's sigmas understated about as
#: much. (The limit was 25 until a one-pass EKF-RTS estimate of example 5 at 10.2 -- heading
#: 18 deg off, 32 sigmas -- and a hand-written record at 24.7 passed as converged.)
MAX_REDUCED_CHI2 = 4.0


#: A measured pitch beyond this puts the Euler model first among a misfit's likely causes. [rad]
NEAR_VERTICAL_PITCH = np.radians(60.0)


def _near_vertical(problem) -> str | None:
    """``"pitch up to X deg"`` where the fitted pitch comes within 30 deg of the vertical, ""
    where it stays away from it, None where no pitch is fitted."""
    channels = list(getattr(problem, "channels", []) or [])
    if "theta" not in channels:
        return None
    pitch = np.abs(np.asarray(problem.z)[:, channels.index("theta")])
    top = float(np.nanmax(pitch)) if np.any(np.isfinite(pitch)) else 0.0
    return f"measured pitch up to {np.degrees(top):.0f} deg" if top > NEAR_VERTICAL_PITCH else ""


def goodness_of_fit(problem, cost: float, attitude: str = "euler") -> tuple[float, str | None]:
    """(2 J' / m, message or None): m = number of fitted samples; message when above the limit.
    ``attitude``: the model that was fitted (its likely causes differ)."""
    m = int(np.count_nonzero(problem.mask))
    chi2 = 2.0 * cost / max(m, 1)
    if chi2 > MAX_REDUCED_CHI2:
        causes = ("mis-stated sigmas, forcing weights (Q) too stiff for the maneuver, an unmodelled instrument "
                  "error, or a wrong local minimum")
        if attitude == "euler":
            # the attitude model first only where the flight comes near the vertical (a 60-deg bank
            # at 5 deg pitch was told to use --attitude quaternion; its cause was Q)
            near = _near_vertical(problem)
            if near is None:
                causes += "; if the flight comes near the vertical, the Euler model (use --attitude quaternion)"
            elif near:
                causes = f"the Euler model near the vertical ({near}: use --attitude quaternion), " + causes
        if getattr(problem.config, "method", None) == "ekf-rts":
            # one pass linearized about its own predictions: the paper's case against it
            causes = ("the one EKF pass, linearized about its own predictions, did not reach the minimum (SMACK "
                      "or iekf-rts iterate to it); else " + causes)
        return chi2, (f"not converged: the fit does not describe the data -- 2J'/m = {chi2:.3g} over {m} "
                      f"fitted samples (a consistent fit gives about 1; limit {MAX_REDUCED_CHI2:g}): {causes}")
    return chi2, None


#: A channel whose mean squared whitened residual over the whole record exceeds this fails
#: the verdict (residuals 4x its stated sigma throughout: the sigma is wrong or the model does
#: not describe the channel); above MAX_REDUCED_CHI2 it is a note. The record-wide 2J'/m
#: averages the channels and hid both: a user's tas sigma understated 5x left tas at 20.4 with
#: 2J'/m at 1.88 (tas z 2.9, wind_n z 2.3; robust scale 19.4). Measured over whole records
#: (SMACK, seeds 0-2, all five examples; the robust scale of :func:`_channel_misfits`): at most
#: 1.3 on the default flight, 1.5-3.1 on the C172x turn, 3.8-7.4 on the MD-11 turbulence turn
#: (the forcing does not follow the turbulence).
CHANNEL_MISFIT_FAIL = 16.0

#: Below this 2J'/m (residuals half their stated sigmas) the sigmas look overstated: a note
#: (the estimate's sigmas are then overstated too). A consistent fit gives about 1; a user's
#: record with every sigma 10x too large gave 0.059 without a word.
MIN_REDUCED_CHI2 = 0.25


#: Median of the chi-square distribution with one degree of freedom: ``median(r^2) / this``
#: estimates a unit-variance residual's variance robustly.
_CHI2_1_MEDIAN = 0.454936


def _residual_scales(problem, resid) -> list:
    """``[(channel, squared residual scale, samples)]`` of every fitted channel with a sample:
    the robust ``median(r^2) / 0.455`` (1 for unit-variance residuals) of the whitened
    residuals ``resid`` (N, m), shared by the verdict's channel checks."""
    r = np.asarray(resid, float)
    mask = np.asarray(problem.mask, bool)
    out = []
    for j, c in enumerate(problem.channels):
        n = int(mask[:, j].sum())
        if n:
            out.append((c, float(np.median(r[mask[:, j], j] ** 2) / _CHI2_1_MEDIAN), n))
    return out


def _channel_misfits(scales, min_samples: int = 10) -> list:
    """``[(squared residual scale, channel, samples)]`` over the whole record, worst first, of
    the channels above :data:`MAX_REDUCED_CHI2` with at least ``min_samples``. The scale is
    robust, ``median(r^2) / 0.455`` (1 for unit-variance residuals), so that it measures the
    channel throughout: a stretch the fit misses is the local misfit's (a 10 s slip of theta
    by 3 deg: mean of r^2 18.2 over the record, this 1.3). ``scales``: :func:`_residual_scales`'."""
    return sorted(((v, c, n) for c, v, n in scales if n >= min_samples and v > MAX_REDUCED_CHI2), reverse=True)


#: A channel whose robust squared residual scale (:func:`_channel_misfits`' measure) is below
#: this fits far better than its stated sigma allows: the sigma looks overstated. Measured on
#: the presets (examples 1-5, JSBSim and analytic flights, seeds 1-2): 0.14 at the least (the
#: accelerometers, whose samples the loose acceleration forcing follows closely); on every
#: shipped maneuver (examples 1-5, seeds 0-29 on the C172x turn) 0.052 (the C172x's alpha);
#: angle sigmas written in degrees and read as rad (57x) gave 3e-4.
CHANNEL_OVERFIT_NOTE = 0.02


def _looks_noiseless(scales) -> bool:
    """Whether most fitted channels' residuals are far below their sigmas (a simulation's
    noiseless check): there a constant rate repeats exactly, which is no frozen sensor.
    ``scales``: :func:`_residual_scales`' (None: no residuals)."""
    values = [v for _, v, _ in scales or []]
    return bool(values) and float(np.median(values)) < CHANNEL_OVERFIT_NOTE


#: A quantized channel's repeated value is "stuck" where the fit of the other channels leaves it
#: by more than this many recording steps and STUCK_SIGMAS of its sigma within the stretch.
#: Measured on FDR-like records (0.1-0.35 deg, 25 ft steps, noise below the step): a steady
#: channel's repeats at most 0.4 step off the fit; alpha stuck for 20 s 8 steps (7.7 sigma), an
#: altimeter 6.4 (13 sigma). On the default flight (alpha in 0.1-deg steps with 0.1 deg of noise)
#: alpha stuck over the climb onset 3.5 steps (3.3 sigma), held over steady flight 0.8. (Runs
#: of equal values need noise below the step, so the sigma, mostly the quantization's, is about
#: 0.3 step, and the steps decide.)
STUCK_STEPS = 2.0
STUCK_SIGMAS = 3.0


def _stuck_quantized(problem, ds) -> list:
    """Sentences for quantized channels' repeated values that the fit says are stuck
    (:attr:`RecordProblem.repeated`): the model, made from every other channel too, moves by
    more than STUCK_STEPS steps and STUCK_SIGMAS sigmas away from the repeated value within
    the stretch. A steady channel repeats by rounding and stays within a step of its fit; a
    stuck FDR alpha, theta or altimeter "converged" before, with its channel's bias 3 sigmas
    off and the winds 3 sigmas off, or h 25 sigmas off."""
    out = []
    t = problem.t
    for c, ta, tb, value, grid in getattr(problem, "repeated", None) or []:
        name = f"residual_{c}"
        if name not in ds or c not in problem.channels:
            continue
        w = (t >= ta) & (t <= tb)
        r = np.asarray(ds[name].values, float)[w]
        r = r[np.isfinite(r)]
        if r.size == 0:
            continue
        sigma = float(problem.sigma[problem.channels.index(c)])
        dev = float(np.max(np.abs(r)))
        if dev > STUCK_STEPS * grid and dev > STUCK_SIGMAS * sigma:
            unit = SI_UNITS[CHANNELS[c]]
            out.append(f"{c} repeats one value ({value + 0.0:.6g} {unit}) over {r.size} samples, "
                       f"{ta - t[0]:.6g}-{tb - t[0]:.6g} s into the record, while the fit of the other channels "
                       f"leaves it by up to {dev:.3g} {unit} ({dev / grid:.1f} of its {grid:.3g}-{unit} steps, "
                       f"{dev / sigma:.1f} sigmas): a stuck sensor on a quantized record (set those samples to NaN)")
    return out


def _overstated_sigma_note(scales, min_samples: int = 10) -> str | None:
    """A note naming the fitted channels whose residuals are far smaller than their sigma
    (``scales``: :func:`_residual_scales`')."""
    # not a wind: a forecast wind's sigma is its forecast's error, often far above the fit's
    low = [f"{c} ({v:.2g})" for c, v, n in scales
           if c not in WIND_STATES and n >= min_samples and v < CHANNEL_OVERFIT_NOTE]
    if not low:
        return None
    return ("the residuals of " + ", ".join(low) + " are far smaller than their stated sigmas (squared residual "
            f"in sigmas, median / 0.455, below {CHANNEL_OVERFIT_NOTE:g}; on the shipped maneuvers at least 0.05): the sigma "
            "looks overstated (a sigma in degrees read as rad: a [measurement_sigma] is SI), the channel is "
            "underweighted and the estimates' sigmas too wide; or the forcing weights (Q) are loose enough for the fit "
            "to follow this channel's noise sample by sample (a dense record: tune them, testbed tune)")


def _tenths(seconds: float) -> str:
    """Seconds to 0.1 s, without a trailing ".0" (1700000000, 3725.3)."""
    return f"{float(seconds):.1f}".rstrip("0").rstrip(".")


def _channel_misfit_verdict(bad) -> tuple[str | None, str | None]:
    """(failure message or None, note or None) of :func:`_channel_misfits`."""
    if not bad:
        return None, None
    listed = ", ".join(f"{c} ({v:.3g} over {n} samples)" for v, c, n in bad)
    what = (f"over the whole record the fit does not follow {listed} (squared residual in sigmas, its median "
            "over the record / 0.455; a consistent fit gives about 1)")
    if bad[0][0] > CHANNEL_MISFIT_FAIL:
        return (f"not converged: the fit does not describe the data -- {what}; above {CHANNEL_MISFIT_FAIL:g} the "
                "channel's stated sigma is too small or the model does not describe it (an instrument error not "
                "estimated, wrong units): the other estimates are pulled by it"), None
    return None, (f"{what}: its stated sigma may be too small, or the forcing weights (Q) too stiff for this "
                  "flight (turbulence); the estimates' sigmas are then optimistic")


#: The verdict's score test of an unestimated constant bias per channel (``smack.bias_score``,
#: Euler model). Candidates are biases the record determines to within BIAS_SIGMA_MAX sample
#: sigmas (one that trades with a state is not: a range bias against the position, 164; a tas
#: bias against its scale factor, 63). A score above BIAS_SCORE_LIMIT sigmas fails the
#: estimate where estimating the bias would move a state by more than BIAS_SHIFT_FAIL of its
#: sigmas, else it is a note. Measured (SMACK, examples 1-5; a review: seeds 0-9 at 1 Hz and
#: 2-20 Hz, gaps): |z| at most 3.8-4.1 on the default and analytic flights, 2.8 on the C172x
#: turn, 5.4 on the MD-11 turbulence turn at 1 Hz and 9.6 at 10-20 Hz (see BIAS_SHARE_FAIL). A 2 deg psi offset (magnetic against true heading; as a success before): z 54 on a
#: user's 4 Hz example-1 record (heading 61 sigmas off, winds 22-33), 23 on the analytic 1 Hz
#: turn; with theta nearly absent, z 13.8 at a bias sigma of 1.34 sample sigmas (review).
BIAS_SIGMA_MAX = 5.0
BIAS_SCORE_LIMIT = 6.0
BIAS_SHIFT_FAIL = 3.0

#: ... and only where the bias would explain at least this share of J' above a consistent
#: fit's (``(z^2 / 2) / (J' - m / 2)``, m fitted samples). A model wrong elsewhere makes score
#: tests unreliable: on the MD-11 turbulence turn at 10-20 Hz, az and tas "biases" scored 6-9.6
#: while explaining 0.0-0.3 % of the misfit, and estimating them made tas and phi worse
#: (review); real offsets explain 16-100 % (psi 1-2 deg, theta 0.5-1 deg, default and analytic
#: flights, 1 and 10 Hz). Below it the finding is a note saying so.
BIAS_SHARE_FAIL = 0.05


def _score_outside_worst_window(problem, resid, e) -> float:
    """The score ``z`` of :func:`smack.bias_score` without the 10-s window (or 10 samples of
    a sparser channel) that contributes most to it. At the solution the score's numerator is
    the sum of the channel's whitened residuals, so a window's share is its residuals' sum: a
    constant error spreads over the record, a stretch the fit misses (a 10 s slip of theta
    by 3 deg: range, psi and ax scores 8-10 from that window alone) does not."""
    j = problem.channels.index(e["channel"])
    m = np.asarray(problem.mask[:, j], bool)
    t, r = problem.t[m], np.asarray(resid, float)[m, j]
    total = float(np.sum(r))
    if t.size < 2 or total == 0.0:
        return e["z"]
    width = misfit_window(t)
    bins = np.floor((t - t[0]) / width).astype(int)
    sums = np.bincount(bins, weights=r)
    worst = float(sums[np.argmax(sums * np.sign(total))])
    # a window holding more than the whole sum: the score is that window's (0, not a sign flip)
    return e["z"] * max((total - worst) / total, 0.0)


def _bias_score_verdict(problem, sol, attitude: str, resid=None, lin=None, ds=None) -> tuple[str | None, str | None]:
    """(failure message or None, note or None) of the per-channel bias score test; ``ds``
    gets the attribute ``bias_score`` (the largest determined score, or why none was made)."""
    if resid is None or not hasattr(problem, "P0_inv") or getattr(sol, "d", None) is None:
        if ds is not None:
            ds.attrs["bias_score"] = "not made (no state history to test)"
        return None, None
    cand = [c for c in problem.channels if f"{c}_bias" not in problem.names]
    if attitude == "quaternion":
        from .quaternion import bias_score as quaternion_bias_score

        raw = quaternion_bias_score(problem, sol, cand)
    else:
        raw = smack.bias_score(problem, sol.X, sol.d, cand, lin=lin, backward=getattr(sol, "backward_info", None))
    scored = [e for e in raw if abs(e["bias_sigmas"]) < BIAS_SIGMA_MAX * abs(e["z"])]     # sigma_b = bias / z
    if ds is not None:
        top = max(scored, key=lambda e: abs(e["z"]), default=None)
        ds.attrs["bias_score"] = ("no channel's bias is determined" if top is None else
                                  f"largest score of a determined unestimated bias: {abs(top['z']):.3g} sigmas "
                                  f"({top['channel']}; limit {BIAS_SCORE_LIMIT:g})")
    found = [e for e in scored if abs(e["z"]) > BIAS_SCORE_LIMIT
             and abs(_score_outside_worst_window(problem, resid, e)) > BIAS_SCORE_LIMIT]
    if not found:
        return None, None
    found.sort(key=lambda e: -abs(e["z"]))
    excess = float(sol.cost_history[-1]) - 0.5 * int(np.count_nonzero(problem.mask))
    for e in found:
        fall = 0.5 * e["z"] ** 2
        e["share"] = min(1.0, fall / max(excess, fall))
    sig = dict(zip(problem.channels, np.atleast_1d(problem.sigma)))
    parts = []
    for e in found[:3]:
        c = e["channel"]
        b = e["bias_sigmas"] * float(sig[c])
        unit = SI_UNITS[CHANNELS[c]]
        shown = f"{np.degrees(b):.3g} deg" if unit == "rad" else f"{b:.3g} {unit}"
        parts.append(f"{c} {shown} (score {abs(e['z']):.0f} sigmas: J' would fall by about {e['z'] ** 2 / 2:.3g}, "
                     f"{100 * e['share']:.2g} % of its excess over a consistent fit's; estimated, it would move "
                     f"{e['state']} by {e['shift']:.2g} of its sigmas)")
    real = [e for e in found if e["share"] >= BIAS_SHARE_FAIL]
    if not real:
        return None, ("a score test finds the residuals leaning like a constant error, a bias of " +
                      "; or of ".join(parts) + f", but it would explain under {100 * BIAS_SHARE_FAIL:g} % of the "
                      "misfit: more likely errors the model does not describe elsewhere (turbulence, forcing "
                      "weights too stiff) than a bias, and estimating one may make the estimate worse")
    accel = any(e["channel"] in ("ax", "ay", "az") for e in real)
    what = ("the data show an unestimated constant error: a bias of " + "; or of ".join(parts) +
            ". Estimate it (parameters.bias in an estimation file) or correct the channel (e.g. magnetic "
            "against true heading, a vane's misalignment" +
            ("; for an accelerometer also the gravity the record implies: a 'gravity' attribute, or origin_lat "
             "for normal gravity at the site -- 9.80665 is taken without them" if accel else "") + ")")
    if attitude == "euler" and max(e["shift"] for e in real) > BIAS_SHIFT_FAIL:
        # the quaternion model's scores run closer to the limit on clean data (4.5 against
        # the Euler model's 2.2 on the C172x turn): a note there, never a failure
        return f"not converged: the fit does not describe the data -- {what}", None
    return None, what


def _undetermined_directions(problem, sol, attitude: str) -> list:
    """Named directions of the initial-state information the data do not determine.

    SMACK reports them (``sol.unresolved``, at its first nominal), and the states whose sigma at
    the solution is beyond any physical value (``smack.SIGMA_BOUNDS``). The EKF-RTS methods start
    from a diffuse prior, whose finite variance hides them (a single radar plot gave a
    north sigma of 500 m and an airspeed 160 kt off, "converged"), so for them the
    information is computed at the solution, as ``--check`` does."""
    unresolved = list(getattr(sol, "unresolved", None) or [])
    if unresolved or getattr(sol, "d", None) is None:
        return unresolved
    if getattr(problem.config, "method", "smack") == "smack":
        # at the solution too: a state determined at the first nominal may not be at the end (an
        # alpha scale factor with estimated winds converged to 317 +- 354, the vertical wind
        # taking up the air-relative motion, J' lower than the true solution's)
        if attitude == "quaternion" or getattr(sol, "X", None) is None:
            return unresolved
        A = smack.solution_information(problem, sol)
        return [f"{nm} (1-sigma {sg:.3g} SI at the solution, beyond any physical value)"
                for nm, sg in smack.implausible_sigmas(A, problem.names)]
    if attitude == "quaternion":
        from .quaternion import initial_information

        A = initial_information(problem, sol.q0, sol.x0, sol.d)
    else:
        A = smack.initial_information(problem, sol.X, sol.d)      # chunked: no gains of every step
    return smack.undetermined_descriptions(A, problem.names)     # as SMACK names them


def _seconds(a: float, b: float) -> str:
    """``a-b`` with the decimals that tell the window's ends apart (``0.2-0.3``, not ``0-0``)."""
    for digits in range(0, 4):
        if round(a, digits) != round(b, digits) or digits == 3:
            return f"{a:.{digits}f}-{b:.{digits}f}"


#: The heading test of :func:`verdict`: turned about the vertical by this angle, a solution
#: whose J' rises by less than HEADING_RISE_LIMIT (one sigma of a profile likelihood) has a
#: heading the data do not determine to within it. [deg]
HEADING_TEST_DEG = 30.0
HEADING_RISE_LIMIT = 0.5

def _heading_rise(problem, sol) -> float | None:
    """The rise of J' when the solution is turned by +-HEADING_TEST_DEG about the vertical (the
    larger side), or None where the test does not apply (a channel pins the heading)."""
    if getattr(sol, "X", None) is None or getattr(sol, "d", None) is None \
            or not hasattr(problem, "heading_rotation_rise") or problem.heading_references:
        return None
    a = np.radians(HEADING_TEST_DEG)
    return problem.heading_rotation_rise(sol, (a, -a))


def _no_heading_profile_note(problem, sol, ds, attitude: str) -> str | None:
    """Where only the wind's variation determines the heading, its Gauss-Newton sigma
    understates the uncertainty several times (``profile.py``); an estimate without the
    profile's sigma says so -- never a silent optimistic sigma."""
    if not getattr(problem, "heading_seen_by_wind_only", False) or getattr(sol, "heading_profile", None) is not None:
        return None
    if ds.attrs.get("method") == "smack" and attitude == "euler":
        why = "its profile likelihood could not be computed (a pinned solve did not converge)"
    else:
        why = (f"the profile likelihood is computed by SMACK on the Euler model only (this is {ds.attrs.get('method')} "
               f"on the {attitude} model): estimate with --method smack --attitude euler for an honest heading sigma")
    return ("psi_sigma is the Gauss-Newton one, which understates the heading's uncertainty where only the wind's "
            "variation determines it (no heading, position or radar channel; example 2 on the default flight: "
            f"3 deg against the profile likelihood's 13-17 deg): {why}")


def _heading_sigma_note(rise, ds) -> str | None:
    """A note where the reported heading sigma claims more than the rotation test allows.

    Turned by +-HEADING_TEST_DEG, J' rises by at most ``rise`` (an upper bound of the
    profile's rise), so the data exclude that heading error at no more than ``sqrt(2 rise)``
    sigma-equivalents; a psi sigma that puts it at more than twice that is optimistic
    (seen: psi and bearing biases estimated on the round Earth, sigma 3 deg, rise 1.18 at 30
    deg, the estimate 7.8 deg off). Gauss-Newton's straight-line curvature along a rotation
    is the cause (see :func:`_undetermined_heading`). ``rise`` is :func:`_heading_rise`'s."""
    if rise is None or not rise >= HEADING_RISE_LIMIT or "psi_sigma" not in ds:
        return None
    sig = float(np.nanmean(ds["psi_sigma"].values))
    claimed, allowed = HEADING_TEST_DEG / np.degrees(sig) if sig > 0 else np.inf, np.sqrt(2.0 * rise)
    if not claimed > 2.0 * allowed:
        return None
    return (f"the heading's sigma ({np.degrees(sig):.2g} deg) is optimistic: turning the whole solution by "
            f"+-{HEADING_TEST_DEG:g} deg raises J' by at most {rise:.3g}, so the data exclude that at no more than "
            f"{allowed:.2g} sigma-equivalents, where the sigma claims {claimed:.2g}; the heading is weakly "
            "determined (estimated psi or bearing biases, or only the wind's variation, take up a turn)")


def _undetermined_heading(problem, sol) -> str | None:
    """The message when turning the whole solution about the vertical leaves J' flat
    (:func:`_flat_heading_message` of :func:`_heading_rise`)."""
    return _flat_heading_message(problem, _heading_rise(problem, sol))


def _flat_heading_message(problem, rise) -> str | None:
    """The message when J' rises by less than HEADING_RISE_LIMIT as the solution turns.

    A Gauss-Newton covariance can call such a heading determined: along a rotation its
    straight-line model adds the forcing's own energy (the turned jerk history) as
    curvature, which the true, curved valley does not have (measured: accelerometers and
    rates alone, no air data, a 5 deg "sigma" on a heading J' does not see at all). The
    rise of J' along the rotation is an upper bound of the heading's profile rise
    (:meth:`~.problem.RecordProblem.heading_rotation_rise`), so a small one is conclusive."""
    if rise is None or rise >= HEADING_RISE_LIMIT:
        return None
    absorbing = [f"{c}_bias" for c in ("psi", "bearing") if c in problem.channels and f"{c}_bias" in problem.names]
    return (f"not determined: the heading -- turning the whole solution about the vertical by "
            f"+-{HEADING_TEST_DEG:g} deg raises J' by at most {max(rise, 0.0):.3g} (less than {HEADING_RISE_LIMIT:g}, one "
            "sigma), so the data do not determine it to within that and its sigma is not meaningful. "
            + (f"The estimated {' and '.join(absorbing)} take up the turn: fix one (or give it a prior), or fit "
               "a position or velocity channel, or measured winds" if absorbing else
               "Fit psi, a position, radar or velocity channel, or air data with winds that vary"))


def _flat_profile_message(profile) -> str | None:
    """The message when the heading's profile likelihood (``profile.py``) leaves it within
    +-90 deg: J' rises by less than one sigma's worth there (a C172 record with measured
    winds: errors of 35-140 deg, profile sigmas of 17-48 deg read at +-9.5 deg)."""
    from .profile import UNDETERMINED_SIGMA

    if profile is None or not profile.sigma > UNDETERMINED_SIGMA:
        return None
    h = float(np.degrees(np.max(np.abs(profile.deltas))))
    return (f"not determined: the heading -- pinned at +-{h:.3g} deg from the estimate, every other state "
            f"re-optimized, J' rises by only {profile.rise[0]:.3g} and {profile.rise[1]:.3g} (its profile "
            f"likelihood's 1-sigma is {np.degrees(profile.sigma):.3g} deg), so only the wind's variation sees it "
            "and not to within 90 deg. Fit psi, a position, radar or velocity channel")


def check_heading(report, problem, nominal) -> None:
    """``--check``: mark the report when the heading is flat at the nominal
    (:func:`_undetermined_heading`)."""
    flat = _undetermined_heading(problem, nominal)
    if flat:
        report.heading_undetermined = flat


#: A local misfit (mean squared whitened residual over a window, :meth:`local_misfit`) above
#: this fails the verdict: the model does not describe that stretch at all. Maneuver
#: transients a stiff forcing weight does not follow leave 5-27 on the default flight (both
#: methods, all five examples); a one-pass EKF-RTS that lost track on a user's mid-turn record
#: left 216 (roll 25 sigma off, constants 5-8 sigma off) with 2J'/m at 3.0, under its limit.
GROSS_LOCAL_MISFIT = 100.0


def _gross_local_misfit(bad, t0=0.0) -> str | None:
    """The verdict's message when the worst window of :meth:`local_misfit` is gross."""
    if not bad or bad[0][0] <= GROSS_LOCAL_MISFIT:
        return None
    v, c, a, b, n = bad[0]
    return (f"misfit: the fit misses {c} at {_seconds(a - t0, b - t0)} s by a mean squared residual of "
            f"{v:.0f} sigma^2 over {n} samples (above {GROSS_LOCAL_MISFIT:g}; a stiff forcing weight leaves 5-27 "
            "at a maneuver transient): the model does not describe that stretch -- an event it lacks, a "
            "sensor fault, or a method that lost track there -- and the estimates are not to be trusted")


def _local_misfit_note(problem, sol, top: int = 3, resid=None) -> tuple[str | None, str | None]:
    """The note of :meth:`~.problem.RecordProblem.local_misfit` at a solution, and the
    verdict's message if the worst window is gross (:data:`GROSS_LOCAL_MISFIT`)."""
    if getattr(sol, "X", None) is None:
        return None, None
    bad = problem.local_misfit(problem.whitened_residuals(sol) if resid is None else resid)
    if not bad:
        return None, None
    t0, unit = 0.0, "s"
    origin = getattr(problem, "raw", {}).get("time", {}).get("time_origin")
    if origin:      # times from an epoch ("seconds since 1970-01-01"): say where in the record
        t0, unit = float(problem.t[0]), f"s into the record (its first sample {_tenths(problem.t[0])} s since {origin})"
    where = ", ".join(f"{c} at {_seconds(a - t0, b - t0)} {unit if i == 0 else 's'} ({v:.1f} over {n} samples)"
                      for i, (v, c, a, b, n) in enumerate(bad[:top]))
    more = f" and {len(bad) - top} more channel(s)" if len(bad) > top else ""
    consts = [nm for nm in problem.names if is_parameter(nm)]
    seen = (" (seen: an alpha delay of 1.1-1.5 s for 0.2, 10 sigmas, absorbing a climb onset the stiff pitch "
            "weight cannot follow)" if any(nm.endswith("_delay") for nm in consts) else "")
    also = (f"; the constants ({', '.join(consts)}) are fitted to the whole record and may carry this misfit "
            f"everywhere{seen}: re-estimate with looser weights (testbed tune) or without the window, and compare"
            if consts else "")
    cfg = problem.config
    allowed = (cfg.method == "smack" and cfg.attitude == "euler"
               and not getattr(problem, "heading_seen_by_wind_only", False))
    burst = ("" if getattr(cfg, "forcing_dof", None) is not None or not allowed else
             ' (a maneuver\'s onset: the Student-t forcing, [forcing_model] distribution = "student-t" in an '
             "estimation file, lets the forcing burst there and widens the sigmas where it does)")
    return (f"local misfit: the fit does not follow {where}{more} (mean squared residual in sigmas; a "
            "consistent fit gives about 1): the estimates there are biased beyond their sigmas -- forcing "
            f"weights (Q) too stiff for that part of the maneuver{burst}, or an event the model lacks{also}"), \
        _gross_local_misfit(bad, t0)


def verdict(problem, sol, ds, attitude: str) -> tuple[bool, str]:
    """(success, message) of a solution: its convergence, then :func:`goodness_of_fit`, then
    whether the data determine every state asked for. The estimate dataset ``ds`` gets
    ``reduced_chi2`` (and ``converged = 0`` with the message when the fit does not describe
    the data or leaves states undetermined)."""
    success, message = bool(sol.converged), sol.message
    if (not success and getattr(problem, "heading_seen_by_wind_only", False)
            and str(message).startswith(smack.RAN_OUT)):
        # the usual cause of an iteration that runs out on such a record (example 2 on a steady wind)
        message = (f"{message} -- likely cause: only the wind's variation along the flight determines the "
                   "heading here (no heading, position or radar channel is fitted), so J' is nearly flat "
                   "along it and is not determined at all on a steady wind; fit psi or a position or radar "
                   "channel (see --check)")
        ds.attrs["message"] = message
    elif not success and str(message).startswith(smack.RAN_OUT):
        flat = _undetermined_heading(problem, sol)
        if flat:      # the iteration crept along a heading J' does not see
            message = f"{message} -- likely cause: {flat[len('not determined: '):]}"
            ds.attrs["message"] = message
    if not success and getattr(sol, "unresolved", None) and "likely cause" not in str(message):
        # an iteration that failed where the data leave directions undetermined: that first
        # (an FDR record without position was told to "check the initial guess")
        message = (f"{message} -- likely cause: the data do not determine {'; '.join(sol.unresolved)} (see --check)")
        ds.attrs["message"] = message
    chi2, misfit = goodness_of_fit(problem, float(sol.cost_history[-1]), attitude=attitude)
    ds.attrs["reduced_chi2"] = chi2
    undetermined = None
    unresolved = _undetermined_directions(problem, sol, attitude)
    if unresolved and not ds.attrs.get("weakly_determined"):
        ds.attrs["weakly_determined"] = "; ".join(unresolved)      # found here for the EKF-RTS methods
    if unresolved:
        # e.g. one radar plot and no air data: the track's offset and velocity trade freely
        undetermined = (f"not determined: the data do not determine these direction(s) or state(s) of the "
                        f"initial state: {'; '.join(unresolved)}; along them the estimate means nothing (the "
                        "solution moves freely along them: its sigmas are unbounded or beyond any physical value). "
                        "Fit a channel that sees them, or give a-priori "
                        "information (P0) in an estimation file")
    lin = None
    if getattr(sol, "X", None) is None:
        resid = None
    elif attitude == "euler" and hasattr(problem, "P0_inv") and problem.N <= smack.CHUNK:
        lin = problem.linearize(sol.X)      # its r is the whitened residuals; the bias score takes H too
        resid = lin.r
    else:
        resid = problem.whitened_residuals(sol)
    # the robust scale of every channel's residuals, once for the three checks that read it
    scales = _residual_scales(problem, resid) if resid is not None else None
    channel_fail, channel_note = (_channel_misfit_verdict(_channel_misfits(scales))
                                  if scales is not None else (None, None))
    misfit = misfit or channel_fail
    overstated = _overstated_sigma_note(scales) if scales is not None else None
    local, gross = _local_misfit_note(problem, sol, resid=resid)       # 0.5 ms of a ~30 ms estimate
    # a stretch the model does not describe at all explains what a bias score would see there
    if success and not misfit and not gross and not undetermined:
        bias_fail, bias_note = _bias_score_verdict(problem, sol, attitude, resid, lin, ds)
    else:
        bias_fail, bias_note = None, None
        ds.attrs["bias_score"] = "not made (the estimate failed an earlier check)"
    misfit = misfit or bias_fail
    rise = _heading_rise(problem, sol) if success and not misfit and not undetermined else None
    heading = _flat_heading_message(problem, rise) or _flat_profile_message(getattr(sol, "heading_profile", None))
    robust = getattr(sol, "forcing_model", None) or {}
    g_chi2 = robust.get("gaussian_reduced_chi2")
    absorbed_note = None
    if robust.get("applied") and g_chi2 is not None and g_chi2 > MAX_REDUCED_CHI2:
        # said, not failed: on an F-16's high-alpha flight the Gaussian fit failed (2J'/m 43-57);
        # under the Student-t example 5 was honest (states 0.6-1.4 sigmas RMS) and examples 1 and
        # 3 less so (theta, q, alpha 1.7-3.6)
        absorbed_note = (f"under the configured forcing weights the fit fails (2J'/m = {g_chi2:.3g}, limit "
                         f"{MAX_REDUCED_CHI2:g}) and the Student-t's bursts carry it: a maneuver the weights are too "
                         "stiff for (tune them: testbed tune, and compare), or a misfit the bursts absorb (mis-stated "
                         "sigmas, an unmodelled instrument error); the sigmas where it bursts are the least sure")
    stuck = list(getattr(problem, "frozen", None) or []) + _stuck_quantized(problem, ds)
    frozen = frozen_note = None
    if stuck and not _looks_noiseless(scales):
        frozen = ("frozen data: " + "; ".join(stuck) + " -- the estimate follows the held value and trades it with "
                  "the states and winds (not to be trusted)")
    elif stuck:
        # a noiseless record (a simulation's check, 2J'/m ~ 1e-3) repeats a constant rate exactly
        frozen_note = ("the record looks noiseless (most channels' residuals far below their sigmas), so these exact "
                       "repeats may be exact values: " + "; ".join(stuck))
    for bad in (frozen, misfit, undetermined, heading):
        if success and bad:
            success, message = False, bad
            ds.attrs["converged"] = 0
            ds.attrs["message"] = message
    notes = list(getattr(problem, "notes", []) or [])
    if frozen_note:
        notes.append(frozen_note)
    if absorbed_note:
        notes.append(absorbed_note)
    if channel_note:
        notes.append(channel_note)
    if overstated:
        notes.append(overstated)
    if bias_note:
        notes.append(bias_note)
    if chi2 < MIN_REDUCED_CHI2 and not misfit:
        notes.append(f"the residuals are smaller than their stated sigmas (2J'/m = {chi2:.3g}; a consistent fit gives "
                     f"about 1, below {MIN_REDUCED_CHI2:g} the sigmas look overstated): the estimate's sigmas are "
                     "then overstated too")
    no_profile = _no_heading_profile_note(problem, sol, ds, attitude) if success else None
    if no_profile:
        notes.append(no_profile)
        ds.attrs["heading_sigma_note"] = no_profile
        if "psi_sigma" in ds:
            # the variable says it too, for a reader of the file who never sees the message
            ds["psi_sigma"].attrs["long_name"] = (str(ds["psi_sigma"].attrs.get("long_name", "1-sigma of psi")) +
                                                  " (Gauss-Newton: understated here, see heading_sigma_note)")
    if success and ds.attrs.get("heading_profile_note"):
        notes.append(str(ds.attrs["heading_profile_note"]))
    weak_heading = _heading_sigma_note(rise, ds) if success else None
    if weak_heading:
        notes.append(weak_heading)
        earlier = ds.attrs.get("heading_sigma_note")
        ds.attrs["heading_sigma_note"] = f"{earlier}; {weak_heading}" if earlier else weak_heading
    if success and gross:
        success, message = False, gross
        ds.attrs["converged"] = 0
        ds.attrs["message"] = message
    if local:
        notes.append(local)
        ds.attrs["local_misfit"] = local
    if notes:
        ds.attrs["notes"] = "; ".join(notes)
        message = f"{message}; note: {'; '.join(notes)}"
    return success, message


def _call_method(method, problem, x0, d, check):
    """``method(problem, x0, d)`` (the registry contract), with ``check=`` only for a method
    that takes it (SMACK, EKF-RTS: the Euler-singularity check of a nominal)."""
    import inspect
    try:
        params = inspect.signature(method).parameters
    except (TypeError, ValueError):
        params = {}
    takes = "check" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return method(problem, x0, d, check=check) if takes else method(problem, x0, d)


def _student_t(pb, sol, cfg, check):
    """The Student-t forcing's EM from the Gaussian solution ``sol`` (robust.py), with what
    the verdict needs to say about it on ``sol.forcing_model``."""
    from .robust import burst_note, student_t_forcing

    if not sol.converged:
        # said, not dropped in silence: the file's forcing_model tells what was estimated
        sol.forcing_model = {"applied": False, "heads": {}, "converged": False,
                             "message": "the Student-t forcing was not applied: the Gaussian solution it starts from "
                                        "did not converge"}
        pb.notes.append(sol.forcing_model["message"])
        return sol
    gauss_chi2 = goodness_of_fit(pb, float(sol.cost_history[-1]), attitude=cfg.attitude)[0]
    sol, robust = student_t_forcing(
        pb, sol, cfg.forcing_dof, lambda p, x0_, d_: _smack_method(p, x0_, d_, check),
        step=lambda p, x0_, d_: smack.solve(p, x0_, d_, max_iterations=1, rel_tol=cfg.rel_tol, check=check))
    robust.update(applied=True, gaussian_reduced_chi2=gauss_chi2)
    sol.forcing_model = robust
    if not robust["converged"] and sol.converged:
        pb.notes.append(robust["message"])
    bursts = burst_note(pb, robust["heads"])
    if bursts:
        pb.notes.append(bursts)
    return sol


#: Global attributes of a measurement record that place its positions on the Earth: an
#: estimate keeps them (its north/east could not be put on a map without them).
POSITION_REFERENCE_ATTRS = ("origin_lat", "origin_lon", "origin_alt", "truth_origin_lat", "truth_origin_lon",
                            "truth_origin_alt", "position_reference", "radar_site_north", "radar_site_east",
                            "radar_site_up")


def _estimate_one(meas, cfg, source, check_only=False, lean=False):
    res = _estimate_one_record(meas, cfg, source, check_only, lean)
    if res.dataset is not None:
        for a in POSITION_REFERENCE_ATTRS:
            if a in meas.attrs and a not in res.dataset.attrs:
                res.dataset.attrs[a] = meas.attrs[a]
    return res


def _estimate_one_record(meas, cfg, source, check_only=False, lean=False):
    t0 = time.perf_counter()
    if cfg.attitude == "quaternion":
        from .quaternion import estimate_quaternion

        return estimate_quaternion(meas, cfg, source, check_only=check_only)
    if cfg.method not in METHODS:
        raise EstimationConfigError(cfg.source, "method", f"unknown method {cfg.method!r}; available: "
                                    f"{sorted(METHODS)}")
    pb = build_problem(meas, cfg, source)
    if cfg.forcing_dof is not None and pb.heading_seen_by_wind_only:
        # its bursts absorb the wind's variation, the one signal that determines the heading
        # here: a C172 heading 75 deg off at a sigma of 4 deg, an F-16's 150 deg off at 1 deg,
        # "converged" (the Gaussian's profile sigmas were 35-38 deg, or the verdict failed)
        raise EstimationConfigError(cfg.source, "forcing_model.distribution", (
            "the Student-t forcing is refused where only the wind's variation determines the heading (no heading, "
            "position or radar channel is fitted, as in example 2): its bursts absorb that variation, and the "
            "heading came out tens of degrees off with a sigma of a few; fit psi or a position or radar channel, "
            "or use the Gaussian forcing"))
    if cfg.forcing_dof is not None and pb.N > MAX_TUNING_SAMPLES:
        # refused before the solve, by the table that asks for it (a ValueError after the whole
        # Gaussian solve, and a traceback, before)
        raise EstimationConfigError(cfg.source, "forcing_model.distribution", (
            f"the Student-t forcing's E-step holds the record's covariances whole: a record of {pb.N} samples, "
            f"expected at most {MAX_TUNING_SAMPLES} (estimate stretches of the flight, or the Gaussian forcing)"))
    x0, d, Xg = initial_guess(pb)
    check = euler_singularity(pb)
    if check_only:
        X = pb.propagate(x0, d)
        rep = check_observability(pb, X, d)
        check_heading(rep, pb, SmackSolution(x0=x0, d=d, X=X, cost_history=[], converged=False, message="",
                                             iterations=0))
        return EstimateResult(None, rep.determined, str(rep), 0, [], cfg, pb, rep, time.perf_counter() - t0)
    msg = check(Xg) if check else None
    if msg:
        J = pb.cost(x0, d)
        return EstimateResult(None, False, msg, 0, [J], cfg, pb, None, time.perf_counter() - t0)
    t_solve = time.perf_counter()
    sol = _call_method(METHODS[cfg.method], pb, x0, d, check)
    if cfg.method == "smack" and cfg.forcing_dof is not None:
        sol = _student_t(pb, sol, cfg, check)
    if cfg.method == "smack" and cfg.delay:
        # the delayed channels' whole-sample re-indexing: the neighbouring shifts, re-solved
        sol = smack.refine_delay_shifts(
            pb, sol, lambda s, x0_: _smack_method(pb, x0_, s.d, check),
            delay_sigma=lambda s: smack.delay_sigmas(pb, smack.initial_information(pb, s.X, s.d)))
    smack.check_unindexed_delays(pb, sol)          # every method: a long delay off any grid
    if cfg.method == "smack" and sol.converged and needs_heading_profile(pb):
        # the heading's honest sigma where only the wind's variation determines it
        sol.heading_profile = heading_profile(pb, sol)
    wall = time.perf_counter() - t0
    t_solve = wall - (t_solve - t0)
    sol.wall_time_s = wall
    ds = estimate_dataset(pb, sol, method=cfg.method, attitude=cfg.attitude,
                          covariance=getattr(sol, "covariance", None), lean=lean)
    ds.attrs["wall_time_s"] = time.perf_counter() - t0
    success, message = verdict(pb, sol, ds, cfg.attitude)
    return EstimateResult(ds, success, message, sol.iterations, list(sol.cost_history),
                          cfg, pb, sol, time.perf_counter() - t0, {"solve_time_s": t_solve})


#: A multi-run estimate's attributes that are each run's words ("run 101: ... | run 202: ..."),
#: even where the runs say the same.
PER_RUN_TEXT = ("notes", "local_misfit", "heading_sigma_note", "weakly_determined", "heading_profile_note",
                "forcing_model", "forcing_em")


def _put_per_run_text(ds, key, values, labels) -> None:
    """``ds.attrs[key]`` as the runs' values labelled by run (``"run 101: ... | run 202: ..."``),
    runs without one left out; no attribute where none has one."""
    ds.attrs.pop(key, None)
    per_run = [f"run {labels[i]}: {v}" for i, v in enumerate(values) if v is not None and str(v) != ""]
    if per_run:
        ds.attrs[key] = " | ".join(per_run)


def _same_attr(a, b) -> bool:
    """Whether two attribute values (numbers, strings or arrays) are equal."""
    try:
        return bool(np.array_equal(np.asarray(a), np.asarray(b)))
    except (TypeError, ValueError):
        return a == b


def estimate(meas: xr.Dataset, config=None, *, example=None, method=None, attitude=None,
             check_only=False, source=None, lean=False) -> EstimateResult:
    """Estimate states, forcing functions and constant instrument errors from a record.

    Parameters
    ----------
    meas : xarray.Dataset
        Measurements per the file contract, SI or any known units; NaN where no sample. A
        ``run`` dim in front of ``time`` is estimated run by run.
    config : str, Path, EstimationConfig or dict, optional
        Estimation file, config, or the tables of an estimation file as a dict (exclusive with
        ``example``).
    example : int, optional
        Paper example 1..5 (Table 1).
    method : {"smack", "ekf-rts", "iekf-rts"}, optional
        Overrides the config's method (a key of :data:`METHODS`).
    attitude : {"euler", "quaternion"}, optional
        Overrides the config's attitude model.
    check_only : bool
        Only build the problem and report observability (``result.message``).
    source : str, optional
        Name of the record for messages.
    lean : bool
        Build only what a sweep scores: no per-instant ``_sigma`` and no residuals in
        ``result.dataset`` (see :mod:`.output`); the numbers it holds are the same. The
        quaternion attitude model always builds the full dataset.

    Returns
    -------
    EstimateResult

    Notes
    -----
    BLAS runs single-threaded inside (restored on return): see :func:`_single_threaded_blas`.
    """
    with _single_threaded_blas():
        return _estimate(meas, config, example, method, attitude, check_only, source, lean)


def _estimate(meas, config, example, method, attitude, check_only, source, lean=False):
    if not isinstance(meas, xr.Dataset):
        # a path here raised "'str' object has no attribute 'encoding'"
        hint = " (read a file with testbed.io.read_flight_data)" if isinstance(meas, (str, os.PathLike)) else ""
        raise TypeError(f"estimate: meas must be an xarray.Dataset of the flight-data contract, got "
                        f"{type(meas).__name__}{hint}")
    cfg = resolve_config(config, example=example, attitude=attitude, method=method)
    source = source or str(meas.encoding.get("source", meas.attrs.get("title", "<dataset>")))
    if "run" in meas.dims:
        if meas.sizes["run"] == 0:
            raise FlightDataError(f"{source}: dimension 'run' has no realization; expected at least one")
        if check_only:
            # what the channels and the maneuver determine is the same in every realization: the
            # first run's check, said to be that (all were computed and run 0's returned unsaid)
            first = _estimate_one(meas.isel(run=0), cfg, f"{source} [run 0]", True, lean)
            first.message = (f"run 0 of {meas.sizes['run']} (the runs share the record's channels and instants; "
                             f"only their noise differs):\n{first.message}")
            return first
        # the record's own run labels name the runs (positions are not labels: isel(run=[1, 0]))
        labels = meas["run"].values if "run" in meas.coords else np.arange(meas.sizes["run"])
        results = [_estimate_one(meas.isel(run=i), cfg, f"{source} [run {labels[i]}]", check_only, lean)
                   for i in range(meas.sizes["run"])]
        ok = all(r.success for r in results)
        dsets = [r.dataset for r in results]
        ds = None
        if all(d is not None for d in dsets):
            nit = max(d.sizes["iteration"] for d in dsets)
            dsets = [d.reindex(iteration=np.arange(nit)) for d in dsets]
            ds = xr.concat(dsets, dim="run", data_vars="all", coords="minimal", compat="override",
                           combine_attrs="override")
            # the record's own run labels (they were renumbered 0, 1, ...)
            ds = ds.assign_coords(run=("run", labels, dict(meas["run"].attrs) if "run" in meas.coords else
                                       {"long_name": "realization of the measurement errors"}))
            ds.attrs["converged"] = int(ok)
            # per run, as numbers (a single record's are a number too)
            ds.attrs["iterations"] = np.array([int(r.iterations) for r in results])
            ds.attrs["message"] = " | ".join(r.message for r in results)
            # per-run verdict attributes, not run 0's (the concat keeps the first run's attrs)
            ds.attrs["reduced_chi2"] = np.array([float(d.attrs.get("reduced_chi2", np.nan)) for d in dsets])
            # the summary of every run's record (run 0's alone told a report that the file was not
            # this record's)
            chans = [c for c in str(ds.attrs.get("fitted_channels", "")).split() if c in meas.data_vars]
            from testbed.io import convert_to_si, record_summary

            ds.attrs["measurements_summary"] = record_summary(convert_to_si(meas[chans], source), chans)
            for key in PER_RUN_TEXT:
                # each run's words, said as its own
                _put_per_run_text(ds, key, [d.attrs.get(key) for d in dsets], labels)
            # the record's title, not run 0's ("... [run 0]")
            ds.attrs["title"] = f"estimate ({cfg.method}, {cfg.attitude}) of: {source}"
            done = {"converged", "iterations", "message", "reduced_chi2", "measurements_summary", "title",
                    *PER_RUN_TEXT}
            for key in sorted({k for d in dsets for k in d.attrs} - done):
                # every attribute that differs between runs is per run (run 0's heading profile
                # sigma, 22.4 deg, stood for runs whose own were 15.5 and 15.2)
                vals = [d.attrs.get(key) for d in dsets]
                if all(_same_attr(v, vals[0]) for v in vals[1:]):
                    continue
                if all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) for v in vals):
                    ds.attrs[key] = np.array(vals, dtype=float)
                else:
                    _put_per_run_text(ds, key, vals, labels)
        if ok:     # every run has its dataset, and ds's notes are theirs, per run
            msg = "all runs converged" + (f"; notes: {ds.attrs['notes']}" if ds is not None and ds.attrs.get("notes") else "")
        else:
            msg = "; ".join(f"run {labels[i]}: {r.message}" for i, r in enumerate(results) if not r.success)
        return EstimateResult(ds, ok, msg, [r.iterations for r in results],
                              [r.cost_history for r in results], cfg, None, None,
                              sum(r.wall_time_s for r in results), {"results": results})
    return _estimate_one(meas, cfg, source, check_only, lean)


# -- CLI ----------------------------------------------------------------------------------
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``estimate`` verb to an argparse subparsers object (sets ``run``)."""
    p = subparsers.add_parser(
        "estimate", help="estimate states, winds and instrument errors from a measurement file",
        description="Estimate states, forcing functions and constant instrument errors (SMACK, Bach & "
                    "Wingrove 1985) from a measurement file of the flight-data contract.")
    p.add_argument("measurements", type=Path, help="measurement file (NetCDF, flight-data contract)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--example", type=int, choices=range(1, 6), metavar="N",
                   help="paper example N (Table 1): fit its measured channels, estimate the rest")
    g.add_argument("--config", type=Path, metavar="EST.toml", help="estimation file (see docs/estimation.md)")
    p.add_argument("-o", "--output", type=Path, default=None, help="estimate file to write (NetCDF)")
    p.add_argument("--method", choices=sorted(METHODS), default=None,
                   help="smack (default), ekf-rts (one EKF pass + RTS smoother, the paper's alternative) "
                        "or iekf-rts (EKF-RTS iterated to the minimum)")
    p.add_argument("--attitude", choices=["euler", "quaternion"], default=None)
    p.add_argument("--check", action="store_true",
                   help="report which states/parameters the data determine, then stop (no iteration)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    """Run the ``estimate`` verb. Exit codes: 0 converged (or --check); 1 the estimate ran but
    did not converge or failed its verdict (the file is still written, ``converged = 0``),
    so that a script tells it from bad input, which raises (exit 2 in the CLI)."""
    from testbed.io import read_flight_data, write_flight_data

    if args.output is not None and not args.check:
        from testbed.cli import check_output

        check_output(args.output, inputs=(args.measurements, getattr(args, "config", None)))  # before the estimate
    meas = read_flight_data(args.measurements)
    res = estimate(meas, args.config, example=args.example, method=args.method, attitude=args.attitude,
                   check_only=args.check, source=str(args.measurements))
    if args.check:
        print(res.message)
        return 0
    hist = res.cost_history if res.cost_history and not isinstance(res.cost_history[0], list) else None
    if hist is not None:
        print("J' per iteration: " + ", ".join(f"{c:.6g}" for c in hist))
    print(f"{'converged' if res.success else 'NOT converged'} ({res.iterations} iterations): {res.message}")
    if res.dataset is not None and args.output is not None:
        path = write_flight_data(res.dataset, args.output)
        print(f"wrote {path}")
    elif args.output is None:
        print("no output file given (-o); nothing written")
    return 0 if res.success else 1


def main(argv=None) -> int:
    """``python -m testbed.estimation.api meas.nc --example 1 -o est.nc``: ``testbed estimate``."""
    from testbed.cli import verb_main

    return verb_main("estimate", argv)


if __name__ == "__main__":
    raise SystemExit(main())
