"""Sensor-error studies on dask.distributed (``testbed sweep``).

* :mod:`testbed.study.spec` -- study files (TOML, strict) and their grid of points.
* :mod:`testbed.study.tasks` -- picklable task specs and the worker function.
* :mod:`testbed.study.store` -- per-chunk NetCDF files, resume, the combined result.
* :mod:`testbed.study.engine` -- :func:`run_sweep`: a local or remote dask cluster.
* :mod:`testbed.study.report` -- figures and tables from a sweep's ``result.nc``.
* :mod:`testbed.study.cli` -- the ``sweep`` verb (``add_parser``, ``run``).
"""
from testbed.study.spec import Axis, Study, load_study, parse_study

__all__ = ["Axis", "Study", "load_study", "parse_study", "run_sweep"]


def __getattr__(name):
    # The engine imports dask lazily: reading a study or a result must not need it.
    if name == "run_sweep":
        from testbed.study.engine import run_sweep

        return run_sweep
    raise AttributeError(name)
