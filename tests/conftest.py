"""Fixtures shared by several test modules."""
from __future__ import annotations

import pytest

from testbed.synthetic import kinematic_truth


@pytest.fixture(scope="session")
def flat_truth():
    """The analytic rising turn without its site (``origin_*`` attributes dropped): flat-Earth
    by construction, so the estimator's ``earth_model = "auto"`` is the paper's flat model
    too and there is no modelling error. Do not modify it (shared by the session)."""
    tr = kinematic_truth()
    for a in ("origin_lat", "origin_lon", "origin_alt"):
        tr.attrs.pop(a, None)
    return tr
