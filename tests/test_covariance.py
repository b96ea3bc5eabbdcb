"""The smoothed covariance from the solver's last backward filter equals the recomputed one."""
from __future__ import annotations

import numpy as np

from testbed.estimation import estimate, smack
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth


def test_reused_backward_filter_gives_the_recomputed_covariance():
    res = estimate(sense(kinematic_truth(), load_suite("example1"), seed=5), example=1)
    pb, sol = res.problem, res.solution
    assert sol.backward_info is not None
    P_reused = smack.smoothed_covariance(pb, sol.X, backward=sol.backward_info)
    P_fresh = smack.smoothed_covariance(pb, sol.X)
    # The reused filter is linearized at the last nominal, one converged step (J' falls by
    # < 1e-9 relative) from X; measured: sigmas agree to 1.1e-4 at worst. A linearized
    # sigma means nothing finer than ~1 %, so 1e-3 is the tolerance.
    sd_r = np.sqrt(np.einsum("kii->ki", P_reused))
    sd_f = np.sqrt(np.einsum("kii->ki", P_fresh))
    np.testing.assert_allclose(sd_r, sd_f, rtol=1e-3)
