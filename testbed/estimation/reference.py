"""A generic sparse nonlinear least-squares reference solver for the discretized J' of a Problem.

It minimizes exactly the cost every solver of the testbed minimizes,
``Problem.cost(x0, d) = 1/2 |v|^2`` with ``v = Problem.weighted_residuals(x0, d)`` (a-priori
terms, fitted samples, whitened forcing), with :func:`scipy.optimize.least_squares` (trust
region reflective, ``x_scale="jac"``, tolerances 1e-15) -- no Kalman filter, no information
filter, nothing shared with SMACK but the problem definition -- so that a SMACK (or EKF-RTS)
minimum can be checked against an independent one.

Variables. The problem's decision variables ``(x0, d)`` are mapped one-to-one (linearly) to
the *state* variables ``u = (X_dyn[0..N-1], c)``: the dynamic states at every sample and the
constant parameters once,

    x0 = (X_dyn[0], c),    d_k = X_dyn[k+1] - [Phi_k (X_dyn[k], c)]_dyn,

because then every residual depends on one or two samples only and the Jacobian is block
sparse (a fitted sample of time ``k``: ``X_dyn[k]`` and ``c``; the forcing of interval ``k``:
``X_dyn[k]``, ``X_dyn[k+1]``, ``c``), while in ``(x0, d)`` a sample depends on every earlier
forcing (a dense triangular Jacobian). The constants ``c`` obey ``c' = 0`` (their rows of
``Phi`` are unit rows; checked), so ``Problem.propagate(x0, d)`` reproduces ``X`` and the
residual vector is ``Problem.weighted_residuals(x0, d)`` entry for entry: the same cost, the
same minimum. The Jacobian is analytic, from ``Problem.linearize`` (the measurement
models' partials) and the whitening ``C_k^-1`` of ``Qd_k``; ``jacobian_check`` compares it
with finite differences.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

__all__ = ["solve_reference", "ReferenceSystem", "DENSE_LIMIT"]

#: Up to this many Jacobian entries (rows x columns) the default is least_squares with the
#: exact (dense SVD) subproblem solver; above it the sparse direct Levenberg-Marquardt.
DENSE_LIMIT = 4_000_000


class ReferenceSystem:
    """Residuals and sparse Jacobian of J' in the state variables ``u`` (see module docstring).

    Parameters
    ----------
    problem : Problem
    """

    def __init__(self, problem):
        self.problem = pb = problem
        self.N, self.n, self.nd = pb.N, pb.n, pb.nd
        N, n, nd = self.N, self.n, self.nd
        self.nc = n - nd
        from .smack import _intervals

        self.disc, self.inv = _intervals(pb)        # with the heavy-tailed model's scales, if any
        for Phi, *_ in self.disc:
            if not np.array_equal(Phi[nd:], np.eye(n)[nd:]):
                raise ValueError("reference solver: the constant parameters of the state model are not "
                                 "constant (rows of Phi beyond the dynamic states are not unit rows)")
        # per-interval blocks: d_k = X_dyn[k+1] - A_k X_dyn[k] - B_k c, whitened by Ci_k
        self.A = np.stack([dsc[0][:nd, :nd] for dsc in self.disc])[self.inv]
        self.B = np.stack([dsc[0][:nd, nd:] for dsc in self.disc])[self.inv]
        self.Ci = np.stack([dsc[3] for dsc in self.disc])[self.inv]
        self.sel_prior = np.nonzero(np.diag(pb.P0_inv) > 0)[0]
        self.sqrt_prior = np.sqrt(np.diag(pb.P0_inv)[self.sel_prior])
        self.k_meas, self.j_meas = np.nonzero(pb.mask)  # time-major, as Problem.weighted_residuals
        self.n_u = N * nd + self.nc
        self._pattern()

    # -- variables ------------------------------------------------------------------------
    def col_dyn(self, k):
        return k * self.nd + np.arange(self.nd)

    @property
    def col_c(self):
        return self.N * self.nd + np.arange(self.nc)

    def to_u(self, x0, d) -> np.ndarray:
        X = self.problem.propagate(x0, d)
        return np.concatenate([X[:, :self.nd].ravel(), np.asarray(x0, float)[self.nd:]])

    def states(self, u) -> np.ndarray:
        """Full state history (N, n) of ``u``."""
        Xd = u[: self.N * self.nd].reshape(self.N, self.nd)
        c = u[self.N * self.nd:]
        return np.concatenate([Xd, np.broadcast_to(c, (self.N, self.nc))], axis=1)

    def to_x0_d(self, u):
        X = self.states(u)
        nd = self.nd
        d = X[1:, :nd] - np.einsum("kij,kj->ki", self.A, X[:-1, :nd]) - np.einsum("kij,j->ki", self.B, X[0, nd:])
        return X[0].copy(), d

    # -- residuals and Jacobian -----------------------------------------------------------
    def residuals(self, u) -> np.ndarray:
        """Whitened residuals, equal to ``problem.weighted_residuals(*to_x0_d(u))``."""
        pb = self.problem
        x0, d = self.to_x0_d(u)
        r = pb.residuals(self.states(u))
        fw = np.einsum("kij,kj->ki", self.Ci, d)
        return np.concatenate([pb.prior_whitened(x0), r[pb.mask], fw.ravel()])

    def _pattern(self):
        """Row and column indices of every structural nonzero (values filled by ``jacobian``)."""
        N, nd, nc = self.N, self.nd, self.nc
        rows, cols = [], []
        r0 = 0
        # prior: x0 = (X_dyn[0], c)
        x0_cols = np.concatenate([self.col_dyn(0), self.col_c])
        rows.append(np.arange(len(self.sel_prior)))
        cols.append(x0_cols[self.sel_prior])
        r0 += len(self.sel_prior)
        self.n_prior = len(self.sel_prior)
        # fitted samples: dense over (X_dyn[k], c)
        nm = len(self.k_meas)
        xc = np.concatenate([np.arange(nd)[None, :] + (self.k_meas * nd)[:, None],
                             np.broadcast_to(self.col_c, (nm, nc))], axis=1)  # (nm, n)
        rows.append(np.repeat(r0 + np.arange(nm), self.n))
        cols.append(xc.ravel())
        r0 += nm
        # forcing of interval k: Ci_k [X_dyn[k+1] - A_k X_dyn[k] - B_k c] -> cols (k+1, k, c)
        kk = np.arange(N - 1)
        rr = r0 + kk[:, None] * nd + np.arange(nd)[None, :]  # (N-1, nd)
        blocks = [(kk + 1) * nd, kk * nd]
        for base in blocks:
            c_ = base[:, None, None] + np.arange(nd)[None, None, :]
            rows.append(np.broadcast_to(rr[:, :, None], (N - 1, nd, nd)).ravel())
            cols.append(np.broadcast_to(c_, (N - 1, nd, nd)).ravel())
        if nc:
            rows.append(np.broadcast_to(rr[:, :, None], (N - 1, nd, nc)).ravel())
            cols.append(np.broadcast_to(self.col_c[None, None, :], (N - 1, nd, nc)).ravel())
        r0 += (N - 1) * nd
        self.n_res = r0
        self._rows = np.concatenate(rows)
        self._cols = np.concatenate(cols)

    def jacobian(self, u) -> sp.csr_matrix:
        """Analytic Jacobian ``d residuals / d u`` (sparse CSR, shape (n_res, n_u))."""
        pb = self.problem
        lin = pb.linearize(self.states(u))
        Hs = lin.H[self.k_meas, self.j_meas]  # (nm, n), weighted dy/dx
        vals = [self.sqrt_prior, (-Hs).ravel()]
        vals.append(self.Ci.ravel())
        vals.append((-np.einsum("kij,kjl->kil", self.Ci, self.A)).ravel())
        if self.nc:
            vals.append((-np.einsum("kij,kjl->kil", self.Ci, self.B)).ravel())
        J = sp.coo_matrix((np.concatenate(vals), (self._rows, self._cols)), shape=(self.n_res, self.n_u))
        return J.tocsr()

    def jacobian_check(self, u, step=1e-6) -> float:
        """Largest |analytic - central difference| of the Jacobian, relative to its largest entry."""
        Ja = self.jacobian(u).toarray()
        Jn = np.empty_like(Ja)
        for i in range(self.n_u):
            h = step * max(1.0, abs(u[i]))
            e = np.zeros(self.n_u)
            e[i] = h
            Jn[:, i] = (self.residuals(u + e) - self.residuals(u - e)) / (2 * h)
        return float(np.max(np.abs(Ja - Jn)) / np.max(np.abs(Ja)))


def _sparse_levenberg_marquardt(sysm, u0, tol, max_iterations=200):
    """Levenberg-Marquardt with Jacobi column scaling and a sparse direct augmented-system solve.

    The step minimizes ``|r + J s|^2 + mu |D s|^2`` (``D`` the column norms of ``J``, as
    ``x_scale="jac"``) through the sparse LU of ``[[I, -J D^-1], [D^-1 J', mu I]]`` (Bjorck's
    augmented system: the conditioning of ``J``, not of ``J'J``). ``mu`` falls by 3 after an
    accepted step and rises by 4 after a rejected one. Stops when an accepted step changes
    the cost by at most ``tol`` relative, or the scaled step is below ``tol``.
    """
    from scipy.sparse.linalg import splu

    u = u0.copy()
    r = sysm.residuals(u)
    cost = 0.5 * float(r @ r)
    mu = 1e-8
    nr = len(r)
    for _ in range(max_iterations):
        J = sysm.jacobian(u)
        D = np.sqrt(np.asarray(J.multiply(J).sum(axis=0)).ravel())
        D[D == 0] = 1.0
        Js = J @ sp.diags(1.0 / D)
        while True:
            K = sp.bmat([[sp.identity(nr), -Js], [Js.T, mu * sp.identity(sysm.n_u)]], format="csc")
            sol = splu(K).solve(np.concatenate([r, np.zeros(sysm.n_u)]))
            step = sol[nr:] / D  # y = r + J s (first block), scaled step D s (second)
            un = u + step
            rn = sysm.residuals(un)
            cn = 0.5 * float(rn @ rn)
            if np.isfinite(cn) and cn <= cost:
                break
            mu *= 4.0
            if mu > 1e12:
                return u, cost
        fall = cost - cn
        u, r, cost = un, rn, cn
        mu = max(mu / 3.0, 1e-14)
        if fall <= tol * max(cost, 1e-300) or np.max(np.abs(step * D)) <= tol * (1.0 + np.max(np.abs(u * D))):
            break
    return u, cost


def solve_reference(problem, x0, d, *, tol=1e-15, max_nfev=None, tr_solver=None, verbose=0):
    """Minimize ``problem.cost`` with a generic sparse trust-region least-squares solver.

    Parameters
    ----------
    problem : Problem
    x0 : ndarray, shape (n,)
        Starting initial state (e.g. :func:`~.init.initial_guess`).
    d : ndarray, shape (N-1, nd)
        Starting forcing.
    tol : float
        ``ftol = xtol = gtol`` of :func:`scipy.optimize.least_squares`.
    max_nfev : int, optional
    tr_solver : {"exact", "lsmr", "sparse-direct"}, optional
        "exact" and "lsmr" are :func:`scipy.optimize.least_squares` (trf) with the dense SVD
        or LSMR subproblem solver; "sparse-direct" is :func:`_sparse_levenberg_marquardt`
        (same scaling, sparse LU of the augmented system), for records too long for a dense
        Jacobian: LSMR stalls on the ill-conditioned examples (example 2, 30 s: 0.5 % above
        the minimum after 2000 evaluations). Default: "exact" up to :data:`DENSE_LIMIT`
        Jacobian entries, else "sparse-direct".
    verbose : int

    Returns
    -------
    x0 : ndarray, shape (n,)
    d : ndarray, shape (N-1, nd)
    cost : float
        ``problem.cost(x0, d)`` at the solution.
    """
    sysm = ReferenceSystem(problem)
    u0 = sysm.to_u(x0, d)
    if tr_solver is None:
        tr_solver = "exact" if sysm.n_res * sysm.n_u <= DENSE_LIMIT else "sparse-direct"
    if tr_solver == "sparse-direct":
        u, _ = _sparse_levenberg_marquardt(sysm, u0, tol)
        x0r, dr = sysm.to_x0_d(u)
        return x0r, dr, problem.cost(x0r, dr)
    if tr_solver == "exact":
        jac = lambda u: sysm.jacobian(u).toarray()  # noqa: E731
    else:
        jac = sysm.jacobian
    kw = {} if tr_solver == "exact" else {"tr_options": {"atol": 1e-14, "btol": 1e-14}}
    res = least_squares(sysm.residuals, u0, jac=jac, method="trf", x_scale="jac", ftol=tol, xtol=tol,
                        gtol=tol, max_nfev=max_nfev, tr_solver=tr_solver, verbose=verbose, **kw)
    x0r, dr = sysm.to_x0_d(res.x)
    return x0r, dr, problem.cost(x0r, dr)
