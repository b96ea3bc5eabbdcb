"""Observability before iterating: which states and parameters the data determine.

The information the fitted channels carry about the initial state (and the appended
constants) along the first nominal solution is ``A = P0^-1 + M_0`` of the backward
information filter: with the forcing functions (the smoothing problem actually solved) and
without them (``Qd = 0``, Eqs. 4-5: ``sum Phi' H' R^-1 H Phi``, the deterministic-trajectory
information). Both are Jacobi-scaled (unit diagonal, so units do not matter) and
eigen-decomposed: the rank, the condition number and the weakest directions, named as
combinations of states, tell what the measurement set and maneuver determine.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .measurement import state_unit
from .smack import _scaled_eig, backward_pass, implausible_sigmas

__all__ = ["ObservabilityReport", "check_observability", "observability_report"]


@dataclass
class ObservabilityReport:
    """Result of :func:`check_observability`.

    Attributes
    ----------
    names : list of str
        States of the model (in order).
    dropped : list of str
        States no fitted channel sees (left out of the model: unobservable).
    rank, rank_deterministic : int
        Numerical rank of the scaled information with / without forcing functions.
    condition, condition_deterministic : float
    sigma0 : dict
        1-sigma of each initial state / parameter from the information with forcing.
    weak : list of (float, str)
        Weakest directions (scaled eigenvalue relative to the largest, description).
    """

    names: list
    dropped: list
    rank: int
    rank_deterministic: int
    condition: float
    condition_deterministic: float
    sigma0: dict
    weak: list = field(default_factory=list)
    rel_tol: float = 1e-12
    notes: list = field(default_factory=list)
    #: Set by the caller when turning the nominal about the vertical leaves J' flat: the
    #: heading is not determined although the information's rank is full (api.check_heading).
    heading_undetermined: str | None = None
    #: ``(name, sigma)`` of states whose 1-sigma is beyond any physical value
    #: (:func:`~.smack.implausible_sigmas`): not determined, whatever the rank says.
    implausible: list = field(default_factory=list)

    @property
    def full_rank(self) -> bool:
        return self.rank == len(self.names)

    @property
    def determined(self) -> bool:
        """Full rank, every sigma within physical values, and a heading that J' sees."""
        return self.full_rank and not self.implausible and not self.heading_undetermined

    def __str__(self) -> str:
        lines = [f"states in the model: {len(self.names)}"]
        if self.dropped:
            lines.append(f"unobservable, left out (no fitted channel sees them): {', '.join(self.dropped)}")
        lines.append(f"information with forcing functions: rank {self.rank}/{len(self.names)}, "
                     f"condition {self.condition:.3g}")
        lines.append(f"information without forcing (deterministic trajectory): rank "
                     f"{self.rank_deterministic}/{len(self.names)}, condition {self.condition_deterministic:.3g}")
        lines.append("weakest directions (scaled eigenvalue / largest):")
        for lam, desc in self.weak:
            lines.append(f"  {lam:9.2e}  {desc}{'   <- NOT determined' if lam < self.rel_tol else ''}")
        lines.append("1-sigma of initial states and parameters (with forcing):")
        for k, v in self.sigma0.items():
            unit = state_unit(k)
            shown = f"  {k:18s} {v:.4g} {unit}"
            if unit.startswith("rad"):
                shown += f"  ({np.degrees(v):.4g} deg{unit[3:]})"        # the angles as people read them
            lines.append(shown)
        if self.implausible:
            lines.append("NOT determined, whatever the rank (1-sigma beyond any physical value, SI): "
                         + ", ".join(f"{nm} {sg:.3g}" for nm, sg in self.implausible))
        lines += self.notes
        if self.heading_undetermined:
            lines.append("HEADING " + self.heading_undetermined + " (at this nominal; the rank above is the "
                         "Gauss-Newton information's, which counts the turned forcing as curvature)")
        return "\n".join(lines)


