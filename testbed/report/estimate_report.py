"""The report of one estimate file, without a truth: ``testbed report EST.nc [--measurements MEAS.nc]``.

For real flight data there is no truth to score against; what an analyst reads is the
estimate itself, with its sigmas, the verdict and its notes, the instrument errors it found,
the residuals of every fitted channel and the cost history. All from the files alone: the
estimate (``kind = estimate``) and, optionally, the measurement record it was made from,
which is checked against the estimate's ``measurements_summary`` (an estimate of another
record is flagged, not plotted over this one) and then drawn beside the estimated channels.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import xarray as xr

from testbed.errors import FlightDataError
from testbed.io import read_flight_data, record_summary, summaries_match
from testbed.io.atomic import atomic_path
from testbed.metrics import QUANTITIES, sigma_name, time_origin
from testbed.report import figures as F
from testbed.report.document import (Banner, Document, FigureBlock, Paragraph, Preformatted, Section, Table,
                                     render_html, render_pdf)

__all__ = ["build_estimate_report", "estimate_document", "HISTORY_QUANTITIES"]

#: What the report draws, in this order, where the estimate holds it: the Table-2 quantities
#: (through :data:`testbed.metrics.QUANTITIES`) and the heights.
HISTORY_QUANTITIES = ("phi", "theta", "psi", "tas", "alpha", "beta", "wind_speed", "wind_from", "wind_up")

#: A measured channel drawn beside the estimate of the same quantity.
_MEASURED_AS = {"phi": "phi", "theta": "theta", "psi": "psi", "tas": "tas", "alpha": "alpha", "beta": "beta"}


def _display(est: xr.Dataset, q: str):
    """(label, unit, values, sigmas) of quantity ``q`` in report units (angles unwrapped)."""
    label, unit, factor, _ = QUANTITIES[q]
    if q == "wind_from":
        label = "wind direction (from)"
    _, y = F.quantity_display(est, q)
    s = est[sigma_name(q)].values if sigma_name(q) in est else np.full(y.shape, np.nan)
    return label, unit, y, s * factor


def fig_estimate_histories(est: xr.Dataset, quantities, meas: xr.Dataset | None = None):
    """The estimated histories with +-1 sigma, and the measured channel where it was fitted."""
    quantities = list(quantities)
    ncols = 2
    nrows = int(np.ceil(len(quantities) / ncols))
    fig, axes = F._figure(1.7 * nrows + 0.5, nrows, ncols, sharex=True)
    t = est["time"].values
    t0 = float(t[0])
    fitted = set(str(est.attrs.get("fitted_channels", "")).split())
    handles = {}
    for i, q in enumerate(quantities):
        ax = axes.flat[i]
        label, unit, y, s = _display(est, q)
        (h,) = ax.plot(t - t0, y, color="C0", lw=1.0)
        handles.setdefault("estimate", h)
        hs = ax.fill_between(t - t0, y - s, y + s, color="C0", alpha=0.25, lw=0)
        handles.setdefault("±1σ", hs)
        ch = _MEASURED_AS.get(q)
        if meas is not None and ch in fitted and ch in meas:
            _, _, factor, wrapped = QUANTITIES[q]
            z = meas[ch].values.astype(float)
            tm = meas["time"].values.astype(float)
            ok = np.isfinite(z)
            if ok.any():
                zz = z[ok]
                if wrapped:       # on the estimate's branch
                    ref = np.interp(tm[ok], t, y / factor)
                    zz = ref + np.angle(np.exp(1j * (zz - ref)))
                (hm,) = ax.plot(tm[ok] - t0, zz * factor, ".", ms=2.0, color="black")
                handles.setdefault("measured (fitted)", hm)
        ax.set_title(f"{chr(97 + i)}) {label}")
        ax.set_ylabel(f"{label} [{unit}]")
        ax.grid(True, alpha=0.3)
    for j in range(len(quantities), nrows * ncols):
        axes.flat[j].set_visible(False)
    for j in range(len(quantities)):
        if j + ncols >= len(quantities):
            axes.flat[j].set_xlabel("time from the first sample [s]")
            axes.flat[j].xaxis.set_tick_params(labelbottom=True)
    fig.legend(list(handles.values()), list(handles.keys()), loc="outside upper center", ncols=len(handles))
    return fig


def fig_forcing_scales(est: xr.Dataset):
    """The Student-t forcing's per-interval scale of Q, per chain (log scale)."""
    names = [v for v in est.data_vars if v.startswith("forcing_scale_")]
    fig, axes = F._figure(2.8, 1, 1)
    ax = axes[0, 0]
    t = est["time"].values
    for k, v in enumerate(names):
        ax.semilogy(t - t[0], est[v].values, drawstyle="steps-post", lw=1.0, label=v[len("forcing_scale_"):],
                    color=f"C{k % 10}")
    ax.axhline(1.0, color="black", lw=0.6)
    ax.set_xlabel("time from the first sample [s]")
    ax.set_ylabel("multiplier of Q [1]")
    ax.set_title("Student-t forcing: scale of each chain's Q per interval")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", ncols=3, fontsize=7)
    return fig


