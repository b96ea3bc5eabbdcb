"""The report of a run directory (``testbed run``), built from its files alone.

Reads ``truth.nc``, ``measurements/example{N}.nc``, ``estimates/example{N}_{method}.nc`` and
``run.json`` (the manifest; optional -- without it the files found are reported, with the
convergence flags the estimate files carry). Never flies, senses or estimates.
"""
from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from testbed.errors import FlightDataError
from testbed.io import read_flight_data, record_summary, summaries_match
from testbed.io.atomic import atomic_path
from testbed.metrics import PAPER_TABLE2, QUANTITIES, TABLE2_ROWS, TIME_COVER_TOLERANCE_S, table2, time_origin

from . import figures as F
from .document import (Banner, Document, FigureBlock, Heading, Paragraph, Preformatted, Section, Table,
                       render_html, render_pdf)

__all__ = ["EstimateEntry", "RunFiles", "load_run", "run_document", "build_run_report", "differs",
           "FAILED_STATUSES"]

MANIFEST = "run.json"
#: The estimation methods in the order a report shows them (testbed.estimation.api.METHODS;
#: the report does not import the estimator).
METHOD_ORDER = ("smack", "ekf-rts", "iekf-rts")
#: Estimate statuses that put a banner on the first page.
FAILED_STATUSES = ("not converged", "error")


@dataclass
class EstimateEntry:
    example: int
    method: str
    status: str  # converged | not converged | error | unavailable | missing | inconsistent | unreadable
    message: str
    iterations: object
    wall_time_s: float | None
    dataset: xr.Dataset | None
    #: how the file differs from what the manifest says of it ("" where it does not)
    mismatch: str = ""


@dataclass
class RunFiles:
    run_dir: Path
    manifest: dict
    truth: xr.Dataset
    measurements: dict  # example -> Dataset
    estimates: dict  # (example, method) -> EstimateEntry

    @property
    def examples(self) -> list:
        return sorted(set(self.measurements) | {k[0] for k in self.estimates})

    @property
    def methods(self) -> list:
        """The manifest's methods, then any other found, SMACK before the comparison methods
        (without a manifest the files' alphabetical order had put EKF-RTS first, and the
        comparison column read "SMACK vs EKF-RTS")."""
        ms = list(self.manifest.get("methods", []))
        found = sorted({m for _, m in self.estimates if m not in ms},
                       key=lambda m: (METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER), m))
        return ms + found

    def available(self, example: int) -> dict:
        """{method: estimate Dataset} of one example, methods in manifest order."""
        return {m: self.estimates[(example, m)].dataset for m in self.methods
                if (example, m) in self.estimates and self.estimates[(example, m)].dataset is not None}


