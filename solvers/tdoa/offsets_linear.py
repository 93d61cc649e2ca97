"""Linear TDOA offsets (Kuang and Åström, §3.1.1): 9r/5s in 3D, 7r/4s in 2D.

Derivation (every step checked numerically in ``tests/test_tdoa_offsets.py``). With
``z_ij = ||r_i - s_j|| + o_j``,

    z_ij^2 - 2 z_ij o_j = R_i^T S_j,   R_i = [1, r_i, r_i^T r_i],
                                       S_j = [s_j^T s_j - o_j^2, -2 s_j, 1],

so ``F = [z_ij^2 - 2 z_ij o_j]`` has rank ``K + 2``. Subtracting the first column removes the
row of ones in ``S``: ``Fbar[i, j] = F[i, j] - F[i, 1]`` (``j >= 2``) factors as
``[1, r_i^T] Sbar_j`` and has rank ``K + 1`` with the ones vector in its column space. With
``n = K + 2`` senders ``Fbar`` (m, K+1) has full column rank, so ``Fbar w = 1`` has exactly
one solution, and

    Fbar w = A w + B (T w) + c (o_1 sum_j w_j) = 1,
    A[i, j] = z_ij^2 - z_i1^2,  B[i, j] = -2 z_ij  (j >= 2),  c_i = 2 z_i1,

is linear in ``u = [w, T w, o_1 sum w]`` (``2K + 3`` unknowns, ``T = diag(o_2..o_n)``). Hence
``o_j = u[K + j] / u[j - 1]`` (1-based, j >= 2) and ``o_1 = u[2K + 3] / sum_{j <= K+1} u_j``:
the printed formulas of the paper, confirmed. ``m = 2K + 3`` receivers is minimal; more give
the least-squares solution. More senders are handled in groups of ``K + 1`` that share
sender 1 (its offset is averaged over the groups).
"""

from __future__ import annotations

import numpy as np

from .._input import centre_columns, check_dim, check_matrix
from ..errors import DegenerateError, InputError
from ._common import plane_word

__all__ = ["min_size", "solve_offsets_linear"]

#: Reciprocal condition number below which the linear system counts as rank deficient.
COND_TOL = 1e-10


def min_size(dim: int) -> tuple[int, int]:
    """Minimal (receivers, senders) of the linear offset solver: ``(2K + 3, K + 2)``."""
    return 2 * dim + 3, dim + 2


def _degenerate_msg(K: int, what: str) -> str:
    return (
        f"the linear offset system is rank deficient ({what}): the receivers or the senders "
        f"are {plane_word(K)} (they do not span {K}-D)"
        + ("; for microphones in a plane use receiver_dim=2" if K == 3 else "")
    )


def _solve_group(Z: np.ndarray, K: int) -> np.ndarray:
    """Offsets for exactly K + 2 senders (columns), any m >= 2K + 3 receivers."""
    m, n = Z.shape
    A = Z[:, 1:] ** 2 - Z[:, :1] ** 2
    B = -2.0 * Z[:, 1:]
    c = 2.0 * Z[:, :1]
    M = np.hstack([A, B, c])
    square = M.shape[0] == M.shape[1]
    if square:  # minimal: singular values for the check, LU for the solution
        sv = np.linalg.svd(M, compute_uv=False)
    else:
        U, sv, Vt = np.linalg.svd(M, full_matrices=False)
    if sv[-1] <= COND_TOL * sv[0]:
        raise DegenerateError(_degenerate_msg(K, f"condition {sv[-1] / sv[0]:.1e}"))
    u = np.linalg.solve(M, np.ones(m)) if square else Vt.T @ ((U.T @ np.ones(m)) / sv)
    w = u[: n - 1]
    sw = w.sum()
    tiny = 1e-12 * np.abs(u).max()
    if np.min(np.abs(w)) <= tiny or abs(sw) <= tiny:
        raise DegenerateError(_degenerate_msg(K, "a coefficient of the ones vector vanishes"))
    o = np.empty(n)
    o[1:] = u[n - 1 : 2 * (n - 1)] / w
    o[0] = u[-1] / sw
    return o


def solve_offsets_linear(Z: np.ndarray, dim: int = 3) -> np.ndarray:
    """Sender offsets from a TDOA matrix by the linear method (paper §3.1.1).

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        ``z_ij = ||r_i - s_j|| + o_j`` in metres, rows = receivers, complete.
        ``m >= 2 dim + 3`` and ``n >= dim + 2`` (9r/5s in 3D, 7r/4s in 2D). Adding a
        constant to a column adds it to that offset and changes nothing else (the columns
        are centred first: offsets of any size up to 1e12 m are fine).
    dim : int
        Dimension of the affine span of receivers and senders.

    Returns
    -------
    ndarray, shape (n,)
        Offsets ``o_j`` in metres (the unique solution; least squares when overdetermined).

    Raises
    ------
    InputError
        Wrong shape, NaN/inf, too few receivers or senders.
    DegenerateError
        Rank-deficient system: receivers or senders do not span ``dim`` dimensions.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> r, s, o = rng.normal(size=(9, 3)), rng.normal(size=(5, 3)), 10 * rng.normal(size=5)
    >>> Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    >>> bool(np.allclose(solve_offsets_linear(Z, 3), o))
    True
    """
    K = check_dim(dim)
    Z = check_matrix(Z, "solve_offsets_linear")
    m, n = Z.shape
    mmin, nmin = min_size(K)
    if m < mmin or n < nmin:
        raise InputError(
            f"too few receivers or senders for the linear offset solver in {K}-D: need at "
            f"least {mmin} receivers (rows) and {nmin} senders (columns), got Z of shape "
            f"{m} x {n}"
        )
    # conditioning: each column shifted (an exact shift of its offset), then one scale
    Zs, mu, scale = centre_columns(Z)
    if n == nmin:
        return _solve_group(Zs, K) * scale + mu
    # more senders: groups of K + 1 sharing sender 1 (the last group is padded)
    others = np.arange(1, n)
    o = np.empty(n)
    o1 = []
    for start in range(0, n - 1, K + 1):
        idx = others[start : start + K + 1]
        if len(idx) < K + 1:
            idx = np.concatenate([others[: K + 1 - len(idx)], idx])
        og = _solve_group(Zs[:, np.concatenate([[0], idx])], K)
        o[idx] = og[1:]
        o1.append(og[0])
    o[0] = float(np.mean(o1))
    return o * scale + mu
