"""State estimation for flight-data analysis: SMACK (Bach & Wingrove 1985) and its problem definition.

Layers (pure functions below, I/O only in ``api``):

* :mod:`.state_models` -- the linear Euler state model, exact discretization (Van Loan).
* :mod:`.measurement` -- h(x) of every contract channel with analytic partials.
* :mod:`.problem` -- :class:`Problem`, the discretized cost ``cost(x0, d)`` every solver minimizes.
* :mod:`.smack` -- backward information filter / forward pass iteration, smoothed covariance.
* :mod:`.profile` -- the heading's profile likelihood where only the wind's variation fixes it.
* :mod:`.observability` -- the ``--check`` report.
* :mod:`.examples` -- Table 1 as configurations; :mod:`.config` -- estimation TOML files.
* :mod:`testbed.metrics` -- Table-2 error statistics, normalized errors.
* :mod:`.api` -- :func:`estimate`, :data:`METHODS`, the ``estimate`` CLI verb.
"""
from .api import METHODS, EstimateResult, add_parser, estimate, run
from .config import EstimationConfig, EstimationConfigError, config_to_toml, load_config
from .examples import TABLE1, example_config
from .observability import ObservabilityReport, check_observability
from .problem import Problem, build_problem

__all__ = ["METHODS", "EstimateResult", "estimate", "add_parser", "run", "EstimationConfig",
           "EstimationConfigError", "load_config", "config_to_toml", "TABLE1", "example_config",
           "Problem", "build_problem", "ObservabilityReport", "check_observability"]
