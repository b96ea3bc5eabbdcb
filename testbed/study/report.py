"""The report of a sweep, from its ``result.nc`` alone: ``SWEEP_DIR/report.html`` and ``report.pdf``.

Entry point for ``testbed report SWEEP_DIR`` (or anyone)::

    from testbed.study.report import build_sweep_report, is_sweep
    if is_sweep(path):                       # a sweep directory or its result.nc
        html_path, pdf_path = build_sweep_report(path)

The pages are a :class:`testbed.report.document.Document` (:func:`sweep_document`), rendered
by the same :func:`~testbed.report.document.render_html` (one self-contained file) and
:func:`~testbed.report.document.render_pdf` (A4) as a run's report. Nothing is estimated:
every number comes from the result file.

What is shown
-------------
* **Summary** (the first page): the study, what was swept, seeds, methods, the status of
  every estimate per method; a red banner when any estimate failed (the estimator raised),
  did not converge, or was not run (an interrupted sweep, a method not available), with a
  table of the points concerned and the estimators' messages.
* **Error against each swept setting** (one section per axis): per scored quantity, the
  median over seeds of the RMS over the record of the error (``*_error_rms``, which a bias
  moves as much as noise does; ``*_error_dev`` in results written before it was scored),
  with the 16th-84th percentile band over seeds, one line per method; when the study has
  exactly one other axis (of at most 6 values) one line per value of that axis as well,
  otherwise the other axes are held at their first value (list the baseline first in the
  study file). Estimated constants (``alpha_bias`` ...) are shown as the median absolute
  error. Statistics use converged estimates only; the last panel is the fraction that
  converged. Then the axis's **sensitivity table**: per quantity, method and example, the
  error (RMS, or deviation) at the axis's smallest and largest values (first and last label of a
  measurement-set axis) (median over seeds, then mean over the other axes' settings complete along this one), their ratio,
  and the log-log slope ``d ln(err) / d ln(setting)`` when every value is positive.
* **Honesty of the sigmas** (when the study scored them, ``score_sigmas = true``, or
  estimated constants): per scored quantity the mean over converged estimates of the
  per-record normalized error squared ``*_nees`` (1 if the estimators' 1-sigmas are honest),
  per constant the mean of ``(error / sigma)^2`` and the share within 3 sigma, with the
  interval that 95 % of honest sweeps would fall in (chi-square over the seeds, the independent samples); then, per axis, that
  mean against the setting.
* **Method against method**: per quantity, each (point, seed)'s RMS error (or deviation) of one
  method against the first method's, with the line y = x (converged estimates of both).
* **Provenance**: the result file, the study file as run (text), the software versions
  the result records, the estimators' wall times.
"""
from __future__ import annotations

import json
import math
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import xarray as xr

from testbed.errors import FlightDataError
from testbed.metrics import QUANTITIES

__all__ = ["is_sweep", "load_sweep", "error_vs_setting_figure", "method_comparison_figure",
           "sensitivity_rows", "sensitivity_table", "seed_summary", "scored_variables", "status_counts",
           "sweep_document", "build_sweep_report", "STATUS_TEXT", "PANELS_PER_FIGURE", "nees_variables",
           "nees_rows", "nees_vs_setting_figure"]

_BAND = (16.0, 84.0)  # percentiles of the band: +-1 sigma of a normal spread

#: Meaning of the result's ``status`` values (``testbed.study.store``).
STATUS_TEXT = {1: "converged", 0: "not converged", -1: "failed", -2: "not run"}
#: Panels of one error-against-setting figure (two columns): more scored variables make
#: more figures, so each stays within an A4 page at the text width.
PANELS_PER_FIGURE = 6


def _result_path(path) -> Path:
    p = Path(path)
    return p / "result.nc" if p.is_dir() else p


def is_sweep(path) -> bool:
    """True if ``path`` is a sweep directory or a sweep result file (``kind = "sweep"``)."""
    p = _result_path(path)
    if not p.is_file():
        return False
    try:
        with xr.open_dataset(p) as ds:
            return ds.attrs.get("kind") == "sweep"
    except (OSError, ValueError):
        return False


def result_kind(path) -> str | None:
    """The ``kind`` attribute of the NetCDF file ``path`` (None if it has none).

    Raises FlightDataError naming the file where it cannot be read (truncated, not NetCDF):
    unlike :func:`is_sweep`, which answers False for that too."""
    p = Path(path)
    try:
        with xr.open_dataset(p) as ds:
            kind = ds.attrs.get("kind")
    except (OSError, ValueError) as exc:
        if isinstance(exc, ValueError) and "did not find a match" in str(exc):
            why = "not a NetCDF file"            # xarray's "no backend" message, shortened
        else:
            why = getattr(exc, "strerror", None) or str(exc)
        raise FlightDataError(f"{p}: unreadable ({why})") from None
    return None if kind is None else str(kind)


def load_sweep(path) -> xr.Dataset:
    """The result Dataset of a sweep directory or result file (FlightDataError if not one)."""
    p = _result_path(path)
    if not p.is_file():
        raise FlightDataError(f"{p}: no such sweep result (expected a sweep directory or its result.nc)")
    with xr.open_dataset(p) as ds:
        ds = ds.load()
    if ds.attrs.get("kind") != "sweep":
        raise FlightDataError(f"{p}: attribute 'kind' is {ds.attrs.get('kind')!r}; expected 'sweep'")
    for v in ("status", "seed", "method"):
        if v not in ds.variables:
            raise FlightDataError(f"{p}: variable {v!r} is missing; not a sweep result")
    return ds


