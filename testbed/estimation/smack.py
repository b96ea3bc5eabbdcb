"""SMACK: the backward information filter / forward pass iteration (paper Eqs. 7, 10-12).

Discrete form, on the exactly discretized problem of :mod:`.problem`. At a nominal
solution ``X`` (from ``x0`` and the forcing ``d``, Eq. 1) the measurement model is
linearized, ``y(x_k + dx_k) ~ y(x_k) + H_k dx_k``, and the cost-to-go of the linear-quadratic
problem from sample ``k`` on is the quadratic ``1/2 dx' M_k dx + alpha_k' dx + const``
(backward information filter, the discrete analog of Eq. 10)::

    M_{N-1} = Y_{N-1},  alpha_{N-1} = -y_{N-1}    (Y = H'R^-1 H, y = H'R^-1 (z - h))
    S_k  = Qd_k^-1 + E' M_{k+1} E
    K_k  = S_k^-1 E' M_{k+1},   kappa_k = S_k^-1 E' alpha_{k+1}
    M~   = M_{k+1} - M_{k+1} E K_k,   alpha~ = alpha_{k+1} - M_{k+1} E kappa_k
    M_k  = Y_k + Phi_k' M~ Phi_k
    alpha_k = -y_k + Phi_k' (alpha~ - M~ E d_k)

then ``dx0 = -(P0^-1 + M_0)^-1 [P0^-1 (x0 - xbar0) + alpha_0]`` (Eq. 7) and the forward pass
(Eqs. 11-12)::

    d_k + dd_k = -(K_k (Phi_k dx_k - E d_k) + kappa_k),  dx_{k+1} = Phi_k dx_k + E dd_k.

Without forcing functions (``Qd -> 0``) the same recursion is the sensitivity-equivalent
algorithm of Eqs. 7-8; :func:`solve` with ``forcing=False`` runs it.

A step is accepted only if J' falls (step halving otherwise); the iteration stops when the
relative fall is below ``rel_tol``. Directions of ``P0^-1 + M_0`` that the data do not
determine (eigenvalues of the Jacobi-scaled matrix below ``1e-12`` of the largest) are not
moved and are reported by name.

Covariance of the smoothed states (two-filter form): ``P_k = (Lambda_k + M_k)^-1`` with
``Lambda_k`` the information of a forward information filter from ``P0^-1`` and the samples
before ``k``, ``M_k`` that of the backward filter (samples from ``k`` on).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack

from .kernels import backward_sweep, forward_affine, propagate_covariance, sparse_columns

__all__ = ["SmackSolution", "backward_pass", "forward_pass", "solve_initial_step", "solve",
           "smoothed_covariance", "weak_directions", "refine_delay_shifts", "CHUNK", "RAN_OUT",
           "ran_out_message", "delay_sigmas", "initial_information", "check_unindexed_delays"]

#: Messages of an iteration that no step along its direction improves.
NO_STEP_CONVERGED = "converged: no step lowers J' further"
NO_STEP_NOT_CONVERGED = ("not converged: no step along the Gauss-Newton direction lowers J' (the "
                         "linearization does not describe the cost here; check the initial guess)")

#: How the message of an iteration that used up its iterations begins (every method's).
RAN_OUT = "not converged: J' still falling after"

def ran_out_message(max_iterations, hist, reindexed, unit="iterations") -> str:
    """The message of an iteration that used up its iterations. Where delayed channels were
    re-indexed on the way, J' moved with the indexing (it may rise at a re-indexing), and
    the message says so instead of calling J' still falling."""
    fall = (hist[-2] - hist[-1]) / max(hist[-1], 1e-300) if len(hist) > 1 else float("nan")
    msg = f"{RAN_OUT} {max_iterations} {unit} (last relative fall {fall:.1e})"
    if reindexed:
        # the range over the late iterations, where the indexing moves (not the initial guess's J')
        late = hist[1:][-max(10, 2 * reindexed):] or hist
        msg += (f"; the delayed channels were re-indexed {reindexed} time(s) on the way, J' between "
                f"{min(late):.6g} and {max(late):.6g} over the last {len(late)} values: a delay the data barely "
                "determine moves the whole-sample indexing (fix it, or check that its channel has a signal)")
    return msg


#: Samples linearized at a time (bounds the (chunk, m, n) Jacobian in memory).
CHUNK = 4096


@dataclass
class SmackSolution:
    """Result of :func:`solve`.

    Attributes
    ----------
    x0 : ndarray, shape (n,)
    d : ndarray, shape (N-1, nd)
        Discrete forcing of each interval.
    X : ndarray, shape (N, n)
        Smoothed state history.
    cost_history : list of float
        J' of the nominal solution before the first and after every accepted iteration.
    converged : bool
    message : str
    iterations : int
    unresolved : list of str
        Named directions of the initial-state information that the data do not determine.
    wall_time_s : float
    backward_info : tuple of ndarray or None
        ``(Y, M, S, K)``: sample information and backward-filter information (N, n, n), the
        forcing information (N, nd, nd) and the gains (N, nd, n) of the last iteration's
        linearization (one-chunk records), for :func:`smoothed_covariance`.
    heading_profile : HeadingProfile or None
        The profile likelihood of the heading (:mod:`.profile`), where only the wind's
        variation determines it; set by :func:`testbed.estimation.estimate`. It widens the
        covariance.
    heading_search : int
        The pinned solves of the search along the heading's profile that found this solution
        (:func:`.profile.heading_search`; 0: plain SMACK).
    heading_search_note : str
        Where that search gave up and plain SMACK was iterated instead: why, and the
        iterations it had spent (which ``iterations`` does not count).
    profile_direction : ndarray, shape (N, n) or None
        The states' change per unit initial heading between the search's last two pinned
        solutions, where it made them: the heading profile's probes start along it.
    """

    x0: np.ndarray
    d: np.ndarray
    X: np.ndarray
    cost_history: list
    converged: bool
    message: str
    iterations: int
    unresolved: list = field(default_factory=list)
    wall_time_s: float = 0.0
    backward_info: tuple | None = None
    heading_profile: object = None
    heading_search: int = 0
    heading_search_note: str = ""
    profile_direction: np.ndarray | None = None


def _intervals(problem):
    """``(disc, inv)``: the distinct discretizations ``(Phi, Qd, Qd_inv, C_inv)`` of the
    record's intervals and the index of each interval's (N-1,). Intervals differ by their
    length and, where the problem has a ``forcing_scale`` (the heavy-tailed forcing model),
    by their forcing covariance's multipliers."""
    scale = getattr(problem, "forcing_scale", None)
    if scale is None and hasattr(problem, "interval_discretizations"):
        return problem.interval_discretizations()
    # cached on the problem, for its clock, forcing scales and model (a jittered clock has a
    # discretization per interval); these are replaced, never changed in place (robust.py's EM
    # assigns new scales)
    key = (problem.dts, scale, problem.model)
    cached = getattr(problem, "__dict__", {}).get("_smack_intervals")
    if cached is not None and all(a is b for a, b in zip(cached[0], key)):
        return cached[1]
    out = _intervals_of(problem, scale)
    if hasattr(problem, "__dict__"):
        problem.__dict__["_smack_intervals"] = (key, out)
    return out


def _intervals_of(problem, scale):
    dts = np.round(problem.dts, 12)
    if scale is None:
        uniq, inv = np.unique(dts, return_inverse=True)
        return problem.model.discretize_many(uniq), inv
    uniq, inv = np.unique(np.column_stack([dts, scale]), axis=0, return_inverse=True)
    disc = [scaled_discretization(dc, row[1:]) for dc, row in zip(problem.model.discretize_many(uniq[:, 0]), uniq)]
    return disc, np.asarray(inv).ravel()


def scaled_discretization(disc, scale):
    """A discretization ``(Phi, Qd, Qd_inv, C_inv)`` with its forcing covariance multiplied
    by ``scale`` (nd,), constant over each chain's block: ``Qd_s = D^1/2 Qd D^1/2`` with
    ``D = diag(scale)`` (Qd is block diagonal over the chains, so this scales each block),
    ``Qd_s^-1 = D^-1/2 Qd^-1 D^-1/2`` and ``C_s^-1 = C^-1 D^-1/2`` (``C_s = D^1/2 C`` is still
    lower triangular)."""
    Phi, Qd, Qd_inv, C_inv = disc
    r = np.sqrt(np.asarray(scale, float))
    rr = np.outer(r, r)
    return Phi, Qd * rr, Qd_inv / rr, C_inv / r[None, :]


def _transitions(disc, inv, k0, k1):
    """``Phi_k`` of the intervals ``k0 ... k1-1``, stacked (k1-k0, n, n)."""
    uniq = np.unique(inv[k0:k1])
    return np.stack([disc[i][0] for i in uniq])[np.searchsorted(uniq, inv[k0:k1])]


