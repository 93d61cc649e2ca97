"""TOA calibration with receivers in a lower-dimensional affine subspace than the senders.

Algorithm 1 of Burgess, Kuang and Åström, "TOA sensor network calibration for receiver and
transmitter spaces with difference in dimension" (EUSIPCO 2013), for any receiver dimension
``p >= 1``: receivers in a ``p``-dimensional affine subspace, senders in ``p + 1``
dimensions. Minimal for ``m = 1 + p + p(p+1)/2`` receivers and ``n = p + 1`` senders; more
of either gives the linear least-squares extension of the paper's §3.4.

Notation (paper §3): ``S[i, j] = d[i+1, j]^2 - d[0, j]^2`` has rank ``p + 1`` and factors as
``S = E F`` with rows ``E_i = [-2 r_i^T, r_i^T r_i]`` and columns ``F_j = [s_j^T, 1]^T``
(projections onto the receiver subspace, gauge ``r_0 = 0``). A compact SVD gives a
factorization up to an unknown ``(p+1) x (p+1)`` matrix; the last row of ones fixes part of
it, and the quadratic constraints on the rows of ``E`` (linear in ``C = A A^T`` and ``b``)
fix the rest up to a rotation in the subspace.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from scipy.linalg import lapack

from .._input import check_dim, check_matrix
from ..errors import DegenerateError, InputError
from ..geometry import Geometry

__all__ = [
    "LowerDimBatch",
    "diagnose_lower_dim",
    "min_receivers",
    "solve_lower_dim",
    "solve_lower_dim_batch",
]

_gesdd, _getrf, _getri, _potrf = lapack.dgesdd, lapack.dgetrf, lapack.dgetri, lapack.dpotrf
_gesv = lapack.dgesv

#: Relative size of the (p+1)-th singular value of S below which S counts as rank deficient.
RANK_TOL = 1e-9
#: Relative size of the (p+2)-th singular value of S above which :func:`diagnose_lower_dim`
#: reports that the receivers span more than p dimensions (noise of 1 mm on a 1 m scene
#: stays well below it).
WRONG_DIM_TOL = 0.01
#: Reciprocal condition number of the step-5 system below which it counts as rank deficient.
COND_TOL = 1e-10


def min_receivers(p: int) -> int:
    """Minimal number of receivers ``1 + p + p(p+1)/2`` for receiver dimension ``p``."""
    return 1 + p + p * (p + 1) // 2


class LowerDimBatch(NamedTuple):
    """Result of :func:`solve_lower_dim_batch`.

    Attributes
    ----------
    receivers : ndarray, shape (N, m, p+1)
        Receiver positions (metres), last coordinate 0, first receiver at the origin.
    senders : ndarray, shape (N, n, p+1)
        Sender positions (metres), last coordinate >= 0.
    real : ndarray of bool, shape (N,)
        False where the instance has no real solution (C not positive definite or a
        negative squared height) or is degenerate; its positions are NaN.
    """

    receivers: np.ndarray
    senders: np.ndarray
    real: np.ndarray


def _check_D(D: np.ndarray, p: int, batch: bool, entry: str | None = None) -> np.ndarray:
    entry = entry or ("solve_lower_dim_batch" if batch else "solve_lower_dim")
    D = check_matrix(
        D, entry, name="D", ndim=3 if batch else 2, nonnegative=True,
        calibrate="solvers.toa.calibrate",
    )  # fmt: skip
    m, n = D.shape[-2:]
    mmin = min_receivers(p)
    if m < mmin or n < p + 1:
        raise InputError(
            f"too few receivers or senders for p={p}: need at least {mmin} receivers "
            f"(rows) and {p + 1} senders (columns), got D of shape {m} x {n}"
        )
    return D


@functools.lru_cache(maxsize=16)
def _triu(p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ia, ib = np.triu_indices(p)
    return ia, ib, np.where(ia == ib, 1.0, 2.0)


def _quadratic_design(V: np.ndarray) -> np.ndarray:
    """Rows ``[v_a v_b (a <= b, doubled off the diagonal), -4 v]`` for the step-5 system.

    V has shape (..., k, p); the result (..., k, p(p+1)/2 + p) so that
    ``design @ [C_upper, b] = v C v^T - 4 v b``.
    """
    ia, ib, wt = _triu(V.shape[-1])
    quad = V[..., ia] * V[..., ib] * wt
    return np.concatenate([quad, -4.0 * V], axis=-1)


def _solve_one(
    D: np.ndarray, p: int, clamp_heights: bool = False
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Algorithm 1 for one (m, n) matrix: the lean path behind :func:`solve_lower_dim`.

    Same arithmetic as :func:`_core` without the batch axis (numpy's per-call overhead
    dominates at these sizes). Returns receivers, senders and ``None``, or the name of the
    failed postcondition ("rank", "step5", "complex").
    """
    m, n = D.shape
    q1 = p + 1
    D2 = D * D
    S = D2[1:] - D2[0]
    # step 2: compact SVD, rank p+1 (LAPACK called directly: numpy's wrappers cost more
    # than the arithmetic at these sizes)
    U, sv, Vt, info = _gesdd(S, full_matrices=0)
    if info != 0 or not sv[p] > RANK_TOL * sv[0]:
        return S, sv, "rank"
    sig = sv[:q1]
    Vq = Vt[:q1]
    # step 3: b0 @ Y0 = 1 in least squares (Y0 Y0^T = Sigma^2), completed to
    # B0 = |b0| H with H orthogonal, last row b0/|b0| (a Householder reflector)
    b0 = Vq.sum(axis=1) / sig
    nb = math.sqrt(b0 @ b0)
    q = b0 / nb
    sgn = 1.0 if q[-1] >= 0 else -1.0
    u = q.copy()
    u[-1] += sgn
    H = np.eye(q1) - np.outer(u, u) * (2.0 / (u @ u))
    H[-1] *= -sgn
    # step 4
    X1 = (U[:, :q1] @ H.T) / nb
    Y1 = (H * (nb * sig)) @ Vq
    V = X1[:, :p]
    # step 5: v C v^T - 4 v b = 4 v_{p+1}
    M = _quadratic_design(V)
    k = M.shape[1]
    rhs = 4.0 * X1[:, p]
    if m - 1 == k:
        lu, piv, info = _getrf(M)
        if info != 0:
            return S, sv, "step5"
        Minv, info = _getri(lu, piv)
        rcond = 1.0 / (np.abs(M).sum(axis=0).max() * np.abs(Minv).sum(axis=0).max())
        if info != 0 or not rcond > COND_TOL:
            return S, sv, "step5"
        sol = Minv @ rhs
    else:
        Um, Ms, Vtm, info = _gesdd(M, full_matrices=0)
        if info != 0 or not Ms[-1] > COND_TOL * Ms[0]:
            return S, sv, "step5"
        sol = Vtm.T @ ((Um.T @ rhs) / Ms)
    ia, ib, _ = _triu(p)
    nq = k - p
    C = np.empty((p, p))
    C[ia, ib] = sol[:nq]
    C[ib, ia] = sol[:nq]
    # step 6: C = A A^T (C not positive definite: the solution is complex)
    A, info = _potrf(C, lower=1)
    if info != 0:
        return S, sv, "complex"
    # step 7
    R_t = -0.5 * (V @ A)
    S_t = _gesv(A, Y1[:p] - np.outer(sol[nq:], Y1[p]))[2].T
    # step 8
    z2 = D2[0] - (S_t * S_t).sum(axis=1)
    if not clamp_heights and (z2 < -1e-9 * D2[0]).any():
        return S, sv, "complex"
    receivers = np.zeros((m, q1))
    receivers[1:, :p] = R_t
    senders = np.empty((n, q1))
    senders[:, :p] = S_t
    senders[:, p] = np.sqrt(np.maximum(z2, 0.0))
    return receivers, senders, None