def scored_variables(ds: xr.Dataset) -> list[tuple[str, str]]:
    """[(variable, label)]: each quantity's ``*_error_rms`` (``*_error_dev`` in results
    written before the RMS was scored) and each constant's ``*_error``."""
    out = []
    for q in str(ds.attrs.get("quantities", "")).split():
        rms, dev = f"{q}_error_rms", f"{q}_error_dev"
        counts = {n: int(np.isfinite(ds[n].values).sum()) if n in ds else 0 for n in (rms, dev)}
        # the RMS where every scored estimate has it (a sweep resumed from chunks scored
        # before the RMS was has it only for the newer ones: the deviation then, for all)
        name, what = (rms, "RMS error") if counts[rms] and counts[rms] >= counts[dev] else (dev, "error dev")
        if counts[name]:
            label, unit = QUANTITIES[q][0], ds[name].attrs.get("units", "")
            out.append((name, f"{label} {what} [{unit}]"))
    for name in sorted(ds.data_vars):
        if name.endswith("_error") and np.isfinite(ds[name].values).any():
            out.append((name, f"|{name[:-6]} error| [{ds[name].attrs.get('units', '')}]"))
    return out


def _axes(ds: xr.Dataset) -> list[str]:
    return [a for a in str(ds.attrs.get("axes", "")).split() if a in ds.dims]


def seed_summary(da: xr.DataArray, ok: xr.DataArray, absolute: bool = False):
    """(median, low, high) over ``seed`` of ``da`` where ``ok`` (NaN where no seed is)."""
    x = da.where(ok)
    if absolute:
        x = abs(x)
    arr = np.moveaxis(x.values, x.get_axis_num("seed"), -1)
    dims = [d for d in x.dims if d != "seed"]
    with warnings.catch_warnings():
        # an all-NaN slice (no converged seed at a point) is NaN, which is what we want
        warnings.filterwarnings("ignore", "All-NaN slice", RuntimeWarning)
        med, lo, hi = (np.nanpercentile(arr, q, axis=-1) for q in (50.0, *_BAND))
    coords = {d: x[d] for d in dims}
    return tuple(xr.DataArray(v, dims=dims, coords=coords) for v in (med, lo, hi))


def _log_axis(values) -> bool:
    v = np.asarray(values, dtype=float)
    return v.size > 2 and np.all(v > 0) and v.max() / v.min() >= 10


def _method_label(method) -> str:
    from testbed.report.figures import method_label

    return method_label(str(method))


def _unit(ds: xr.Dataset, name: str) -> str:
    return str(ds[name].attrs.get("units", ""))


def _figure(size_in):
    """A figure outside pyplot (nothing to close) with constrained layout and an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _panel_text(ds: xr.Dataset, name: str) -> tuple[str, str]:
    """(panel title, y label with unit) of a scored variable: the label is short enough for a panel."""
    unit = _unit(ds, name) or "1"
    for suffix, what in (("_error_rms", "RMS error"), ("_error_dev", "error deviation")):
        if name.endswith(suffix):
            q = name[: -len(suffix)]
            return (QUANTITIES[q][0] if q in QUANTITIES else q), f"{what} [{unit}]"
    return f"{name[: -len('_error')]} (estimated constant)", f"|estimate - applied| [{unit}]"


def _setting_panels(ds: xr.Dataset, axis: str, n: int):
    """A figure of ``n`` panels (two a row) against ``axis``: ``(fig, axes, order, x)``, with
    the axis's values in increasing order (``order``) and their plotting positions ``x``."""
    from testbed.report.document import TEXT_WIDTH_IN

    ncol = min(2, n)
    nrow = math.ceil(n / ncol)
    fig = _figure((TEXT_WIDTH_IN, 2.3 * nrow + 0.7))
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    coord = ds[axis]
    # Numeric axes are drawn in increasing order (a study lists its baseline first).
    order = np.arange(coord.size) if coord.dtype.kind in "OUS" else np.argsort(coord.values.astype(float),
                                                                               kind="stable")
    x = np.arange(coord.size) if coord.dtype.kind in "OUS" else coord.values.astype(float)[order]
    return fig, axes, order, x


def _finish_setting_panels(fig, axes, n: int, ds: xr.Dataset, axis: str, x, legend: dict):
    """The x axis of every used panel (labels of a categorical axis, log scale of a wide one),
    the unused panels hidden, one legend below."""
    coord = ds[axis]
    for ax in axes[:n]:
        ax.set_xlabel(_axis_label(ds, axis))
        if coord.dtype.kind in "OUS":
            ax.set_xticks(x, [str(v) for v in coord.values], rotation=15)
        elif _log_axis(x):
            ax.set_xscale("log")
        ax.grid(True, alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="outside lower center", ncols=min(3, len(legend)),
                   fontsize="small")
    return fig