def _closed_loop(Phi_all, K, nd):
    """``A_k = (I - E K_k) Phi_k`` (m, n, n): the forward pass's map of ``dx_k`` under the
    backward filter's feedback, and the smoothed covariance's propagator."""
    A = Phi_all.copy()
    A[:, :nd, :] -= K[:len(Phi_all)] @ Phi_all
    return A


def _chunks_backward(N, chunk=None):
    chunk = chunk or CHUNK
    k1 = N
    while k1 > 0:
        k0 = max(0, k1 - chunk)
        yield k0, k1
        k1 = k0


def _spd_solve(S, B):
    """``S^-1 B`` for symmetric positive definite ``S`` (LAPACK posv: one Cholesky, little
    call overhead -- these are the per-step solves of the sweeps); LU if not SPD."""
    _, x, info = lapack.dposv(S, B)
    if info != 0:
        return np.linalg.solve(S, B)
    return x


def _info_blocks(problem, X, k0, k1):
    lin = problem.linearize(X, slice(k0, k1))
    Ht = np.swapaxes(lin.H, 1, 2)
    Y = Ht @ lin.H                                   # batched H'H (matmul, not einsum: 5x faster)
    y = (Ht @ lin.r[:, :, None])[:, :, 0]
    return Y, y


def _sweep_back(problem, X, d, disc, inv, k0, k1, M, a, *, forcing=True, K=None, kappa=None,
                logdet=False, info=None, record_M=None, record_S=None):
    """Backward information filter over samples ``k1-1 ... k0``.

    ``(M, a)`` is the information of the samples from ``k1`` on (None when ``k1 == N``).
    ``K``/``kappa`` (shape (k1-k0, nd, n) / (k1-k0, nd)), when given, receive the gains of the
    intervals ``k0 ... k1-1`` (the last one, ``k1-1 -> k1``, only if ``k1 < N``).
    Returns ``(M, a, sum log det S)`` at sample ``k0``. ``record_M`` (k1-k0, n, n), when
    given, receives ``M_k`` of every sample of the block (the smoothed covariance reuses it);
    ``record_S`` (k1-k0, nd, nd), the forcing information ``S_k`` of every interval.

    The steps are :func:`.kernels.backward_sweep` (the module docstring's algebra, compiled:
    in numpy the per-step calls' overhead on these small matrices was 3x their arithmetic).
    """
    n, nd = problem.n, problem.nd
    Y, yv = info if info is not None else _info_blocks(problem, X, k0, k1)
    k = k1 - 1
    if M is None:
        M, a = Y[k - k0].copy(), -yv[k - k0]
        if record_M is not None:
            record_M[k - k0] = M
        k -= 1
    else:
        M, a = np.array(M, float), np.array(a, float)
    if k < k0:
        return M, a, 0.0
    m = k - k0 + 1
    # the block's own discretizations only (a jittered clock has about one per sample)
    uniq, idx = np.unique(inv[k0:k0 + m], return_inverse=True)
    rows, vals, counts = sparse_columns(np.stack([disc[i][0] for i in uniq]))
    qd_invs = np.ascontiguousarray(np.stack([disc[i][2] for i in uniq]))
    idx = np.ascontiguousarray(np.ravel(idx), dtype=np.int64)
    dk = np.ascontiguousarray(d[k0:k0 + m]) if forcing else np.zeros((m, nd))
    empty3 = np.empty((0, 1, 1))
    want_gains = forcing and K is not None
    lds = backward_sweep(M, a, np.ascontiguousarray(Y[:m]), np.ascontiguousarray(yv[:m]), rows, vals, counts, idx,
                         qd_invs,
                         bool(forcing), dk,
                         K if want_gains else empty3, kappa if want_gains else np.empty((0, 1)),
                         record_M if record_M is not None else empty3,
                         record_S if (forcing and record_S is not None) else empty3,
                         want_gains, record_M is not None, forcing and record_S is not None, bool(logdet and forcing))
    return M, a, float(lds)


def backward_pass(problem, X, d, *, forcing=True, logdet=False):
    """Backward information filter at the nominal ``X`` (see module docstring).

    Returns
    -------
    M0 : ndarray, shape (n, n)
    alpha0 : ndarray, shape (n,)
    K : ndarray, shape (N-1, nd, n)
    kappa : ndarray, shape (N-1, nd)
    logdet_S : float
        ``sum_k log det S_k`` (0 unless ``logdet``); used by the marginal likelihood.
    """
    N, n, nd = problem.N, problem.n, problem.nd
    disc, inv = _intervals(problem)
    K = np.zeros((N, nd, n))
    kappa = np.zeros((N, nd))
    M = a = None
    lds = 0.0
    for k0, k1 in _chunks_backward(N):
        M, a, l_ = _sweep_back(problem, X, d, disc, inv, k0, k1, M, a, forcing=forcing, K=K[k0:k1],
                               kappa=kappa[k0:k1], logdet=logdet)
        lds += l_
    return M, a, K[:N - 1], kappa[:N - 1], lds


#: The forward pass's gains of every step are kept (not recomputed chunk by chunk from the
#: backward filter's checkpoints) while they take at most this much memory: recomputing them
#: made a record of several chunks sweep twice per iteration (per-sample time 1.4-1.6x that of
#: a one-chunk record). Beyond it, the chunks past the budget are swept again. [bytes]
GAIN_MEMORY = 1 << 30


def _backward_checkpoints(problem, X, d, disc, inv):
    """Backward filter storing the information at chunk starts, and the gains of the first
    chunk (the forward pass needs them first) -- of every chunk where they fit in
    :data:`GAIN_MEMORY`. Memory O(CHUNK n^2 + N/CHUNK n^2), plus the kept gains O(N nd n).

    ``first = (k1, K, kappa)``: the gains of the steps ``0 ... k1-1``, kept. A record of one
    chunk also keeps its sample information ``Y_k``, the filter's ``M_k``, the forcing
    information ``S_k`` and the gains ``K_k`` (``ck["info"] = (Y, M, S, K)``): the smoothed
    covariance is made from them at the solution."""
    N, n, nd = problem.N, problem.n, problem.nd
    ck = {}
    M = a = None
    # the steps whose gains are kept: the chunks from the start that fit (at least the first;
    # the forward pass recomputes the rest from their checkpoints)
    ends = [k1 for _, k1 in _chunks_backward(N)]
    keep = max([k1 for k1 in ends if k1 * nd * (n + 1) * 8 <= GAIN_MEMORY] or [min(ends)])
    K = np.zeros((keep, nd, n))
    kap = np.zeros((keep, nd))
    for k0, k1 in _chunks_backward(N):
        ck[k1] = (M, a)
        if k1 <= keep:
            rec = rec_S = info = None
            if k0 == 0 and k1 == N:
                info = _info_blocks(problem, X, k0, k1)
                rec = np.empty((N, n, n))
                rec_S = np.empty((N, nd, nd))
            M, a, _ = _sweep_back(problem, X, d, disc, inv, k0, k1, M, a, K=K[k0:k1], kappa=kap[k0:k1], info=info,
                                  record_M=rec, record_S=rec_S)
            if rec is not None:
                ck["info"] = (info[0], rec, rec_S, K)
        else:
            M, a, _ = _sweep_back(problem, X, d, disc, inv, k0, k1, M, a)
    first = (keep, K, kap)
    return M, a, ck, first


def _forward_chunked(problem, X, d, disc, inv, dx0, ck, first):
    """Forward pass (Eqs. 11-12) with the kept gains, recomputing those of any later chunk
    from its checkpoint."""
    N = problem.N
    dX = np.empty((N, problem.n))
    dd = np.zeros((N - 1, problem.nd))
    dx = np.asarray(dx0, float).copy()
    dX[0] = dx
    keep, K_kept, kap_kept = first
    for k0, k1 in reversed(list(_chunks_backward(N))):      # the backward filter's chunks, in time order
        if k0 >= N - 1:
            break
        if k1 <= keep:
            K, kap = K_kept[k0:k1], kap_kept[k0:k1]
        else:
            K = np.zeros((k1 - k0, problem.nd, problem.n))
            kap = np.zeros((k1 - k0, problem.nd))
            M, a = ck[k1]
            _sweep_back(problem, X, d, disc, inv, k0, k1, M, a, K=K, kappa=kap)
        dx = _forward_steps(problem, disc, inv, dx, d, K, kap, k0, min(k1, N - 1), dX, dd)
    return dX, dd


