"""Compiled per-step recursions of the SMACK sweeps (numba).

The backward information filter is a recursion over samples on 20-30 state matrices. In
numpy each step is about ten calls on 22 x 22 arrays, and the calls' overhead, not their
arithmetic, set its cost (18-22 us a step, of which about 5 us is arithmetic). The same
algebra compiled (numba, calling the same LAPACK and BLAS) takes a third of that. The
algebra is :mod:`.smack`'s module docstring; the kernels are pure functions of arrays.

Compiled on first use (about 10 s) and cached (numba's cache: beside this file, else in the
user's cache directory, ``NUMBA_CACHE_DIR`` if set), so a later process loads them in ~0.1 s.
Where no cache can be written (a read-only installation run by a user without a home
directory) they are compiled in every process instead.
"""
from __future__ import annotations

import numpy as np
from numba import njit


def _compiled(fn):
    """``fn`` compiled, cached where numba finds a writable cache (it refuses ``cache=True``
    at decoration when there is none: the package's import then failed)."""
    try:
        return njit(cache=True)(fn)
    except RuntimeError:
        return njit(cache=False)(fn)

__all__ = ["backward_sweep", "forward_affine", "propagate_covariance", "sparse_columns", "warm_up"]


def sparse_columns(phis):
    """The nonzeros of each column of each transition: ``(rows, vals, counts)`` of shapes
    (u, n, w), (u, n, w), (u, n), ``w`` the most in a column. The transitions of the chain
    models have at most a chain's length per column, so ``Phi' M Phi`` costs ``O(n^2 w)``
    instead of ``O(n^3)``."""
    nz = np.asarray(phis) != 0.0
    counts = nz.sum(axis=1)                                          # (u, n): per column
    w = max(int(counts.max()), 1)
    order = np.argsort(~nz, axis=1, kind="stable")[:, :w, :]         # each column's nonzero rows first
    vals = np.take_along_axis(np.asarray(phis, float), order, axis=1) * (np.arange(w)[None, :, None] < counts[:, None, :])
    rows = np.ascontiguousarray(np.swapaxes(order, 1, 2), dtype=np.int64)
    vals = np.ascontiguousarray(np.swapaxes(vals, 1, 2))
    counts = np.ascontiguousarray(counts, dtype=np.int64)
    return rows, vals, counts


@_compiled
def _cholesky(S, L):  # pragma: no cover - compiled
    """Lower Cholesky factor of ``S`` into ``L``; False if ``S`` is not positive definite."""
    m = S.shape[0]
    for j in range(m):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        ljj = np.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, m):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / ljj
        for i in range(j):
            L[i, j] = 0.0
    return True