def error_vs_setting_figure(ds: xr.Dataset, axis: str, variables=None, converged_panel: bool = True):
    """Figure: scored variables (and the converged fraction) against ``axis``.

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep result (:func:`load_sweep`).
    axis : str
        One of the result's swept axes (its ``axes`` attribute).
    variables : list of (name, label), optional
        The panels, from :func:`scored_variables` (default: all of them).
    converged_panel : bool
        Add a last panel with the fraction of run estimates that converged.

    Returns
    -------
    matplotlib.figure.Figure
        ``TEXT_WIDTH_IN`` wide (A4 text width), two panels a row, legend below.
    """
    scored = list(scored_variables(ds) if variables is None else variables)
    others = [a for a in _axes(ds) if a != axis]
    split = others[0] if len(others) == 1 and ds.sizes[others[0]] <= 6 else None
    fixed = {a: 0 for a in others if a != split}
    ok = ds["status"] == 1
    panels = scored + ([("converged", "fraction converged")] if converged_panel else [])
    n = len(panels)
    fig, axes, order, x = _setting_panels(ds, axis, n)
    styles = ["-", "--", ":", "-."]
    n_ex = ds.sizes["example"]
    legend = {}
    for k, (name, label) in enumerate(panels):
        ax = axes[k]
        for im, method in enumerate(ds["method"].values):
            for ie, example in enumerate(ds["example"].values):
                for iv in range(ds.sizes[split] if split else 1):
                    sel = dict(fixed, method=im, example=ie, maneuver=0)
                    if split:
                        sel[split] = iv
                    part = ds.isel(sel).isel({axis: order})
                    tag = _method_label(method) + (f" ex{example}" if n_ex > 1 else "") + \
                        (f", {split} = {ds[split].values[iv]}" if split else "")
                    color = f"C{iv % 10}" if split else f"C{(im * n_ex + ie) % 10}"
                    style = styles[im % len(styles)]
                    if name == "converged":
                        # failed estimates (status -1) count as not converged; not run (-2) do not count
                        done = (part["status"] != -2).sum("seed")
                        frac = (part["status"] == 1).sum("seed") / done.where(done > 0)
                        if not np.isfinite(frac.values).any():
                            continue
                        line, = ax.plot(x, frac.values, style, color=color, marker="o", ms=3, label=tag)
                        legend.setdefault(tag, line)
                        continue
                    med, lo, hi = seed_summary(part[name], ok.isel(sel).isel({axis: order}),
                                               absolute=name.endswith("_error"))
                    if not np.isfinite(med.values).any():
                        continue
                    line, = ax.plot(x, med.values, style, color=color, marker="o", ms=3, label=tag)
                    ax.fill_between(x, lo.values, hi.values, color=color, alpha=0.15, linewidth=0)
                    legend.setdefault(tag, line)
        if name == "converged":
            ax.set_ylim(-0.05, 1.05)
            ax.set_title("estimates that converged", fontsize="small")
            ax.set_ylabel("fraction [1]")
        else:
            title, ylabel = _panel_text(ds, name)
            ax.set_title(title, fontsize="small")
            ax.set_ylabel(ylabel)
    return _finish_setting_panels(fig, axes, n, ds, axis, x, legend)


def _axis_label(ds: xr.Dataset, axis: str) -> str:
    unit = str(ds[axis].attrs.get("units", ""))
    if ds[axis].attrs.get("sweep_mode") == "scale":
        return f"{axis} [x base value]"
    return f"{axis}" + (f" [{unit}]" if unit else "")


def _methods_with_results(ds: xr.Dataset) -> list[str]:
    return [str(m) for m in ds["method"].values if (ds["status"].sel({"method": m}) == 1).any()]


def method_comparison_figure(ds: xr.Dataset, methods: tuple[str, str] | None = None):
    """Figure: per scored variable, method B's error against method A's (each point and seed).

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep result.
    methods : (A, B), optional
        Default: the first two methods with converged estimates.

    Returns
    -------
    matplotlib.figure.Figure or None
        ``TEXT_WIDTH_IN`` wide; None when fewer than two methods have converged estimates
        or nothing is scored.
    """
    from testbed.report.document import TEXT_WIDTH_IN

    if methods is None:
        have = _methods_with_results(ds)
        if len(have) < 2:
            return None
        methods = (have[0], have[1])
    a, b = methods
    scored = scored_variables(ds)
    if not scored:
        return None
    ncol = min(2, len(scored))
    nrow = math.ceil(len(scored) / ncol)
    fig = _figure((TEXT_WIDTH_IN, 2.9 * nrow))
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    ok = (ds["status"].sel({"method": a}) == 1) & (ds["status"].sel({"method": b}) == 1)
    for k, (name, label) in enumerate(scored):
        ax = axes[k]
        xa = ds[name].sel({"method": a}).where(ok).values.ravel()
        xb = ds[name].sel({"method": b}).where(ok).values.ravel()
        if name.endswith("_error"):
            xa, xb = np.abs(xa), np.abs(xb)
        m = np.isfinite(xa) & np.isfinite(xb)
        ax.plot(xa[m], xb[m], ".", ms=4, alpha=0.6, color="C0")
        if m.any():
            top = 1.05 * max(xa[m].max(), xb[m].max())
            lim = [0.0, top if top > 0 else 1.0]
            ax.plot(lim, lim, "k--", lw=0.8)
            worse = float(np.mean(xb[m] > xa[m]))
            ax.text(0.03, 0.97, f"{_method_label(b)} larger in {100 * worse:.0f}% of {int(m.sum())}",
                    transform=ax.transAxes, ha="left", va="top", fontsize="small")
        unit = _unit(ds, name) or "1"
        title, ylabel = _panel_text(ds, name)
        ax.set_title(f"{title}: {ylabel.split(' [')[0]}", fontsize="small")
        ax.set_xlabel(f"{_method_label(a)} [{unit}]")
        ax.set_ylabel(f"{_method_label(b)} [{unit}]")
        ax.grid(True, alpha=0.3)
    for ax in axes[len(scored):]:
        ax.set_visible(False)
    return fig