def load_run(run_dir) -> RunFiles:
    """Read every file of a run directory (see ``docs/report.md`` for the layout)."""
    run_dir = Path(run_dir)
    truth_path = run_dir / "truth.nc"
    man_path = run_dir / MANIFEST
    if man_path.is_file():
        try:
            manifest = json.loads(man_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise FlightDataError(f"{man_path}: not valid JSON ({exc}); expected the run manifest") from exc
    else:
        manifest = {}
    if "truth" in manifest and manifest["truth"] is None:
        # a truth.nc there is an earlier run's: the report follows the manifest
        err = manifest.get("error") or {}
        how = (f"failed at stage {err.get('stage')!r}: {err.get('message')}" if manifest.get("status") == "failed"
               else f"stopped ({manifest.get('status')!r}) before its truth file was written")
        raise FlightDataError(f"{man_path}: the run `{manifest.get('command_line', '?')}` {how}; it finished "
                              "no stage to report (run the command again)")
    if not truth_path.is_file():
        raise FlightDataError(f"{truth_path}: missing: expected the truth file of a run directory "
                              "(made by `testbed run`)")
    truth = read_flight_data(truth_path, kind="truth")
    measurements = {}
    wanted = manifest.get("examples")
    if manifest and "measurements" in manifest:
        # the files this run wrote, as its manifest names them (an earlier run's are ignored); a
        # listed file that is gone is left out, and the report's first page says so
        listed = manifest["measurements"]
        if not isinstance(listed, dict) or not all(isinstance(e, dict) and isinstance(e.get("file"), str)
                                                   and str(k).isdigit() for k, e in listed.items()):
            raise FlightDataError(f"{man_path}: measurements: expected {{example number: {{\"file\": path, ...}}}} "
                                  "as `testbed run` writes it")
        for key, e in listed.items():
            p = run_dir / e["file"]
            if p.is_file() and (not wanted or int(key) in wanted):
                measurements[int(key)] = read_flight_data(p, kind="measurements")
    else:
        # no list of files: the files by their names, of the manifest's examples if it has any
        for p in sorted((run_dir / "measurements").glob("example*.nc")):
            m = re.fullmatch(r"example(\d+)\.nc", p.name)
            if m and (not wanted or int(m.group(1)) in wanted):
                measurements[int(m.group(1))] = read_flight_data(p, kind="measurements")
    estimates = {}
    if manifest and "estimates" in manifest:
        for e in manifest["estimates"].values():
            n, method = int(e["example"]), e["method"]
            entry = EstimateEntry(n, method, e["status"], e.get("message", ""), e.get("iterations"),
                                  e.get("wall_time_s"), None)
            if e.get("file"):
                p = run_dir / e["file"]
                if p.is_file():
                    entry = _from_file(p, n, method, measurements.get(n), entry, truth)
                else:
                    entry.status, entry.message = "missing", f"{p} is missing"
                    entry.iterations = entry.wall_time_s = None
            estimates[(n, method)] = entry
    else:
        for p in sorted((run_dir / "estimates").glob("example*_*.nc")):
            m = re.fullmatch(r"example(\d+)_(.+)\.nc", p.name)
            if not m:
                continue
            n, method = int(m.group(1)), m.group(2)
            estimates[(n, method)] = _from_file(p, n, method, measurements.get(n), None, truth)
    return RunFiles(run_dir, manifest, truth, measurements, estimates)


#: Estimate instants and the record's may differ by this much (rounding of a time axis). [s]
SPAN_TOLERANCE_S = TIME_COVER_TOLERANCE_S


def _from_file(path: Path, example: int, method: str, meas, listed, truth=None) -> "EstimateEntry":
    """The entry of an estimate file, checked against where it sits: its own ``example`` and
    ``method`` attributes must be those of its name (or manifest entry), and its time span the
    span of the run's measurement file of that example (a helper's copy of another flight's,
    or another example's, estimate was scored without a word). Status, iterations and wall
    time are the file's; where the manifest (``listed``) says otherwise the message says so."""
    try:
        ds = read_flight_data(path, kind="estimate")
    except FlightDataError as exc:
        # one bad file is that estimate's problem, not the whole report's (it aborted, exit 2)
        return EstimateEntry(example, method, "unreadable", f"{exc}; it is not scored", None, None, None)
    problems = []
    of = str(ds.attrs.get("title", "")).rpartition(" of: ")[2]
    expected = meas.encoding.get("source") if meas is not None else None
    if of.endswith(".nc") and expected and Path(of).name != Path(str(expected)).name:
        # the estimate names the record it was made from (another flight's, same example and span,
        # was scored against this truth: airspeed 29.8 kt off, "converged")
        problems.append(f"it is the estimate of {Path(of).name}, not of this run's {Path(str(expected)).name}")
    for key, want in (("example", example), ("method", method)):
        got = ds.attrs.get(key)
        if got is not None and str(got) != str(want):
            problems.append(f"its {key} attribute is {str(got)!r}, not {str(want)!r}")
    summary = ds.attrs.get("measurements_summary")
    if summary and meas is not None:
        chans = [c for c in str(ds.attrs.get("fitted_channels", "")).split() if c in meas.data_vars]
        if not summaries_match(summary, record_summary(meas, chans)):
            # the record it was made from is not this run's (another flight's estimate with the
            # same example, method, span and file name was scored: tas 32.7 kt off)
            problems.append(f"its measurements_summary (the record it was made from) is not that of this run's "
                            f"measurements of example {example}")
    if truth is not None:
        e_origin, t_origin = time_origin(ds), time_origin(truth)     # the metrics' own clocks
        if bool(e_origin) != bool(t_origin):
            # one clock absolute and the other not: the metrics cannot put them on one clock
            problems.append(f"its time counts from {e_origin} and the truth's from its own start" if e_origin else
                            f"its time counts from its own start and the truth's from {t_origin}")
    if meas is not None and ds.sizes.get("time") and meas.sizes.get("time"):
        te, tm = ds["time"].values, meas["time"].values
        if abs(float(te[0]) - float(tm[0])) > SPAN_TOLERANCE_S or abs(float(te[-1]) - float(tm[-1])) > SPAN_TOLERANCE_S:
            problems.append(f"it spans {float(te[0]):.6g}-{float(te[-1]):.6g} s and the run's measurements of "
                            f"example {example} {float(tm[0]):.6g}-{float(tm[-1]):.6g} s")
    if problems:
        return EstimateEntry(example, method, "inconsistent",
                             f"{path} does not belong here: {'; '.join(problems)} (an estimate of another record "
                             "or example); it is not scored", None, None, None)
    ok = bool(int(ds.attrs.get("converged", 0)))
    status = "converged" if ok else "not converged"
    iterations, wall = ds.attrs.get("iterations"), ds.attrs.get("wall_time_s")
    message = str(ds.attrs.get("message", ""))
    mismatch = ""
    if listed is not None:
        message = listed.message
        scalar = np.ndim(iterations) == 0 and isinstance(listed.iterations, (int, np.integer))
        if listed.status in ("converged", "not converged") and (
                listed.status != status or (scalar and iterations is not None
                                            and int(iterations) != int(listed.iterations))):
            mismatch = (f"{path.name} is not the file {MANIFEST} describes ({listed.status}, {listed.iterations} "
                        f"iterations there; {status}, {iterations} in the file: rewritten after the run?); the "
                        "report follows the file")
            message = f"{mismatch}; its message: {ds.attrs.get('message', '')}"
    return EstimateEntry(example, method, status, message, iterations, wall, ds, mismatch)


# -- comparisons --------------------------------------------------------------------------
def differs(value: tuple, reference: tuple) -> bool:
    """Whether an error statistic (mean, dev) differs from a reference (mean, dev).

    It differs when the means are further apart than the reference's deviation, or when the
    deviations differ by more than a factor of 2 either way: the scatter of a 180-sample
    record's statistics under a different noise draw is well inside both (the standard error
    of a mean is dev / sqrt(N_eff) and of a deviation about dev / sqrt(2 N_eff)).
    """
    m, d = value
    mr, dr = reference
    if not all(np.isfinite([m, d, mr, dr])):
        return True
    if abs(m - mr) > max(dr, 1e-12):
        return True
    return not (0.5 * dr <= d <= 2.0 * dr)


def _md(v) -> str:
    return "—" if v is None else f"{v[0]:.3f} ({v[1]:.3f})"


def _fmt_time(s) -> str:
    return "—" if s is None else f"{float(s):.2f} s"


def _quantities_in(est: xr.Dataset, names) -> list:
    need = {"wind_speed": ("wind_n", "wind_e"), "wind_from": ("wind_n", "wind_e"), "wind_up": ("wind_d",)}
    return [q for q in names if all(v in est for v in need.get(q, (q,)))]


def _table2(rf: RunFiles) -> tuple[Table, dict]:
    """Table 2 of this run beside the paper's; {(example, method): {quantity: (mean, dev)}}."""
    stats = {}
    for n in rf.examples:
        if n not in TABLE2_ROWS:
            continue
        for m, est in rf.available(n).items():
            qs = _quantities_in(est, TABLE2_ROWS[n])
            stats[(n, m)] = (table2(est, rf.truth, n) if len(qs) == len(TABLE2_ROWS[n])
                             else {q: table2_one(est, rf.truth, q) for q in qs})
    methods = rf.methods
    header = ["example", "estimated variable", "paper"] + [f"{F.method_label(m)} (this run)" for m in methods]
    pair = len(methods) >= 2
    if pair:
        header.append(f"{F.method_label(methods[1])} vs {F.method_label(methods[0])}")
    rows, marks = [], []
    for n in rf.examples:
        for q in TABLE2_ROWS.get(n, ()):
            label, unit, _, _ = QUANTITIES[q]
            paper = PAPER_TABLE2.get(q, {}).get(n)
            row = [str(n), f"{label}, {unit}", _md(paper)]
            mk = ["", "", ""]
            for m in methods:
                v = stats.get((n, m), {}).get(q)
                st = rf.estimates.get((n, m))
                if v is None:
                    row.append("unavailable" if st is not None and st.status == "unavailable" else
                               ("failed" if st is not None and st.status in FAILED_STATUSES else "—"))
                    mk.append("muted")
                else:
                    row.append(_md(v) + ("" if st is None or st.status == "converged" else " *"))
                    mk.append("diff" if paper is not None and differs(v, paper) else "")
                    if st is not None and st.status != "converged":
                        mk[-1] = "bad"
            if pair:
                a = stats.get((n, methods[0]), {}).get(q)
                b = stats.get((n, methods[1]), {}).get(q)
                if a is None or b is None:
                    row.append("—")
                    mk.append("muted")
                else:
                    row.append(f"Δmean {b[0] - a[0]:+.3f}, dev ×{b[1] / a[1]:.2f}" if a[1] > 0 else
                               f"Δmean {b[0] - a[0]:+.3f}")
                    mk.append("diff" if differs(b, a) else "")
            rows.append(row)
            marks.append(mk)
    notes = ("Error between estimated and true time histories over the record: mean (standard deviation), in "
             "the paper's units. Highlighted: this run differs from the paper (or, in the last column, the "
             "second method from the first) -- the means are further apart than the reference's deviation, or "
             "the deviations differ by more than a factor of 2. * marks an estimate that did not converge "
             "(red). The paper's numbers come from its own simulation and noise, so differences of the order "
             "of its deviations are expected.")
    return Table(header, rows, "Table 2: estimation errors, this run beside Bach & Wingrove (1985)", marks, notes,
                 ident="table2", align="ll"), stats


def table2_one(est, truth, q):
    """(mean, dev) of one Table-2 quantity's error (when an estimate lacks another's states)."""
    from testbed.metrics import error_series

    d = error_series(est, truth, q) * QUANTITIES[q][2]
    d = d[np.isfinite(d)]
    return (float(np.mean(d)), float(np.std(d))) if d.size else (np.nan, np.nan)


def _param_table(rf: RunFiles, n: int) -> Table | None:
    """Estimated constant instrument errors beside the applied ones."""
    meas = rf.measurements.get(n)
    ests = rf.available(n)
    names = []
    for est in ests.values():
        for v in est.data_vars:
            if est[v].ndim == 0 and not v.endswith("_sigma") and re.search(r"_(bias|scale_factor|delay)$", v):
                if v not in names:
                    names.append(v)
    applied_only = []
    if meas is not None:
        for ch in meas.data_vars:
            a = meas[ch].attrs
            for kind, key in (("bias", "sensor_bias"), ("scale_factor", "sensor_scale_factor"),
                              ("delay", "sensor_delay")):
                val = a.get(key)
                if val is not None and np.isfinite(float(val)) and float(val) != 0.0 and f"{ch}_{kind}" not in names:
                    applied_only.append(f"{ch}_{kind}")
    if not names and not applied_only:
        return None
    methods = list(ests)
    header = ["parameter", "unit", "applied"] + [f"{F.method_label(m)} estimate ± 1σ" for m in methods] + \
             [f"{F.method_label(m)} error / σ" for m in methods]
    rows, marks = [], []
    for v in names + applied_only:
        kind = "scale_factor" if v.endswith("_scale_factor") else v.rsplit("_", 1)[1]
        ch = v[: -len(kind) - 1]
        if kind == "scale_factor":
            unit, factor = "%", 100.0
        elif kind == "delay":
            unit, factor = "s", 1.0
        else:
            si = meas[ch].attrs.get("units", "") if meas is not None and ch in meas else ""
            if not si:
                si = next((e[v].attrs.get("units", "") for e in ests.values() if v in e), "")
            unit, factor = F.display_unit(si)
        key = {"bias": "sensor_bias", "scale_factor": "sensor_scale_factor", "delay": "sensor_delay"}[kind]
        applied = float(meas[ch].attrs.get(key, 0.0)) if meas is not None and ch in meas else np.nan
        row = [f"{ch} {kind.replace('_', ' ')}", unit, f"{applied * factor:.4g}" if np.isfinite(applied) else "—"]
        mk = ["", "", ""]
        zs = []
        for m in methods:
            e = ests[m]
            if v in e:
                x, s = float(e[v].values), float(e[f"{v}_sigma"].values) if f"{v}_sigma" in e else np.nan
                row.append(f"{x * factor:.4g} ± {s * factor:.2g}")
                mk.append("")
                zs.append((x - applied) / s if s > 0 and np.isfinite(applied) else np.nan)
            else:
                row.append("not estimated")
                mk.append("muted")
                zs.append(None)
        for z in zs:
            if z is None:
                row.append("—")
                mk.append("muted")
            else:
                row.append(f"{z:+.2f}" if np.isfinite(z) else "—")
                mk.append("diff" if np.isfinite(z) and abs(z) > 3 else "")
        rows.append(row)
        marks.append(mk)
    notes = ("Applied: the truth of the sensor errors recorded in the measurement file (measured = (1 + s) "
             "true(t - delay) + bias + noise). Highlighted: the estimate is more than 3σ from the applied value. "
             "'not estimated': an applied error the example's model does not estimate.")
    return Table(header, rows, f"Example {n}: constant instrument errors, applied and estimated", marks, notes,
                 ident=f"params{n}", align="ll")


def _residual_table(rf: RunFiles, n: int, channels) -> Table:
    ests = rf.available(n)
    header = ["channel", "unit", "σ (measurement)"] + [f"{F.method_label(m)} RMS" for m in ests] + \
             [f"{F.method_label(m)} RMS/σ" for m in ests]
    rows, marks = [], []
    for ch in channels:
        unit, factor, sigma = "", 1.0, np.nan
        rms = []
        for est in ests.values():
            v = f"residual_{ch}"
            if v in est:
                unit, factor = F.display_unit(est[v].attrs.get("units", ""))
                sigma = float(est[v].attrs.get("sigma", np.nan))
                r = est[v].values
                r = r[np.isfinite(r)]
                rms.append(float(np.sqrt(np.mean(r ** 2))) if r.size else np.nan)
            else:
                rms.append(np.nan)
        row = [ch, unit, f"{sigma * factor:.3g}"] + [f"{x * factor:.3g}" if np.isfinite(x) else "—" for x in rms]
        mk = ["", "", ""] + ["" for _ in rms]
        for x in rms:
            ratio = x / sigma if np.isfinite(x) and sigma > 0 else np.nan
            row.append(f"{ratio:.2f}" if np.isfinite(ratio) else "—")
            mk.append("diff" if np.isfinite(ratio) and not 0.5 <= ratio <= 2.0 else "")
        rows.append(row)
        marks.append(mk)
    notes = ("RMS over the samples; RMS/σ near 1 means the fit leaves what the noise explains. Highlighted: "
             "RMS/σ outside [0.5, 2].")
    return Table(header, rows, f"Example {n}: residuals (measured minus model) per channel", marks, notes,
                 ident=f"resid{n}", align="ll")


def _status_rows(rf: RunFiles):
    rows, marks = [], []
    for n in rf.examples:
        for m in rf.methods:
            e = rf.estimates.get((n, m))
            if e is None:
                continue
            cost = "—"
            if e.dataset is not None and "cost" in e.dataset:
                c = e.dataset["cost"].values
                c = c[np.isfinite(c)]
                cost = f"{c[-1]:.5g}" if c.size else "—"
            rows.append([str(n), F.method_label(m), e.status, str(e.iterations if e.iterations is not None else "—"),
                         cost, _fmt_time(e.wall_time_s)])
            marks.append(["", "", {"converged": "ok", "unavailable": "muted"}.get(e.status, "bad"), "", "", ""])
    return rows, marks


def _banners(rf: RunFiles) -> list:
    out = []
    status = rf.manifest.get("status")
    if rf.manifest and status == "failed":
        err = rf.manifest.get("error") or {}
        out.append(Banner(f"FAILED RUN: the run stopped at stage '{err.get('stage')}' with an error: "
                          f"{err.get('message')}; this report shows the stages that finished.", "error"))
    elif rf.manifest and status != "complete":
        out.append(Banner(f"INCOMPLETE RUN: the manifest says '{status}' -- the run was interrupted; this report "
                          "shows the stages that finished.", "error"))
    if not rf.manifest:
        out.append(Banner(f"NO MANIFEST: {rf.run_dir / MANIFEST} is missing; this report shows the files found, "
                          "by their names and attributes, without the run's command, seed or times.", "error"))
    bad = [e for e in rf.estimates.values() if e.status in FAILED_STATUSES + ("missing", "inconsistent", "unreadable")]
    for e in bad:
        what = {"not converged": "DID NOT CONVERGE", "error": "FAILED", "missing": "IS MISSING",
                "inconsistent": "IS NOT THIS RUN'S", "unreadable": "CANNOT BE READ"}[e.status]
        why, notes = _split_notes(_why(e))
        out.append(Banner(f"Example {e.example}, {F.method_label(e.method)}: the estimate {what}"
                          + (f" (after {e.iterations} iterations)" if e.status == "not converged" else "")
                          + f": {why}", "error", f"Notes: {notes}" if notes else ""))
    for e in rf.estimates.values():
        if e.mismatch and e.status not in FAILED_STATUSES:
            out.append(Banner(f"Example {e.example}, {F.method_label(e.method)}: {e.mismatch}.", "error"))
    if rf.manifest.get("examples"):
        missing = [n for n in rf.manifest["examples"] if n not in rf.measurements]
        if missing:
            files = ", ".join(str(rf.run_dir / (rf.manifest.get("measurements", {}).get(str(n), {}).get("file")
                                                or f"measurements/example{n}.nc")) for n in missing)
            out.append(Banner(f"No measurement file for example(s) {', '.join(map(str, missing))}: {files} "
                              "missing.", "error"))
    unavailable = sorted({e.method for e in rf.estimates.values() if e.status == "unavailable"})
    for m in unavailable:
        msg = next(e.message for e in rf.estimates.values() if e.method == m and e.status == "unavailable")
        out.append(Banner(f"Method {F.method_label(m)} was not available in this installation: {msg}. Its columns "
                          "are empty.", "note"))
    return out


def _weak_heading_notes(rf: RunFiles) -> str:
    """A sentence per estimate whose heading the data determine only weakly (its file holds
    the heading profile's sigma): a yaw error of many Gauss-Newton sigmas, with a small
    deviation over the record, read as a wrong answer without it (example 2: -23 deg against
    a 1-sigma of 14 deg)."""
    parts = []
    for (n, m), e in sorted(rf.estimates.items()):
        ds = e.dataset
        if ds is None or "heading_profile_sigma_deg" not in ds.attrs:
            continue
        prof = float(ds.attrs["heading_profile_sigma_deg"])
        gn = ds.attrs.get("heading_gauss_newton_sigma_deg")
        parts.append(f"Example {n}, {F.method_label(m)}: the data determine the heading only through the wind's "
                     f"variation; its 1-sigma is {prof:.1f} deg (profile likelihood"
                     + (f"; Gauss-Newton's {float(gn):.1f} deg" if gn is not None else "")
                     + "), so a yaw error of that size is within it; the small deviation in Table 2 is that of "
                       "an offset nearly constant over the record.")
    return " ".join(parts)


def _split_notes(msg: str) -> tuple[str, str]:
    """``(verdict, notes)`` of an estimate's message: the estimator appends its notes after
    ``"; note: "`` (:func:`testbed.estimation.api.verdict`); a multi-run record's messages,
    joined by ``" | "``, are split run by run (a later run's verdict stays in the headline)."""
    heads, notes = [], []
    for part in str(msg).split(" | "):          # a multi-run record's messages, run by run
        head, sep, note = part.partition("; note: ")
        heads.append(head)
        if sep:
            notes.append(note)
    return " | ".join(heads), " | ".join(notes)


def _why(e: EstimateEntry) -> str:
    """The entry's message without a leading repetition of its status."""
    msg = str(e.message).strip()
    for prefix in (e.status + ":", e.status.upper() + ":"):
        if msg.lower().startswith(prefix.lower()):
            msg = msg[len(prefix):].strip()
    return msg


def _example_text(n: int, meas, ests: dict) -> str:
    est = next(iter(ests.values()), None)
    parts = []
    if meas is not None and meas.attrs.get("sensors_description"):
        parts.append(str(meas.attrs["sensors_description"]).rstrip(".") + ".")
    if est is not None:
        parts.append(f"Fitted channels: {est.attrs.get('fitted_channels', '?')}.")
        try:
            cfg = tomllib.loads(str(est.attrs.get("config", "")))
        except tomllib.TOMLDecodeError:
            cfg = {}
        known = cfg.get("channels", {}).get("known_inputs", [])
        if known:
            parts.append(f"Known inputs: {' '.join(known)}.")
        params = cfg.get("parameters", {})
        pl = [f"{k.replace('_', ' ')} of {', '.join(v)}" for k, v in params.items() if v]
        if pl:
            parts.append(f"Also estimated: {'; '.join(pl)}.")
        if est.attrs.get("unobserved_states"):
            parts.append(f"States the data do not determine (dropped): {est.attrs['unobserved_states']}.")
        if est.attrs.get("weakly_determined"):
            parts.append(f"Weakly determined: {est.attrs['weakly_determined']}.")
    parts.append(f"Table 2 quantities: {', '.join(QUANTITIES[q][0] for q in TABLE2_ROWS.get(n, ()))}.")
    return " ".join(p for p in parts if p)


def _example_section(rf: RunFiles, n: int) -> Section:
    sec = Section(f"Example {n}", ident=f"example{n}")
    meas = rf.measurements.get(n)
    ests = rf.available(n)
    sec.blocks.append(Paragraph(_example_text(n, meas, ests)))
    for m in rf.methods:
        e = rf.estimates.get((n, m))
        if e is not None and e.status != "converged":
            sec.blocks.append(Banner(f"{F.method_label(m)}: {e.status}: {_why(e)}",
                                     "note" if e.status == "unavailable" else "error"))
        elif e is not None and e.dataset is not None and e.dataset.attrs.get("notes"):
            # what the verdict noted without failing it (a local misfit, a flat Earth taken)
            sec.blocks.append(Banner(f"{F.method_label(m)}: note: {e.dataset.attrs['notes']}", "note"))
    if not ests:
        sec.blocks.append(Paragraph("No estimate of this example to show."))
        return sec
    quantities = _quantities_in(next(iter(ests.values())), TABLE2_ROWS.get(n, ()))
    for k in range(0, len(quantities), 3):
        qs = quantities[k:k + 3]
        names = ", ".join(QUANTITIES[q][0] for q in qs)
        fig = F.fig_example_histories(rf.truth, ests, qs, f"Example {n}: estimated and true {names}",
                                      letter0=k)
        sec.blocks.append(FigureBlock(fig, f"Example {n}: estimated (±1σ band from the smoothed covariance) and "
                                           f"true {names} (left), and the estimation error with the same band "
                                           f"(right); like the paper's Figs. 1-5.", ident=f"fig-ex{n}-hist{k // 3}"))
    channels = []
    for est in ests.values():
        for v in est.data_vars:
            if v.startswith("residual_") and v[9:] not in channels:
                channels.append(v[9:])
    if channels:
        sec.blocks.append(Heading("Residuals", 3))
        sec.blocks.append(FigureBlock(F.fig_residuals(ests, channels, meas),
                                      f"Example {n}: residuals (measured minus model) of every fitted channel, "
                                      "with the channel's ±1σ noise (dotted).", ident=f"fig-ex{n}-resid"))
        sec.blocks.append(_residual_table(rf, n, channels))
    pt = _param_table(rf, n)
    if pt is not None:
        sec.blocks.append(Heading("Instrument errors", 3))
        sec.blocks.append(pt)
    sec.blocks.append(Heading("Convergence", 3))
    sec.blocks.append(FigureBlock(F.fig_cost(ests), f"Example {n}: cost J' of the nominal solution per iteration.",
                                  ident=f"fig-ex{n}-cost"))
    return sec


def _provenance(rf: RunFiles) -> Section:
    sec = Section("Provenance", ident="provenance")
    man, truth = rf.manifest, rf.truth
    rows = [["run directory", str(rf.run_dir)],
            ["command line", str(man.get("command_line", "—"))],
            ["started / finished (UTC)", f"{man.get('started', '—')} / {man.get('finished', '—')}"],
            ["maneuver", str(man.get("maneuver", truth.attrs.get("maneuver", "—")))],
            ["maneuver file", str(man.get("maneuver_source", "—"))],
            ["maneuver sha256", str(truth.attrs.get("maneuver_sha256", "—"))],
            ["aircraft", str(truth.attrs.get("aircraft", "—"))],
            ["truth source", str(truth.attrs.get("source", "—"))],
            ["sensor seed", str(man.get("seed", "—"))]]
    for n, meas in sorted(rf.measurements.items()):
        rows.append([f"example {n} sensors", f"{meas.attrs.get('sensors', '?')} (seed {meas.attrs.get('seed', '?')})"])
    if man.get("max_iterations_override") is not None:
        rows.append(["iteration limit override", str(man["max_iterations_override"])])
    sec.blocks.append(Table(["item", "value"], rows, "Run", ident="prov-run", align="ll"))
    versions = dict(man.get("versions", {}))
    for key, name in (("jsbsim_version", "jsbsim (truth)"), ("testbed_version", "testbed (truth)")):
        if key in truth.attrs:
            versions.setdefault(name, str(truth.attrs[key]))
    if versions:
        sec.blocks.append(Table(["software", "version"], [[k, str(v)] for k, v in versions.items()],
                                "Software versions", ident="prov-versions", align="ll"))
    times = [["flight (JSBSim)", _fmt_time(truth.attrs.get("wall_time_s"))]]
    for s in man.get("stages", []):
        times.append([f"stage: {s['stage']}", _fmt_time(s.get("wall_time_s"))])
    for e in rf.estimates.values():
        if e.dataset is not None and "wall_time_s" in e.dataset.attrs:
            times.append([f"estimator: example {e.example} {F.method_label(e.method)}",
                          _fmt_time(e.dataset.attrs["wall_time_s"])])
    if man.get("wall_time_s") is not None:
        times.append(["whole run", _fmt_time(man["wall_time_s"])])
    sec.blocks.append(Table(["what", "wall time"], times, "Wall times", ident="prov-times"))
    if truth.attrs.get("maneuver_text"):
        sec.blocks.append(Preformatted("Maneuver file", str(truth.attrs["maneuver_text"])))
    for n, meas in sorted(rf.measurements.items()):
        if meas.attrs.get("sensors_config"):
            sec.blocks.append(Preformatted(f"Sensor settings, example {n} ({meas.attrs.get('sensors', '')})",
                                           str(meas.attrs["sensors_config"])))
    for (n, m), e in sorted(rf.estimates.items()):
        if e.dataset is not None and e.dataset.attrs.get("config"):
            sec.blocks.append(Preformatted(f"Estimation settings, example {n}, {F.method_label(m)}",
                                           str(e.dataset.attrs["config"])))
    return sec


def run_document(rf: RunFiles) -> Document:
    """The report of a run as a :class:`~testbed.report.document.Document`."""
    truth, man = rf.truth, rf.manifest
    name = man.get("maneuver", truth.attrs.get("maneuver", rf.run_dir.name))
    aircraft = truth.attrs.get("aircraft", "")
    t = truth["time"].values
    doc = Document(f"testbed run: {name}" + (f" ({aircraft})" if aircraft else ""),
                   f"{truth.attrs.get('title', '')} -- {t[-1] - t[0]:.0f} s of flight; sensor seed "
                   f"{man.get('seed', '?')}; methods {', '.join(F.method_label(m) for m in rf.methods) or '—'}; "
                   f"run finished {man.get('finished', '?')}.")
    first = Section("Summary", ident="summary")
    banners = _banners(rf)
    first.blocks.extend(banners)
    if not any(b.kind == "error" for b in banners):
        first.blocks.append(Paragraph("Every available estimate converged."))
    rows, marks = _status_rows(rf)
    first.blocks.append(Table(["example", "method", "status", "iterations", "final cost J'", "estimator wall time"],
                              rows, "Estimates of this run", marks, ident="status", align="lll"))
    t2, _ = _table2(rf)
    first.blocks.append(t2)
    weak = _weak_heading_notes(rf)
    if weak:
        first.blocks.append(Paragraph(weak))
    doc.sections.append(first)

    man_sec = Section("The maneuver", ident="maneuver")
    h = truth["h"].values
    # h is the height above the site's tangent plane, not an altitude (docs/truth.md): 68-160 m
    # below the geodetic altitude 30 km out on the default flight
    alt = (f"Altitude {truth['altitude'].values.min():.0f} to {truth['altitude'].values.max():.0f} m (geodetic); "
           if "altitude" in truth else "")
    man_sec.blocks.append(Paragraph(
        f"{truth.attrs.get('title', 'Truth')}. {alt}height above the radar site's tangent plane (h) "
        f"{h.min():.0f} to {h.max():.0f} m; {truth.sizes['time']} truth samples at "
        f"{1.0 / np.median(np.diff(t)):.0f} Hz."))
    if truth.attrs.get("pilot_notes"):
        man_sec.blocks.append(Banner(f"The flight is not quite the one the maneuver file asks for: "
                                     f"{truth.attrs['pilot_notes']}", "note"))
    man_sec.blocks.append(FigureBlock(F.fig_ground_track(truth), "Ground track relative to the radar site (the "
                                      "origin of the flat frame).", ident="fig-track"))
    man_sec.blocks.append(FigureBlock(F.fig_flight_histories(truth), "Altitude, true airspeed, bank and heading "
                                      "of the truth against time.", ident="fig-flight"))
    man_sec.blocks.append(FigureBlock(F.fig_wind(truth), "The wind applied (truth): horizontal magnitude, the "
                                      "direction it blows from, and the vertical wind (positive up).",
                                      ident="fig-wind"))
    doc.sections.append(man_sec)
    for n in rf.examples:
        doc.sections.append(_example_section(rf, n))
    doc.sections.append(_provenance(rf))
    return doc


def _write_text_atomic(text: str, path: Path) -> Path:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return path


def build_run_report(run_dir) -> tuple[Path, Path]:
    """Build ``RUN_DIR/report.html`` and ``RUN_DIR/report.pdf`` from the run's files alone
    (:func:`testbed.report.build_report` takes a run or a sweep directory).

    Returns
    -------
    (html_path, pdf_path)
    """
    run_dir = Path(run_dir)
    rf = load_run(run_dir)
    doc = run_document(rf)
    html_path = _write_text_atomic(render_html(doc), run_dir / "report.html")
    pdf_path = render_pdf(doc, run_dir / "report.pdf")
    return html_path, pdf_path
