"""Reports built from files: ``testbed report RUN_DIR`` (and ``testbed run``'s last stage).

* :func:`build_report` -- ``DIR/report.html`` (self-contained) and ``DIR/report.pdf`` (A4)
  from the files alone, of a run directory (:mod:`testbed.report.run_report`) or a sweep
  directory (:mod:`testbed.study.report`).
* :mod:`testbed.report.document` -- the document model and its HTML / PDF renderers.
* :mod:`testbed.report.figures` -- the figures (matplotlib, Agg), A4 text width.

Layout of a run directory and of the report: ``docs/report.md``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from testbed.report.run_report import build_run_report, load_run, run_document

__all__ = ["build_report", "build_run_report", "load_run", "run_document", "add_parser", "run", "main"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``report`` verb to an argparse subparsers object (sets ``run``)."""
    p = subparsers.add_parser(
        "report", help="rebuild a run's (or a sweep's, or one estimate's) report.html and report.pdf from its files",
        description="Rebuild DIR/report.html and DIR/report.pdf from the files alone; nothing is flown or "
                    "estimated. DIR is a run directory made by `testbed run` (truth.nc, measurements/, "
                    "estimates/, run.json) or a sweep directory made by `testbed sweep` (result.nc). Given one "
                    "estimate file instead (an estimate of real flight data, with no truth), the report shows "
                    "the estimate, its sigmas, verdict, instrument errors, residuals and cost.")
    p.add_argument("run_dir", type=Path, metavar="DIR",
                   help="run directory made by `testbed run`, sweep directory (or its result.nc) made by "
                        "`testbed sweep`, or one estimate file (kind = estimate: real flight data, no truth)")
    p.add_argument("--measurements", type=Path, default=None, metavar="MEAS.nc",
                   help="with an estimate file: the measurement file it was made from (checked against the "
                        "estimate, then drawn beside it)")
    p.add_argument("-o", "--output-dir", type=Path, default=None, metavar="OUT",
                   help="with an estimate file: where its report goes (default: beside the estimate, "
                        "NAME_report.html and NAME_report.pdf)")
    p.set_defaults(run=run)
    return p


def build_report(path, *, measurements=None, output_dir=None) -> tuple[Path, Path]:
    """``report.html`` and ``report.pdf`` of a run directory (made by ``testbed run``) or of a
    sweep directory or its ``result.nc`` (made by ``testbed sweep``), from the files alone.

    Returns
    -------
    (html_path, pdf_path)

    Raises
    ------
    FlightDataError
        A file is missing or unreadable, or a sweep directory has no combined result.
    """
    from testbed.errors import FlightDataError
    from testbed.study.report import build_sweep_report, result_kind

    d = Path(path)
    expected = ("expected a run directory made by `testbed run`, or a sweep directory (or its result.nc) "
                "made by `testbed sweep`")
    if not d.exists():
        raise FlightDataError(f"{d}: does not exist; {expected}")
    if not d.is_dir():  # only a sweep's result file may be given instead of its directory
        try:
            kind = result_kind(d)
        except FlightDataError as exc:
            raise FlightDataError(f"{exc}: {d} is not a directory, nor a sweep result; {expected}") from None
        if kind == "sweep":
            _only_for_estimates(measurements, output_dir, d)
            return build_sweep_report(d)
        if kind == "estimate":
            from testbed.report.estimate_report import build_estimate_report

            return build_estimate_report(d, measurements, output_dir)
        what = f"a NetCDF file of kind {kind!r}" if kind else "a NetCDF file"
        raise FlightDataError(f"{d}: not a directory ({what}); {expected}")
    _only_for_estimates(measurements, output_dir, d)
    if (d / "result.nc").is_file():
        try:
            kind = result_kind(d / "result.nc")
        except FlightDataError as exc:  # damaged, not missing: say so, and how to rewrite it
            raise FlightDataError(f"{exc}: {d} is a sweep directory whose result is damaged or truncated; "
                                  "run the same `testbed sweep` command again: it rewrites result.nc from "
                                  "the chunks") from None
        if kind == "sweep":
            return build_sweep_report(d)
    if d.is_dir() and not (d / "truth.nc").exists() and ((d / "study.toml").is_file() or (d / "chunks").is_dir()):
        # a sweep directory (study.toml, chunks/) whose result was never combined: a sweep
        # killed outright (SIGKILL, a lost node) before it wrote result.nc
        n = len(list((d / "chunks").glob("*.nc"))) if (d / "chunks").is_dir() else 0
        raise FlightDataError(f"{d / 'result.nc'}: missing: {d} is a sweep directory ({n} finished chunk"
                              f"{'s' if n != 1 else ''} in {d / 'chunks'}) whose result was never written -- the "
                              "sweep was stopped before it could combine them; run the same `testbed sweep` "
                              "command again: it resumes from the chunks and writes result.nc")
    return build_run_report(d)


def _only_for_estimates(measurements, output_dir, d):
    if measurements is not None or output_dir is not None:
        from testbed.config import ConfigError

        raise ConfigError("<command line>", "--measurements" if measurements is not None else "--output-dir",
                          f"is for the report of one estimate file; {d} is a run or sweep, whose report is "
                          "written in its own directory from its own files")


def run(args) -> int:
    """Run the ``report`` verb: 0 when both files were written."""
    html_path, pdf_path = build_report(args.run_dir, measurements=getattr(args, "measurements", None),
                                       output_dir=getattr(args, "output_dir", None))
    print(f"wrote {html_path} and {pdf_path}")
    return 0


def main(argv=None) -> int:
    """``python -m testbed.report DIR``: ``testbed report``."""
    from testbed.cli import verb_main

    return verb_main("report", argv)