def _parameter_rows(est: xr.Dataset):
    rows = []
    for v in est.data_vars:
        m = re.search(r"^(.*)_(bias|scale_factor|delay)$", v)
        if est[v].ndim != 0 or m is None:
            continue
        ch, kind = m.group(1), m.group(2)
        if kind == "scale_factor":
            unit, factor = "%", 100.0
        elif kind == "delay":
            unit, factor = "s", 1.0
        else:
            unit, factor = F.display_unit(est[v].attrs.get("units", ""))
        x = float(est[v].values)
        s = float(est[f"{v}_sigma"].values) if f"{v}_sigma" in est else np.nan
        rows.append([f"{ch} {kind.replace('_', ' ')}", unit, f"{x * factor:.4g}", f"{s * factor:.2g}",
                     f"{x / s:+.2f}" if s > 0 else "—"])
    return rows


def _residual_rows(est: xr.Dataset):
    rows, marks = [], []
    for v in est.data_vars:
        if not v.startswith("residual_"):
            continue
        ch = v[len("residual_"):]
        r = est[v].values.astype(float)
        ok = np.isfinite(r)
        sigma = float(est[v].attrs.get("sigma", np.nan))
        unit, factor = F.display_unit(est[v].attrs.get("units", ""))
        rms = float(np.sqrt(np.mean(r[ok] ** 2))) if ok.any() else np.nan
        z = rms / sigma if sigma > 0 else np.nan
        rows.append([ch, unit, str(int(ok.sum())), f"{sigma * factor:.3g}", f"{rms * factor:.3g}",
                     f"{z:.2f}" if np.isfinite(z) else "—"])
        marks.append(["", "", "", "", "", "bad" if np.isfinite(z) and (z > 2.0 or z < 0.14) else ""])
    return rows, marks