def _forward_steps(problem, disc, inv, dx, d, K, kappa, k0, k1, dX, dd, forcing=True):
    """Steps ``k0 ... k1-1`` of the forward pass from ``dx`` at ``k0``; fills ``dX[k0+1:k1+1]``
    and ``dd[k0:k1]``, returns ``dx`` at ``k1``.

    With the feedback ``W_k = -(K_k y_k + kappa_k)`` on ``y_k = Phi_k dx_k - E d_k``, the step is
    the affine map ``dx_{k+1} = (I - E K_k) y_k - E kappa_k = A_k dx_k + c_k``: ``A_k`` and
    ``c_k`` are built for all steps at once, the loop is compiled (:func:`.kernels.forward_affine`),
    and ``dd_k = W_k - d_k`` is batched afterwards."""
    nd, n = problem.nd, problem.n
    m = k1 - k0
    if m <= 0:
        return dx
    Phi_all = _transitions(disc, inv, k0, k1)
    if forcing:
        Kb = K[:m]
        A = _closed_loop(Phi_all, Kb, nd)
        c = np.zeros((m, n))
        c[:, :nd] = (Kb[:, :, :nd] @ d[k0:k1, :, None])[:, :, 0] - d[k0:k1] - kappa[:m]
    else:
        A, c = Phi_all, None
    dx = forward_affine(np.ascontiguousarray(A), c if c is not None else np.zeros((0, n)),
                        np.ascontiguousarray(dx, dtype=float), dX[k0 + 1:k1 + 1], c is not None)
    if forcing:
        Y = (Phi_all @ dX[k0:k1, :, None])[:, :, 0]
        Y[:, :nd] -= d[k0:k1]
        dd[k0:k1] = -((Kb @ Y[:, :, None])[:, :, 0] + kappa[:m]) - d[k0:k1]
    return dx.copy()


def forward_pass(problem, dx0, d, K, kappa, *, forcing=True):
    """Forward pass (Eqs. 11-12): ``dX`` (N, n) and the forcing change ``dd`` (N-1, nd)."""
    N, n, nd = problem.N, problem.n, problem.nd
    disc, inv = _intervals(problem)
    dX = np.empty((N, n))
    dd = np.zeros((N - 1, nd))
    dx = np.asarray(dx0, float).copy()
    dX[0] = dx
    _forward_steps(problem, disc, inv, dx, d, K, kappa, 0, N - 1, dX, dd, forcing=forcing)
    return dX, dd


def _scaled_eig(A):
    diag = np.diag(A).copy()
    D = np.sqrt(np.where(diag > 0, diag, 1.0))
    As = A / np.outer(D, D)
    lam, V = np.linalg.eigh(0.5 * (As + As.T))
    return lam, V, D


def weak_directions(A, names, rel=1e-12, top=3):
    """Directions of an information matrix that the data do not (or barely) determine.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        Information matrix (e.g. ``P0^-1 + M_0``).
    names : list of str
    rel : float
        Eigenvalues of the Jacobi-scaled matrix below ``rel * max`` count as undetermined.
    top : int
        Components named per direction.

    Returns
    -------
    list of (float, str)
        (scaled eigenvalue, description such as ``"0.71 psi - 0.70 wind_n"``), weakest first.
    """
    lam, V, _ = _scaled_eig(A)
    out = []
    lmax = max(lam.max(), 1e-300)
    for i in np.argsort(lam):
        if lam[i] >= rel * lmax:
            break
        v = V[:, i]
        order = np.argsort(-np.abs(v))[:top]
        desc = " ".join(f"{'+' if v[j] >= 0 else '-'}{abs(v[j]):.2f} {names[j]}" for j in order)
        out.append((float(lam[i] / lmax), desc.lstrip("+")))
    return out


#: A 1-sigma beyond these says the data hold nothing on the state, whatever the rank of the
#: Jacobi-scaled information (an FDR record without position: wind_n 1.3e15 m/s at "rank
#: 19/19, condition 278", a state whose information is tiny in absolute terms). [SI]
SIGMA_BOUNDS = {"angle": np.pi, "angular_rate": 10.0, "angular_acceleration": 100.0, "length": 1e7,
                "velocity": 1e3, "acceleration": 1e3, "scale_factor": 10.0, "delay": 1e3,
                # a wind known to no better than 50 m/s is not known (review: an FDR record on the
                # round Earth gave wind_n -833 m/s with a 165 m/s sigma, "converged")
                "wind": 50.0}
_ANGLES = ("phi", "theta", "psi")
_POSITIONS = ("north", "east", "h")


def _state_kind(name: str) -> str | None:
    """The kind of :data:`SIGMA_BOUNDS` of an Euler-model state or parameter, or None."""
    from .measurement import CHANNELS

    for suffix, kind in (("_scale_factor", "scale_factor"), ("_delay", "delay"), ("_bias", None)):
        if name.endswith(suffix):          # first: wind_from_bias is an angle's bias, not a wind
            ch = name[: -len(suffix)]
            return kind if kind else (CHANNELS.get(ch) if CHANNELS.get(ch) in SIGMA_BOUNDS else None)
    base, _, order = name.partition("_")
    if name in _ANGLES or name in _POSITIONS:
        return "angle" if name in _ANGLES else "length"
    if base in _ANGLES + _POSITIONS and order in ("dot", "ddot"):
        rate = {"dot": "angular_rate", "ddot": "angular_acceleration"} if base in _ANGLES else \
            {"dot": "velocity", "ddot": "acceleration"}
        return rate[order]
    if name in ("wind_n", "wind_e", "wind_d"):
        return "wind"
    # the quaternion model's attitude error and body-rate states
    if name in ("rot_x", "rot_y", "rot_z"):
        return "angle"
    if name in ("p", "q", "r"):
        return "angular_rate"
    if name in ("p_dot", "q_dot", "r_dot"):
        return "angular_acceleration"
    return None


def implausible_sigmas(A, names) -> list:
    """``(name, sigma)`` of the states whose 1-sigma from the information ``A`` exceeds
    :data:`SIGMA_BOUNDS` of its kind: not determined, though the scaled rank may be full."""
    lam, V, D = _scaled_eig(A)
    lam = np.maximum(lam, 1e-14 * max(lam.max(), 1e-300))
    var = np.einsum("ij,j,ij->i", V, 1.0 / lam, V) / D ** 2
    out = []
    for nm, v in zip(names, var):
        kind = _state_kind(nm)
        if kind is not None and np.sqrt(max(v, 0.0)) > SIGMA_BOUNDS[kind]:
            out.append((nm, float(np.sqrt(v))))
    return out


def undetermined_descriptions(A, names) -> list:
    """The weak directions of ``A`` (:func:`weak_directions`) and the states whose sigma is
    beyond any physical value (:func:`implausible_sigmas`), as descriptions."""
    out = [desc for _, desc in weak_directions(A, names)]
    out += [f"{nm} (1-sigma {sg:.3g} SI, beyond any physical value)" for nm, sg in implausible_sigmas(A, names)]
    return out


def solve_initial_step(A, b, rel=1e-12):
    """``-A^-1 b`` restricted to the directions ``A`` determines (Jacobi-scaled eigen split)."""
    lam, V, D = _scaled_eig(A)
    lmax = max(lam.max(), 1e-300)
    ok = lam > rel * lmax
    bs = b / D
    step = V[:, ok] @ ((V[:, ok].T @ bs) / lam[ok])
    return -step / D


