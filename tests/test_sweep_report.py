"""The report of a sweep: ``testbed report SWEEP_DIR`` writes report.html and report.pdf from result.nc.

Two sweeps:

* a real one, run by the sweep engine (``run_sweep``) on an in-process dask client, on the
  analytic truth (60 s at 20 Hz, a second per estimate): two settings of the noise scale x
  two measurement sets, one of which removes the radar that example 1 needs (every estimate
  there FAILS), and a method the testbed does not have (every estimate NOT RUN). So the first
  page must carry both banners, with counts known from the study alone.
* the hand-valued result of ``tests/test_study.py`` (chunks combined by the store): two
  methods whose wind error is exactly 0.3 and 0.45 x the noise scale, for the method
  comparison and the sensitivity numbers.

The HTML and PDF checks are those of the run report (``tests/test_report.py``), imported.
"""
from __future__ import annotations

import html as htmllib
import json
import re
import tomllib

import numpy as np
import pytest
import xarray as xr

import test_report as R  # the run report's checks, reused (pytest puts tests/ on sys.path)
from test_study import _synthetic_result

from testbed import cli
from testbed.errors import FlightDataError
from testbed.estimation import api
from testbed.io import write_flight_data
from testbed.report import build_report
from testbed.report import figures as F
from testbed.report.document import TEXT_WIDTH_IN, render_html
from testbed.study import store
from testbed.study.report import (PANELS_PER_FIGURE, build_sweep_report, error_vs_setting_figure, load_sweep,
                                  method_comparison_figure, nees_rows, nees_vs_setting_figure, scored_variables,
                                  sweep_document)
from testbed.study.spec import parse_study
from testbed.synthetic import kinematic_truth

STUDY = """
name = "tiny"
description = "noise scale and a measurement set without radar, on a short analytic turn"
maneuvers = ["{truth}"]
examples = [1]
methods = ["smack", "ekf-rts"]
seeds = 2
score_sigmas = true

[[axis]]
name = "noise_scale"
channels = "all"
field = "sigma"
mode = "scale"
values = [1.0, 3.0]

[[axis]]
name = "measurement_set"
[axis.sets]
full = []
no_radar = ["range", "bearing"]
"""
# From the study alone: 2 x 2 points x 2 methods x 2 seeds = 16 estimates; EKF-RTS, kept out of
# the registry while the sweep runs, is not available: its 8 are not run; SMACK fails at the 2 no_radar points (2 seeds each) and converges elsewhere.
TOTAL, NOT_RUN, FAILED, CONVERGED = 16, 8, 4, 4


@pytest.fixture(scope="module")
def engine_sweep(tmp_path_factory):
    from distributed import Client

    from testbed.study.engine import run_sweep

    root = tmp_path_factory.mktemp("sweep")
    write_flight_data(kinematic_truth(duration=60.0, rate=20.0, turn_deg=45.0), root / "truth.nc")
    text = STUDY.format(truth=root / "truth.nc")
    study = parse_study(tomllib.loads(text), text=text, source=str(root / "tiny.toml"))
    with pytest.MonkeyPatch.context() as mp, open(root / "sweep.log", "w") as log, \
            Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address="127.0.0.1:0") as client:
        mp.delitem(api.METHODS, "ekf-rts", raising=False)  # not available, whether or not it is registered
        out = run_sweep(study, root / "tiny", client=client, progress=False, log=log, timeout=120)
    assert out.estimates_done == TOTAL - NOT_RUN and out.missing_methods == ("ekf-rts",)
    assert cli.main(["report", str(root / "tiny")]) == 0  # the command, as a user runs it
    return root / "tiny"


@pytest.fixture(scope="module")
def two_method_sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("handvalued")
    ds = _synthetic_result(root)
    store.write_result(ds, root)
    # the result file itself names the sweep as well; testbed.report.build_report takes it too
    html, pdf = build_report(root / "result.nc")
    assert html == root / "report.html" and pdf.is_file()
    return root


def _ids(text: str) -> set:
    return set(re.findall(r'\sid="([^"]+)"', text))


def _first_section(text: str) -> str:
    return text.split('<section id="axis-')[0]


def _table_rows(text: str, ident: str) -> list[list[str]]:
    body = re.search(rf'<table id="{re.escape(ident)}">(.*?)</table>', text, re.S).group(1)
    return [[htmllib.unescape(c) for c in re.findall(r"<td[^>]*>(.*?)</td>", row)]
            for row in re.findall(r"<tr>(.*?)</tr>", body, re.S) if "<td" in row]