@_compiled
def backward_sweep(M, a, Y, yv, rows, vals, counts, phi_idx, qd_invs, forcing, d, K_out, kappa_out, record_M,
                   record_S, want_gains, want_M, want_S, want_logdet):  # pragma: no cover - compiled
    """Backward information filter over the steps ``j = m-1 ... 0`` of a block.

    Parameters
    ----------
    M, a : ndarray, shape (n, n), (n,)
        Information of the samples after the block's last step (``j = m``), updated in place.
    Y, yv : ndarray, shape (m, n, n), (m, n)
        Each sample's information ``H'R^-1 H`` and ``H'R^-1 r``.
    rows, vals, counts :
        The distinct transitions by their columns' nonzeros (:func:`sparse_columns`);
        ``phi_idx`` (m,) says each interval's (``j -> j+1``).
    qd_invs : ndarray, shape (u, nd, nd)
        The distinct discrete forcing informations, by the same index.
    forcing : bool
        False: no forcing functions (``Qd -> 0``: the sensitivity-equivalent algorithm).
    d : ndarray, shape (m, nd)
        Each interval's discrete forcing.
    K_out, kappa_out : ndarray, shape (m, nd, n), (m, nd)
        Receive the gains (``want_gains``).
    record_M, record_S : ndarray, shape (m, n, n), (m, nd, nd)
        Receive ``M_j`` and ``S_j`` (``want_M``, ``want_S``).

    Returns
    -------
    float
        ``sum_j log det S_j`` (0 unless ``want_logdet``).

    With ``L L' = S`` and ``W = L^-1 [E'M, E'a]``: ``M~ = M - W'W``, ``alpha~ = alpha - W' w``
    (``w`` W's last column), the gains ``L'^-1 W``. A forcing information that is not positive
    definite (rounding, at the edge) takes an LU solve instead.
    """
    m = Y.shape[0]
    n = M.shape[0]
    nd = qd_invs.shape[1]
    lds = 0.0
    S = np.empty((nd, nd))
    L = np.empty((nd, nd))
    W = np.empty((nd, n + 1))
    G = np.empty((nd, n + 1))
    Mt = np.empty((n, n))
    Ut = np.empty((n, n))
    at = np.empty(n)
    T = np.empty((n, n))
    for j in range(m - 1, -1, -1):
        if forcing:
            S[:, :] = qd_invs[phi_idx[j]]
            for r in range(nd):
                for c in range(nd):
                    S[r, c] += M[r, c]
            if want_S:
                record_S[j] = S
            if _cholesky(S, L):
                # W = L^-1 [E'M, E'a] (forward substitution, by rows)
                for r in range(nd):
                    for c in range(n):
                        W[r, c] = M[r, c]
                    W[r, n] = a[r]
                    for k in range(r):
                        lrk = L[r, k]
                        for c in range(n + 1):
                            W[r, c] -= lrk * W[k, c]
                    inv_l = 1.0 / L[r, r]
                    for c in range(n + 1):
                        W[r, c] *= inv_l
                # M~ = M - W'W, alpha~ = alpha - W'w (rank-one updates by rows)
                for r in range(n):
                    for c in range(n):
                        Mt[r, c] = M[r, c]
                    at[r] = a[r]
                for k in range(nd):
                    wn = W[k, n]
                    for r in range(n):
                        wr = W[k, r]
                        at[r] -= wr * wn
                        for c in range(n):
                            Mt[r, c] -= wr * W[k, c]
                if want_gains:
                    # G = L'^-1 W (back substitution, by rows): [K, kappa]
                    for r in range(nd - 1, -1, -1):
                        for c in range(n + 1):
                            G[r, c] = W[r, c]
                        for k in range(r + 1, nd):
                            lkr = L[k, r]
                            for c in range(n + 1):
                                G[r, c] -= lkr * G[k, c]
                        inv_l = 1.0 / L[r, r]
                        for c in range(n):
                            K_out[j, r, c] = G[r, c] * inv_l
                            G[r, c] *= inv_l
                        G[r, n] *= inv_l
                        kappa_out[j, r] = G[r, n]
                if want_logdet:
                    for i in range(nd):
                        lds += 2.0 * np.log(L[i, i])
            else:
                rhs = np.empty((nd, n + 1))
                rhs[:, :n] = M[:nd, :]
                rhs[:, n] = a[:nd]
                if not (np.all(np.isfinite(S)) and np.all(np.isfinite(rhs))):
                    # a linearization that is not finite: NaN information, as numpy's algebra
                    # gave (the iteration then ends saying no step lowers J'), and NaN in every
                    # output row not reached (not the previous iteration's values)
                    M[:, :] = np.nan
                    a[:] = np.nan
                    for r in range(j + 1):
                        if want_M:
                            record_M[r] = np.nan
                        if want_S:
                            record_S[r] = np.nan
                        if want_gains:
                            K_out[r] = np.nan
                            kappa_out[r] = np.nan
                    return np.nan
                GL = np.linalg.solve(S, rhs)                     # S^-1 [E'M, E'a]
                if want_gains:
                    K_out[j] = GL[:, :n]
                    kappa_out[j] = GL[:, n]
                ME = np.ascontiguousarray(M[:, :nd])
                Mt[:, :] = M - ME @ np.ascontiguousarray(GL[:, :n])
                at[:] = a - ME @ np.ascontiguousarray(GL[:, n])
                if want_logdet:
                    lds += np.log(abs(np.linalg.det(S)))
            # alpha~ - M~ E d_j: the forcing offset of the interval
            for r in range(n):
                t = 0.0
                for k in range(nd):
                    t += Mt[r, k] * d[j, k]
                at[r] -= t
        else:
            Mt[:, :] = M
            at[:] = a
        # M = Y + Phi' M~ Phi (symmetrized: the information spans ~1e12, asymmetry feeds back),
        # alpha = -y + Phi' alpha~, by the columns' nonzeros of Phi
        u = phi_idx[j]
        for i in range(n):                     # T = Phi' M~ (rows of M~ combined), alpha = Phi' alpha~
            ai = 0.0
            for c in range(n):
                T[i, c] = 0.0
            for q in range(counts[u, i]):
                r_ = rows[u, i, q]
                v = vals[u, i, q]
                ai += v * at[r_]
                for c in range(n):
                    T[i, c] += v * Mt[r_, c]
            a[i] = ai - yv[j, i]
        for r in range(n):                     # Ut = T'
            for c in range(n):
                Ut[r, c] = T[c, r]
        for i in range(n):                     # Mt = Phi' Ut = Phi' M~ Phi (M~ symmetric)
            for c in range(n):
                Mt[i, c] = 0.0
            for q in range(counts[u, i]):
                r_ = rows[u, i, q]
                v = vals[u, i, q]
                for c in range(n):
                    Mt[i, c] += v * Ut[r_, c]
        for r in range(n):
            for c in range(n):
                M[r, c] = 0.5 * (Mt[r, c] + Mt[c, r]) + Y[j, r, c]
        if want_M:
            record_M[j] = M
    return lds