def solve(problem, x0, d, *, max_iterations=50, rel_tol=1e-9, forcing=True, check=None):
    """Iterate SMACK from ``(x0, d)`` until J' stops falling.

    Parameters
    ----------
    problem : Problem
    x0 : ndarray, shape (n,)
    d : ndarray, shape (N-1, nd)
        Initial forcing (ignored and held at 0 when ``forcing`` is False).
    max_iterations : int
    rel_tol : float
        Converged when an accepted step lowers J' by less than ``rel_tol * J'``.
    forcing : bool
        False: the special case without unknown forcing functions (Eqs. 7-8).
    check : callable(X) -> str or None, optional
        Validity check of a nominal solution (e.g. Euler-angle singularity); a returned
        message stops the iteration as not converged.

    Returns
    -------
    SmackSolution
    """
    t_start = time.perf_counter()
    x0 = np.asarray(x0, float).copy()
    d = np.zeros((problem.N - 1, problem.nd)) if not forcing else np.asarray(d, float).copy()
    X = problem.propagate(x0, d)
    J = problem.cost(x0, d)
    hist = [J]
    converged, message, it = False, "", 0
    unresolved = []
    reindexed = 0
    bend = forcing and getattr(problem, "has_heading_retraction", False)
    backward_info = None
    if getattr(problem, "reset_delay_history", None) is not None:
        problem.reset_delay_history()
    if not np.isfinite(J):
        return SmackSolution(x0, d, X, hist, False, "initial cost is not finite (check the initial guess "
                             "and the measurements)", 0, [], time.perf_counter() - t_start)
    for it in range(1, max_iterations + 1):
        if check is not None:
            msg = check(X)
            if msg:
                message = msg
                it -= 1
                break
        if getattr(problem, "update_delay_shifts", None) is not None and problem.update_delay_shifts(X):
            # a delayed channel was re-indexed by whole samples (Problem.update_delay_shifts):
            # the same (x0, d) has a slightly different J'; the iteration goes on from it
            J = problem.cost(x0, d)
            hist.append(J)
            reindexed += 1
        if forcing:
            disc, inv = _intervals(problem)
            ck = first = backward_info = None          # the last iteration's gains, freed first
            M0, a0, ck, first = _backward_checkpoints(problem, X, d, disc, inv)
            backward_info = ck.get("info")
        else:
            M0, a0, K, kappa, _ = backward_pass(problem, X, d, forcing=False)
        A = problem.P0_inv + M0
        b = problem.P0_inv @ (x0 - problem.x0_prior) + a0
        if it == 1:
            unresolved = undetermined_descriptions(A, problem.names)
        dx0 = solve_initial_step(A, b)
        if forcing:
            dX, dd = _forward_chunked(problem, X, d, disc, inv, dx0, ck, first)
        else:
            dX, dd = forward_pass(problem, dx0, d, K, kappa, forcing=False)
        lam = 1.0
        accepted = False
        while lam >= 2.0 ** -20:
            x0n = x0 + lam * dx0
            dn = d + lam * dd
            Xn = problem.propagate(x0n, dn)
            if bend:
                # curvilinear line search along the heading valley (Problem.retract); the bent
                # history is the propagation of its own (x0, d) (to rounding): J' on it directly
                Xn = problem.retract(X, Xn)
                x0n, dn = Xn[0].copy(), problem.forcing_of(Xn)
            Jn = problem.cost_at(Xn, x0n, dn)
            if np.isfinite(Jn) and Jn <= J:
                accepted = True
                break
            lam *= 0.5
        if accepted and bend and lam == 1.0:
            # Along the heading valley the Gauss-Newton model is more curved than J' (weak
            # information, large residual curvature): extend the step while J' keeps falling.
            while lam < 64.0:
                x0t, dt_ = x0 + 2.0 * lam * dx0, d + 2.0 * lam * dd
                Xr = problem.retract(X, problem.propagate(x0t, dt_))
                x0t, dt_ = Xr[0].copy(), problem.forcing_of(Xr)
                Jt = problem.cost_at(Xr, x0t, dt_)
                if not (np.isfinite(Jt) and Jt < Jn):
                    break
                lam, x0n, dn, Jn, Xn = 2.0 * lam, x0t, dt_, Jt, Xr
        if not accepted:
            # At the minimum rounding can make every step look uphill.
            if abs(Jn - J) <= 10 * rel_tol * max(J, 1e-300) or lam < 2.0 ** -20:
                converged = abs(problem.cost(x0 + dx0, d + dd) - J) <= 1e3 * rel_tol * max(J, 1e-300)
            message = NO_STEP_CONVERGED if converged else NO_STEP_NOT_CONVERGED
            it -= 1
            break
        fall = J - Jn
        x0, d, J, X = x0n, dn, Jn, Xn
        hist.append(J)
        if fall <= rel_tol * max(J, 1e-300):
            if getattr(problem, "update_delay_shifts", None) is not None and problem.update_delay_shifts(X):
                J = problem.cost(x0, d)      # converged under the old indexing: go on under the new
                hist.append(J)
                reindexed += 1
                continue
            converged = True
            message = f"converged: J' fell by {fall / max(J, 1e-300):.1e} (relative) in the last iteration"
            break
    else:
        message = ran_out_message(max_iterations, hist, reindexed)
    if check is not None and converged:
        msg = check(X)
        if msg:
            converged, message = False, msg
    return SmackSolution(x0=x0, d=d, X=X, cost_history=hist, converged=converged, message=message,
                         iterations=it, unresolved=unresolved, wall_time_s=time.perf_counter() - t_start,
                         backward_info=backward_info)


#: A neighbouring shift is kept only if it lowers the score by more than this: one unit of
#: chi-square (2 J'). Smaller differences between two indexings are what extrapolating over
#: a different fraction of a step changes; the iteration's own choice then stands.
KEEP_SHIFT = 0.5

#: A delay that moves by more than this many of its sigmas when its channel is re-indexed by
#: a sample, while J' rises by less than ``min(dev^2 / 8, DELAY_FLAT)``, is not determined by
#: its signal (:func:`refine_delay_shifts`; measured: at most 0.6 sigma where a signal
#: determines it, 1.6-13 sigma with J' within -5 to +2.4 where the channel has none).
DELAY_CONSISTENCY = 1.0
DELAY_FLAT = 5.0


def initial_information(problem, X, d) -> np.ndarray:
    """``P0^-1 + M_0`` at the nominal ``(X, d)`` (n, n), by a backward filter that keeps no
    gains beyond its first chunk (memory O(CHUNK n^2), unlike :func:`backward_pass`)."""
    disc, inv = _intervals(problem)
    return problem.P0_inv + _backward_checkpoints(problem, X, d, disc, inv)[0]


def solution_information(problem, sol) -> np.ndarray:
    """``P0^-1 + M_0`` at a SMACK-style solution (``X``, ``d``): the solver's last backward
    filter where it kept one (records of one chunk), else :func:`initial_information` (never
    :func:`backward_pass`, whose gains of every step took 500 MB at 180,000 samples)."""
    back = getattr(sol, "backward_info", None)
    if back is not None:
        return problem.P0_inv + back[1][0]
    return initial_information(problem, sol.X, sol.d)


def delay_sigmas(problem, A) -> dict:
    """``{channel: 1-sigma of its delay}`` from the initial-state information ``A``
    (``P0^-1 + M_0``; a delay is a constant state, so its variance is the same at every
    sample). [s]"""
    if not problem.delayed:
        return {}
    P = _robust_inv(A)
    return {c: float(np.sqrt(max(P[i, i], 0.0))) for c, i in problem.delayed}


def check_unindexed_delays(problem, sol):
    """On a record on no regular grid a delayed channel is not re-indexed: its model is the
    state extrapolated over the whole delay, ``h(Phi(-tau) x_k)``. Over more than a step of
    the channel's own clock that extrapolation weights the second derivatives by
    ``tau^2 / 2`` and can trade with a bias (seen: an alpha delay of -8 s with its bias 4
    sigma off, at a lower J' than the true 0.3 s would give, reported converged). Such a
    solution is marked not converged, saying why and what to do (after any reason the solve
    gave already). Every method's (SMACK,
    EKF-RTS, IEKF-RTS): the model is theirs too. It also refuses a correct long delay there
    (the 2 Hz turn's 1.5 s, recovered to 0.01 s): that is the price of a rule that cannot
    tell it from the -8 s."""
    if problem.uniform_step is not None or not problem.delayed:
        return
    bad = []
    priors = getattr(getattr(problem, "config", None), "prior_sigma", {}) or {}
    for c, i in problem.delayed:
        t = problem.t[problem.mask[:, problem.channels.index(c)]]
        step = float(np.median(np.diff(t))) if t.size > 1 else np.inf
        tau = float(sol.X[0, i])
        fixed = priors.get(f"{c}_delay")
        if fixed is not None and fixed <= 0.1 * step:
            # a delay known to a tenth of a step (fixed by its prior) cannot trade with a bias: the
            # extrapolation over it is then only the model, as for any known delay (a user's 0.25 s
            # on a 20 + 8 Hz recorder log was refused, with the advice to fix it, which it was)
            continue
        if abs(tau) > step:
            bad.append(f"the delay of {c} ({tau:.3g} s) is more than a step of its channel ({step:.3g} s) "
                       "on a record whose samples are on no regular grid (channels on clocks of their own), "
                       "where the channel is modelled by extrapolating the state over the whole delay: a poor "
                       "model over that long, which can trade with a bias. Put the channels on one regular "
                       "grid (samples may be missing; each channel is then re-indexed by whole samples), or "
                       "fix the delay")
    if bad:
        # appended to another reason the solve already gave: both are the user's to fix
        sol.message = ("not converged: " if sol.converged else f"{sol.message}; also, ") + "; ".join(bad)
        sol.converged = False