def _expected_ids(ds: xr.Dataset) -> tuple[set, set]:
    """Figure and table ids the report of ``ds`` must hold, from the result's layout."""
    axes = ds.attrs["axes"].split()
    figs = {f"fig-{a}-0" for a in axes}
    tables = {"study", "axes", "completeness", "prov-sweep", "prov-versions", "prov-times"}
    tables |= {f"sens-{a}" for a in axes}
    if any(str(v).endswith("_nees") for v in ds.data_vars):
        tables.add("nees")
        figs |= {f"fig-nees-{a}" for a in axes}
    if ((ds["status"] == 0) | (ds["status"] == -1)).any():
        tables.add("problems")
    return figs, tables


# -- the engine's sweep: content of the first page ------------------------------------------
def test_report_holds_every_figure_and_table(engine_sweep):
    ds = load_sweep(engine_sweep)
    text = (engine_sweep / "report.html").read_text()
    figs, tables = _expected_ids(ds)
    assert figs | tables <= _ids(text)
    assert "fig-methods-ekf-rts" not in text  # a method without results is not compared
    R.test_html_is_self_contained(engine_sweep)  # no scripts, no external resources


def test_first_page_says_what_failed_and_what_was_not_run(engine_sweep):
    ds = load_sweep(engine_sweep)
    assert int((ds["status"] == -2).sum()) == NOT_RUN and int((ds["status"] == -1).sum()) == FAILED
    first = _first_section((engine_sweep / "report.html").read_text())
    banners = re.findall(r'class="banner error" role="alert">([^<]*)<', first)
    assert len(banners) == 2, banners
    assert f"INCOMPLETE SWEEP: {NOT_RUN} of {TOTAL} estimates were NOT RUN" in banners[0]
    assert "method EKF-RTS was not available" in banners[0]
    assert f"{FAILED} of {TOTAL} estimates FAILED" in banners[1]
    assert "Every estimate of the sweep was run and converged." not in first
    # completeness per method: converged, not converged, failed, not run, estimates
    rows = {r[0]: r[2:] for r in _table_rows(first, "completeness")}
    assert rows == {"SMACK": [str(CONVERGED), "0", str(FAILED), "0", "8"],
                    "EKF-RTS": ["0", "0", "0", str(NOT_RUN), "8"]}
    # the failed points, both seeds each, and the estimator's message naming the missing channel
    problems = _table_rows(first, "problems")
    assert sorted(r[0] for r in problems) == ["noise_scale = 1.0, measurement_set = no_radar",
                                              "noise_scale = 3.0, measurement_set = no_radar"]
    assert all(r[3] == "failed" and r[4] == "0 1" for r in problems)
    assert "variable &#x27;range&#x27; is missing" in first
    # what was swept, and the seeds
    axes = {r[0]: r[2] for r in _table_rows(first, "axes")}
    assert axes == {"noise_scale": "1.0, 3.0", "measurement_set": "full, no_radar"}
    assert ["seeds", "2 (0 1), the same at every point"] in _table_rows(first, "study")


def test_provenance_is_the_result_files(engine_sweep):
    ds = load_sweep(engine_sweep)
    text = (engine_sweep / "report.html").read_text()
    prov = text.split('<section id="provenance"')[1]
    assert htmllib.escape(ds.attrs["study_config"].strip("\n"), quote=True) in prov
    times = {r[0]: r for r in _table_rows(prov, "prov-times")}
    w = ds["wall_time_s"].sel(method="smack").values
    w = w[np.isfinite(w)]
    assert times["SMACK"][2] == str(w.size) and times["SMACK"][3] == f"{w.sum():.1f} s"
    assert times["EKF-RTS"][2] == "0"


# -- the engine's sweep: the files render ---------------------------------------------------
@R.needs_poppler
def test_pdf_pages_are_a4_and_not_blank(engine_sweep, tmp_path):
    pages = R._pages(engine_sweep / "report.pdf", tmp_path / "png")
    # summary, one page per axis, provenance: each section starts a page
    assert len(pages) >= 2 + len(load_sweep(engine_sweep).attrs["axes"].split())
    for k, img in enumerate(pages, 1):
        h, w = img.shape[:2]
        assert abs(h / w - 297 / 210) < 0.01, f"page {k} is not A4 portrait"
        assert img[..., :3].std() > 0.03, f"page {k} is blank"  # a page with only its number: < 0.01