def _rank_cond(A, rel):
    lam, V, D = _scaled_eig(A)
    lmax = max(lam.max(), 1e-300)
    rank = int(np.sum(lam > rel * lmax))
    cond = float(lmax / lam.min()) if lam.min() > 0 else float("inf")
    return rank, cond, lam / lmax, V, D


def check_observability(problem, X, d, *, rel_tol=1e-12, n_weak=5) -> ObservabilityReport:
    """Observability report of a problem at a nominal solution (e.g. the initial guess).

    Parameters
    ----------
    problem : Problem
    X : ndarray, shape (N, n)
        Nominal state history (the linearization point).
    d : ndarray, shape (N-1, nd)
    rel_tol : float
        Scaled eigenvalues below ``rel_tol`` count as not determined.
    n_weak : int
        Number of weakest directions listed.
    """
    M0, _, _, _, _ = backward_pass(problem, X, d)
    Md, _, _, _, _ = backward_pass(problem, X, d, forcing=False)
    return observability_report(problem, problem.P0_inv + M0, problem.P0_inv + Md, rel_tol=rel_tol,
                                n_weak=n_weak)


def observability_report(problem, A, Ad, *, rel_tol=1e-12, n_weak=5) -> ObservabilityReport:
    """The report of the initial-state information with (``A``) and without (``Ad``) the
    forcing functions, both (n, n) over ``problem.names`` (any attitude model)."""
    rank, cond, lam, V, D = _rank_cond(A, rel_tol)
    rank_d, cond_d, _, _, _ = _rank_cond(Ad, rel_tol)
    weak = []
    for i in np.argsort(lam)[:n_weak]:
        v = V[:, i] / D
        v = v / np.abs(v).max()
        # name components by their share of the scaled direction
        vs = V[:, i]
        order = np.argsort(-np.abs(vs))[:3]
        desc = " ".join(f"{'+' if vs[j] >= 0 else '-'}{abs(vs[j]):.2f} {problem.names[j]}" for j in order)
        weak.append((float(lam[i]), desc.lstrip("+")))
    lam_full, Vf, Df = _scaled_eig(A)
    lmax = max(lam_full.max(), 1e-300)
    lam_c = np.maximum(lam_full, 1e-14 * lmax)
    P = ((Vf / lam_c) @ Vf.T) / np.outer(Df, Df)
    sigma0 = {nm: float(np.sqrt(max(P[i, i], 0.0))) for i, nm in enumerate(problem.names)}
    return ObservabilityReport(names=list(problem.names), dropped=list(problem.dropped), rank=rank,
                               rank_deterministic=rank_d, condition=cond, condition_deterministic=cond_d,
                               sigma0=sigma0, weak=weak, rel_tol=rel_tol, notes=_heading_notes(problem, sigma0),
                               implausible=implausible_sigmas(A, problem.names))


def _heading_notes(problem, sigma0):
    """What determines the heading when neither it nor a position is measured."""
    if "psi" not in problem.names or "psi" in problem.channels:
        return []
    if {"range", "bearing", "north", "east", "vn", "ve"} & set(problem.channels):
        return [f"heading (psi): 1-sigma {np.degrees(sigma0['psi']):.2g} deg, from the measured "
                "horizontal track (radar/position/velocity) through the air data and winds"]
    return [f"heading (psi): 1-sigma {np.degrees(sigma0['psi']):.2g} deg at this nominal. Nothing measures "
            "it directly: the air data rotated to NED plus the wind must integrate like the rotated "
            "accelerometers, and a heading error changes that only through the wind's VARIATION along "
            "the flight ((I - R(dpsi)) dw/dt) and the Coriolis term (2 Omega x v, ~0.03 m/s2). The cost is "
            "flat and curved in heading, so this Gauss-Newton sigma understates the real spread (example 2 "
            "on the default flight with the preset noise: ~15 deg seed to seed); the estimate reports the "
            "heading's profile-likelihood sigma instead (estimation/profile.py)."]