def refine_delay_shifts(problem, sol, resolve, *, delay_sigma, max_moves=4):
    """Whole-sample search over the delayed channels' re-indexing, after convergence, and
    the test that each delay is determined by its channel's signal.

    The iteration moves a delay continuously and re-indexes its channel only past half a
    step, entering a shift at most twice (``update_delay_shifts``). Where extrapolating the
    model over that half step is worse than the delay's own signal (a delayed accelerometer
    on a loop: the centripetal jerk), or where a weakly determined delay would cycle between
    two indexings, the iteration stays at a wrong whole sample, with a small sigma. So, per
    delayed channel, the shift its delay asks for (if the delay is outside its window) and
    then the neighbouring shifts ``m -+ 1`` are tried: the channel re-indexed, its delay set
    to ``m dt``, everything re-solved warm from the solution. A converged candidate is kept
    if it is settled (every delay within its indexing's window) and the solution is not, or
    if both are alike and its score is lower by more than :data:`KEEP_SHIFT`; the search goes
    on that way (at most ``max_moves`` moves per channel; after a move the other way is not
    tried: it holds the solution just left). The score is J' plus, for the samples a shift drops off
    the record's end (or gains), their expected share of J' -- each channel's mean
    ``r^2 / 2`` at the solution, so that fewer fitted samples do not pass for a better fit,
    whatever the sigmas' scale.

    A delay whose 1-sigma exceeds a step is re-solved under one other indexing only (the
    one it asks for, else the next) and may stay outside its window: the neighbouring
    indexings are within its uncertainty, and re-solving a long high-rate record under each
    would cost minutes apiece to follow the noise.

    Every re-solve is also a test. A delay that its channel's signal determines comes back
    under a neighbouring indexing within a fraction of its sigma (measured: at most 0.6);
    one whose channel has no signal is fitted to the noise through the extrapolation, and
    its Gauss-Newton sigma (the curvature of fitted noise) is meaningless: it moves by
    several sigmas (measured: 1.6-13) while J' stays within a few units. A delay moving by
    more than :data:`DELAY_CONSISTENCY` of its sigma under a fit nearly as good (J' within
    ``min(dev^2 / 8, DELAY_FLAT)``: a profile at least 4x flatter than the sigma says) makes
    the solution not converged.

    Parameters
    ----------
    problem : RecordProblem
        Its re-indexing is left as the returned solution's (``whitened_residuals`` under the
        current indexing).
    sol : solution
        A converged solution (``x0``, ``cost_history``, ``iterations``, ``converged``).
    resolve : callable(sol, x0) -> solution
        The solver, warm from ``sol`` with the initial state ``x0``.
    delay_sigma : callable(sol) -> dict
        ``{channel: 1-sigma of its delay [s]}`` at solution ``sol`` (:func:`delay_sigmas`).

    Returns
    -------
    solution
        ``sol`` or a better one, with ``iterations`` the total over every solve (the first,
        and every candidate tried), ``cost_history`` the first solve's followed by each
        kept candidate's, ``delay_moves`` the shifts taken, ``delay_trials`` the
        ``(channel, shift, delay, converged, score)`` of the first solve and every candidate, and
        the message saying how many were tried and taken.
    """
    delayed = problem.delayed
    dt = problem.uniform_step
    if not delayed or dt is None or not sol.converged:
        sol.delay_moves = 0
        return sol
    hist = list(sol.cost_history)
    iterations = int(sol.iterations)
    moves_taken = tries = 0
    trials = [(c, problem.delay_shift(c), float(sol.x0[i]), True, float(sol.cost_history[-1])) for c, i in delayed]

    def counts():
        return np.count_nonzero(problem.mask, axis=0)

    def shares(s):
        """Each channel's mean ``r^2 / 2`` at solution ``s``, and its fitted samples."""
        res, n = problem.whitened_residuals(s), counts()
        return 0.5 * np.sum(np.where(problem.mask, res * res, 0.0), axis=0) / np.maximum(n, 1), n

    def settled(s):
        """Every delay within its indexing's window (the extrapolation the model is meant for)."""
        return not problem.unsettled_delays(s.x0)

    best = sol
    share, n_best = shares(best)
    best_settled = settled(best)

    def attempt(c, idl, m):
        """Re-solve with channel ``c`` re-indexed by ``m``; keep it if better: a settled
        solution beats an unsettled one whatever their J' (an unsettled one's lower J' is
        noise fitted through an extrapolation over more than a step), else by KEEP_SHIFT."""
        nonlocal best, best_settled, n_best, share, tries, iterations, moves_taken, hist
        saved = {ch: problem.delay_shift(ch) for ch, _ in delayed}
        problem.set_delay_shift(c, m)
        x0 = np.array(best.x0, float).copy()
        x0[idl] = m * dt
        cand = resolve(best, x0)
        tries += 1
        iterations += int(cand.iterations)
        score = cand.cost_history[-1] + float(share @ (n_best - counts()))
        trials.append((c, m, float(cand.x0[idl]), bool(cand.converged), float(score)))
        cand_settled = settled(cand)
        if cand.converged and ((cand_settled and not best_settled)
                               or (cand_settled == best_settled and score < best.cost_history[-1] - KEEP_SHIFT)):
            best_settled = cand_settled
            best = cand
            hist += list(cand.cost_history)
            moves_taken += 1
            share, n_best = shares(best)
            return True
        for ch, mm in saved.items():          # back to the best solution's indexing
            if problem.delay_shift(ch) != mm:
                problem.set_delay_shift(ch, mm)
        return False

    def usable(m):
        return abs(m) <= problem.N - 2

    sigma = delay_sigma(best)
    wide = {c for c, sg in sigma.items() if not sg <= dt}      # NaN counts as wide
    for c, idl in delayed:
        # a delay left outside its indexing's window (the iteration does not go back to a
        # shift it left): first the shift the delay itself asks for, kept unless clearly worse
        m_tau = int(np.round(best.x0[idl] / dt))
        outside = any(ch == c for ch, _, _ in problem.unsettled_delays(best.x0))
        if c in wide:
            m = m_tau if outside else problem.delay_shift(c) + 1
            if usable(m):
                attempt(c, idl, m)
            continue
        if outside and usable(m_tau):
            attempt(c, idl, m_tau)
        moved = False
        for direction in (1, -1):
            if moved:
                break
            for _ in range(max_moves):
                m = problem.delay_shift(c) + direction
                if not usable(m) or not attempt(c, idl, m):
                    break
                moved = True
    best.delay_moves = moves_taken
    best.delay_trials = trials
    if moves_taken:       # the kept solution's (else the first solve's, computed above)
        sigma = delay_sigma(best)
    tau_best = {c: float(best.x0[i]) for c, i in delayed}
    moving = {}
    for c, _, tau, ok, score in trials:
        dev = abs(tau - tau_best[c]) / sigma[c] if ok and sigma[c] > 0 else 0.0
        # J' rises by dev^2 / 2 along a delay its data determine; a fit nearly as good (at
        # least 4x flatter, and within DELAY_FLAT) that far away is a flat profile. A worse
        # whole sample left behind rises by much more (the loop's accelerometer: 133 at 80
        # sigma), no-signal channels by -5 to +2.4 at 1.6-13 sigma.
        flat = score - best.cost_history[-1] < min(dev * dev / 8.0, DELAY_FLAT)
        if dev > DELAY_CONSISTENCY and flat and dev > moving.get(c, (0.0, 0.0))[0]:
            moving[c] = (dev, tau)
    unsettled = problem.unsettled_delays(best.x0)
    wide = {c for c in wide if c not in moving and not sigma[c] <= dt}
    # outside its window by no more than its sigma: the indexing is within its uncertainty
    # (review: one left 8.5 steps away was accepted)
    accepted = [(c, tau, m) for c, tau, m in unsettled
                if c in wide and abs(tau - m * dt) <= 0.5 * dt + sigma[c]]
    unsettled = [u for u in unsettled if u not in accepted and u[0] not in moving]
    failures = [
        f"the delay of {c} is not determined by its channel's signal: re-solved under another whole-sample "
        f"indexing it moves from {tau_best[c]:.3g} to {tau:.3g} s, {dev:.1f} times its sigma of {sigma[c]:.2g} s "
        "(the fit follows the noise through the extrapolation; check that the channel varies over the record, "
        "or fix the delay)" for c, (dev, tau) in moving.items()]
    failures += [
        f"the delay of {c} ({tau:.3g} s) does not settle on a whole-sample re-indexing (left at {m} samples "
        f"of {dt:.3g} s, it asks for {int(np.round(tau / dt))}): under each indexing its best value lies in "
        "another's window, a delay the data barely determine (the extrapolation over a fraction of a step "
        "weighs more than its signal); fix it, or estimate it with a larger sigma of the channel"
        for c, tau, m in unsettled]
    if failures:
        best.converged = False
        best.message = "not converged: " + "; ".join(failures)
    note = "".join(
        f"; the delay of {c} ({tau:.3g} +- {sigma[c]:.2g} s) is left outside its whole-sample re-indexing's "
        f"window ({m} samples of {dt:.3g} s): its sigma exceeds a step, so the indexing is within its "
        "uncertainty" for c, tau, m in accepted)
    best.iterations = iterations
    best.cost_history = hist
    best.message = (f"{best.message}{note}; whole-sample delay search: {tries} shift(s) re-solved, "
                    f"{moves_taken} taken")
    return best


