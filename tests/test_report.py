"""The run report: built from files only; HTML renders in headless Chromium; PDF pages not blank.

The run directory is made once per module from the analytic truth (60 s at 20 Hz, so the
five estimates take seconds), through the real pipeline: the report sees exactly the files
`testbed run` writes.
"""
from __future__ import annotations

import html as htmllib
import json
import re
import shutil
import subprocess
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from testbed import pipeline  # noqa: E402
from testbed.estimation import api  # noqa: E402
from testbed.metrics import TABLE2_ROWS  # noqa: E402
from testbed.report import build_report, load_run  # noqa: E402
from testbed.report import figures as F  # noqa: E402
from testbed.report.run_report import differs  # noqa: E402
from testbed.synthetic import kinematic_truth  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PDFTOPPM = shutil.which("pdftoppm")
PDFTOTEXT = shutil.which("pdftotext")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)")
needs_poppler = pytest.mark.skipif(PDFTOPPM is None or PDFTOTEXT is None,
                                   reason="poppler-utils is not installed (.ci/run installs it)")


@pytest.fixture(scope="module")
def truth():
    # a 45-deg turn fits 60 s (the 180-deg default needs 152 s); estimates then take a second each
    return kinematic_truth(duration=60.0, rate=20.0, turn_deg=45.0)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, truth):
    out = tmp_path_factory.mktemp("run") / "synthetic"
    pipeline.run_pipeline(truth=truth, out_dir=out, seed=0, progress=False)
    return out


@pytest.fixture(scope="module")
def nonconverged_dir(tmp_path_factory, truth):
    """Example 3 stopped after one iteration (it needs three to converge on this record)."""
    out = tmp_path_factory.mktemp("run") / "nonconverged"
    pipeline.run_pipeline(truth=truth, out_dir=out, examples=(3,), methods=("smack",), max_iterations=1,
                          progress=False)
    return out


def _ids(text: str) -> set:
    return set(re.findall(r'\sid="([^"]+)"', text))