@R.needs_poppler
def test_pdf_has_the_banners_on_page_one_and_every_caption(engine_sweep):
    page1 = R._pdf_text(engine_sweep / "report.pdf", 1, 1)
    assert "INCOMPLETE SWEEP" in page1 and "FAILED" in page1 and "Completeness" in page1
    text = R._pdf_text(engine_sweep / "report.pdf")
    for needle in ("Error against noise_scale", "Error against measurement_set", "Sensitivity to noise_scale",
                   "Provenance", "Study file (as run)"):
        assert needle in text, needle
    html = (engine_sweep / "report.html").read_text()
    for cap in re.findall(r"<figcaption>(.*?)</figcaption>", html):
        words = htmllib.unescape(cap).split()[:5]
        assert re.search(r"\s+".join(map(re.escape, words)), text), words


@R.needs_chromium
def test_html_renders_in_chromium(engine_sweep, tmp_path):
    page = tmp_path / "checked.html"
    page.write_text((engine_sweep / "report.html").read_text().replace("<head>", "<head>" + R._CHECK, 1))
    res = R._chromium(["--virtual-time-budget=10000", "--dump-dom", page.as_uri()], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    m = re.search(r'data-check="([^"]*)"', res.stdout)
    assert m, "the page's load handler did not run: " + res.stderr[-2000:]
    r = json.loads(htmllib.unescape(m.group(1)))
    assert r["errors"] == []
    figs, tables = _expected_ids(load_sweep(engine_sweep))
    assert figs <= set(r["figure_ids"]) and tables <= set(r["table_ids"])
    assert r["images"] == r["decoded"] == r["shown"] == len(r["figure_ids"])
    assert all(n >= 2 for n in r["table_rows"])


# -- the hand-valued two-method sweep ------------------------------------------------------------
def test_complete_sweep_has_no_banner_and_compares_methods(two_method_sweep):
    text = (two_method_sweep / "report.html").read_text()
    assert "banner" not in _first_section(text).split("</style>")[1]
    assert "Every estimate of the sweep was run and converged." in text
    assert {"fig-methods-ekf-rts", "fig-radar_rate-0", "fig-noise_scale-0", "fig-alpha_bias-0"} <= _ids(text)


def test_sensitivity_tables_hold_the_hand_values(two_method_sweep):
    text = (two_method_sweep / "report.html").read_text()
    # error = 0.3 (SMACK) and 0.45 (EKF-RTS) x noise scale: from scale 1 to 4 the ratio is 4 and the
    # log-log slope 1 (highlighted: more than a factor of 2); radar rate and alpha bias change nothing
    noise = {r[1]: r for r in _table_rows(text, "sens-noise_scale")}
    assert noise["SMACK"][3:] == ["1.0 → 4.0", "0.3", "1.2", "4", "1.00"]
    assert noise["EKF-RTS"][3:] == ["1.0 → 4.0", "0.45", "1.8", "4", "1.00"]
    assert re.search(r'<td class="diff">4</td>', text.split('id="sens-noise_scale"')[1].split("</table>")[0])
    rate = {r[1]: r for r in _table_rows(text, "sens-radar_rate")}
    # the level is the mean over the noise scales (1, 2, 4): 0.3 x 7 / 3 = 0.7 for SMACK
    assert rate["SMACK"][3:] == ["0.1 → 1.0", "0.7", "0.7", "1", "0.00"]
    assert 'class="diff"' not in text.split('id="sens-radar_rate"')[1].split("</table>")[0]


def test_method_comparison_points_are_the_hand_values(two_method_sweep):
    ds = load_sweep(two_method_sweep)
    ax = method_comparison_figure(ds).axes[0]
    x, y = ax.lines[0].get_data()
    # every point and seed of both methods: 12 points x 3 seeds, EKF-RTS's error 1.5 x SMACK's
    assert x.size == ds.sizes["seed"] * np.prod([ds.sizes[a] for a in ds.attrs["axes"].split()]) == 36
    np.testing.assert_allclose(y, 1.5 * x, rtol=1e-12)
    assert [t.get_text() for t in ax.texts] == ["EKF-RTS larger in 100% of 36"]


def test_not_converged_estimates_get_a_banner(two_method_sweep, tmp_path):
    ds = load_sweep(two_method_sweep)
    ds["status"][dict(radar_rate=1, noise_scale=2, alpha_bias=0, method=1, seed=2)] = 0
    first = _first_section(render_html(sweep_document(ds)))
    banners = re.findall(r'class="banner error" role="alert">([^<]*)<', first)
    assert len(banners) == 1 and f"1 of {ds['status'].size} estimates DID NOT CONVERGE" in banners[0]
    assert _table_rows(first, "problems")[0][:5] == [
        "radar_rate = 0.1, noise_scale = 4.0, alpha_bias = 0.0", "EKF-RTS", "1", "not converged", "2"]


def test_many_scored_variables_make_several_figures(two_method_sweep):
    """Past PANELS_PER_FIGURE panels an axis gets another figure; the converged panel comes last."""
    ds = load_sweep(two_method_sweep)
    for k in range(PANELS_PER_FIGURE):
        ds[f"c{k}_bias_error"] = ds["wind_speed_error_dev"] * (k + 1)
        ds[f"c{k}_bias_error"].attrs["units"] = "deg"
    assert len(scored_variables(ds)) == PANELS_PER_FIGURE + 1
    doc = sweep_document(ds)
    section = next(s for s in doc.sections if s.ident == "axis-noise_scale")
    figs = [b for b in section.blocks if hasattr(b, "png")]
    assert [b.ident for b in figs] == ["fig-noise_scale-0", "fig-noise_scale-1"]
    assert "(1 of 2)" in figs[0].caption and "Last panel" in figs[1].caption


# -- figures ---------------------------------------------------------------------------------
def test_figures_fit_the_page_and_nothing_overlaps(engine_sweep, two_method_sweep):
    figures = []
    for sweep in (engine_sweep, two_method_sweep):
        ds = load_sweep(sweep)
        figures += [(f"{sweep.name} {a}", error_vs_setting_figure(ds, a)) for a in ds.attrs["axes"].split()]
    figures.append(("methods", method_comparison_figure(load_sweep(two_method_sweep))))
    for name, fig in figures:
        w, h = fig.get_size_inches()
        assert w <= TEXT_WIDTH_IN + 1e-9 and h <= 10.0, name  # fits the A4 text block
        overlaps = F.text_overlaps(fig)  # draws the figure
        assert overlaps == [], (name, overlaps)
        fb = fig.bbox
        for ax in fig.axes:
            if not ax.get_visible():
                continue
            assert "[" in ax.get_ylabel(), (name, ax.get_ylabel())  # units on both axes
            assert "[" in ax.get_xlabel() or ax.get_xlabel() == "measurement_set", (name, ax.get_xlabel())
            bb = ax.get_tightbbox(fig.canvas.get_renderer())
            assert fb.x0 - 1 <= bb.x0 and bb.x1 <= fb.x1 + 1 and fb.y0 - 1 <= bb.y0 and bb.y1 <= fb.y1 + 1, name


def test_scored_sigmas_reach_the_result_and_the_report(engine_sweep):
    """``score_sigmas = true``: every converged estimate has its quantities' normalized errors,
    the report tabulates their mean (hand-recomputed here from the result) and plots it."""
    ds = load_sweep(engine_sweep)
    ok = (ds["status"] == 1).values
    for q in ds.attrs["quantities"].split():
        v = ds[f"{q}_nees"].values
        assert np.isfinite(v[ok]).all() and (v[ok] > 0).all(), q
        assert np.isnan(v[~ok]).all(), q          # failed and not-run estimates score nothing
    rows = {r["name"]: r for r in nees_rows(ds) if r["method"] == "smack"}
    v = ds["wind_speed_nees"].sel(method="smack").values
    m = (ds["status"].sel(method="smack") == 1).values
    assert rows["wind_speed_nees"]["mean"] == pytest.approx(float(v[m].mean()), rel=1e-12)
    assert rows["wind_speed_nees"]["n"] == CONVERGED and rows["wind_speed_nees"]["interval"] is None
    text = (engine_sweep / "report.html").read_text()
    assert "Honesty of the sigmas" in text
    assert _table_rows(text, "nees")[0][:4] == ["wind horizontal magnitude", F.method_label("smack"), "1",
                                                f"{CONVERGED} (2)"]
    fig = nees_vs_setting_figure(ds, "noise_scale")
    assert [a.get_title() for a in fig.axes if a.get_visible()][:1] == ["wind horizontal magnitude"]
    assert F.text_overlaps(fig) == []


def test_constants_get_a_chi_square_interval(two_method_sweep):
    """Estimated constants: mean of (error/sigma)^2 against the chi-square(n)/n interval, by hand."""
    from scipy.stats import chi2

    ds = load_sweep(two_method_sweep)
    n = int(ds["status"].isel(method=0, example=0).size)                   # every estimate converged
    k = ds.sizes["seed"]                                                  # the independent samples
    ds["alpha_bias_error"] = xr.full_like(ds["status"], 0.2, dtype=float)
    ds["alpha_bias_sigma"] = xr.full_like(ds["status"], 0.1, dtype=float)   # every error is 2 sigma
    rows = [r for r in nees_rows(ds) if r["name"] == "alpha_bias_error" and r["method"] == "smack"]
    assert len(rows) == 1
    r = rows[0]
    assert r["n"] == n and r["seeds"] == k and r["mean"] == pytest.approx(4.0) and r["within_3sigma"] == 1.0
    assert r["interval"] == pytest.approx((chi2.ppf(0.025, k) / k, chi2.ppf(0.975, k) / k))
    assert "Honesty of the sigmas" in render_html(sweep_document(ds))


def test_report_of_something_else_is_a_clear_error(tmp_path):
    write_flight_data(kinematic_truth(duration=60.0, rate=5.0, turn_deg=45.0), tmp_path / "truth.nc")
    with pytest.raises(FlightDataError, match=r"truth.nc: attribute 'kind' is 'truth'; expected 'sweep'"):
        build_sweep_report(tmp_path / "truth.nc")


def test_report_of_a_damaged_missing_or_wrong_path_names_it(tmp_path, capsys):
    from testbed.report import main

    ds = _synthetic_result(tmp_path / "sweep")
    store.write_result(ds, tmp_path / "sweep")
    full = (tmp_path / "sweep" / "result.nc").read_bytes()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "result.nc").write_bytes(full[:5000])  # `head -c 5000`: truncated, HDF5 error
    write_flight_data(kinematic_truth(duration=60.0, rate=5.0, turn_deg=45.0), tmp_path / "truth.nc")
    cases = [
        (tmp_path / "cut", [f"{tmp_path / 'cut' / 'result.nc'}: unreadable", "damaged or truncated"]),
        (tmp_path / "cut" / "result.nc", ["result.nc: unreadable", "not a directory"]),
        (tmp_path / "truth.nc", [f"{tmp_path / 'truth.nc'}: not a directory", "kind 'truth'"]),
        (tmp_path / "nowhere", [f"{tmp_path / 'nowhere'}: does not exist"]),
    ]
    for path, words in cases:
        with pytest.raises(FlightDataError) as e:
            build_report(path)
        for w in words:
            assert w in str(e.value), (path, str(e.value))
        assert "missing" not in str(e.value) and "truth.nc/truth.nc" not in str(e.value)
        assert main([str(path)]) == 2
        capsys.readouterr()
    assert not list((tmp_path / "cut").glob("report.*"))


