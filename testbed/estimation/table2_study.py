"""The paper's Table 2 on a truth record: ours over noise seeds, the paper's, and the floor.

For each Table-2 entry (quantity of an example) :func:`table2_study` senses the truth with
the example's sensor preset for every seed, estimates, and reports

* ``mean``, ``dev``: the per-record time-mean and time-deviation of estimate minus truth
  (the paper's "mean (dev)" of one record), averaged over seeds, and their spread;
* ``crb``: the Cramer-Rao floor of the linearized problem -- the smoother's 1-sigma of the
  quantity at the converged solution (the inverse of the information of the converged
  problem under the configured Q and the preset's noise), averaged over the record and the
  seeds (report units);
* ``nees``: the RMS over record and seeds of the normalized error (estimate - truth) /
  sigma; 1 when the covariance is honest (time-correlated: one record is a few
  independent samples, so expect a few tens of percent scatter);
* ``paper_mean``, ``paper_dev``: Table 2.

Estimated constants (example 2: alpha/beta bias, tas scale factor) are compared with the
values the sensor model applied (the measurement file's ``sensor_bias`` /
``sensor_scale_factor`` attributes): per seed estimate, sigma, applied value.

:func:`format_table2_study` prints the comparison as plain text.
"""
from __future__ import annotations

import time

import numpy as np
import xarray as xr

from testbed.metrics import PAPER_TABLE2, QUANTITIES, TABLE2_ROWS, aligned_times, error_series

__all__ = ["table2_study", "format_table2_study", "sigma_series"]

#: quantity of Table 2 -> estimate variable whose ``_sigma`` is its 1-sigma
_SIGMA_OF = {"wind_up": "wind_d"}


def sigma_series(est: xr.Dataset, name: str) -> np.ndarray:
    """1-sigma (SI) of a Table-2 quantity from an estimate (``wind_up`` is ``wind_d``'s)."""
    return est[f"{_SIGMA_OF.get(name, name)}_sigma"].values


def _applied(meas, param):
    ch, kind = (param.rsplit("_", 2)[0], "sensor_scale_factor") if param.endswith("_scale_factor") else (
        param.rsplit("_", 1)[0], "sensor_bias")
    v = meas[ch].attrs.get(kind, 0.0)
    return float(v)


def table2_study(truth: xr.Dataset, seeds=range(20), methods=("smack",), examples=(1, 2, 3, 4, 5), *,
                 estimate_kw=None) -> xr.Dataset:
    """Table 2 over noise seeds on one truth record (see the module docstring).

    Parameters
    ----------
    truth : xarray.Dataset
        Truth record (e.g. ``testbed.sim.fly.fly_cached()``).
    seeds : iterable of int
        Sensor noise seeds.
    methods : sequence of str
        Estimation methods (keys of ``testbed.estimation.api.METHODS``).
    examples : sequence of int
        Paper examples 1..5.
    estimate_kw : dict, optional
        Extra keyword arguments of :func:`testbed.estimation.api.estimate`.

    Returns
    -------
    xarray.Dataset
        Dims ``method``, ``entry`` (coords ``example``, ``quantity`` along ``entry``) with
        ``mean``, ``dev``, ``mean_spread``, ``dev_spread``, ``crb``, ``nees``, ``paper_mean``,
        ``paper_dev`` (report units, ``units`` attr per entry), and per (``method``,
        ``example``) ``converged_fraction``, ``iterations_max``, ``wall_time_median_s``;
        parameter estimates on (``method``, ``parameter``, ``seed``): ``param_estimate``,
        ``param_sigma``, ``param_applied``.
    """
    from testbed.sensors import load_suite, sense

    from .api import estimate

    seeds = list(seeds)
    examples = list(examples)
    methods = list(methods)
    entries = [(ex, q) for ex in examples for q in TABLE2_ROWS[ex]]
    nE, nM, nS = len(entries), len(methods), len(seeds)
    stat = {k: np.full((nM, nE), np.nan) for k in ("mean", "dev", "mean_spread", "dev_spread", "crb", "nees")}
    conv = np.zeros((nM, len(examples)))
    itmax = np.zeros((nM, len(examples)), int)
    wall = np.zeros((nM, len(examples)))
    params = {}
    kw = dict(estimate_kw or {})
    for im, method in enumerate(methods):
        for ie, ex in enumerate(examples):
            suite = load_suite(f"example{ex}")
            per = {q: {"mean": [], "dev": [], "crb": [], "z2": []} for q in TABLE2_ROWS[ex]}
            n_ok, its, walls = 0, [], []
            for js, seed in enumerate(seeds):
                meas = sense(truth, suite, seed=seed)
                t0 = time.perf_counter()
                res = estimate(meas, example=ex, method=method, **kw)
                walls.append(time.perf_counter() - t0)
                n_ok += bool(res.success)
                its.append(int(res.iterations))
                est = res.dataset
                times = aligned_times(est, truth)
                for q in TABLE2_ROWS[ex]:
                    f = QUANTITIES[q][2]
                    e = error_series(est, truth, q, times)
                    s = sigma_series(est, q)
                    ok = np.isfinite(e) & np.isfinite(s)
                    per[q]["mean"].append(np.mean(e[ok]) * f)
                    per[q]["dev"].append(np.std(e[ok]) * f)
                    per[q]["crb"].append(np.mean(s[ok]) * f)
                    per[q]["z2"].append(np.mean((e[ok] / s[ok]) ** 2))
                for nm in est.data_vars:
                    if est[nm].ndim == 0 and not nm.endswith("_sigma") and (nm.endswith("_bias") or nm.endswith(
                            "_scale_factor")):
                        key = (method, ex, nm)
                        params.setdefault(key, [[np.nan] * nS for _ in range(3)])
                        params[key][0][js] = float(est[nm])
                        params[key][1][js] = float(est[f"{nm}_sigma"])
                        params[key][2][js] = _applied(meas, nm)
            conv[im, ie] = n_ok / nS
            itmax[im, ie] = max(its)
            wall[im, ie] = float(np.median(walls))
            for q in TABLE2_ROWS[ex]:
                k = entries.index((ex, q))
                m, d = np.array(per[q]["mean"]), np.array(per[q]["dev"])
                stat["mean"][im, k], stat["dev"][im, k] = m.mean(), d.mean()
                stat["mean_spread"][im, k], stat["dev_spread"][im, k] = m.std(), d.std()
                stat["crb"][im, k] = float(np.mean(per[q]["crb"]))
                stat["nees"][im, k] = float(np.sqrt(np.mean(per[q]["z2"])))
    coords = {"method": methods, "example_number": ("example_number", examples),
              "entry": np.arange(nE), "example": ("entry", [e for e, _ in entries]),
              "quantity": ("entry", [q for _, q in entries]), "seed": seeds}
    units = [QUANTITIES[q][1] for _, q in entries]
    data = {k: (("method", "entry"), v, {"units": "report units (see entry_units)"}) for k, v in stat.items()}
    data["nees"] = (("method", "entry"), stat["nees"], {"units": "1", "long_name": "RMS normalized error"})
    data["paper_mean"] = (("entry",), [PAPER_TABLE2[q][e][0] for e, q in entries])
    data["paper_dev"] = (("entry",), [PAPER_TABLE2[q][e][1] for e, q in entries])
    data["entry_units"] = (("entry",), units)
    data["converged_fraction"] = (("method", "example_number"), conv)
    data["iterations_max"] = (("method", "example_number"), itmax)
    data["wall_time_median_s"] = (("method", "example_number"), wall)
    pnames = sorted({(ex, nm) for (_, ex, nm) in params})
    if pnames:
        coords["parameter"] = [f"ex{ex}:{nm}" for ex, nm in pnames]
        arr = np.full((3, nM, len(pnames), nS), np.nan)
        for (method, ex, nm), v in params.items():
            arr[:, methods.index(method), pnames.index((ex, nm)), :] = np.array(v)
        for i, k in enumerate(("param_estimate", "param_sigma", "param_applied")):
            data[k] = (("method", "parameter", "seed"), arr[i], {"units": "SI (rad, 1)"})
    return xr.Dataset(data, coords=coords, attrs={"n_seeds": nS, "truth": str(truth.attrs.get("title", ""))})