def sensitivity_rows(ds: xr.Dataset) -> list[dict]:
    """Rows of the sensitivity table (see the module docstring)."""
    rows = []
    ok = ds["status"] == 1
    for axis in _axes(ds):
        numeric = ds[axis].dtype.kind in "fiu"
        order = np.argsort(ds[axis].values.astype(float), kind="stable") if numeric else np.arange(ds.sizes[axis])
        coord = ds[axis][order]
        vals = coord.values.astype(float) if numeric else None
        for name, label in scored_variables(ds):
            med, _, _ = seed_summary(ds[name], ok, absolute=name.endswith("_error"))
            others = [d for d in med.dims if d not in (axis, "method", "example")]
            if others:
                # only the combinations of the other axes that have a result at every setting of
                # this one (settings without any result aside): the ends must average the same
                # points (an incomplete sweep, or points failing at one setting only, once
                # reversed a trend: 0.75 -> 0.58 for 0.75 -> 0.77)
                has_any = med.notnull().any(others)
                med = med.where((med.notnull() | ~has_any).all(axis))
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
                curve = (med.mean(others, skipna=True) if others else med).isel({axis: order})
            for method in ds["method"].values:
                for example in ds["example"].values:
                    c = curve.sel({"method": method, "example": example}).values.astype(float)
                    if not np.isfinite(c).any():
                        continue
                    first, last = c[0], c[-1]
                    slope = np.nan
                    if numeric and np.all(vals > 0):
                        m = np.isfinite(c) & (c > 0)
                        # every setting or none: a slope over the settings an interrupted sweep
                        # finished (2 of 4) read -0.17 under "0.1 -> 1.0", the full sweep's -0.06
                        if m.all() and m.sum() >= 2 and np.ptp(np.log(vals)) > 0:
                            slope = float(np.polyfit(np.log(vals), np.log(c), 1)[0])
                    rows.append({"axis": axis, "quantity": name, "label": label, "method": str(method),
                                 "example": int(example), "first_value": coord.values[0],
                                 "last_value": coord.values[-1], "error_first": float(first),
                                 "error_last": float(last),
                                 "ratio": float(last / first) if first and np.isfinite(first) else np.nan,
                                 "loglog_slope": slope})
    return rows


def _g(x) -> str:
    """A number for a table: 4 significant digits, an em dash when there is none."""
    return f"{x:.4g}" if x is not None and np.isfinite(x) else "—"


def _slope_text(x) -> str:
    # rounded first, so that a slope of -1e-17 reads 0.00, not -0.00
    return f"{round(x, 2) + 0.0:.2f}" if np.isfinite(x) else "—"


def sensitivity_table(rows: list[dict], axis: str | None = None):
    """The sensitivity rows (of one ``axis``, or all) as a document :class:`Table`.

    A ratio cell is highlighted ("diff") when the error changes by a factor of 2 or more
    between the axis's ends.
    """
    from testbed.report.document import Table

    if axis is not None:
        rows = [r for r in rows if r["axis"] == axis]
    header = (["axis"] if axis is None else []) + ["quantity", "method", "ex", "setting low → high",
                                                    "error at low", "error at high", "ratio",
                                                    "d ln err / d ln setting"]
    body, marks = [], []
    for r in rows:
        strong = np.isfinite(r["ratio"]) and not 0.5 < r["ratio"] < 2.0
        body.append(([r["axis"]] if axis is None else [])
                    + [r["label"], _method_label(r["method"]), str(r["example"]),
                       f"{r['first_value']} → {r['last_value']}", _g(r["error_first"]), _g(r["error_last"]),
                       _g(r["ratio"]), _slope_text(r["loglog_slope"])])
        marks.append([""] * (len(header) - 2) + ["diff" if strong else "", ""])
    return Table(header, body, f"Sensitivity to {axis}" if axis else "Sensitivity", marks,
                 notes="Error at the axis's smallest and largest setting (first and last label of a measurement "
                       "set): median over seeds of converged estimates, then mean over the other axes' settings "
                       "that have a result at every setting of this axis that has any (the same points at both ends). The slope "
                       "is the least-squares fit of ln(error) against ln(setting) over every value (none, —, where a setting "
                       "has no result). Highlighted: "
                       "the error changes by a factor of 2 or more.",
                 ident=f"sens-{axis}" if axis else "sensitivity", align="lll")


def status_counts(ds: xr.Dataset) -> dict:
    """{(method, example): {status: count}} over every point and seed (keys of :data:`STATUS_TEXT`)."""
    out = {}
    for method in ds["method"].values:
        for example in ds["example"].values:
            st = ds["status"].sel({"method": method, "example": example}).values.ravel()
            out[(str(method), int(example))] = {s: int(np.count_nonzero(st == s)) for s in STATUS_TEXT}
    return out


def _point_text(ds: xr.Dataset, index: dict) -> str:
    """``noise_scale = 2, measurement_set = no_radar`` (and the maneuver when there are several)."""
    parts = [f"{a} = {ds[a].values[index[a]]}" for a in _axes(ds)]
    if ds.sizes["maneuver"] > 1:
        parts.insert(0, f"maneuver {ds['maneuver'].values[index['maneuver']]}")
    return ", ".join(parts) or "—"


def _seed_text(seeds: list) -> str:
    seeds = sorted(seeds)
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return " ".join(map(str, seeds))