def _core(D: np.ndarray, p: int, clamp_heights: bool = False) -> dict[str, np.ndarray]:
    """Algorithm 1, vectorized over the leading axis of D (shape (N, m, n))."""
    N, m, n = D.shape
    q1 = p + 1
    D2 = D * D
    S = D2[:, 1:, :] - D2[:, :1, :]  # (N, m-1, n)
    # step 2: rank-(p+1) factorization S = X0 Y0 (QR for p+1 senders, else compact SVD)
    if n == q1:
        X0, Y0 = np.linalg.qr(S)
        sv = np.linalg.svd(Y0, compute_uv=False)
    else:
        U, sv, Vt = np.linalg.svd(S, full_matrices=False)
        X0 = U[:, :, :q1]
        Y0 = sv[:, :q1, None] * Vt[:, :q1, :]
    scale = np.where(sv[:, 0] > 0, sv[:, 0], 1.0)
    rank_ok = sv[:, p] > RANK_TOL * scale
    # step 3: b0 with b0 @ Y0 = 1 (least squares) ...
    if n == q1:
        Ysafe = np.where(rank_ok[:, None, None], Y0, np.eye(q1)[None])
        b0 = np.linalg.solve(np.swapaxes(Ysafe, 1, 2), np.ones((N, q1, 1)))[:, :, 0]
    else:
        sig = sv[:, :q1]
        b0 = (Vt[:, :q1, :] @ np.ones(n)) / np.where(sig > 0, sig, 1.0)  # Y0 Y0^T = Sigma^2
    nb = np.linalg.norm(b0, axis=1)
    nb = np.where(nb > 0, nb, 1.0)
    q = b0 / nb[:, None]
    # ... completed to nb * (orthogonal matrix with last row q) by a Householder reflector
    s = np.where(q[:, -1] >= 0, 1.0, -1.0)
    u = q.copy()
    u[:, -1] += s
    uu = np.einsum("ij,ij->i", u, u)
    H = np.eye(q1)[None] - 2.0 * u[:, :, None] * u[:, None, :] / uu[:, None, None]
    H[:, -1, :] *= -s[:, None]  # last row becomes q
    # step 4
    X1 = (X0 @ np.swapaxes(H, 1, 2)) / nb[:, None, None]
    Y1 = nb[:, None, None] * (H @ Y0)
    V = X1[:, :, :p]
    w = X1[:, :, p]
    # step 5: v C v^T - 4 v b = 4 v_{p+1}, linear in (C, b)
    M = _quadratic_design(V)  # (N, m-1, k)
    k = M.shape[-1]
    rhs = 4.0 * w
    sol = None
    if m - 1 == k:
        try:
            Minv = np.linalg.inv(M)
        except np.linalg.LinAlgError:  # an exactly singular instance: take the SVD path
            Minv = None
        if Minv is not None:
            norm1 = np.abs(M).sum(axis=1).max(axis=1) * np.abs(Minv).sum(axis=1).max(axis=1)
            cond_ok = 1.0 / norm1 > COND_TOL
            sol = (Minv @ rhs[:, :, None])[:, :, 0]
    if sol is None:
        Um, Ms, Vtm = np.linalg.svd(M, full_matrices=False)
        cond_ok = Ms[:, -1] > COND_TOL * np.where(Ms[:, 0] > 0, Ms[:, 0], 1.0)
        Ms_safe = np.where(Ms > 0, Ms, 1.0)
        sol = np.einsum("nji,nj->ni", Vtm, np.einsum("nij,ni->nj", Um, rhs) / Ms_safe)
    sol = np.where(np.isfinite(sol), sol, 0.0)
    nq = p * (p + 1) // 2
    ia, ib, _ = _triu(p)
    C = np.zeros((N, p, p))
    C[:, ia, ib] = sol[:, :nq]
    C[:, ib, ia] = sol[:, :nq]
    bvec = sol[:, nq:]
    # step 6: C = A A^T needs C positive definite (else the solution is complex)
    ev = np.linalg.eigvalsh(C)
    pd = ev[:, 0] > 0
    Csafe = np.where(pd[:, None, None], C, np.eye(p)[None])
    A = np.linalg.cholesky(Csafe)
    # step 7: E = X1 B1 (first p columns -2 r), F = B1^{-1} Y1 (first p rows s~)
    R_t = -0.5 * (V @ A)  # (N, m-1, p)
    rhsF = Y1[:, :p, :] - bvec[:, :, None] * Y1[:, p : p + 1, :]
    S_t = np.linalg.solve(A, rhsF)  # (N, p, n)
    S_t = np.swapaxes(S_t, 1, 2)  # (N, n, p)
    # step 8: heights from the first receiver (at the origin)
    z2 = D2[:, 0, :] - np.einsum("nij,nij->ni", S_t, S_t)
    tol = 1e-9 * np.maximum(D2[:, 0, :], np.finfo(float).tiny)
    height_ok = np.full(N, True) if clamp_heights else (z2 >= -tol).all(axis=1)
    z = np.sqrt(np.maximum(z2, 0.0))
    receivers = np.zeros((N, m, q1))
    receivers[:, 1:, :p] = R_t
    senders = np.concatenate([S_t, z[:, :, None]], axis=2)
    return {
        "receivers": receivers,
        "senders": senders,
        "rank_ok": rank_ok,
        "cond_ok": cond_ok,
        "pd": pd,
        "height_ok": height_ok,
        "sv": sv,
        "S": S,
    }