@_compiled
def forward_affine(A, c, dx, out, with_c):  # pragma: no cover - compiled
    """``dx_{j+1} = A_j dx_j + c_j`` for ``j = 0 ... m-1`` from ``dx`` (n,), into ``out`` (m, n);
    returns the last."""
    m, n = A.shape[0], A.shape[1]
    x = dx.copy()
    for j in range(m):
        for r in range(n):
            t = c[j, r] if with_c else 0.0
            for k in range(n):
                t += A[j, r, k] * x[k]
            out[j, r] = t
        x[:] = out[j]
    return x


@_compiled
def propagate_covariance(A, S, P):  # pragma: no cover - compiled
    """``P_{j+1} = A_j P_j A_j' + E S_j^-1 E'`` (symmetrized) for ``j = 0 ... m-1``, in place
    in ``P`` (m+1, n, n) from ``P[0]``; ``S`` (m, nd, nd). False (``P`` partly filled) where
    an ``S_j`` is not positive definite."""
    m, n = A.shape[0], A.shape[1]
    nd = S.shape[1]
    L = np.empty((nd, nd))
    Li = np.empty((nd, nd))
    W = np.empty((n, n))
    for j in range(m):
        if not _cholesky(S[j], L):
            return False
        # Li = L^-1 (lower), S^-1 = Li' Li
        for c in range(nd):
            for r in range(nd):
                Li[r, c] = 0.0
            Li[c, c] = 1.0 / L[c, c]
            for r in range(c + 1, nd):
                t = 0.0
                for k in range(c, r):
                    t -= L[r, k] * Li[k, c]
                Li[r, c] = t / L[r, r]
        for r in range(n):                     # W = A P
            for c in range(n):
                W[r, c] = 0.0
            for k in range(n):
                ark = A[j, r, k]
                if ark != 0.0:
                    for c in range(n):
                        W[r, c] += ark * P[j, k, c]
        for r in range(n):                     # P' = W A'
            for c in range(n):
                t = 0.0
                for k in range(n):
                    t += W[r, k] * A[j, c, k]
                P[j + 1, r, c] = t
        for r in range(nd):                    # + S^-1 on the forcing block
            for c in range(nd):
                t = 0.0
                for k in range(max(r, c), nd):
                    t += Li[k, r] * Li[k, c]
                P[j + 1, r, c] += t
        for r in range(n):
            for c in range(r + 1, n):
                t = 0.5 * (P[j + 1, r, c] + P[j + 1, c, r])
                P[j + 1, r, c] = t
                P[j + 1, c, r] = t
    return True


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel with the argument types the passes
    use, on tiny arrays: a long job calls it first, so that its first estimate's wall time is
    the estimate's, not the one-time compilation's (about 10 s)."""
    n, nd, m = 3, 2, 2
    e3, e2 = np.empty((0, 1, 1)), np.empty((0, 1))
    M = np.eye(n)
    Y = np.broadcast_to(np.eye(n), (m, n, n)).copy()
    rows, vals, counts = sparse_columns(np.eye(n)[None])
    qd = np.broadcast_to(np.eye(nd), (1, nd, nd)).copy()
    idx = np.zeros(m, np.int64)
    K, kap = np.zeros((m, nd, n)), np.zeros((m, nd))
    backward_sweep(M.copy(), np.zeros(n), Y, np.zeros((m, n)), rows, vals, counts, idx, qd, True, np.zeros((m, nd)),
                   K, kap, Y.copy(), np.zeros((m, nd, nd)), True, True, True, True)
    backward_sweep(M.copy(), np.zeros(n), Y, np.zeros((m, n)), rows, vals, counts, idx, qd, False, np.zeros((m, nd)),
                   e3, e2, e3, e3, False, False, False, False)
    forward_affine(Y, np.zeros((m, n)), np.zeros(n), np.zeros((m, n)), True)
    P = np.zeros((m + 1, n, n))
    P[0] = np.eye(n)
    propagate_covariance(Y, np.broadcast_to(np.eye(nd), (m, nd, nd)).copy(), P)