def _robust_inv(A):
    diag = np.diag(A)
    if np.all(diag > 0):
        D = np.sqrt(diag)
        As = A / np.outer(D, D)
        try:
            Ls = np.linalg.cholesky(As)
            if np.min(np.diag(Ls)) ** 2 > 1e-12:  # well enough conditioned for a direct inverse
                Li = np.linalg.inv(Ls)
                return (Li.T @ Li) / np.outer(D, D)
        except np.linalg.LinAlgError:
            pass
    lam, V, D = _scaled_eig(A)
    lmax = max(lam.max(), 1e-300)
    # An undetermined direction keeps a (huge) variance 1/(1e-14 lmax), never a silent 0.
    lam = np.maximum(lam, 1e-14 * lmax)
    Pi = (V / lam) @ V.T
    return Pi / np.outer(D, D)


def _robust_inv_batch(A):
    """:func:`_robust_inv` of a stack (B, n, n): batched Cholesky of the Jacobi-scaled
    matrices, the eigen fallback only for the ones that fail or are ill conditioned."""
    diag = np.einsum("kii->ki", A)
    out = np.empty_like(A)
    good = np.all(diag > 0, axis=1)
    idx = np.nonzero(good)[0]
    if len(idx):
        D = np.sqrt(diag[idx])
        As = A[idx] / (D[:, :, None] * D[:, None, :])
        ok = np.ones(len(idx), bool)
        try:
            Ls = np.linalg.cholesky(As)
        except np.linalg.LinAlgError:
            Ls = None
        if Ls is None:
            good[:] = False
        else:
            ok = np.min(np.einsum("kii->ki", Ls), axis=1) ** 2 > 1e-12
            Li = np.linalg.inv(Ls[ok])
            out[idx[ok]] = (np.swapaxes(Li, 1, 2) @ Li) / (D[ok][:, :, None] * D[ok][:, None, :])
            good[idx[~ok]] = False
    for k in np.nonzero(~good)[0]:
        out[k] = _robust_inv(A[k])
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _widen(P, widen, k0, k1):
    """``P + gain U U'`` over samples ``k0:k1`` (``widen = (U, gain)``), in place."""
    if widen is not None and widen[1] > 0:
        U = widen[0][k0:k1]
        P += widen[1] * (U[:, :, None] * U[:, None, :])
    return P


#: :func:`_forward_covariance` propagates the smoothed covariance from the first instant's
#: only where the Jacobi-scaled ``P0^-1 + M_0`` has its eigenvalues within this ratio: an
#: undetermined direction's huge variance would otherwise spread rounding errors into the
#: determined states' (the per-instant inversion keeps each instant's separate).
FORWARD_COVARIANCE_MAX_COND = 1e8


def _forward_covariance(problem, disc, inv, Y, Mk, S, K):
    """Smoothed covariances ``P_k`` (N, n, n) propagated from ``P_0 = (P0^-1 + M_0)^-1`` with
    the backward filter's gains, or None where ``P0^-1 + M_0`` is ill conditioned.

    Given ``x_k`` and all the data, the forcing of interval k is ``W_k = -(K_k y_k + kappa_k)``
    with ``y_k = Phi_k x_k - E d_k``, plus an error of covariance ``S_k^-1`` independent of
    ``x_k``'s (the backward filter holds everything after k; nothing before k informs
    ``W_k`` given ``x_k``). So ``x_{k+1} = (I - E K_k) Phi_k x_k + ...`` and::

        P_{k+1} = A_k P_k A_k' + E S_k^-1 E',   A_k = (I - E K_k) Phi_k,

    the forward pass's own map (:func:`_forward_steps`). Equal to ``(Lambda_k + M_k)^-1`` of
    the two-filter form to rounding (1e-14 relative on the five examples), at half its cost.
    """
    N, n, nd = problem.N, problem.n, problem.nd
    A0 = problem.P0_inv + Mk[0]
    lam, _, _ = _scaled_eig(A0)
    if not lam.min() > lam.max() / FORWARD_COVARIANCE_MAX_COND:
        return None
    P = np.empty((N, n, n))
    P[0] = _robust_inv(A0)
    if N == 1:
        return P
    m = N - 1
    A = _closed_loop(_transitions(disc, inv, 0, m), K, nd)
    if not propagate_covariance(np.ascontiguousarray(A), np.ascontiguousarray(S[:m]), P):
        return None          # a forcing information not positive definite: the two-filter form
    return P


def _forward_covariance_chunked(problem, X, disc, inv, widen, consumer):
    """:func:`_forward_covariance` on a record of several chunks, at ``X``: one backward sweep
    keeps the filter's information at the chunk starts, then chunk by chunk in time order the
    sweep is run again from its checkpoint for the gains and forcing informations, and the
    covariance is propagated through the chunk. Memory O(CHUNK n^2). Returns the covariances
    (None when a ``consumer`` takes them), or False where ``P0^-1 + M_0`` is ill conditioned or
    a forcing information is not positive definite (the caller then runs the two-filter form).
    The two-filter form ran three per-step loops in numpy and an inversion per instant: it made
    a record of several chunks 1.3x slower per sample than a record of one."""
    N, n, nd = problem.N, problem.n, problem.nd
    d0 = np.zeros((N - 1, nd))                   # the information and gains do not depend on d
    ck = {}
    M = a = None
    for k0, k1 in _chunks_backward(N):
        ck[k1] = (M, a)
        M, a, _ = _sweep_back(problem, X, d0, disc, inv, k0, k1, M, a)
    A0 = problem.P0_inv + M
    lam, _, _ = _scaled_eig(A0)
    if not lam.min() > lam.max() / FORWARD_COVARIANCE_MAX_COND:
        return False
    out = np.empty((N, n, n)) if consumer is None else None
    Pk = _robust_inv(A0)
    for k0, k1 in reversed(list(_chunks_backward(N))):
        m = k1 - k0
        K = np.zeros((m, nd, n))
        S = np.empty((m, nd, nd))
        Mc, ac = ck[k1]
        _sweep_back(problem, X, d0, disc, inv, k0, k1, Mc, ac, K=K, kappa=np.zeros((m, nd)), record_S=S)
        steps = m if k1 < N else m - 1          # the intervals k0 ... k1-1 (none after N-1)
        P = np.empty((steps + 1, n, n))
        P[0] = Pk
        if steps:
            A = _closed_loop(_transitions(disc, inv, k0, k0 + steps), K[:steps], nd)
            if not propagate_covariance(np.ascontiguousarray(A), np.ascontiguousarray(S[:steps]), P):
                return False
        if k1 < N:
            Pk = P[m].copy()
        block = _widen(P[:m], widen, k0, k1)
        if consumer is None:
            out[k0:k1] = block
        else:
            consumer(k0, k1, block)
    return out


