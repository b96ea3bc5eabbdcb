"""The report's figures, from datasets only (matplotlib, Agg), sized for an A4 text width.

Every function takes Datasets of the flight-data contract (SI) and returns a
``matplotlib.figure.Figure`` ``TEXT_WIDTH_IN`` wide, with labelled axes in report units
(kt, deg, m/s, km, s), a legend where more than one line is drawn, and constrained layout
so that no text overlaps (:func:`text_overlaps` checks that, for the tests).
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from testbed import frames  # noqa: E402
from testbed.metrics import QUANTITIES, error_series, quantity_si, sigma_name  # noqa: E402
from testbed.units import KNOT  # noqa: E402

from .document import TEXT_WIDTH_IN  # noqa: E402

__all__ = ["METHOD_STYLE", "method_label", "display_unit", "fig_ground_track", "fig_flight_histories",
           "fig_wind", "fig_example_histories", "fig_residuals", "fig_cost", "text_overlaps"]

DEG = np.pi / 180.0

#: Line colour and label of each method (others get a default).
METHOD_STYLE = {"smack": ("tab:blue", "SMACK"), "ekf-rts": ("tab:orange", "EKF-RTS")}
_TRUTH = dict(color="black", lw=1.1, label="true")

plt.rcParams.update({"font.size": 8, "axes.titlesize": 8.5, "axes.labelsize": 8, "legend.fontsize": 7,
                     "xtick.labelsize": 7, "ytick.labelsize": 7, "figure.dpi": 100})


def method_label(method: str) -> str:
    return METHOD_STYLE.get(method, (None, method))[1]


def _method_color(method: str, k: int) -> str:
    return METHOD_STYLE.get(method, (f"C{k + 2}", None))[0]


def display_unit(si_unit: str) -> tuple[str, float]:
    """(report unit, factor from SI) for a contract SI unit string."""
    return {"rad": ("deg", 1 / DEG), "rad s-1": ("deg/s", 1 / DEG), "m s-2": ("m/s²", 1.0),
            "m s-1": ("m/s", 1.0), "m": ("m", 1.0), "1": ("1", 1.0), "s": ("s", 1.0)}.get(si_unit, (si_unit, 1.0))


def _figure(height_in: float, nrows: int, ncols: int, **kw):
    fig, axes = plt.subplots(nrows, ncols, figsize=(TEXT_WIDTH_IN, height_in), layout="constrained",
                             squeeze=False, **kw)
    return fig, axes


def fig_ground_track(truth: xr.Dataset):
    """Ground track (east, north) from the radar site, with the site and start/end marked."""
    fig, ax = _figure(4.2, 1, 1)
    ax = ax[0, 0]
    n, e = truth["north"].values / 1e3, truth["east"].values / 1e3
    t = truth["time"].values
    ax.plot(e, n, color="tab:blue", lw=1.4, label="ground track")
    ax.plot(e[0], n[0], "o", color="tab:green", ms=6, label=f"start (t = {t[0]:.0f} s)")
    ax.plot(e[-1], n[-1], "s", color="tab:red", ms=6, label=f"end (t = {t[-1]:.0f} s)")
    ax.plot(0.0, 0.0, "^", color="black", ms=8, label="radar site (origin)")
    # time ticks every 30 s along the track
    step = max(1, int(round(30.0 / np.median(np.diff(t))))) if t.size > 1 else 1
    ax.plot(e[::step], n[::step], ".", color="tab:blue", ms=4, label="every 30 s")
    ax.set_xlabel("east of radar site [km]")
    ax.set_ylabel("north of radar site [km]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", framealpha=0.9)
    ax.set_title("Ground track (flat frame at the radar site)")
    return fig


def fig_flight_histories(truth: xr.Dataset):
    """Altitude (geodetic, else the height above the site's tangent plane), true airspeed,
    bank and heading against time."""
    fig, axes = _figure(6.0, 2, 2, sharex=True)
    t = truth["time"].values
    psi = np.unwrap(truth["psi"].values) / DEG
    psi = psi - 360.0 * np.round(psi[0] / 360.0)  # start on [-180, 180]: a north heading is 0, not 360
    panels = [
        ((truth["altitude"].values, "altitude (geodetic) [m]", "Altitude") if "altitude" in truth else
         (truth["h"].values, "height above the site's tangent plane [m]", "Height")),
        (truth["tas"].values / KNOT, "true airspeed [kt]", "True airspeed"),
        (truth["phi"].values / DEG, "bank (roll) angle [deg]", "Bank"),
        (psi, "heading (yaw) angle [deg]", "Heading (unwrapped)"),
    ]
    for ax, (y, lab, title) in zip(axes.flat, panels):
        ax.plot(t, y, color="black", lw=1.1)
        ax.set_ylabel(lab)
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    return fig


def fig_wind(truth: xr.Dataset):
    """The wind applied: horizontal magnitude, direction it blows from, vertical (up)."""
    fig, axes = _figure(5.2, 3, 1, sharex=True)
    t = truth["time"].values
    speed, frm = frames.wind_speed_direction(truth["wind_n"].values, truth["wind_e"].values, convention="from")
    frm = np.unwrap(frm) / DEG
    frm = frm - 360.0 * np.floor(frm[0] / 360.0)
    panels = [(speed / KNOT, "magnitude [kt]", "Horizontal wind magnitude"),
              (frm, "from [deg]", "Horizontal wind direction (blowing from, clockwise from north)"),
              (-truth["wind_d"].values, "up [m/s]", "Vertical wind (positive up)")]
    for ax, (y, lab, title) in zip(axes[:, 0], panels):
        ax.plot(t, y, color="black", lw=1.1)
        ax.set_ylabel(lab)
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    return fig


def quantity_display(ds: xr.Dataset, q: str):
    """(time, quantity ``q`` of a truth or estimate in report units, on a continuous branch for
    angles)."""
    label, unit, factor, wrapped = QUANTITIES[q]
    y = quantity_si(ds, q)
    if wrapped:
        y = np.unwrap(y)
    if q == "wind_from":
        # a compass direction from 0 to 360 deg, as the maneuver page draws it (not -102 for 258)
        y = y - 2.0 * np.pi * np.floor(y[0] / (2.0 * np.pi))
    return ds["time"].values, y * factor


def fig_example_histories(truth: xr.Dataset, estimates: dict, quantities, title: str, letter0: int = 0):
    """Estimated and true histories with +-1 sigma (left) and the error with +-1 sigma (right).

    estimates : {method: estimate Dataset}
    quantities : Table-2 quantity names (testbed.metrics.QUANTITIES keys)
    letter0 : index of the first panel letter (3 -> "d)"), for a figure continued

    The estimate is drawn on the truth's branch for wrapped angles (truth + wrapped error),
    so a heading through 180 deg does not jump.
    """
    quantities = list(quantities)
    fig, axes = _figure(1.75 * len(quantities) + 0.5, len(quantities), 2, sharex=True)
    for i, q in enumerate(quantities):
        label, unit, factor, wrapped = QUANTITIES[q]
        if q == "wind_from":
            label = "wind direction (from)"   # the paper's "wind horizontal heading" is where it blows from
        tt, ytrue = quantity_display(truth, q)
        axv, axe = axes[i]
        axv.plot(tt, ytrue, **_TRUTH)
        for k, (method, est) in enumerate(estimates.items()):
            color = _method_color(method, k)
            te = est["time"].values
            err = error_series(est, truth, q) * factor
            ref = np.interp(te, tt, ytrue)
            sig = est[sigma_name(q)].values * factor if sigma_name(q) in est else np.full(te.shape, np.nan)
            ls = "-" if k == 0 else "--"
            axv.plot(te, ref + err, color=color, lw=1.0, ls=ls, label=f"{method_label(method)} estimate")
            axv.fill_between(te, ref + err - sig, ref + err + sig, color=color, alpha=0.25, lw=0,
                             label=f"{method_label(method)} ±1σ")
            axe.plot(te, err, color=color, lw=1.0, ls=ls, label=f"{method_label(method)} error")
            axe.fill_between(te, -sig, sig, color=color, alpha=0.2, lw=0, label=f"{method_label(method)} ±1σ")
        axe.axhline(0.0, color="black", lw=0.6)
        axv.set_ylabel(f"{label} [{unit}]")
        axe.set_ylabel(f"error [{unit}]")
        axv.set_title(f"{chr(97 + letter0 + i)}) {label}: estimated and true")
        axe.set_title(f"{chr(97 + letter0 + i)}) {label}: estimate − true")
        for ax in (axv, axe):
            ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    # one legend above the panels, titled with the figure's title: inside an axes it would hide
    # data of some panel, and a suptitle beside an outside legend is placed under it
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncols=min(len(labels), 5), framealpha=0.9,
               title=title, title_fontproperties={"size": 9, "weight": "bold"})
    return fig


def fig_residuals(estimates: dict, channels, meas: xr.Dataset | None = None):
    """Residual (measured minus model) of every fitted channel, with the channel's +-1 sigma."""
    channels = list(channels)
    ncols = 3
    nrows = max(1, int(np.ceil(len(channels) / ncols)))
    fig, axes = _figure(1.45 * nrows + 0.6, nrows, ncols, sharex=True)
    handles = {}
    for j, ch in enumerate(channels):
        ax = axes.flat[j]
        unit, factor = "", 1.0
        sigma = np.nan
        for k, (method, est) in enumerate(estimates.items()):
            v = f"residual_{ch}"
            if v not in est:
                continue
            unit, factor = display_unit(est[v].attrs.get("units", ""))
            sigma = float(est[v].attrs.get("sigma", np.nan))
            r = est[v].values * factor
            ok = np.isfinite(r)
            (h,) = ax.plot(est["time"].values[ok], r[ok], ".", ms=2.2 if k == 0 else 1.6,
                           color=_method_color(method, k), label=method_label(method))
            handles.setdefault(method_label(method), h)
        if np.isfinite(sigma):
            for s in (-1, 1):
                hs = ax.axhline(s * sigma * factor, color="black", lw=0.7, ls=":")
            handles.setdefault("±1σ of the channel", hs)
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_title(ch)
        ax.set_ylabel(f"{ch} [{unit}]")
        ax.grid(True, alpha=0.3)
    for j in range(len(channels), nrows * ncols):
        axes.flat[j].set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    for j in range(len(channels)):  # a bottom label wherever the panel below is missing
        if j + ncols >= len(channels):
            axes.flat[j].set_xlabel("time [s]")
            axes.flat[j].xaxis.set_tick_params(labelbottom=True)
    if handles:
        fig.legend(list(handles.values()), list(handles.keys()), loc="outside upper center", ncols=len(handles),
                   markerscale=3)
    return fig


def fig_cost(estimates: dict):
    """Cost J' of the nominal solution per iteration, per method (log scale)."""
    fig, axes = _figure(2.6, 1, 1)
    ax = axes[0, 0]
    drawn = 0
    for k, (method, est) in enumerate(estimates.items()):
        if "cost" not in est:
            continue
        c = est["cost"].values
        it = est["iteration"].values if "iteration" in est.coords else np.arange(c.size)
        ok = np.isfinite(c) & (c > 0)
        ax.semilogy(it[ok], c[ok], "o-", ms=3, color=_method_color(method, k), label=method_label(method))
        drawn += 1
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost J' (log scale) [1]")
    ax.set_title("Cost per iteration")
    ax.grid(True, which="both", alpha=0.3)
    if drawn:
        ax.legend(loc="best")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    return fig


def text_overlaps(fig) -> list[tuple[str, str]]:
    """Pairs of texts drawn on ``fig`` whose bounding boxes overlap.

    Only the texts a draw actually renders count (matplotlib keeps spare tick labels that
    are never drawn); the boxes are shrunk by a few percent so that touching is not overlap.
    """
    import matplotlib.text as mtext

    drawn = []
    original = mtext.Text.draw

    def recording_draw(self, renderer):
        original(self, renderer)
        if self.get_visible() and self.get_text().strip():
            drawn.append(self)

    mtext.Text.draw = recording_draw
    try:
        fig.canvas.draw()
    finally:
        mtext.Text.draw = original
    renderer = fig.canvas.get_renderer()
    boxes = []
    for t in drawn:
        bb = t.get_window_extent(renderer)
        if bb.width > 0 and bb.height > 0:
            boxes.append((t, bb.shrunk(0.96, 0.85)))
    out = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            (a, ba), (b, bb) = boxes[i], boxes[j]
            if ba.overlaps(bb):
                out.append((a.get_text(), b.get_text()))
    return out