def _rank_cause(S: np.ndarray, p: int, rank_tol: float = RANK_TOL) -> str:
    """Explain a rank-deficient S (Theorem 3.1 i): receivers or sender projections."""
    sv = np.linalg.svd(S, compute_uv=False)
    scale = sv[0] if sv[0] > 0 else 1.0
    rank = int(np.sum(sv > rank_tol * scale)) if sv[0] > 0 else 0
    low = {1: "coincide", 2: "are collinear", 3: "are coplanar"}
    recv_msg = (
        f"receivers {low[p]}" if p in low else f"receivers span only a {p - 1}-D affine subspace"
    )
    recv_msg += f" (S has rank {rank} < p+1 = {p + 1})"
    if p >= 2:
        recv_msg += f": use p={p - 1}"
    proj = {1: "coincide", 2: "are collinear", 3: "are coplanar"}
    where = {1: "line", 2: "plane"}.get(p, "subspace")
    send_msg = (
        f"the senders' projections onto the receiver {where} "
        f"{proj.get(p, f'span only a {p - 1}-D affine subspace')} (S has rank {rank} < p+1 = "
        f"{p + 1}): move or add senders so that their projections span the receivers' "
        f"{p}-D subspace"
    )
    if p == 1:
        # rank 0: every receiver sees every sender at the same distance as receiver 1
        return recv_msg if rank == 0 else send_msg
    if rank < p:
        return (
            f"S has rank {rank} < p = {p}: receivers and sender projections both span less "
            f"than {p} dimensions; check the data, or use a lower p"
        )
    # Receivers in a (p-1)-D subspace make the rank-p data an exact (p-1)-D problem: the
    # step-5 system of dimension p-1 is then consistent. Degenerate senders leave it
    # inconsistent (a per-receiver term remains that no quadric of dimension p-1 explains).
    U, sv_, Vt = np.linalg.svd(S, full_matrices=False)
    X0 = U[:, :p]
    Y0 = sv_[:p, None] * Vt[:p]
    b0 = Vt[:p] @ np.ones(S.shape[1]) / sv_[:p]
    if abs(np.linalg.norm(b0 @ Y0 - 1.0)) > 1e-6 * np.sqrt(S.shape[1]):
        return send_msg
    Q, _ = np.linalg.qr(np.column_stack([b0 / np.linalg.norm(b0), np.eye(p)]))
    Bh = np.vstack([Q[:, 1:p].T, (b0 / np.linalg.norm(b0))[None]])
    X1 = X0 @ Bh.T / np.linalg.norm(b0)
    M = _quadratic_design(X1[:, : p - 1])
    rhs = 4.0 * X1[:, p - 1]
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    resid = np.linalg.norm(M @ sol - rhs) / max(np.linalg.norm(rhs), 1e-300)
    return recv_msg if resid < max(1e-6, 10 * rank_tol) else send_msg


