"""Slow: the paper's Table 2 on JSBSim truth over 20 noise seeds (SMACK, all five examples).

Bar per Table-2 entry: the deviation within 2x the paper's, or within 1.5x its Cramer-Rao
floor (the smoother's 1-sigma at the optimum: the preset noise is larger than the paper's,
so the paper's numbers are not reachable for every entry); honest sigmas (RMS normalized
error); example 2's air-data calibration within 3 sigma of the applied values.
"""
from __future__ import annotations

import numpy as np
import pytest

from testbed.estimation.table2_study import format_table2_study, table2_study

#: Entries that miss the bar today, and why (docs/estimation.md, "Table 2"). The test fails
#: on any other miss; an entry here that starts passing is reported by the failure message
#: of the Table-2 test so the list is kept true.
KNOWN_GAPS = {
    # (example, state) -> the bar it misses. Empty since the heading's profile likelihood
    # (estimation/profile.py) made example 2's yaw sigma honest: NEES 7.06 -> 1.31 (its mean
    # error of -16 deg, a bias of the joint optimum, is inside the 16-deg profile sigma).
}

#: RMS normalized error bounds: 20 records of 181 strongly time-correlated samples are some
#: 40-100 independent chi^2 terms, so an honest covariance gives 1 +- 0.2 (2 sigma); the
#: linearization and the tuned (not true) Q widen that to [0.5, 1.7].
NEES_BOUNDS = (0.5, 1.7)


@pytest.fixture(scope="module")
def study():
    from testbed.sim.fly import fly_cached
    return table2_study(fly_cached(), seeds=range(20), methods=("smack",), examples=(1, 2, 3, 4, 5))


def _misses(study):
    m = study.sel({"method": "smack"})
    out = {}
    for k in m["entry"].values:
        e = m.sel(entry=k)
        key = (int(e.example), str(e.quantity.values))
        why = []
        dev, paper, crb, nees = float(e.dev), float(e.paper_dev), float(e.crb), float(e.nees)
        if not (dev <= 2.0 * paper or dev <= 1.5 * crb):
            why.append("dev/CRB")
        if not NEES_BOUNDS[0] < nees < NEES_BOUNDS[1]:
            why.append("NEES")
        if why:
            out[key] = why
    return out


@pytest.mark.slow
def test_table2_over_seeds_meets_the_bar(study):
    print(format_table2_study(study))
    m = study.sel({"method": "smack"})
    assert np.all(m.converged_fraction.values == 1.0), m.converged_fraction.values
    misses = _misses(study)
    unexpected = {k: v for k, v in misses.items() if k not in KNOWN_GAPS}
    assert not unexpected, f"Table-2 entries missing the bar: {unexpected}\n{format_table2_study(study)}"
    # the list is kept true: an entry that starts passing must leave it
    fixed = [k for k in KNOWN_GAPS if k not in misses]
    assert not fixed, f"entries now meet the bar; remove them from KNOWN_GAPS: {fixed}"
    # example 2: alpha/beta bias and tas scale factor within 3 sigma of the applied values
    for p in m["parameter"].values:
        x = m.sel(parameter=p)
        z = (x.param_estimate.values - x.param_applied.values) / x.param_sigma.values
        assert np.mean(np.abs(z) < 3.0) >= 0.95, (p, z)
        # and not a constant: the applied values are the preset's (0.5 deg, -0.5 deg, 2 %)
        assert np.all(x.param_applied.values != 0.0)