def smoothed_covariance(problem, X, *, consumer=None, forcing=True, widen=None, backward=None):
    """Covariance of the smoothed states, ``P_k = (Lambda_k + M_k)^-1``, at a solution ``X``.

    Memory is O(CHUNK n^2) whatever N when a ``consumer`` is given. A record of several
    chunks propagates the covariance forward chunk by chunk (:func:`_forward_covariance_chunked`)
    where ``P0^-1 + M_0`` is well conditioned; else (and for the one-chunk two-filter form) the
    forward filter keeps its information only at chunk starts and is re-run over each chunk as
    the backward filter reaches it, the inversions batched per chunk.

    Parameters
    ----------
    problem : Problem
    X : ndarray, shape (N, n)
        The converged state history (linearization point).
    consumer : callable(k0, k1, P), optional
        Called with each block of covariances ``P`` (k1-k0, n, n), in no set order (the
        forward propagation delivers the first block first, the two-filter form the last),
        and a block may be delivered again (where the forward propagation meets a forcing
        information that is not positive definite part way, the two-filter form delivers
        every block): a consumer writes by ``k0:k1``, as the estimate's output does. When
        absent, all covariances are returned.
    widen : tuple (U, gain), optional
        A rank-one widening ``P_k + gain U_k U_k'`` (U shape (N, n)): the heading profile's
        (:class:`~.profile.HeadingProfile`).
    backward : tuple (Y, M, S, K) of ndarray, optional
        The solver's last backward filter (``SmackSolution.backward_info``). Its
        linearization is the last nominal's, which differs from ``X`` by the last accepted
        step (relative fall of J' below rel_tol). Where its initial-state information
        ``P0^-1 + M_0`` is well conditioned, the covariances are then propagated forward
        from ``P_0 = (P0^-1 + M_0)^-1`` with the filter's own gains (:func:`_forward_covariance`:
        no forward filter, no inversion per instant); else only the forward filter is run.

    Returns
    -------
    ndarray, shape (N, n, n) or None
        Covariances when no consumer is given. Undetermined directions get infinite variance.
    """
    N, n, nd = problem.N, problem.n, problem.nd
    disc, inv = _intervals(problem)
    chunks = [(k0, min(N, k0 + CHUNK)) for k0 in range(0, N, CHUNK)]
    infos = {}

    def info(k0, k1):
        if (k0, k1) in infos:
            return infos.pop((k0, k1))
        return _info_blocks(problem, X, k0, k1)

    def forward(k0, k1, Lm, Lam=None, Yy=None):
        """Forward information filter (prior and samples before k) over [k0, k1)."""
        Y, _ = Yy if Yy is not None else info(k0, k1)
        spd = _spd_solve
        for k in range(k0, k1):
            if Lam is not None:
                Lam[k - k0] = Lm
            if k == N - 1:
                break
            i = inv[k]
            G = AinvT[i] @ (Lm + Y[k - k0]) @ Ainv[i]
            if forcing:
                S = disc[i][2] + G[:nd, :nd]
                G = G - G[:, :nd] @ spd(S, G[:nd, :])
            Lm = 0.5 * (G + G.T)
        return Lm

    if backward is not None and forcing and len(chunks) == 1 and len(backward) == 4:
        P = _forward_covariance(problem, disc, inv, *backward)
        if P is not None:
            P = _widen(P, widen, 0, N)
            if consumer is None:
                return P
            consumer(0, N, P)
            return None
    if forcing and len(chunks) > 1:
        done = _forward_covariance_chunked(problem, X, disc, inv, widen, consumer)
        if done is not False:
            return done
    # the two-filter form: its backward-in-time transitions (built only here: a jittered clock
    # has one per interval)
    dt_of = np.empty(len(disc))
    dt_of[inv] = np.round(problem.dts, 12)              # each discretization's interval length
    Ainv = dict(enumerate(problem.model.transitions_at(-dt_of)))
    AinvT = {i: np.ascontiguousarray(A.T) for i, A in Ainv.items()}
    PhiT = {i: np.ascontiguousarray(dc[0].T) for i, dc in enumerate(disc)}
    if backward is not None and forcing and len(chunks) == 1:
        Y, Mk = backward[:2]
        Lam = np.empty((N, n, n))
        forward(0, N, problem.P0_inv.copy(), Lam, (Y, None))
        P = _widen(_robust_inv_batch(Lam + Mk), widen, 0, N)
        if consumer is None:
            return P
        consumer(0, N, P)
        return None
    starts = {}
    Lm = problem.P0_inv.copy()
    last_Lam = None
    for k0, k1 in chunks:
        starts[k0] = Lm
        if k1 == N:
            # the backward sweep starts here: keep this chunk's filter and linearization
            Yy = info(k0, k1)
            last_Lam = np.empty((k1 - k0, n, n))
            forward(k0, k1, Lm, last_Lam, Yy)
            infos[(k0, k1)] = Yy
        else:
            Lm = forward(k0, k1, Lm)
    out = np.empty((N, n, n)) if consumer is None else None
    M = None
    for k0, k1 in reversed(chunks):
        Y, _ = info(k0, k1)
        if k1 == N:
            Lam = last_Lam
        else:
            Lam = np.empty((k1 - k0, n, n))
            forward(k0, k1, starts[k0], Lam, (Y, None))
        Atot = np.empty((k1 - k0, n, n))
        spd = _spd_solve
        for k in range(k1 - 1, k0 - 1, -1):
            if M is None:
                M = Y[k - k0].copy()
            else:
                i = inv[k]
                Phi, _, Qd_inv, _ = disc[i]
                if forcing:
                    S = Qd_inv + M[:nd, :nd]
                    M = M - M[:, :nd] @ spd(S, M[:nd, :])
                M = Y[k - k0] + PhiT[i] @ M @ Phi
                M = 0.5 * (M + M.T)
            Atot[k - k0] = M
        Atot += Lam
        P = _widen(_robust_inv_batch(Atot), widen, k0, k1)
        if consumer is None:
            out[k0:k1] = P
        else:
            consumer(k0, k1, P)
    return out


def negative_log_likelihood(problem, sol: SmackSolution) -> float:
    """Laplace approximation of ``-log p(z | Q)`` at a converged solution (constants dropped).

    For the linearized problem with the discrete forcing ``d_k ~ N(0, Qd_k)`` and no
    a-priori information on the undetermined part of ``x0``::

        -log p(z | Q) = J'_min + 1/2 sum_k log det S_k + 1/2 log det(P0^-1 + M_0)
                        + 1/2 sum_k log det Qd_k + const,

    because eliminating ``d_{N-2}, ..., d_0`` and then ``x0`` factors the Hessian of J' into
    the ``S_k`` of the backward information filter and ``P0^-1 + M_0``. This is the
    objective of the forcing-weight rule (:func:`testbed.estimation.tuning.tune_forcing`).
    """
    M0, _, _, _, lds = backward_pass(problem, sol.X, sol.d, logdet=True)
    return _laplace_nll(problem, sol, M0, lds)


def _laplace_nll(problem, sol, M0, lds) -> float:
    """:func:`negative_log_likelihood` from the backward filter's ``M_0`` and ``sum log det S_k``."""
    lam, _, D = _scaled_eig(problem.P0_inv + M0)
    lam = np.maximum(lam, 1e-300)
    ld_A = float(np.sum(np.log(lam)) + 2.0 * np.sum(np.log(D)))
    disc, inv = _intervals(problem)
    counts = np.bincount(inv, minlength=len(disc))
    ld_Q = sum(c * np.linalg.slogdet(dc[1])[1] for dc, c in zip(disc, counts) if c)
    return float(sol.cost_history[-1] + 0.5 * lds + 0.5 * ld_A + 0.5 * ld_Q)


def likelihood_with_filter(problem, sol: SmackSolution):
    """``(negative_log_likelihood(problem, sol), (Y, M, S, K))``: the likelihood from one
    backward sweep that also keeps its filter (the sample information, ``M_k``, ``S_k`` and
    gains of every step), which :func:`testbed.estimation.tuning.forcing_score` takes instead
    of sweeping again (``testbed tune`` swept twice per evaluation). Memory O(N n^2): for
    tuning records (at most ``tuning.MAX_TUNING_SAMPLES``)."""
    N, n, nd = problem.N, problem.n, problem.nd
    disc, inv = _intervals(problem)
    info = _info_blocks(problem, sol.X, 0, N)
    K = np.zeros((N, nd, n))
    kappa = np.zeros((N, nd))
    M_rec = np.empty((N, n, n))
    S_rec = np.empty((N, nd, nd))
    M0, _, lds = _sweep_back(problem, sol.X, sol.d, disc, inv, 0, N, None, None, K=K, kappa=kappa, logdet=True,
                             info=info, record_M=M_rec, record_S=S_rec)
    return _laplace_nll(problem, sol, M0, lds), (info[0], M_rec, S_rec, K)