def _step5_cause(p: int) -> str:
    shape = {1: "two of the receivers coincide", 2: "the receivers lie on a common conic"}.get(
        p, "the receivers lie on a common quadric"
    )
    return (
        f"the step-5 linear system for C and b is rank deficient: {shape}; "
        "move one receiver or add receivers"
    )


def diagnose_lower_dim(D: np.ndarray, p: int, *, tol: float = 1e-4) -> str | None:
    """Explain why the lower-dimensional solver may fail on (noisy) data, if it can.

    :func:`solve_lower_dim` raises :class:`DegenerateError` only for exactly degenerate
    input. Measured data are never exactly degenerate; this looks for a configuration that
    is degenerate within ``tol`` (relative size of the (p+1)-th singular value of S, or
    reciprocal condition number of the step-5 system) and names the cause.

    Parameters
    ----------
    D : ndarray, shape (m, n)
        Complete distance matrix, metres.
    p : int
        Receiver-subspace dimension.
    tol : float
        Relative threshold.

    Returns
    -------
    str or None
        The cause, or None when the configuration is well conditioned.
    """
    p = check_dim(p, "receiver dimension p")
    D = _check_D(D, p, batch=False, entry="diagnose_lower_dim")
    D2 = D * D
    S = D2[1:] - D2[0]
    sv = np.linalg.svd(S, compute_uv=False)
    if sv[p] <= tol * sv[0]:
        return f"nearly degenerate (sigma_{p + 1}/sigma_1 of S = {sv[p] / sv[0]:.1e}): " + (
            _rank_cause(S, p, rank_tol=tol)
        )
    U, _, _ = np.linalg.svd(S, full_matrices=False)
    Ms = np.linalg.svd(_quadratic_design(U[:, :p]), compute_uv=False)
    if Ms[-1] <= tol * Ms[0]:
        return f"nearly degenerate: {_step5_cause(p)}"
    if len(sv) > p + 1 and sv[p + 1] > WRONG_DIM_TOL * sv[0]:
        return (
            f"S has a large singular value number {p + 2} (sigma_{p + 2}/sigma_1 = "
            f"{sv[p + 1] / sv[0]:.1e}): the data do not look like receivers in a {p}-D "
            f"subspace; try p={p + 1} (or a solver for receivers and senders in the same space)"
        )
    return None