_MAX_PROBLEM_ROWS = 40


def _problem_blocks(ds: xr.Dataset, statuses=(0, -1)) -> list:
    """A table of the (point, method) entries with a status in ``statuses``, and their messages."""
    from testbed.report.document import Preformatted, Table

    st = ds["status"]
    dims = st.dims
    groups: dict = defaultdict(list)
    messages: dict = {}
    for idx in np.argwhere(np.isin(st.values, statuses)):
        index = dict(zip(dims, (int(i) for i in idx)))
        status = int(st.values[tuple(idx)])
        msg = str(ds["message"].values[tuple(idx)]).strip() or "(no message)"
        num = messages.setdefault(msg, len(messages) + 1)
        key = (_point_text(ds, index), str(ds["method"].values[index["method"]]),
               int(ds["example"].values[index["example"]]), status, num)
        groups[key].append(int(ds["seed"].values[index["seed"]]))
    if not groups:
        return []
    rows, marks = [], []
    for (point, method, example, status, num), seeds in list(groups.items())[:_MAX_PROBLEM_ROWS]:
        rows.append([point, _method_label(method), str(example), STATUS_TEXT[status], _seed_text(seeds), f"[{num}]"])
        marks.append(["", "", "", "bad", "", ""])
    more = len(groups) - len(rows)
    table = Table(["point", "method", "ex", "status", "seeds", "message"], rows,
                  "Estimates that failed or did not converge", marks,
                  notes=(f"... and {more} more (point, method) entries. " if more > 0 else "")
                  + "Messages below, by number.", ident="problems", align="lllll")
    text = "\n".join(f"[{k}] {m}" for m, k in messages.items())
    return [table, Preformatted("Estimators' messages", text)]


def _banners(ds: xr.Dataset) -> list:
    from testbed.report.document import Banner

    st = ds["status"].values
    total = st.size
    out = []
    n_fail, n_nc, n_not = (int(np.count_nonzero(st == s)) for s in (-1, 0, -2))
    unavailable = str(ds.attrs.get("methods_unavailable", "")).split()
    if n_not:
        why = []
        for m in unavailable:
            if m in ds["method"].values:
                k = int((ds["status"].sel({"method": m}) == -2).sum())
                why.append(f"method {_method_label(m)} was not available when the sweep ran ({k} estimates)")
        rest = n_not - sum(int((ds["status"].sel({"method": m}) == -2).sum()) for m in unavailable
                           if m in ds["method"].values)
        if rest:
            why.append(f"{rest} estimates of available methods have no result (an interrupted sweep or failed "
                       "tasks)")
        out.append(Banner(f"INCOMPLETE SWEEP: {n_not} of {total} estimates were NOT RUN: " + "; ".join(why)
                          + ". Running the same `testbed sweep` command again computes only the missing ones.",
                          "error"))
    if n_fail:
        out.append(Banner(f"{n_fail} of {total} estimates FAILED (the estimator raised) -- see the table of "
                          "failed points below.", "error"))
    if n_nc:
        out.append(Banner(f"{n_nc} of {total} estimates DID NOT CONVERGE -- see the table below; the figures and "
                          "tables use converged estimates only.", "error"))
    return out


def _values_text(ds: xr.Dataset, axis: str) -> str:
    return ", ".join(str(v) for v in ds[axis].values)


def _summary_section(ds: xr.Dataset, source: Path | None):
    from testbed.report.document import Paragraph, Section, Table

    sec = Section("Summary", ident="summary")
    banners = _banners(ds)
    sec.blocks.extend(banners)
    if not banners:
        sec.blocks.append(Paragraph("Every estimate of the sweep was run and converged."))
    seeds = [int(s) for s in ds["seed"].values]
    methods = [str(m) for m in ds["method"].values]
    unavailable = str(ds.attrs.get("methods_unavailable", "")).split()
    rows = [["study", str(ds.attrs.get("study", "—"))],
            ["description", str(ds.attrs.get("description", "")) or "—"],
            ["study file", str(ds.attrs.get("study_source", "—"))],
            ["maneuvers", ", ".join(map(str, ds["maneuver"].values))],
            ["examples", ", ".join(str(int(e)) for e in ds["example"].values)],
            ["methods", ", ".join(_method_label(m) + (" (not available when run)" if m in unavailable else "")
                                  for m in methods)],
            ["seeds", f"{len(seeds)} ({_seed_text(seeds)}), the same at every point"],
            ["scored quantities", ", ".join(QUANTITIES[q][0] if q in QUANTITIES else q
                                            for q in str(ds.attrs.get("quantities", "")).split()) or "—"],
            ["estimates", f"{int(ds.attrs.get('estimates_done', 0))} of {int(ds.attrs.get('estimates_total', 0))} "
                          "run"]]
    sec.blocks.append(Table(["item", "value"], rows, "The study", ident="study", align="ll"))
    axes = _axes(ds)
    if axes:
        arows = [[a, str(ds[a].attrs.get("long_name", "")), _values_text(ds, a),
                  str(ds[a].attrs.get("units", "")) or "—"] for a in axes]
        sec.blocks.append(Table(["axis", "what it changes", "values (first: baseline)", "unit"], arows,
                                "What was swept", ident="axes", align="llll"))
    crow, cmark = [], []
    for (method, example), c in status_counts(ds).items():
        n = sum(c.values())
        crow.append([_method_label(method), str(example)] + [str(c[s]) for s in (1, 0, -1, -2)] + [str(n)])
        cmark.append(["", "", "ok" if c[1] == n else ""] + ["bad" if c[s] else "" for s in (0, -1, -2)] + [""])
    sec.blocks.append(Table(["method", "ex", "converged", "not converged", "failed", "not run", "estimates"], crow,
                            "Completeness: estimates per method (every point and seed)", cmark,
                            ident="completeness", align="ll"))
    have = _methods_with_results(ds)
    if ds.sizes["method"] > 1 and len(have) < 2:
        missing = [_method_label(m) for m in ds["method"].values if str(m) not in have]
        sec.blocks.append(Paragraph("No method-against-method comparison: " + ", ".join(missing)
                                    + (" have" if len(missing) > 1 else " has") + " no converged estimate."))
    sec.blocks.extend(_problem_blocks(ds))
    return sec


