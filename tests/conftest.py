"""Fixtures shared by several test modules."""
from __future__ import annotations

import signal

import pytest

from testbed.synthetic import kinematic_truth

# A test run started in the background by a non-interactive shell (`cmd &`, nohup) inherits
# SIGINT ignored, and Python then installs no KeyboardInterrupt handler: the tests of Ctrl-C
# handling would see nothing. Restore Python's own handler (children spawned later get the
# default disposition back on exec).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def flat_truth():
    """The analytic rising turn without its site (``origin_*`` attributes dropped): flat-Earth
    by construction, so the estimator's ``earth_model = "auto"`` is the paper's flat model
    too and there is no modelling error. Do not modify it (shared by the session)."""
    tr = kinematic_truth()
    for a in ("origin_lat", "origin_lon", "origin_alt"):
        tr.attrs.pop(a, None)
    return tr
