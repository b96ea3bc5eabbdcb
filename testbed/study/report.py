"""Report pages of a sweep, from its ``result.nc`` alone: figures, a sensitivity table.

Entry point for ``testbed report`` (or anyone)::

    from testbed.study.report import is_sweep, write_sweep_report
    if is_sweep(path):                       # a sweep directory or its result.nc
        pages = write_sweep_report(path, out_dir)
        pages.markdown                       # out_dir/sweep_<name>.md (embeds the figures)
        pages.figures                        # [Path] PNG files
        pages.tables                         # {"sensitivity": markdown text, ...}

What is shown
-------------
* **Error against each swept setting**: per scored quantity, the median over seeds of the
  error's standard deviation over the record (``*_error_dev``), with the 16th-84th
  percentile band over seeds, one line per method; when the study has exactly one other
  axis (of at most 6 values) one line per value of that axis as well, otherwise the other
  axes are held at their first value (list the baseline first in the study file).
  Estimated constants (``alpha_bias`` ...) are shown as the median absolute error.
  Statistics use converged estimates only; the last panel is the fraction that converged.
* **Method against method**: per quantity, each (point, seed)'s error deviation of one
  method against another's, with the line y = x.
* **Sensitivity table**: per axis, quantity, method and example, the error deviation at the
  axis's smallest and largest values (first and last label of a measurement-set axis) (median over seeds, then mean over the other axes), their
  ratio, and the log-log slope ``d ln(err) / d ln(setting)`` when every value is positive.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import xarray as xr

from testbed.errors import FlightDataError
from testbed.metrics import QUANTITIES

__all__ = ["is_sweep", "load_sweep", "SweepPages", "write_sweep_report", "error_vs_setting_figure",
           "method_comparison_figure", "sensitivity_rows", "sensitivity_markdown", "seed_summary",
           "scored_variables"]

_BAND = (16.0, 84.0)  # percentiles of the band: +-1 sigma of a normal spread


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
    """[(variable, label)]: each quantity's ``*_error_dev`` and each constant's ``*_error``."""
    out = []
    for q in str(ds.attrs.get("quantities", "")).split():
        name = f"{q}_error_dev"
        if name in ds and np.isfinite(ds[name].values).any():
            label, unit = QUANTITIES[q][0], ds[name].attrs.get("units", "")
            out.append((name, f"{label} error dev [{unit}]"))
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


def error_vs_setting_figure(ds: xr.Dataset, axis: str):
    """Figure: each scored variable (and the converged fraction) against ``axis``."""
    from matplotlib.figure import Figure

    scored = scored_variables(ds)
    others = [a for a in _axes(ds) if a != axis]
    split = others[0] if len(others) == 1 and ds.sizes[others[0]] <= 6 else None
    fixed = {a: 0 for a in others if a != split}
    ok = ds["status"] == 1
    n = len(scored) + 1
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig = Figure(figsize=(4.2 * ncol, 3.2 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    coord = ds[axis]
    categorical = coord.dtype.kind in "OUS"
    # Numeric axes are drawn in increasing order (a study lists its baseline first).
    order = np.arange(coord.size) if categorical else np.argsort(coord.values.astype(float), kind="stable")
    x = np.arange(coord.size) if categorical else coord.values.astype(float)[order]
    styles = ["-", "--", ":", "-."]
    colors = [f"C{i}" for i in range(10)]
    sel0 = {a: i for a, i in fixed.items()}
    for k, (name, label) in enumerate(scored + [("converged", "fraction converged")]):
        ax = axes[k]
        for im, method in enumerate(ds["method"].values):
            for ie, example in enumerate(ds["example"].values):
                for iv in range(ds.sizes[split] if split else 1):
                    sel = dict(sel0, method=im, example=ie, maneuver=0)
                    if split:
                        sel[split] = iv
                    part = ds.isel(sel).isel({axis: order})
                    tag = f"{method}" + (f" ex{example}" if ds.sizes["example"] > 1 else "") + \
                          (f", {split}={ds[split].values[iv]}" if split else "")
                    color = colors[iv % 10] if split else colors[(im * ds.sizes["example"] + ie) % 10]
                    style = styles[im % len(styles)]
                    if name == "converged":
                        done = part["status"] >= 0
                        frac = (part["status"] == 1).sum("seed") / done.sum("seed").where(done.sum("seed") > 0)
                        ax.plot(x, frac.values, style, color=color, marker="o", ms=3, label=tag)
                        ax.set_ylim(-0.05, 1.05)
                        continue
                    med, lo, hi = seed_summary(part[name], ok.isel(sel).isel({axis: order}),
                                               absolute=name.endswith("_error"))
                    if not np.isfinite(med.values).any():
                        continue
                    ax.plot(x, med.values, style, color=color, marker="o", ms=3, label=tag)
                    ax.fill_between(x, lo.values, hi.values, color=color, alpha=0.15, linewidth=0)
        ax.set_ylabel(label)
        unit = ds[axis].attrs.get("units", "")
        ax.set_xlabel(f"{axis}" + (f" [{unit}]" if unit and unit not in ("1",) else ""))
        if categorical:
            ax.set_xticks(x, [str(v) for v in coord.values], rotation=20)
        elif _log_axis(x):
            ax.set_xscale("log")
        ax.grid(True, alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=min(4, len(labels)), fontsize="small")
    held = ", ".join(f"{a} = {ds[a].values[0]}" for a in fixed)
    fig.suptitle(f"sweep {ds.attrs.get('study', '')}: error vs {axis} (median, {_BAND[0]:g}-{_BAND[1]:g}% "
                 f"over seeds)" + (f"; {held}" if held else ""), fontsize="medium")
    return fig


def method_comparison_figure(ds: xr.Dataset, methods: tuple[str, str] | None = None):
    """Figure: per scored variable, method B's error against method A's (each point and seed).

    Returns None when fewer than two methods have results.
    """
    from matplotlib.figure import Figure

    have = [str(m) for m in ds["method"].values if (ds["status"].sel({"method": m}) >= 0).any()]
    if methods is None:
        if len(have) < 2:
            return None
        methods = (have[0], have[1])
    a, b = methods
    scored = scored_variables(ds)
    if not scored:
        return None
    ncol = min(3, len(scored))
    nrow = math.ceil(len(scored) / ncol)
    fig = Figure(figsize=(3.8 * ncol, 3.6 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    for k, (name, label) in enumerate(scored):
        ax = axes[k]
        ok = (ds["status"].sel({"method": a}) == 1) & (ds["status"].sel({"method": b}) == 1)
        xa = ds[name].sel({"method": a}).where(ok).values.ravel()
        xb = ds[name].sel({"method": b}).where(ok).values.ravel()
        if name.endswith("_error"):
            xa, xb = np.abs(xa), np.abs(xb)
        m = np.isfinite(xa) & np.isfinite(xb)
        ax.plot(xa[m], xb[m], ".", ms=4, alpha=0.6)
        if m.any():
            lim = [0.0, 1.05 * max(xa[m].max(), xb[m].max())]
            ax.plot(lim, lim, "k--", lw=0.8)
            worse = float(np.mean(xb[m] > xa[m]))
            ax.set_title(f"{b} worse in {100 * worse:.0f}% of {m.sum()}", fontsize="small")
        ax.set_xlabel(f"{a}: {label}", fontsize="small")
        ax.set_ylabel(f"{b}", fontsize="small")
        ax.grid(True, alpha=0.3)
    for ax in axes[len(scored):]:
        ax.set_visible(False)
    fig.suptitle(f"sweep {ds.attrs.get('study', '')}: {b} against {a} (converged estimates)", fontsize="medium")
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
                        if m.sum() >= 2 and np.ptp(np.log(vals[m])) > 0:
                            slope = float(np.polyfit(np.log(vals[m]), np.log(c[m]), 1)[0])
                    rows.append({"axis": axis, "quantity": name, "label": label, "method": str(method),
                                 "example": int(example), "first_value": coord.values[0],
                                 "last_value": coord.values[-1], "error_first": float(first),
                                 "error_last": float(last),
                                 "ratio": float(last / first) if first and np.isfinite(first) else np.nan,
                                 "loglog_slope": slope})
    return rows


def sensitivity_markdown(rows: list[dict]) -> str:
    """The sensitivity table as Markdown text."""
    head = ("| axis | quantity | method | ex | setting low -> high | error at low | error at high "
            "| ratio | d ln err / d ln setting |\n|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        slope = "" if not np.isfinite(r["loglog_slope"]) else f"{r['loglog_slope']:.2f}"
        lines.append(f"| {r['axis']} | {r['label']} | {r['method']} | {r['example']} | {r['first_value']} -> "
                     f"{r['last_value']} | {r['error_first']:.4g} | {r['error_last']:.4g} | {r['ratio']:.3g} "
                     f"| {slope} |")
    return head + "\n".join(lines) + "\n"


@dataclass
class SweepPages:
    """Files :func:`write_sweep_report` wrote."""

    markdown: Path
    figures: list = field(default_factory=list)
    tables: dict = field(default_factory=dict)


def write_sweep_report(source, out_dir, *, dpi: int = 110) -> SweepPages:
    """Write a sweep's report pages (figures as PNG, a Markdown page) into ``out_dir``.

    Parameters
    ----------
    source : path or xarray.Dataset
        A sweep directory, its ``result.nc``, or the loaded result.
    out_dir : path
        Created if needed.
    """
    ds = source if isinstance(source, xr.Dataset) else load_sweep(source)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = ds.attrs.get("study", "sweep")
    figures = []
    parts = [f"# Sweep `{name}`\n", f"{ds.attrs.get('description', '')}\n",
             f"{int(ds.attrs.get('estimates_done', 0))} of {int(ds.attrs.get('estimates_total', 0))} estimates; "
             f"{int((ds['status'] == 1).sum())} converged, {int((ds['status'] == 0).sum())} not converged, "
             f"{int((ds['status'] == -1).sum())} failed. Seeds: {ds.sizes['seed']}. Methods: "
             f"{', '.join(map(str, ds['method'].values))}"
             + (f" ({ds.attrs['methods_unavailable']} not available when run)" if ds.attrs.get("methods_unavailable")
                else "") + ".\n"]
    for axis in _axes(ds):
        fig = error_vs_setting_figure(ds, axis)
        path = out / f"sweep_{name}_{axis}.png"
        fig.savefig(path, dpi=dpi)
        figures.append(path)
        parts.append(f"\n## Error against {axis} ({ds[axis].attrs.get('long_name', '')})\n\n![{axis}]({path.name})\n")
    fig = method_comparison_figure(ds)
    if fig is not None:
        path = out / f"sweep_{name}_methods.png"
        fig.savefig(path, dpi=dpi)
        figures.append(path)
        parts.append(f"\n## Method against method\n\n![methods]({path.name})\n")
    table = sensitivity_markdown(sensitivity_rows(ds))
    parts.append("\n## Sensitivity\n\nMedian over seeds of the error, mean over the other axes.\n\n" + table)
    md = out / f"sweep_{name}.md"
    md.write_text("\n".join(parts), encoding="utf-8")
    return SweepPages(markdown=md, figures=figures, tables={"sensitivity": table})