def _axis_section(ds: xr.Dataset, axis: str, sens_rows: list):
    from testbed.report.document import FigureBlock, Paragraph, Section

    sec = Section(f"Error against {axis}", ident=f"axis-{axis}")
    others = [a for a in _axes(ds) if a != axis]
    split = others[0] if len(others) == 1 and ds.sizes[others[0]] <= 6 else None
    held = [a for a in others if a != split]
    text = f"{axis}: {ds[axis].attrs.get('long_name', '')}; values {_values_text(ds, axis)}."
    if split:
        text += f" One line per method and per value of {split}."
    if held:
        text += " The other axes are held at their first value: " + ", ".join(
            f"{a} = {ds[a].values[0]}" for a in held) + "."
    if ds.sizes["maneuver"] > 1:
        text += f" Maneuver {ds['maneuver'].values[0]} (the table averages over every maneuver)."
    sec.blocks.append(Paragraph(text))
    scored = scored_variables(ds)
    chunks = [scored[i:i + PANELS_PER_FIGURE] for i in range(0, len(scored), PANELS_PER_FIGURE)] or [[]]
    for k, part in enumerate(chunks):
        last = k == len(chunks) - 1
        fig = error_vs_setting_figure(ds, axis, part, converged_panel=last)
        what = "Error statistics" if part else "Fraction converged"
        sec.blocks.append(FigureBlock(
            fig, f"{what} against {axis}" + (f" ({k + 1} of {len(chunks)})" if len(chunks) > 1 else "")
            + f": median over seeds (lines) and the {_BAND[0]:g}th-{_BAND[1]:g}th percentile band over seeds, "
              "converged estimates only; quantities: RMS over the record of estimate minus truth (its standard "
              "deviation in results written before the RMS was scored); "
              "constants: absolute estimate minus applied value."
            + (" Last panel: fraction of the run estimates that converged." if last and part else ""),
            ident=f"fig-{axis}-{k}"))
    if any(r["axis"] == axis for r in sens_rows):
        sec.blocks.append(sensitivity_table(sens_rows, axis))
    else:
        sec.blocks.append(Paragraph(f"No sensitivity to {axis}: no converged estimate has a scored error."))
    return sec


def nees_variables(ds: xr.Dataset) -> list[tuple[str, str]]:
    """[(name, label)] of the normalized errors the result holds: each quantity's ``*_nees``
    (scored with ``score_sigmas``) and each estimated constant (``*_error`` with ``*_sigma``)."""
    out = []
    for q in str(ds.attrs.get("quantities", "")).split():
        if f"{q}_nees" in ds and np.isfinite(ds[f"{q}_nees"].values).any():
            out.append((f"{q}_nees", QUANTITIES[q][0] if q in QUANTITIES else q))
    for name in sorted(ds.data_vars):
        base = name[: -len("_error")] if name.endswith("_error") else None
        if base and f"{base}_sigma" in ds and np.isfinite(ds[name].values).any():
            out.append((name, f"{base} (estimated constant)"))
    return out


def _nees_values(ds: xr.Dataset, name: str) -> xr.DataArray:
    """Per (point, seed) normalized error squared of ``name`` (a ``*_nees`` or a constant's ``*_error``)."""
    if name.endswith("_nees"):
        return ds[name]
    sig = ds[f"{name[: -len('_error')]}_sigma"]
    return (ds[name] / sig.where(sig > 0)) ** 2


def nees_rows(ds: xr.Dataset) -> list[dict]:
    """Rows of the honesty table: per (variable, method, example) over converged estimates of
    every point: ``mean`` (mean normalized error squared), ``n`` (estimates), ``worst`` (the
    largest mean over seeds at one point), ``within_3sigma`` (constants: share with
    ``|error| <= 3 sigma``) and, for constants, the 95 % interval ``(lo, hi)`` of the mean of
    ``seeds`` honest chi-square(1) draws, ``seeds`` the distinct seeds among them: a sweep's
    points share their noise draws (common random numbers), so only the seeds are
    independent samples (per-record means of time-correlated errors have no such simple
    interval: None)."""
    from scipy.stats import chi2

    ok = ds["status"] == 1
    rows = []
    for name, label in nees_variables(ds):
        v = _nees_values(ds, name).where(ok)
        for method in ds["method"].values:
            for example in ds["example"].values:
                x = v.sel({"method": method, "example": example})
                flat = x.values.ravel()
                flat = flat[np.isfinite(flat)]
                if not flat.size:
                    continue
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
                    per_point = np.nanmean(np.moveaxis(x.values, x.get_axis_num("seed"), -1), axis=-1)
                constant = not name.endswith("_nees")
                seed_ok = np.isfinite(np.moveaxis(x.values, x.get_axis_num("seed"), 0).reshape(x.sizes["seed"], -1))
                k = int(np.count_nonzero(seed_ok.any(axis=1)))       # distinct seeds
                rows.append(dict(name=name, label=label, method=str(method), example=int(example), n=flat.size,
                                 seeds=k, mean=float(flat.mean()), worst=float(np.nanmax(per_point)),
                                 within_3sigma=float(np.mean(flat <= 9.0)) if constant else None,
                                 interval=(float(chi2.ppf(0.025, k) / k), float(chi2.ppf(0.975, k) / k))
                                 if constant else None))
    return rows


