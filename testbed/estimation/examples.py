"""The paper's five examples (Bach & Wingrove 1985, Table 1) as estimation configurations.

Table 1 as data: for each example, which channel groups are measured (fitted, or taken as
known inputs for the winds) and which quantities are estimated. ``--example N`` fits
exactly the measured channels, whatever else the file holds.
"""
from __future__ import annotations

from .config import DEFAULT_FORCING, EstimationConfig, EstimationConfigError

__all__ = ["GROUPS", "TABLE1", "example_config"]

#: Channel groups of Table 1.
GROUPS = {
    "accelerations": ("ax", "ay", "az"),
    "angular_velocities": ("p", "q", "r"),
    "radar": ("range", "bearing", "h"),
    "winds": ("wind_n", "wind_e", "wind_d"),
    "euler_angles": ("phi", "theta", "psi"),
    "air_data": ("tas", "alpha", "beta"),
}

#: Table 1: per example, group -> "measured" | "estimated" (absent: not used).
TABLE1 = {
    1: {"accelerations": "measured", "radar": "measured", "winds": "estimated",
        "euler_angles": "measured", "air_data": "measured"},
    2: {"accelerations": "measured", "angular_velocities": "measured", "winds": "measured",
        "euler_angles": "estimated", "air_data": "measured"},
    3: {"radar": "measured", "winds": "measured", "euler_angles": "measured", "air_data": "estimated"},
    4: {"accelerations": "measured", "radar": "measured", "winds": "measured",
        "euler_angles": "measured", "air_data": "estimated"},
    5: {"accelerations": "measured", "angular_velocities": "measured", "radar": "measured",
        "winds": "measured", "euler_angles": "estimated", "air_data": "estimated"},
}



def example_config(n: int, *, attitude: str = "euler", method: str = "smack",
                   forcing: dict | None = None) -> EstimationConfig:
    """Estimation configuration of paper example ``n`` (1..5).

    Measured winds are known inputs; example 2 also estimates the alpha and beta biases
    and the tas scale factor (the air-data calibration of Table 1's footnote).
    """
    if n not in TABLE1:
        raise EstimationConfigError(f"--example {n}", "example", f"expected 1..5, got {n!r}")
    row = TABLE1[n]
    fit = tuple(c for g, use in row.items() if use == "measured" and g != "winds" for c in GROUPS[g])
    known = GROUPS["winds"] if row.get("winds") == "measured" else ()
    estimated = tuple(c for g, use in row.items() if use == "estimated" for c in GROUPS[g])
    extra = {}
    if n == 2:
        # heading is seen only through the wind's variation: a long, flat valley, which the
        # SMACK method follows by its search along the heading's profile (profile.py): 26-49
        # iterations on the default flight (seeds 1-20), 34-53 on the C172x turn (seeds 1-6)
        extra = dict(bias=("alpha", "beta"), scale_factor=("tas",), max_iterations=500)
    return EstimationConfig(fit=fit, known_inputs=known, forcing=dict(forcing or DEFAULT_FORCING),
                            attitude=attitude, method=method, example=n, estimated=estimated,
                            source=f"--example {n}", **extra)