def solve_lower_dim(D: np.ndarray, p: int, *, clamp_heights: bool = False) -> list[Geometry]:
    """Solve TOA calibration with receivers in a ``p``-D subspace and senders in ``p + 1``.

    Parameters
    ----------
    D : ndarray, shape (m, n)
        Distances ``||r_i - s_j||`` in metres, rows = receivers, columns = senders, complete
        (no NaN). ``m >= 1 + p + p(p+1)/2`` and ``n >= p + 1``; more than the minimum gives
        the linear least-squares solution (paper §3.4), a starting point for
        :func:`solvers.refine.bundle_adjust`.
    p : int
        Dimension of the affine subspace the receivers span (1: line, 2: plane, ...).
    clamp_heights : bool
        On noisy data a sender close to the receiver subspace can get a negative squared
        height (step 8), which makes the solution complex. By default that solution is not
        returned; with ``clamp_heights=True`` such heights are set to 0 instead (useful
        as an initial estimate for bundle adjustment). C not positive definite still
        means no real solution.

    Returns
    -------
    list of Geometry
        All real solutions: zero or one. Receivers have shape (m, p+1) with last coordinate
        0 and the first receiver at the origin; senders (n, p+1) with last coordinate >= 0
        (each sender's mirror image in the receiver subspace fits equally well; the
        geometry is tagged ``receiver_dim=p``). An empty list means the data have only a
        complex solution (C not positive definite, or a negative squared sender height).

    Raises
    ------
    InputError
        Wrong shape, NaN/inf, an entry beyond 1e12 m, negative distances, too few
        receivers or senders.
    DegenerateError
        Theorem 3.1: S has rank < p + 1 because the receivers or the senders' projections
        span less than assumed (the message says which, and suggests the lower ``p`` for
        receivers), or the step-5 system is rank deficient.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> r = np.column_stack([rng.uniform(-0.5, 0.5, (6, 2)), np.zeros(6)])  # table
    >>> s = rng.normal(size=(3, 3))                                         # room
    >>> D = np.linalg.norm(r[:, None] - s[None], axis=2)
    >>> [g] = solve_lower_dim(D, p=2)
    >>> g.receivers.shape, g.senders.shape
    ((6, 3), (3, 3))
    >>> bool(np.allclose(g.distances(), D))
    True
    """
    p = check_dim(p, "receiver dimension p")
    D = _check_D(D, p, batch=False)
    receivers, senders, failed = _solve_one(D, p, clamp_heights)
    if failed == "rank":
        raise DegenerateError(_rank_cause(receivers, p))
    if failed == "step5":
        raise DegenerateError(_step5_cause(p))
    if failed == "complex":
        return []
    m, n = D.shape
    g = Geometry(
        receivers=receivers,
        senders=senders,
        receiver_dim=p,
        metadata={
            "solver": "toa.lower_dim",
            "p": p,
            "minimal": m == min_receivers(p) and n == p + 1,
        },
    )
    g.residuals = D - g.distances()
    return [g]