def expected_ids(run_dir: Path) -> tuple[set, set]:
    """Figure and table ids the report must hold, from the manifest alone."""
    man = json.loads((run_dir / "run.json").read_text())
    figs = {"fig-track", "fig-flight", "fig-wind"}
    tables = {"status", "table2", "prov-run", "prov-versions", "prov-times"}
    for n in man["examples"]:
        if any(e["file"] for e in man["estimates"].values() if e["example"] == n):
            figs |= {f"fig-ex{n}-hist{k}" for k in range((len(TABLE2_ROWS[n]) + 2) // 3)}
            figs |= {f"fig-ex{n}-resid", f"fig-ex{n}-cost"}
            tables.add(f"resid{n}")
    if any(e["file"] for e in man["estimates"].values() if e["example"] == 2):
        tables.add("params2")  # example 2 estimates air-data biases and a scale factor
    return figs, tables


# -- the run directory -----------------------------------------------------------------------
def test_run_directory_holds_every_stage(run_dir):
    man = json.loads((run_dir / "run.json").read_text())
    assert man["status"] == "complete"
    assert (run_dir / "truth.nc").is_file()
    for n in pipeline.EXAMPLES:
        assert pipeline.measurement_path(run_dir, n).is_file()
        for m in pipeline.DEFAULT_METHODS:
            e = man["estimates"][f"example{n}_{m}"]
            if m in api.METHODS:
                assert e["status"] in ("converged", "not converged", "error"), e
            else:  # another engineer's method, not registered yet: recorded, not a crash
                assert e["status"] == "unavailable" and e["file"] is None
        # converged or not, SMACK's solution is written (whether it converges is the estimator's business)
        assert man["estimates"][f"example{n}_smack"]["status"] in ("converged", "not converged")
        assert pipeline.estimate_path(run_dir, n, "smack").is_file()
    assert (run_dir / "report.html").stat().st_size > 0 and (run_dir / "report.pdf").stat().st_size > 0
    stages = [s["stage"] for s in man["stages"]]
    # truth, the estimator's kernels, per example its measurements and three methods, the report
    assert stages[:2] == ["truth", "kernels"] and stages[-1] == "report" and len(stages) == 2 + 5 * 3 + 1


def test_report_reads_only_files(run_dir, tmp_path, monkeypatch):
    """Rebuilding the report must not fly, sense or estimate: those entry points explode here."""
    import importlib

    import testbed.sensors
    import testbed.sim.fly as fly_mod

    sense_mod = importlib.import_module("testbed.sensors.sense")  # the package re-exports the function

    def boom(*a, **k):
        raise AssertionError("the report called the pipeline")

    for mod, name in ((api, "estimate"), (fly_mod, "fly"), (fly_mod, "fly_cached"), (sense_mod, "sense"),
                      (testbed.sensors, "sense")):
        monkeypatch.setattr(mod, name, boom)
    monkeypatch.setitem(api.METHODS, "smack", boom)
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    for f in ("report.html", "report.pdf"):
        (copy / f).unlink()
    html_path, pdf_path = build_report(copy)
    assert html_path == copy / "report.html" and pdf_path == copy / "report.pdf"
    figs, tables = expected_ids(copy)
    assert figs | tables <= _ids(html_path.read_text())


def test_report_without_manifest_uses_the_files(run_dir, tmp_path):
    """A run directory without run.json (e.g. files gathered by hand) is read from the files."""
    from testbed.report.run_report import _table2

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    (copy / "run.json").unlink()
    rf = load_run(copy)
    assert sorted(rf.measurements) == [1, 2, 3, 4, 5]
    assert {k for k in rf.estimates} >= {(n, "smack") for n in range(1, 6)}
    for (n, m), e in rf.estimates.items():  # statuses from the files' `converged` attributes
        assert e.status == ("converged" if int(e.dataset.attrs["converged"]) else "not converged")
    table, stats = _table2(rf)
    assert len(table.rows) == sum(len(r) for r in TABLE2_ROWS.values())
    assert set(stats) >= {(n, "smack") for n in range(1, 6)}


def test_an_estimate_that_is_not_this_runs_is_not_scored(run_dir, tmp_path):
    """A helper copied another example's estimate over one (and a shorter flight's over
    another) and rewrote a third after the run: the report scored the first two as this
    run's and showed the manifest's iterations for the third. Now the files' ``example``,
    ``method`` and time span are checked against where they sit, the status, iterations and
    wall time are the file's, and a file the manifest does not describe gets a banner; the
    same checks hold without a manifest (which gets a banner of its own), SMACK first."""
    import xarray as xr

    from testbed.report.run_report import _banners, _table2

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    est = copy / "estimates"
    shutil.copy(est / "example3_smack.nc", est / "example4_smack.nc")          # another example's
    with xr.open_dataset(est / "example1_smack.nc") as ds:                      # a shorter record's
        ds.load().isel(time=slice(0, 30)).to_netcdf(est / "example1_short.nc")
    (est / "example1_short.nc").replace(est / "example1_smack.nc")
    with xr.open_dataset(est / "example5_smack.nc") as ds:                      # rewritten after the run
        ds = ds.load()
    ds.attrs.update(converged=0, iterations=99, message="not converged: rewritten")
    ds.to_netcdf(est / "example5_smack.nc")
    rf = load_run(copy)
    e4, e1, e5 = (rf.estimates[(n, "smack")] for n in (4, 1, 5))
    assert e4.status == "inconsistent" and "its example attribute is '3', not '4'" in e4.message
    assert e1.status == "inconsistent" and "it spans 0-" in e1.message
    assert e4.dataset is None and e1.dataset is None
    assert e5.status == "not converged" and e5.iterations == 99 and "is not the file run.json describes" in e5.message
    text = " ".join(b.text for b in _banners(rf))
    assert "Example 4, SMACK: the estimate IS NOT THIS RUN'S" in text and "Example 1, SMACK: the estimate IS NOT" in text
    _, stats = _table2(rf)
    assert (4, "smack") not in stats and (1, "smack") not in stats and (3, "smack") in stats
    (copy / "run.json").unlink()
    rf = load_run(copy)
    assert rf.methods[0] == "smack" and rf.estimates[(4, "smack")].status == "inconsistent"
    assert "NO MANIFEST" in " ".join(b.text for b in _banners(rf))


def test_measurement_files_follow_the_manifest(run_dir, tmp_path):
    """With a manifest, the measurement files it lists (and only its examples'); a manifest
    without that list still limits the files by name to its examples; a list in another
    shape is refused, naming the manifest and the key."""
    import json

    from testbed.errors import FlightDataError

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    man = json.loads((copy / "run.json").read_text())
    assert sorted(load_run(copy).measurements) == sorted(int(k) for k in man["measurements"])
    del man["measurements"]
    man["examples"] = [2]
    (copy / "run.json").write_text(json.dumps(man))
    assert sorted(load_run(copy).measurements) == [2]       # example1.nc ... are there as well
    man["measurements"] = [{"file": "measurements/example2.nc"}]
    (copy / "run.json").write_text(json.dumps(man))
    with pytest.raises(FlightDataError, match=r"run\.json: measurements: expected"):
        load_run(copy)


def test_missing_truth_is_a_clear_error(tmp_path):
    from testbed.errors import FlightDataError
    from testbed.report import main

    with pytest.raises(FlightDataError, match=r"truth\.nc: missing"):
        build_report(tmp_path)
    assert main([str(tmp_path)]) == 2


# -- HTML ----------------------------------------------------------------------------------
def test_html_is_self_contained(run_dir):
    text = (run_dir / "report.html").read_text()
    # nothing fetched from anywhere: no scripts, stylesheets, frames, or non-data URLs
    assert not re.search(r"<(script|link|iframe|object|embed)\b", text, re.I)
    for attr in re.findall(r'\s(?:src|href)="([^"]*)"', text):
        assert attr.startswith(("data:image/png;base64,", "#")), attr[:80]
    assert "url(" not in text


_CHECK = """<script>
window.__errors = [];
window.addEventListener('error', function (e) {
  window.__errors.push(e.message ? String(e.message) : 'resource failed: ' + (e.target && e.target.tagName));
}, true);
(function () { var orig = console.error; console.error = function () {
  window.__errors.push(Array.prototype.join.call(arguments, ' ')); orig.apply(console, arguments); }; })();
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var tables = Array.prototype.slice.call(document.querySelectorAll('table'));
  var r = {images: imgs.length,
           decoded: imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length,
           shown: imgs.filter(function (i) { var b = i.getBoundingClientRect(); return b.width > 300 && b.height > 100; }).length,
           tables: tables.length,
           table_rows: tables.map(function (t) { return t.rows.length; }),
           figure_ids: imgs.map(function (i) { return i.parentElement.id; }),
           table_ids: tables.map(function (t) { return t.id; }),
           errors: window.__errors};
  document.body.setAttribute('data-check', JSON.stringify(r));
});
</script>"""


def _chromium(args, tmp_path, timeout=120):
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", "--host-resolver-rules=MAP * ~NOTFOUND",  # offline: no name resolves
           f"--user-data-dir={tmp_path / 'chromium-profile'}", "--enable-logging=stderr", "--v=0",
           "--window-size=1000,1400", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@needs_chromium
def test_html_renders_in_chromium_with_every_figure_and_table(run_dir, tmp_path):
    page = tmp_path / "checked.html"
    page.write_text((run_dir / "report.html").read_text().replace("<head>", "<head>" + _CHECK, 1))
    res = _chromium(["--virtual-time-budget=10000", "--dump-dom", page.as_uri()], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    m = re.search(r'data-check="([^"]*)"', res.stdout)
    assert m, "the page's load handler did not run: " + res.stderr[-2000:]
    r = json.loads(htmllib.unescape(m.group(1)))
    assert r["errors"] == []
    # JavaScript errors would also appear in Chromium's log as "Uncaught ..." console lines
    assert not [ln for ln in res.stderr.splitlines() if "CONSOLE" in ln and "Uncaught" in ln]
    figs, tables = expected_ids(run_dir)
    assert figs <= set(r["figure_ids"]) and tables <= set(r["table_ids"])
    assert r["images"] == r["decoded"] == r["shown"] == len(r["figure_ids"])  # every figure decoded, laid out
    assert all(n >= 2 for n in r["table_rows"])  # a header and at least one row each


@needs_chromium
def test_html_screenshot_is_not_blank(run_dir, tmp_path):
    shot = tmp_path / "shot.png"
    res = _chromium([f"--screenshot={shot}", (run_dir / "report.html").as_uri()], tmp_path)
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    img = mpimg.imread(shot)
    assert img.shape[0] >= 1000 and img[..., :3].std() > 0.05


# -- PDF -----------------------------------------------------------------------------------
def _pages(pdf: Path, out: Path) -> list[np.ndarray]:
    out.mkdir()
    subprocess.run([PDFTOPPM, "-r", "50", "-png", str(pdf), str(out / "page")], check=True, timeout=120)
    return [mpimg.imread(p) for p in sorted(out.glob("page-*.png"))]


def _pdf_text(pdf: Path, first: int | None = None, last: int | None = None) -> str:
    args = [PDFTOTEXT, "-layout"] + (["-f", str(first)] if first else []) + (["-l", str(last)] if last else [])
    return subprocess.run(args + [str(pdf), "-"], check=True, capture_output=True, text=True, timeout=60).stdout


@needs_poppler
def test_pdf_pages_are_a4_and_not_blank(run_dir, tmp_path):
    pages = _pages(run_dir / "report.pdf", tmp_path / "png")
    assert len(pages) >= 8  # summary, maneuver, five examples, provenance: one page at least each
    for k, img in enumerate(pages, 1):
        h, w = img.shape[:2]
        assert abs(h / w - 297 / 210) < 0.01, f"page {k} is not A4 portrait"
        # a blank white page has std 0; a page with only its number has < 0.01
        assert img[..., :3].std() > 0.03, f"page {k} is blank"


@needs_poppler
def test_pdf_has_the_same_sections_and_tables(run_dir):
    text = _pdf_text(run_dir / "report.pdf")
    for needle in ["Summary", "The maneuver", "Table 2: estimation errors", "Provenance", "Software versions",
                   "Sensor settings, example 3"] + [f"Example {n}" for n in range(1, 6)]:
        assert needle in text, needle
    html = (run_dir / "report.html").read_text()
    # every figure caption of the HTML is in the PDF (text is wrapped differently: compare word runs)
    for cap in re.findall(r"<figcaption>(.*?)</figcaption>", html):
        words = htmllib.unescape(cap).split()[:4]
        assert re.search(r"\s+".join(map(re.escape, words)), text), words


@needs_poppler
def test_nonconverged_run_says_so_on_the_first_page(nonconverged_dir):
    man = json.loads((nonconverged_dir / "run.json").read_text())
    assert man["estimates"]["example3_smack"]["status"] == "not converged"
    assert pipeline.run_status(nonconverged_dir) == 1
    html = (nonconverged_dir / "report.html").read_text()
    first_section = html.split('<section id="maneuver"')[0]
    assert re.search(r'class="banner error" role="alert">Example 3, SMACK: the estimate DID NOT CONVERGE',
                     first_section)
    page1 = _pdf_text(nonconverged_dir / "report.pdf", 1, 1)
    assert "DID NOT CONVERGE" in page1 and "Example 3, SMACK" in page1


def test_first_page_banners_match_the_manifest(run_dir):
    """A banner for every estimate that did not converge, and none otherwise."""
    man = json.loads((run_dir / "run.json").read_text())
    first = (run_dir / "report.html").read_text().split('<section id="maneuver"')[0]
    failed = [e for e in man["estimates"].values() if e["status"] in ("not converged", "error")]
    assert first.count('class="banner error"') == len(failed)
    for e in failed:
        assert f"Example {e['example']}, {F.method_label(e['method'])}: the estimate" in first
    assert ("Every available estimate converged." in first) == (not failed)


def test_unavailable_and_failing_methods_are_recorded(truth, tmp_path, monkeypatch):
    def broken(problem, x0, d, check=None):
        raise ZeroDivisionError("synthetic estimator bug")

    monkeypatch.setitem(api.METHODS, "broken", broken)
    out = pipeline.run_pipeline(truth=truth, out_dir=tmp_path / "r", examples=(3,),
                                methods=("smack", "no-such-method", "broken"), progress=False)
    est = json.loads((out / "run.json").read_text())["estimates"]
    assert est["example3_no-such-method"]["status"] == "unavailable"
    assert est["example3_broken"]["status"] == "error"
    assert "ZeroDivisionError: synthetic estimator bug" in est["example3_broken"]["message"]
    assert not pipeline.estimate_path(out, 3, "broken").exists()
    html = (out / "report.html").read_text()
    assert "Example 3, broken: the estimate FAILED" in html
    assert "Method no-such-method was not available" in html


# -- figures -------------------------------------------------------------------------------
def _figures(run_dir):
    rf = load_run(run_dir)
    t = rf.truth
    yield "track", F.fig_ground_track(t)
    yield "flight", F.fig_flight_histories(t)
    yield "wind", F.fig_wind(t)
    for n in (1, 5):
        ests = rf.available(n)
        yield f"ex{n}", F.fig_example_histories(t, ests, TABLE2_ROWS[n][:3], f"Example {n}")
        ch = [v[9:] for v in next(iter(ests.values())).data_vars if v.startswith("residual_")]
        yield f"resid{n}", F.fig_residuals(ests, ch)
        yield f"cost{n}", F.fig_cost(ests)


def test_figures_are_readable_at_a4_width(run_dir):
    import matplotlib.pyplot as plt

    for name, fig in _figures(run_dir):
        try:
            w, h = fig.get_size_inches()
            assert w <= 7.0 + 1e-9 and h <= 10.0, name  # fits the A4 text block
            assert F.text_overlaps(fig) == [], name
            fb = fig.bbox
            for ax in fig.axes:
                if not ax.get_visible():
                    continue
                assert "[" in ax.get_ylabel() or name == "track" and "km" in ax.get_ylabel(), (name, ax.get_ylabel())
                if ax.xaxis.get_tick_params().get("labelbottom", True):  # shared x: labelled where ticks show
                    assert "[" in ax.get_xlabel() or ax.get_xlabel() == "iteration", (name, ax.get_xlabel())
                bb = ax.get_tightbbox(fig.canvas.get_renderer())
                assert fb.x0 - 1 <= bb.x0 and bb.x1 <= fb.x1 + 1 and fb.y0 - 1 <= bb.y0 and bb.y1 <= fb.y1 + 1, name
            if name.startswith(("ex", "resid", "cost")):
                assert any(ax.get_legend() for ax in fig.axes) or fig.legends, name
            if name.startswith("ex"):  # true, estimate and band of every method
                labels = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
                assert labels[0] == "true" and "SMACK estimate" in labels and "SMACK ±1σ" in labels, labels
        finally:
            plt.close(fig)


def test_text_overlaps_detects_overlap():
    """The overlap check itself: two labels at the same place overlap, apart they do not."""
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(4, 3))
    fig.text(0.5, 0.5, "first label")
    fig.text(0.52, 0.5, "second label")
    fig.text(0.1, 0.1, "far away")
    try:
        assert F.text_overlaps(fig) == [("first label", "second label")]
    finally:
        plt.close(fig)


# -- comparisons -------------------------------------------------------------------------------
def test_differs_rule():
    ref = (0.0, 1.0)
    assert not differs((0.9, 1.0), ref)  # mean within the reference's deviation
    assert differs((1.1, 1.0), ref)  # mean beyond it
    assert not differs((0.0, 0.5), ref) and not differs((0.0, 2.0), ref)  # factor-2 band, inclusive
    assert differs((0.0, 0.49), ref) and differs((0.0, 2.01), ref)
    assert differs((np.nan, 1.0), ref)


def test_an_estimates_notes_are_shown_in_its_example_section(run_dir):
    """What the verdict noted without failing the estimate (a local misfit, a flat Earth
    taken) is shown beside that example's plots, not only in the file's attributes."""
    from testbed.report import load_run, run_document
    from testbed.report.document import render_html

    rf = load_run(run_dir)
    e = rf.estimates[(3, "smack")]
    assert e.status == "converged"
    e.dataset.attrs["notes"] = "local misfit: the fit does not follow theta at 10-20 s (test)"
    html = render_html(run_document(rf))
    section = html.split('id="example3"')[1].split("<section")[0]
    assert 'class="banner note"' in section and "SMACK: note: local misfit: the fit does not follow theta" in section


def test_tall_figure_and_its_caption_share_one_page(tmp_path):
    """A figure taller than the page is shrunk so that it and its whole caption fit on one
    page: nothing before it is pushed to a page of its own, the caption is not split."""
    import io

    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_pdf import PdfPages

    from testbed.report.document import _Pager

    fig = plt.figure(figsize=(6.0, 14.0), dpi=20)  # taller than A4's text height; low dpi: fast
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    caption = "A tall figure. " * 60  # several lines at the caption's 110 characters
    with PdfPages(tmp_path / "t.pdf") as pdf:
        pg = _Pager(pdf)
        pg.new_page()  # a fresh page: the image has all of it
        pg.image(buf.getvalue(), (6.0, 14.0), caption)
        texts = [t.get_text() for t in pg.fig.texts]
        assert pg.page_no == 1 and pg.y <= pg.bottom + 0.15  # 0.15: the caption's gap after its last line
        cap = next(t for t in texts if t.startswith("A tall figure."))
        assert cap.replace("\n", " ").strip() == caption.strip()  # the whole caption on this page
        pg.flush()


def test_failure_banner_puts_the_verdict_first_and_the_notes_below():
    """The red banner's bold headline is the verdict alone; the notes the estimator appended
    (``"; note: "``, api.verdict) follow in normal weight, in HTML and in the PDF's order."""
    from testbed.report.document import Banner, _html_block
    from testbed.report.run_report import _split_notes

    msg = "not converged: J' rose; note: local misfit: theta at 10-20 s; the constants (x_bias) may carry it"
    head, notes = _split_notes(msg)
    assert head == "not converged: J' rose"
    assert notes == "local misfit: theta at 10-20 s; the constants (x_bias) may carry it"
    assert _split_notes("converged: J' fell by 1e-10") == ("converged: J' fell by 1e-10", "")
    runs = _split_notes("run 1: converged; note: a | run 2: not converged: J' rose; note: b")
    assert runs == ("run 1: converged | run 2: not converged: J' rose", "a | b")
    out = _html_block(Banner("Example 1, SMACK: the estimate DID NOT CONVERGE: " + head, "error", "Notes: " + notes))
    headline = re.match(r'<div class="banner error" role="alert">([^<]*)<div class="detail">([^<]*)</div></div>$', out)
    assert headline, out
    assert "note" not in headline.group(1) and "local misfit" in headline.group(2)
    assert "detail" not in _html_block(Banner("plain"))


def test_an_unreadable_or_foreign_estimate_is_named_not_scored(run_dir, tmp_path):
    """A 0-byte estimate file aborted the whole report (exit 2) where a missing one got a
    banner; an estimate of another record with the same example, method and span (its title
    names that record) was scored against this truth. Both are named and left out."""
    import xarray as xr

    from testbed.report.run_report import _banners

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    (copy / "estimates" / "example3_smack.nc").write_bytes(b"")
    p = copy / "estimates" / "example4_smack.nc"
    with xr.open_dataset(p) as ds:
        ds = ds.load()
    ds.attrs["title"] = "estimate (smack, euler) of: /elsewhere/md11_m4.nc"
    ds.to_netcdf(p)
    rf = load_run(copy)
    e3, e4 = rf.estimates[(3, "smack")], rf.estimates[(4, "smack")]
    assert e3.status == "unreadable" and e3.dataset is None
    assert e4.status == "inconsistent" and "it is the estimate of md11_m4.nc, not of this run's example4.nc" in e4.message
    text = " ".join(b.text for b in _banners(rf))
    assert "Example 3, SMACK: the estimate CANNOT BE READ" in text and "Example 4, SMACK: the estimate IS NOT" in text


def test_an_estimate_of_another_record_with_the_same_name_is_not_scored(run_dir, truth, tmp_path):
    """Every run names its records example{N}.nc, so a copy of another run's estimate (same
    example, method, span and file name) passed the name check and was scored (tas 32.7 kt off
    for an MD-11's). The estimate records a summary of the record it was made from; here the
    estimate of another noise draw of this very flight is told apart, and the run's own are not,
    nor one of this record written in degrees and knots (a bit-exact digest called it foreign)."""
    from testbed.estimation import estimate
    from testbed.io import write_flight_data
    from testbed.sensors import load_suite, sense

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    other = sense(truth, load_suite("example3"), seed=99)
    write_flight_data(other, tmp_path / "example3.nc")
    from testbed.io import read_flight_data
    est = estimate(read_flight_data(tmp_path / "example3.nc"), example=3)
    write_flight_data(est.dataset, copy / "estimates" / "example3_smack.nc")
    rf = load_run(copy)
    e3 = rf.estimates[(3, "smack")]
    assert e3.status == "inconsistent" and "its measurements_summary" in e3.message and e3.dataset is None
    assert all(e.status != "inconsistent" for k, e in rf.estimates.items() if k != (3, "smack"))


def test_the_same_record_in_other_units_is_this_runs(run_dir, tmp_path):
    """An estimate of the run's own example-3 record, written by hand in degrees and knots and
    estimated from that file, is this run's (the conversion rounds in the last bits)."""
    from testbed.estimation import estimate
    from testbed.io import read_flight_data, write_flight_data
    from testbed.units import KNOT

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    meas = read_flight_data(copy / "measurements" / "example3.nc")
    hand = meas.copy()
    for c in ("phi", "theta", "psi"):
        hand[c] = ("time", np.degrees(meas[c].values), dict(meas[c].attrs, units="deg",
                                                          sigma=float(np.degrees(meas[c].attrs["sigma"]))))
    write_flight_data(hand, tmp_path / "example3.nc")
    est = estimate(read_flight_data(tmp_path / "example3.nc"), example=3)
    write_flight_data(est.dataset, copy / "estimates" / "example3_smack.nc")
    assert load_run(copy).estimates[(3, "smack")].status == "converged"


# -- the report of one estimate (real flight data: no truth) ----------------------------------
def test_report_of_one_estimate_file_without_truth(run_dir, tmp_path):
    """`testbed report EST.nc --measurements MEAS.nc`: an estimate of real data has no truth;
    its report shows the estimate with its sigmas, verdict, constants, residuals and cost, and
    refuses to draw a measurement record the estimate was not made from."""
    from testbed.report import main
    from testbed.report.estimate_report import fig_estimate_histories

    est = run_dir / "estimates" / "example2_smack.nc"
    meas = run_dir / "measurements" / "example2.nc"
    assert main([str(est), "--measurements", str(meas), "-o", str(tmp_path / "out")]) == 0
    html = (tmp_path / "out" / "example2_smack_report.html").read_text()
    assert (tmp_path / "out" / "example2_smack_report.pdf").stat().st_size > 10_000
    assert {"status", "params", "residuals", "fig-histories", "fig-residuals", "fig-cost"} <= _ids(html)
    assert "IS NOT THE RECORD" not in html and "tas scale factor" in html
    # another example's record is not this estimate's: flagged, not drawn
    assert main([str(est), "--measurements", str(run_dir / "measurements" / "example3.nc"),
                 "-o", str(tmp_path / "other")]) == 0
    other = (tmp_path / "other" / "example2_smack_report.html").read_text()
    assert "IS NOT THE RECORD THIS ESTIMATE WAS MADE FROM" in other
    # beside the estimate by default; the options are for an estimate file only
    copy = tmp_path / "copy.nc"
    shutil.copy(est, copy)
    assert main([str(copy)]) == 0 and (tmp_path / "copy_report.html").is_file()
    assert main([str(run_dir), "--measurements", str(meas)]) == 2
    from testbed.io import read_flight_data

    fig = fig_estimate_histories(read_flight_data(est), ["phi", "psi", "tas", "wind_from"], read_flight_data(meas))
    assert F.text_overlaps(fig) == []