def estimate_document(est: xr.Dataset, est_path: Path, meas: xr.Dataset | None = None,
                      meas_path: Path | None = None) -> Document:
    """The report of an estimate (and, optionally, its measurement record) as a Document."""
    a = est.attrs
    t = est["time"].values
    of = str(a.get("title", "")).rpartition(" of: ")[2] or str(est_path)
    origin = time_origin(est)
    span = f"{t[-1] - t[0]:.6g} s" + (f" from {origin} + {t[0]:.6g} s" if origin else "")
    method = str(a.get("method", "?"))
    doc = Document(f"testbed estimate: {Path(str(est_path)).name}",
                   f"{F.method_label(method)}, {a.get('attitude', '?')} attitude model, of {of}; {span}, "
                   f"{est.sizes['time']} instants; fitted: {a.get('fitted_channels', '?')}.")
    first = Section("Summary", ident="summary")
    ok = bool(int(a.get("converged", 0)))
    message = str(a.get("message", ""))
    head, _, notes = message.partition("; note: ")
    if not ok:
        first.blocks.append(Banner(f"NOT CONVERGED or failed its verdict: {head}", "error"))
    if meas is not None:
        chans = [c for c in str(a.get("fitted_channels", "")).split() if c in meas.data_vars]
        summary = a.get("measurements_summary")
        if summary and not summaries_match(summary, record_summary(meas, chans)):
            first.blocks.append(Banner(
                f"{Path(str(meas_path)).name} IS NOT THE RECORD THIS ESTIMATE WAS MADE FROM: its fitted channels' "
                "count, mean and RMS differ from the estimate's measurements_summary; the measurements are not drawn",
                "error"))
            meas = None
    if notes or a.get("notes"):
        first.blocks.append(Banner("Notes of the verdict", "note", str(a.get("notes", notes))))
    if ok:
        first.blocks.append(Paragraph(f"The estimate converged and passed the verdict's checks: {head}."))
    rows = [["status", "converged" if ok else "not converged"],
            ["iterations", str(a.get("iterations", "—"))],
            ["final cost J'", f"{float(est['cost'].values[-1]):.8g}" if "cost" in est else "—"],
            ["2J'/m (reduced chi-square)", f"{float(a['reduced_chi2']):.3g}" if "reduced_chi2" in a else "—"],
            ["forcing", str(a.get("forcing_model", "gaussian (Eq. 9)"))],
            ["Earth model", f"{a.get('earth_model', '?')}, gravity {float(a.get('gravity', np.nan)):.6g} m s-2"],
            ["bias score", str(a.get("bias_score", "—"))],
            ["estimator wall time", f"{float(a.get('wall_time_s', np.nan)):.3g} s"]]
    for key, what in (("weakly_determined", "weakly determined"), ("unobserved_states", "not observed (left out)"),
                      ("heading_sigma_note", "heading sigma")):
        if a.get(key):
            rows.append([what, str(a[key])])
    if "heading_profile_sigma_deg" in a:
        rows.append(["heading profile sigma", f"{float(a['heading_profile_sigma_deg']):.3g} deg (Gauss-Newton "
                     f"{float(a.get('heading_gauss_newton_sigma_deg', np.nan)):.3g} deg)"])
    first.blocks.append(Table(["item", "value"], rows, "The estimate", ident="status", align="ll"))
    par = _parameter_rows(est)
    if par:
        first.blocks.append(Table(["parameter", "unit", "estimate", "1σ", "estimate / σ"], par,
                                  "Estimated constant instrument errors", ident="params", align="ll"))
    doc.sections.append(first)

    hist = Section("Estimated histories", ident="histories")
    qs = [q for q in HISTORY_QUANTITIES if all(v in est for v in (("wind_n", "wind_e") if q in ("wind_speed", "wind_from")
                                                                 else ("wind_d",) if q == "wind_up" else (q,)))]
    if qs:
        hist.blocks.append(FigureBlock(fig_estimate_histories(est, qs, meas), (
            "Estimates with their ±1σ band (the smoothed covariance; the heading's widened along its profile where "
            "the record has one)" + (", and the fitted measurements (dots, from " + Path(str(meas_path)).name +
                                     "; they include the instrument errors the estimate removes: the biases, scale "
                                     "factors and delays of the table above)" if meas is not None else "") + "."), ident="fig-histories"))
    if "h" in est:
        h, hs = est["h"].values, est["h_sigma"].values if "h_sigma" in est else np.full(t.shape, np.nan)
        sig = (f", 1σ {np.nanmedian(hs):.2g} m (median)" if np.isfinite(hs).any() else
               " (no per-instant sigmas: a lean estimate)")
        hist.blocks.append(Paragraph(f"Height above the origin's tangent plane (h): {np.nanmin(h):.0f} to "
                                     f"{np.nanmax(h):.0f} m{sig}."))
    if any(v.startswith("forcing_scale_") for v in est.data_vars):
        hist.blocks.append(FigureBlock(fig_forcing_scales(est), (
            "Where the forcing bursts: each interval's multiplier of the configured Q (Student-t forcing, EM); above "
            "1 the model lets the maneuver change faster there and the sigmas widen."), ident="fig-forcing"))
    doc.sections.append(hist)

    fit = Section("Fit", ident="fit")
    rr, rm = _residual_rows(est)
    if rr:
        fit.blocks.append(Table(["channel", "unit", "samples", "σ (stated)", "residual RMS", "RMS / σ"], rr,
                                "Residuals of the fitted channels (measured minus model)", rm, (
                                    "Highlighted: RMS / σ above 2 (the channel's sigma too small, or the model "
                                    "misses it) or below 0.14 (its sigma overstated)."), ident="residuals", align="ll"))
        chans = [r[0] for r in rr]
        fit.blocks.append(FigureBlock(F.fig_residuals({method: est}, chans), "Residual of every fitted channel, with "
                                      "its stated ±1σ.", ident="fig-residuals"))
    if "cost" in est:
        fit.blocks.append(FigureBlock(F.fig_cost({method: est}), "Cost J' per iteration.", ident="fig-cost"))
    doc.sections.append(fit)

    prov = Section("Provenance", ident="provenance")
    prov.blocks.append(Table(["item", "value"], [
        ["estimate file", str(Path(str(est_path)).resolve())],
        ["measurement file", str(Path(str(meas_path)).resolve()) if meas_path else "— (not given)"],
        ["estimated from", of],
        ["software", str(a.get("source", "—"))]], "Files", ident="prov-files", align="ll"))
    if a.get("config"):
        prov.blocks.append(Preformatted("Estimation settings", str(a["config"])))
    if message:
        prov.blocks.append(Preformatted("The estimate's message", message))
    doc.sections.append(prov)
    return doc


