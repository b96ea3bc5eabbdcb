"""State models of the SMACK smoother (paper Eqs. 13-14): pure, linear, exactly discretized.

The Euler state model (Bach & Wingrove 1985, Eqs. 13-14) is a set of integrator chains:

* attitude, per axis ``a`` in (phi, theta, psi): ``[a, a_dot, a_ddot]``, ``a''' = w_a``;
* position, per axis ``p`` in (north, east, h): ``[p, p_dot, p_ddot]``, ``p''' = w_p``
  (``h`` is altitude, up positive, as in the file contract; ``vd = -h_dot``);
* winds ``[wind_n, wind_e, wind_d]`` (down positive), ``wind' = w_wind`` (random walk);
* appended constants (biases, scale factors, delays): ``c' = 0``.

``f_x = F`` is constant along any trajectory, so the transition over an interval ``dt`` is
``Phi = expm(F dt)`` exactly, and the forcing-function cost of the interval is exact too:
the continuous forcing of least energy ``1/2 int w' Q^-1 w dt`` that carries ``x_k`` to
``x_{k+1}`` costs ``1/2 d' Qd^-1 d`` with ``d = x_{k+1} - Phi x_k`` and ``Qd`` the
controllability Gramian ``int_0^dt expm(F s) G Q G' expm(F' s) ds`` (Van Loan). The
discrete problem's unknown forcing is therefore ``d_k`` restricted to the states that
carry noise (the "dynamic" states); constants carry none.

States that no fitted channel sees, directly or through the chain they drive, are left
out of the model (e.g. position in the paper's example 2): they are unobservable and their
least-squares value is arbitrary, so carrying them would only make ``M`` singular.
"""
from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ATTITUDE_AXES",
    "POSITION_AXES",
    "WIND_STATES",
    "FORCING_GROUPS",
    "euler_chains",
    "LinearStateModel",
    "build_euler_model",
]

ATTITUDE_AXES = ("phi", "theta", "psi")
POSITION_AXES = ("north", "east", "h")
WIND_STATES = ("wind_n", "wind_e", "wind_d")
#: Forcing-function groups and the chain heads they drive; the weight (spectral density) of
#: each group is one number per axis in the configuration.
FORCING_GROUPS = {
    "attitude": ATTITUDE_AXES,
    "position": POSITION_AXES,
    "wind": WIND_STATES,
}


def euler_chains(include_winds: bool) -> list[tuple[str, ...]]:
    """Integrator chains of the full Euler state model, head first.

    Parameters
    ----------
    include_winds : bool
        Whether the winds are states (estimated) rather than known inputs.

    Returns
    -------
    list of tuple of str
        ``("phi", "phi_dot", "phi_ddot")`` ... ``("h", "h_dot", "h_ddot")`` and, with winds,
        ``("wind_n",)``, ``("wind_e",)``, ``("wind_d",)``. The forcing function of a chain
        drives its last element.
    """
    chains = [(a, f"{a}_dot", f"{a}_ddot") for a in ATTITUDE_AXES + POSITION_AXES]
    if include_winds:
        chains += [(w,) for w in WIND_STATES]
    return chains