def format_table2_study(ds: xr.Dataset) -> str:
    """Plain-text table: paper mean (dev), ours mean (dev) +- spread, CRB, NEES, ratios."""
    lines = []
    for method in ds["method"].values:
        m = ds.sel({"method": method})
        lines.append(f"Table 2, method {method}, {ds.attrs.get('n_seeds')} seeds "
                     f"(ours: mean over seeds of the per-record mean and dev; CRB: smoother 1-sigma)")
        lines.append(f"{'ex':>2} {'quantity':10} {'unit':4} {'paper mean (dev)':>18} {'ours mean (dev)':>18} "
                     f"{'dev spread':>10} {'CRB':>7} {'dev/paper':>9} {'dev/CRB':>7} {'NEES':>5}")
        for k in m["entry"].values:
            e = m.sel(entry=k)
            lines.append(f"{int(e.example):>2} {str(e.quantity.values):10} {str(e.entry_units.values):4} "
                         f"{float(e.paper_mean):+8.3f} ({float(e.paper_dev):6.3f}) "
                         f"{float(e['mean']):+8.3f} ({float(e.dev):6.3f}) {float(e.dev_spread):10.3f} "
                         f"{float(e.crb):7.3f} {float(e.dev) / float(e.paper_dev):9.2f} "
                         f"{float(e.dev) / float(e.crb):7.2f} {float(e.nees):5.2f}")
        for ex in m["example_number"].values:
            x = m.sel(example_number=ex)
            lines.append(f"example {int(ex)}: converged {float(x.converged_fraction):.0%}, max iterations "
                         f"{int(x.iterations_max)}, median wall {1e3 * float(x.wall_time_median_s):.0f} ms")
        if "parameter" in m.coords:
            for p in m["parameter"].values:
                x = m.sel(parameter=p)
                est, sg, app = x.param_estimate.values, x.param_sigma.values, x.param_applied.values
                z = (est - app) / sg
                lines.append(f"{p}: applied {app[0]:+.5f}, estimate mean {np.nanmean(est):+.5f} "
                             f"(spread {np.nanstd(est):.5f}), mean sigma {np.nanmean(sg):.5f}, "
                             f"within 3 sigma {np.mean(np.abs(z) < 3):.0%}, RMS z {np.sqrt(np.nanmean(z ** 2)):.2f}")
        lines.append("")
    return "\n".join(lines)