def build_estimate_report(est_path, measurements=None, output_dir=None) -> tuple[Path, Path]:
    """``<estimate name>_report.html`` and ``.pdf`` beside the estimate (or in ``output_dir``).

    Parameters
    ----------
    est_path : path
        An estimate file (``kind = estimate``) of one record (no ``run`` dimension).
    measurements : path, optional
        The measurement file it was made from: checked against the estimate's
        ``measurements_summary``, then drawn beside the fitted channels.
    output_dir : path, optional

    Returns
    -------
    (html_path, pdf_path)
    """
    est_path = Path(est_path)
    est = read_flight_data(est_path, kind="estimate")
    if "run" in est.dims:
        raise FlightDataError(f"{est_path}: an estimate of {est.sizes['run']} runs (dimension 'run'); expected one "
                              "record's (a sweep's report is `testbed report SWEEP_DIR`)")
    meas = None
    if measurements is not None:
        # a record estimate took (a hand-written one may have no kind) is a record here too
        meas = read_flight_data(measurements)
        if meas.attrs.get("kind", "measurements") != "measurements":
            raise FlightDataError(f"{measurements}: global attribute 'kind' is {meas.attrs['kind']!r}; expected "
                                  "'measurements' (or none: a hand-written record)")
    out = Path(output_dir) if output_dir is not None else est_path.parent
    out.mkdir(parents=True, exist_ok=True)
    doc = estimate_document(est, est_path, meas, Path(measurements) if measurements is not None else None)
    html_path = out / f"{est_path.stem}_report.html"
    with atomic_path(html_path) as tmp:
        Path(tmp).write_text(render_html(doc), encoding="utf-8")
    pdf_path = render_pdf(doc, out / f"{est_path.stem}_report.pdf")
    return html_path, pdf_path