def _nees_table(rows: list[dict]):
    from testbed.report.document import Table

    body, marks = [], []
    for r in rows:
        lo_hi = r["interval"]
        outside = lo_hi is not None and not lo_hi[0] <= r["mean"] <= lo_hi[1]
        body.append([r["label"], _method_label(r["method"]), str(r["example"]), f"{r['n']} ({r['seeds']})",
                     _g(r["mean"]),
                     f"{_g(lo_hi[0])} – {_g(lo_hi[1])}" if lo_hi else "—", _g(r["worst"]),
                     f"{100 * r['within_3sigma']:.0f}%" if r["within_3sigma"] is not None else "—"])
        marks.append([""] * 4 + ["diff" if outside else ""] + [""] * 3)
    return Table(["variable", "method", "ex", "estimates (seeds)", "mean (error/σ)²", "honest 95 %", "worst point",
                  "within 3σ"], body, "Normalized errors of the estimators' 1-sigmas", marks,
                 notes="Converged estimates of every point. Quantities: each estimate's mean over the record of "
                       "(estimate - truth)^2 / sigma^2, then the mean over estimates; the record's errors are "
                       "correlated in time, so no simple interval applies, but far from 1 the sigmas are not "
                       "honest (above 1: optimistic). Constants: (estimate - applied)^2 / sigma^2; highlighted "
                       "when outside the interval that 95 % of sweeps with honest sigmas would give: the points "
                       "share their noise draws (common random numbers), so the interval counts the seeds, not "
                       "the estimates. Worst point: the largest mean over the seeds of one point.",
                 ident="nees", align="lll")


def nees_vs_setting_figure(ds: xr.Dataset, axis: str):
    """Figure: mean normalized error squared over converged seeds against ``axis``, one panel
    per :func:`nees_variables` entry (the other axes at their first value), a line at 1.

    Returns
    -------
    matplotlib.figure.Figure or None
        None when the result holds no normalized errors.
    """
    panels = nees_variables(ds)
    if not panels:
        return None
    ok = ds["status"] == 1
    others = {a: 0 for a in _axes(ds) if a != axis}
    n = len(panels)
    fig, axes, order, x = _setting_panels(ds, axis, n)
    n_ex = ds.sizes["example"]
    legend = {}
    for k, (name, label) in enumerate(panels):
        ax = axes[k]
        v = _nees_values(ds, name).where(ok)
        for im, method in enumerate(ds["method"].values):
            for ie, example in enumerate(ds["example"].values):
                part = v.isel(dict(others, method=im, example=ie, maneuver=0)).isel({axis: order})
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
                    mean = np.nanmean(part.transpose(axis, "seed").values, axis=1)
                if not np.isfinite(mean).any():
                    continue
                tag = _method_label(method) + (f" ex{example}" if n_ex > 1 else "")
                line, = ax.plot(x, mean, ["-", "--", ":", "-."][im % 4], color=f"C{(im * n_ex + ie) % 10}",
                                marker="o", ms=3, label=tag)
                legend.setdefault(tag, line)
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_title(label, fontsize="small")
        ax.set_ylabel("mean (error/σ)² [1]")
    return _finish_setting_panels(fig, axes, n, ds, axis, x, legend)


def _sigmas_section(ds: xr.Dataset):
    from testbed.report.document import FigureBlock, Paragraph, Section

    sec = Section("Honesty of the sigmas", ident="sigmas")
    rows = nees_rows(ds)
    if not rows:
        sec.blocks.append(Paragraph("No converged estimate has a normalized error."))
        return sec
    if not any(name.endswith("_nees") for name, _ in nees_variables(ds)):
        sec.blocks.append(Paragraph("The per-instant sigmas of the quantities were not scored (set score_sigmas "
                                    "= true in the study file); the estimated constants' are below."))
    sec.blocks.append(_nees_table(rows))
    for axis in _axes(ds):
        fig = nees_vs_setting_figure(ds, axis)
        if fig is not None:
            held = [a for a in _axes(ds) if a != axis]
            sec.blocks.append(FigureBlock(
                fig, f"Mean normalized error squared against {axis} (converged seeds; dotted: 1, honest sigmas; "
                     "above: optimistic)" + (". Other axes at their first value: " + ", ".join(
                         f"{a} = {ds[a].values[0]}" for a in held) if held else "")
                + (f"; maneuver {ds['maneuver'].values[0]} (the table covers every maneuver)"
                   if ds.sizes["maneuver"] > 1 else "") + ".",
                ident=f"fig-nees-{axis}"))
    return sec