def solve_lower_dim_batch(D: np.ndarray, p: int, *, clamp_heights: bool = False) -> LowerDimBatch:
    """Vectorized :func:`solve_lower_dim` over a stack of distance matrices.

    Parameters
    ----------
    D : ndarray, shape (N, m, n)
        N complete distance matrices in metres, rows = receivers.
    p : int
        Receiver-subspace dimension.
    clamp_heights : bool
        As in :func:`solve_lower_dim`.

    Returns
    -------
    LowerDimBatch
        ``receivers`` (N, m, p+1), ``senders`` (N, n, p+1) and ``real`` (N,) bool. Instances
        without a real solution, or degenerate ones, have ``real == False`` and NaN
        positions (no exception is raised for them).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(2)
    >>> r = np.concatenate([rng.uniform(-.5, .5, (100, 6, 2)), np.zeros((100, 6, 1))], 2)
    >>> s = rng.normal(size=(100, 3, 3))
    >>> D = np.linalg.norm(r[:, :, None] - s[:, None], axis=3)
    >>> sol = solve_lower_dim_batch(D, 2)
    >>> sol.receivers.shape, int(sol.real.sum())
    ((100, 6, 3), 100)
    """
    p = check_dim(p, "receiver dimension p")
    D = _check_D(D, p, batch=True)
    if D.shape[0] == 0:
        m, n = D.shape[1:]
        return LowerDimBatch(np.zeros((0, m, p + 1)), np.zeros((0, n, p + 1)), np.zeros(0, bool))
    out = _core(D, p, clamp_heights)
    real = out["rank_ok"] & out["cond_ok"] & out["pd"] & out["height_ok"]
    rec = np.where(real[:, None, None], out["receivers"], np.nan)
    snd = np.where(real[:, None, None], out["senders"], np.nan)
    return LowerDimBatch(rec, snd, real)