def bias_score(problem, X, d, channels, lin=None, backward=None):
    """Score test of an unestimated constant bias on each of ``channels`` at a converged solution.

    The problem is augmented with one constant bias per channel (in units of the channel's
    sigma: its whitened Jacobian column is 1 where the channel has a sample); one backward
    pass at ``(X, d)`` gives the augmented initial-state information ``A`` and gradient ``b``.
    For channel ``c`` alone (the other biases left out), with ``I`` the problem's own states::

        S_c = A_cc - A_cI A_II^+ A_Ic,   g_c = b_c - A_cI A_II^+ b_I,
        bias_c = -g_c / S_c (sigma units),   z_c = g_c / sqrt(S_c),
        dx0 = -A_II^+ A_Ic bias_c            (the initial state's change if it were estimated)

    ``z_c^2 / 2`` is the fall of J' one Gauss-Newton step with the bias would give. ``lin``,
    optional: ``problem.linearize(X)`` of the whole record, if the caller has it.
    ``backward``, optional: the solver's last backward filter ``(Y, M, S, K)`` of the whole
    record (``SmackSolution.backward_info``); with ``lin`` it gives the biases' rows of the
    augmented filter without a second sweep of the problem's own states
    (:func:`_bias_rows`: ~1 ms against ~6 ms). Its information is the last nominal's (one
    accepted step before ``X``, a fall of J' below rel_tol), the gradients are at ``X``.

    Returns
    -------
    list of dict
        Per channel: ``channel``, ``z``, ``bias_sigmas`` (bias over the channel's sigma),
        ``shift`` (the largest ``|dx0_i|`` over state i's sigma ``sqrt((A_II^+)_ii)``) and
        ``state`` (its name).
    """
    n, nd, N = problem.n, problem.nd, problem.N
    chans = [c for c in channels if c in problem.channels]
    if not chans:
        return []
    cols = [problem.channels.index(c) for c in chans]
    nb = len(chans)
    na = n + nb
    if (backward is not None and lin is not None and len(lin.r) == N and len(backward[1]) == N
            and N > 1 and backward[1].shape[1] == n):
        return bias_statistics(*_with_prior(problem, *_bias_rows(problem, d, lin, backward, cols), X[0]),
                               n, chans, problem.names)
    disc, inv = _intervals(problem)
    disc_a = []
    for Phi, Qd, Qd_inv, *rest in disc:
        Pa = np.eye(na)
        Pa[:n, :n] = Phi
        disc_a.append((Pa, Qd, Qd_inv, *rest))
    shape = type("Augmented", (), {"n": na, "nd": nd})()
    M = a = None
    for k0, k1 in _chunks_backward(N):
        if lin is not None and len(lin.r) == N:
            H, r = lin.H[k0:k1], lin.r[k0:k1]
        else:
            part = problem.linearize(X, slice(k0, k1))
            H, r = part.H, part.r
        info = bias_augmented_information(H, r, problem.mask[k0:k1], cols)
        M, a, _ = _sweep_back(shape, X, d, disc_a, inv, k0, k1, M, a, info=info)
    return bias_statistics(*_with_prior(problem, M, a, X[0]), n, chans, problem.names)


def _bias_rows(problem, d, lin, backward, cols):
    """The augmented initial-state information and gradient of :func:`bias_score` from a
    kept backward filter ``(Y, M, S, K)``.

    A constant bias has no forcing and an identity transition, so the augmented filter's
    ``S_k`` and gains on the states are the problem's own; only its new rows need a
    recursion. With ``A_k = (I - E K_k) Phi_k`` (the forward pass's closed loop), ``C``
    the states-bias block, ``D`` the bias block and ``a``/``c`` the gradient parts (the
    bordered sweep of :func:`_sweep_back`, written out)::

        C_k = A_k' C_{k+1} + H_k' Hb_k,       a_k = A_k' (a_{k+1} - M_{k+1} E d_k) - H_k' r_k
        D_0 = sum_k Hb_k' Hb_k - sum_k C_{k+1}' E S_k^-1 E' C_{k+1}
        c_0 = -sum_k Hb_k' r_k - sum_k (C_{k+1}' E kappa_k + ((I - E K_k)' C_{k+1})' E d_k)

    with ``kappa_k = S_k^-1 E' a_{k+1}``. One product per step in the loop, the rest batched.
    Returns ``(M_aug, a_aug)`` at the first sample (n + nb), as the full sweep would.
    """
    n, nd, N = problem.n, problem.nd, problem.N
    _, Mk, S, K = backward
    H, r, mask = lin.H, lin.r, problem.mask
    nb = len(cols)
    disc, inv = _intervals(problem)
    m = N - 1
    A = _closed_loop(_transitions(disc, inv, 0, m), K[:m], nd)
    At = np.ascontiguousarray(np.swapaxes(A, 1, 2))
    mb = mask[:, cols].astype(float)                       # (N, nb): Hb_k is this on the channel's row
    Hc = H[:, cols, :]                                     # (N, nb, n)
    Yxb = np.swapaxes(Hc, 1, 2) * mb[:, None, :]           # H_k' Hb_k (N, n, nb)
    y = (np.swapaxes(H, 1, 2) @ r[:, :, None])[:, :, 0]   # H_k' r_k
    yb = mb * r[:, cols]                                   # Hb_k' r_k
    # Z_k = [C_k, a_k] (n, nb + 1) = A_k' Z_{k+1} + add_k; Z_{k+1} of every interval is kept
    # for the batched sums
    add = np.zeros((N, n, nb + 1))
    add[:, :, :nb] = Yxb
    add[:, :, nb] = -y
    add[:m, :, nb] -= (At @ (Mk[1:, :, :nd] @ d[:m, :, None]))[:, :, 0]
    Znext = np.empty((m, n, nb + 1))
    Z = add[N - 1].copy()
    matmul = np.matmul
    for k in range(m - 1, -1, -1):
        Znext[k] = Z
        Z = matmul(At[k], Z)
        Z += add[k]
    C1, a1 = Znext[:, :nd, :nb], Znext[:, :nd, nb]         # E' C_{k+1}, E' a_{k+1}
    S_inv = np.linalg.inv(S[:m])                           # one batched inversion (two solves cost 2x)
    SinvC = S_inv @ C1                                     # S_k^-1 E' C_{k+1}
    kappa = (S_inv @ a1[:, :, None])[:, :, 0]
    UC = C1 - np.swapaxes(K[:m, :, :nd], 1, 2) @ C1        # E' (I - E K_k)' C_{k+1}
    D = np.diag(mb.sum(axis=0)) - np.sum(np.swapaxes(C1, 1, 2) @ SinvC, axis=0)
    c = (-yb.sum(axis=0) - np.sum((np.swapaxes(C1, 1, 2) @ kappa[:, :, None])[:, :, 0], axis=0)
         - np.sum((np.swapaxes(UC, 1, 2) @ d[:m, :, None])[:, :, 0], axis=0))
    Ma = np.empty((n + nb, n + nb))
    Ma[:n, :n] = Mk[0]
    Ma[:n, n:] = Z[:, :nb]
    Ma[n:, :n] = Z[:, :nb].T
    Ma[n:, n:] = 0.5 * (D + D.T)
    return Ma, np.concatenate([Z[:, nb], c])


def bias_augmented_information(H, r, mask, cols):
    """Sample information ``(Y, y)`` of a block with one constant bias per channel ``cols``
    appended to the states (in sigma units: its whitened Jacobian column is the channel's
    mask). ``H`` (Nb, m, n) and ``r`` (Nb, m) are the block's whitened linearization."""
    n = H.shape[2]
    Ha = np.zeros(H.shape[:2] + (n + len(cols),))
    Ha[:, :, :n] = H
    for i, j in enumerate(cols):
        Ha[:, j, n + i] = mask[:, j]
    Ht = np.swapaxes(Ha, 1, 2)
    return Ht @ Ha, (Ht @ r[:, :, None])[:, :, 0]


def _with_prior(problem, M, a, x0):
    """The augmented initial-state information and gradient: the problem's a-priori term on
    its own states, none on the appended biases."""
    n = problem.n
    A, b = M.copy(), a.copy()
    A[:n, :n] += problem.P0_inv
    b[:n] += problem.P0_inv @ (x0 - problem.x0_prior)
    return A, b


def bias_statistics(A, b, n, chans, names):
    """The per-channel statistics of :func:`bias_score` from the augmented initial-state
    information ``A`` (n + m, n + m) and gradient ``b`` (the problem's ``n`` states first,
    then one bias per channel of ``chans``, in sigma units); ``names`` the ``n`` states'."""
    AII = A[:n, :n]
    lam, V, D = _scaled_eig(AII)
    ok = lam > 1e-12 * max(lam.max(), 1e-300)

    def pinv_apply(v):
        vs = v / D if v.ndim == 1 else v / D[:, None]
        out = V[:, ok] @ ((V[:, ok].T @ vs) / (lam[ok] if v.ndim == 1 else lam[ok][:, None]))
        return out / D if v.ndim == 1 else out / D[:, None]

    var = np.diag(pinv_apply(np.eye(n)))
    sig = np.sqrt(np.where(var > 0, var, np.inf))
    out = []
    for i, c in enumerate(chans):
        Aic = A[:n, n + i]
        w = pinv_apply(Aic)
        S = float(A[n + i, n + i] - Aic @ w)
        g = float(b[n + i] - w @ b[:n])
        if not S > 1e-12 * max(float(A[n + i, n + i]), 1e-300):
            continue                      # a bias the states already take up entirely
        bias = -g / S
        dx0 = -w * bias
        ratio = np.abs(dx0) / sig
        k = int(np.argmax(ratio))
        out.append({"channel": c, "z": g / np.sqrt(S), "bias_sigmas": bias, "shift": float(ratio[k]),
                    "state": names[k]})
    return out