@dataclass
class LinearStateModel:
    """A linear time-invariant state model ``x' = F x + G w`` made of integrator chains.

    Attributes
    ----------
    names : list of str, length n
        Name of every state index (used by the observability report and the output).
    F : ndarray, shape (n, n)
        ``f_x``; strictly upper triangular in this ordering (chains head first), so the
        transition matrix is unit upper triangular.
    forcing_names : list of str, length nw
        Name of every forcing function (``"phi_dddot"``, ..., ``"wind_n_dot"``).
    G : ndarray, shape (n, nw)
        ``f_w``.
    q : ndarray, shape (nw,)
        Spectral densities of the forcing functions, the diagonal of ``Q`` in Eq. 9.
        [(state unit / s^order)^2 s]
    dyn : ndarray of int, shape (nd,)
        Indices of the states that carry discrete process noise (all chain states).
    const : ndarray of int
        Indices of the appended constant parameters.
    """

    names: list
    F: np.ndarray
    forcing_names: list
    G: np.ndarray
    q: np.ndarray
    dyn: np.ndarray
    const: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n(self) -> int:
        return len(self.names)

    @property
    def nd(self) -> int:
        return len(self.dyn)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def has(self, name: str) -> bool:
        return name in self.names

    def _blocks(self):
        """Index sets of the independent chains (connected components of ``F``): ``F`` and
        ``G Q G'`` are block diagonal over them, so every matrix exponential splits."""
        if "blocks" not in self._cache:
            parent = list(range(self.n))

            def find(i):
                while parent[i] != i:
                    parent[i] = parent[parent[i]]
                    i = parent[i]
                return i
            for i, j in zip(*np.nonzero(self.F)):
                parent[find(i)] = find(j)
            groups = {}
            for i in range(self.n):
                groups.setdefault(find(i), []).append(i)
            self._cache["blocks"] = [np.array(g) for g in groups.values()]
        return self._cache["blocks"]

    def transitions_at(self, dts) -> np.ndarray:
        """``Phi(dt_i) = expm(F dt_i)`` (B, n, n) of many intervals at once: ``F`` is strictly
        upper triangular (nilpotent), so ``expm(F dt) = sum_k (F dt)^k / k!`` ends exactly at
        the first power of ``F`` that vanishes."""
        dts = np.asarray(dts, float)
        powers = self._cache.get("F_powers")
        if powers is None:
            powers, P = [], np.eye(self.n)
            while np.any(P) and len(powers) <= self.n:
                powers.append(P)
                P = P @ self.F
            if np.any(P):
                raise ValueError("transitions_at: F is not nilpotent (not strictly upper triangular in the "
                                 "chains' order); its exponential is not a finite power series")
            self._cache["F_powers"] = powers = np.stack(powers)
        coef = np.stack([dts ** k / math.factorial(k) for k in range(len(powers))], axis=1)   # (B, K)
        return np.einsum("bk,kij->bij", coef, powers)

    def discretize(self, dt: float):
        """Exact discretization over one interval, cached per ``dt``.

        Parameters
        ----------
        dt : float
            Interval length, > 0. [s]

        Returns
        -------
        Phi : ndarray, shape (n, n)
            Transition matrix.
        Qd : ndarray, shape (nd, nd)
            Van Loan integral restricted to the dynamic states (positive definite).
        Qd_inv : ndarray, shape (nd, nd)
            Its inverse, the weight of the discrete forcing in J'.
        Qd_chol_inv : ndarray, shape (nd, nd)
            ``C^-1`` with ``Qd = C C'``: the whitening of the discrete forcing,
            ``d' Qd^-1 d = |C^-1 d|^2``.
        """
        return self.discretize_many([dt])[0]

    def discretize_many(self, dts) -> list:
        """:meth:`discretize` of many intervals: ``[(Phi, Qd, Qd_inv, C_inv)]``, one per
        ``dts`` entry. The Van Loan matrix of each chain is nilpotent, so its exponential is a
        finite power series, evaluated for all the intervals not cached yet at once (a
        jittered clock has about one distinct interval per sample: scipy's ``expm`` one by
        one took 0.8 ms each, 36 s for 40,000)."""
        keys = [round(float(u), 12) for u in np.atleast_1d(dts)]
        todo = sorted({k for k in keys if k not in self._cache})
        for b0 in range(0, len(todo), DISCRETIZE_BLOCK):     # the batch's arrays bounded in memory
            self._discretize_batch(todo[b0:b0 + DISCRETIZE_BLOCK])
        return [self._cache[k] for k in keys]

    def _discretize_batch(self, todo) -> None:
        """Cache :meth:`discretize` of the interval lengths ``todo`` (rounded, not cached)."""
        if todo:
            n, nd = self.n, self.nd
            tv = np.array(todo)
            B = len(tv)
            GQG = self.G @ np.diag(self.q) @ self.G.T
            Phi = np.zeros((B, n, n))
            Qd_full = np.zeros((B, n, n))
            for b in self._blocks():
                m = len(b)
                A = np.zeros((2 * m, 2 * m))
                A[:m, :m] = -self.F[np.ix_(b, b)]
                A[:m, m:] = GQG[np.ix_(b, b)]
                A[m:, m:] = self.F[np.ix_(b, b)].T
                # A is nilpotent (F strictly upper triangular in the chain's order, F' lower):
                # expm(A dt) = sum_k (A dt)^k / k! ends exactly at its first vanishing power,
                # which batches (scipy's expm loops over a stack one matrix at a time)
                powers, P = [], np.eye(2 * m)
                while np.any(P) and len(powers) <= 2 * m:
                    powers.append(P)
                    P = P @ A
                if np.any(P):
                    raise ValueError("discretize: F is not nilpotent (not strictly upper triangular in the "
                                     "chains' order); its Van Loan exponential is not a finite power series")
                coef = np.stack([tv ** k / math.factorial(k) for k in range(len(powers))], axis=1)
                E = np.einsum("bk,kij->bij", coef, np.stack(powers))          # (B, 2m, 2m)
                Pb = np.swapaxes(E[:, m:, m:], 1, 2)
                Phi[:, b[:, None], b[None, :]] = Pb
                Qd_full[:, b[:, None], b[None, :]] = Pb @ E[:, :m, m:]
            dyn = np.asarray(self.dyn)
            Qd = 0.5 * (Qd_full + np.swapaxes(Qd_full, 1, 2))[:, dyn[:, None], dyn[None, :]]
            C = np.linalg.cholesky(Qd)
            C_inv = np.linalg.solve(C, np.broadcast_to(np.eye(nd), C.shape))
            Qd_inv = np.swapaxes(C_inv, 1, 2) @ C_inv
            Qd_inv = 0.5 * (Qd_inv + np.swapaxes(Qd_inv, 1, 2))
            for i, k in enumerate(todo):
                self._cache[k] = (Phi[i].copy(), Qd[i].copy(), Qd_inv[i].copy(), C_inv[i].copy())

    def propagate(self, x0: np.ndarray, d: np.ndarray, dts: np.ndarray) -> np.ndarray:
        """Nominal solution ``x_{k+1} = Phi_k x_k + E d_k`` (Eq. 1, discrete, exact).

        Parameters
        ----------
        x0 : ndarray, shape (n,)
            Initial state.
        d : ndarray, shape (N-1, nd)
            Discrete forcing of each interval (on the dynamic states).
        dts : ndarray, shape (N-1,)
            Interval lengths. [s]

        Returns
        -------
        X : ndarray, shape (N, n)
        """
        N = len(dts) + 1
        X = np.empty((N, self.n))
        X[0] = x0
        if N == 1:
            return X
        D = np.zeros((N - 1, self.n))
        D[:, self.dyn] = d
        # Phi is unit upper triangular: integrate the states from the last to the first,
        # each one a cumulative sum of its increments (no per-step Python loop).
        for i, cols, rows in self._propagation_plan(dts):
            inc = D[:, i].copy()
            if cols is not None:
                inc += np.sum(rows * X[:-1, cols], axis=1)
            X[1:, i] = x0[i] + np.cumsum(inc)
        return X

    def _propagation_plan(self, dts):
        """Per state (last first): the later states its row of Phi couples to and that row
        per interval, (N-1, len(cols)) or (1, len(cols)) for one interval length; cached per
        time grid (an iteration propagates the same grid many times)."""
        key = ("plan", dts.shape, dts.tobytes())
        plan = self._cache.get(key)
        if plan is not None:
            return plan
        uniq, inv = np.unique(np.round(dts, 12), return_inverse=True)
        Phis = np.stack([dc[0] for dc in self.discretize_many(uniq)])
        plan = []
        for i in range(self.n - 1, -1, -1):
            cols = np.nonzero(np.any(Phis[:, i, i + 1:] != 0.0, axis=0))[0] + i + 1
            if len(cols):
                # row i of each interval's Phi: never an (N-1, n, n) gather
                rows = Phis[:, i, cols][inv] if len(uniq) > 1 else Phis[0, i, cols][None, :]
                plan.append((i, cols, rows))
            else:
                plan.append((i, None, None))
        stale = [k for k in self._cache if isinstance(k, tuple) and k[0] == "plan"]
        for k in stale[:-3]:  # bound the memory: a few time grids per model
            del self._cache[k]
        self._cache[key] = plan
        return plan