def test_sweep_report_scores_the_rms_error_so_a_bias_shows():
    """A bias sweep moves the error's mean, not its spread: the report ranked by the
    deviation alone (a user's 1 deg alpha bias: wind error mean 3.2 m/s, dev 0.21 -> 0.30,
    "ratio 1.4"). score_estimate now writes the RMS, sqrt(mean^2 + dev^2) by hand here,
    and the report's panels and sensitivity tables use it where the result has it."""
    from testbed.study.report import scored_variables
    from testbed.study.tasks import score_estimate

    t = np.arange(10.0)
    truth = xr.Dataset({"tas": ("time", np.full(10, 100.0), {"units": "m s-1"})},
                       coords={"time": ("time", t, {"units": "s"})})
    est = truth.copy()
    est["tas"] = est["tas"] + 1.0 + np.where(np.arange(10) % 2 == 0, 0.5, -0.5)   # mean 1, dev 0.5 [m/s]
    values, _ = score_estimate(est, None, truth, ["tas"])
    kt = 1.0 / 0.514444
    assert values["tas_error_mean"] == pytest.approx(1.0 * kt, rel=1e-5)
    assert values["tas_error_dev"] == pytest.approx(0.5 * kt, rel=1e-5)
    assert values["tas_error_rms"] == pytest.approx(np.sqrt(1.25) * kt, rel=1e-5)
    ds = xr.Dataset({"tas_error_dev": ("seed", [0.5]), "tas_error_rms": ("seed", [1.1])}, attrs={"quantities": "tas"})
    assert [n for n, _ in scored_variables(ds)] == ["tas_error_rms"]
    assert [n for n, _ in scored_variables(ds.drop_vars("tas_error_rms"))] == ["tas_error_dev"]
    # resumed from older chunks: the RMS only for some estimates -> the deviation for all
    mixed = xr.Dataset({"tas_error_dev": ("seed", [0.5, 0.6]), "tas_error_rms": ("seed", [1.1, np.nan])},
                       attrs={"quantities": "tas"})
    assert [n for n, _ in scored_variables(mixed)] == ["tas_error_dev"]
