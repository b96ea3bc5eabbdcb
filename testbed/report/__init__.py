"""Reports built from files: ``testbed report RUN_DIR`` (and ``testbed run``'s last stage).

* :func:`build_report` -- ``RUN_DIR/report.html`` (self-contained) and ``RUN_DIR/report.pdf``
  (A4) from the run's files alone (:mod:`testbed.report.run_report`).
* :mod:`testbed.report.document` -- the document model and its HTML / PDF renderers.
* :mod:`testbed.report.figures` -- the figures (matplotlib, Agg), A4 text width.

Layout of a run directory and of the report: ``docs/report.md``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from testbed.report.run_report import build_report, load_run, run_document

__all__ = ["build_report", "load_run", "run_document", "add_parser", "run", "main"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``report`` verb to an argparse subparsers object (sets ``run``)."""
    p = subparsers.add_parser(
        "report", help="rebuild a run's (or a sweep's) report.html and report.pdf from its files",
        description="Rebuild DIR/report.html and DIR/report.pdf from the files alone; nothing is flown or "
                    "estimated. DIR is a run directory made by `testbed run` (truth.nc, measurements/, "
                    "estimates/, run.json) or a sweep directory made by `testbed sweep` (result.nc).")
    p.add_argument("run_dir", type=Path, metavar="DIR",
                   help="run directory made by `testbed run`, or sweep directory (or its result.nc) made by "
                        "`testbed sweep`")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    """Run the ``report`` verb: 0 when both files were written."""
    from testbed.study.report import build_sweep_report, is_sweep

    if is_sweep(args.run_dir):
        html_path, pdf_path = build_sweep_report(args.run_dir)
    else:
        html_path, pdf_path = build_report(args.run_dir)
    print(f"wrote {html_path} and {pdf_path}")
    return 0


def main(argv=None) -> int:
    """``python -m testbed.report DIR``: ``testbed report``."""
    from testbed.cli import verb_main

    return verb_main("report", argv)