#: Interval lengths discretized in one batch by :meth:`LinearStateModel.discretize_many`.
DISCRETIZE_BLOCK = 2048


def build_euler_model(keep: set, params: list, q: dict) -> LinearStateModel:
    """The Euler state model with the given states kept and constants appended.

    Parameters
    ----------
    keep : set of str
        Chain states to keep (see :func:`euler_chains`); must be closed under "drives":
        if a chain element is kept, every later element of its chain is kept.
    params : list of str
        Names of appended constants (``"alpha_bias"``, ``"tas_scale_factor"`` ...).
    q : dict
        Spectral density of the forcing of each chain head, e.g. ``{"phi": 1e-4}``.

    Returns
    -------
    LinearStateModel
    """
    names, forcing = [], []
    links = []
    include_winds = any(w in keep for w in WIND_STATES)
    for chain in euler_chains(include_winds):
        kept = [s for s in chain if s in keep]
        if not kept:
            continue
        if kept != list(chain[len(chain) - len(kept):]):
            raise ValueError(f"state set not closed along chain {chain}: {kept}")
        start = len(names)
        names += kept
        links += [(start + j, start + j + 1) for j in range(len(kept) - 1)]
        forcing.append((len(names) - 1, chain[0]))
    nd = len(names)
    names += list(params)
    n = len(names)
    F = np.zeros((n, n))
    for i, j in links:
        F[i, j] = 1.0
    G = np.zeros((n, len(forcing)))
    qv = np.zeros(len(forcing))
    fnames = []
    for c, (row, head) in enumerate(forcing):
        G[row, c] = 1.0
        if head not in q or not q[head] > 0:
            raise ValueError(f"forcing weight of {head!r} must be > 0, got {q.get(head)!r}")
        qv[c] = q[head]
        fnames.append(names[row] + "_dot" if head in WIND_STATES else f"{head}_dddot")
    return LinearStateModel(names=names, F=F, forcing_names=fnames, G=G, q=qv,
                            dyn=np.arange(nd), const=np.arange(nd, n))