def _methods_section(ds: xr.Dataset):
    from testbed.report.document import FigureBlock, Section

    sec = Section("Method against method", ident="methods")
    have = _methods_with_results(ds)
    for b in have[1:]:
        fig = method_comparison_figure(ds, (have[0], b))
        if fig is None:
            continue
        sec.blocks.append(FigureBlock(
            fig, f"{_method_label(b)} against {_method_label(have[0])}: the error of each (point, seed) both "
                 "methods converged on, with the line y = x; above it, the second method's error is larger.",
            ident=f"fig-methods-{b}"))
    return sec


def _provenance_section(ds: xr.Dataset, source: Path | None):
    from testbed.report.document import Preformatted, Section, Table

    sec = Section("Provenance", ident="provenance")
    rows = [["result file", str(source) if source else "—"],
            ["study file", str(ds.attrs.get("study_source", "—"))],
            ["history", str(ds.attrs.get("history", "—"))],
            ["conventions", str(ds.attrs.get("Conventions", "—"))]]
    sec.blocks.append(Table(["item", "value"], rows, "Sweep", ident="prov-sweep", align="ll"))
    versions = _versions(ds)
    if versions:
        sec.blocks.append(Table(["software", "version"], [[k, v] for k, v in versions.items()], "Software versions",
                                ident="prov-versions", align="ll"))
    else:
        sec.blocks.append(Table(["software", "version"], [["(all)", "not recorded in result.nc"]],
                                "Software versions", ident="prov-versions", align="ll"))
    wall = ds["wall_time_s"]
    trows = []
    for method in ds["method"].values:
        for example in ds["example"].values:
            w = wall.sel({"method": method, "example": example}).values.ravel()
            w = w[np.isfinite(w)]
            trows.append([_method_label(method), str(int(example)), str(w.size),
                          f"{w.sum():.1f} s" if w.size else "—", f"{np.median(w):.2f} s" if w.size else "—",
                          f"{w.max():.2f} s" if w.size else "—"])
    w = wall.values[np.isfinite(wall.values)]
    trows.append(["all", "", str(w.size), f"{w.sum():.1f} s" if w.size else "—",
                  f"{np.median(w):.2f} s" if w.size else "—", f"{w.max():.2f} s" if w.size else "—"])
    sec.blocks.append(Table(["method", "ex", "estimates timed", "total", "median", "largest"], trows,
                            "Estimator wall times", notes="Wall time of each estimate on its worker (the "
                            "sweep's elapsed time is shorter on several workers).", ident="prov-times", align="ll"))
    if ds.attrs.get("study_config"):
        sec.blocks.append(Preformatted("Study file (as run)", str(ds.attrs["study_config"]).strip("\n")))
    return sec


def _versions(ds: xr.Dataset) -> dict:
    """Software versions the result records: a ``versions`` JSON attribute, or ``*_version`` attributes."""
    out = {}
    raw = ds.attrs.get("versions")
    if raw:
        try:
            out.update({str(k): str(v) for k, v in json.loads(raw).items()})
        except (ValueError, AttributeError):
            out["versions"] = str(raw)
    for k, v in ds.attrs.items():
        if k.endswith("_version"):
            out.setdefault(k[: -len("_version")], str(v))
    return out


def sweep_document(ds: xr.Dataset, source=None):
    """The report of a sweep as a :class:`~testbed.report.document.Document`.

    Parameters
    ----------
    ds : xarray.Dataset
        The sweep result (:func:`load_sweep`).
    source : path, optional
        The result file it came from (shown in the provenance).
    """
    from testbed.report.document import Document

    st = ds["status"].values
    name = ds.attrs.get("study", "sweep")
    axes = _axes(ds)
    doc = Document(f"testbed sweep: {name}",
                   (f"{ds.attrs['description']} -- " if ds.attrs.get("description") else "")
                   + f"swept {', '.join(axes) or 'nothing'}; {ds.sizes['seed']} seeds; methods "
                   f"{', '.join(_method_label(m) for m in ds['method'].values)}; "
                   f"{int(np.count_nonzero(st == 1))} of {st.size} estimates converged.")
    src = Path(source) if source is not None else None
    doc.sections.append(_summary_section(ds, src))
    rows = sensitivity_rows(ds)
    for axis in axes:
        doc.sections.append(_axis_section(ds, axis, rows))
    if nees_variables(ds):
        doc.sections.append(_sigmas_section(ds))
    if len(_methods_with_results(ds)) > 1:
        doc.sections.append(_methods_section(ds))
    doc.sections.append(_provenance_section(ds, src))
    return doc


def build_sweep_report(sweep, out_dir=None) -> tuple[Path, Path]:
    """Build ``report.html`` and ``report.pdf`` of a sweep from its ``result.nc`` alone.

    Parameters
    ----------
    sweep : path
        A sweep directory (made by ``testbed sweep``) or its ``result.nc``.
    out_dir : path, optional
        Where the two files go (created if needed); default: the sweep directory.

    Returns
    -------
    (html_path, pdf_path)

    Raises
    ------
    FlightDataError
        ``sweep`` is not a sweep result (names the file and what was expected).
    """
    from testbed.report.document import render_html, render_pdf
    from testbed.report.run_report import _write_text_atomic

    path = _result_path(sweep)
    ds = load_sweep(path)
    out = Path(out_dir) if out_dir is not None else path.parent
    out.mkdir(parents=True, exist_ok=True)
    doc = sweep_document(ds, path.resolve())
    html_path = _write_text_atomic(render_html(doc), out / "report.html")
    pdf_path = render_pdf(doc, out / "report.pdf")
    return html_path, pdf_path
