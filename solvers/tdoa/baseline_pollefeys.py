"""Baseline: the linear TDOA offset scheme of Pollefeys and Nistér (ICASSP 2008).

The unmodified scheme the stratified paper improves on (derivation checked in
``tests/test_tdoa_offsets.py``): ``F = [z_ij^2 - 2 z_ij o_j] = R^T S`` with
``R_i = [1, r_i, r_i^T r_i]`` has rank ``K + 2`` and the ones vector in its column space, so
for ``n = K + 2`` senders ``F w = 1`` has one solution, linear in ``u = [w, T w]``:

    sum_j z_ij^2 w_j - 2 sum_j z_ij (o_j w_j) = 1,   o_j = (T w)_j / w_j.

``2K + 4`` unknowns: 10 receivers and 5 senders in 3D, 8 and 4 in 2D — one receiver more
than :func:`solvers.tdoa.solve_offsets_linear`.
"""

from __future__ import annotations

import numpy as np

from .._input import centre_columns, check_dim, check_matrix
from ..errors import DegenerateError, InputError
from ._common import plane_word

__all__ = ["solve_offsets_pollefeys"]

COND_TOL = 1e-10


def solve_offsets_pollefeys(Z: np.ndarray, dim: int = 3) -> np.ndarray:
    """Sender offsets by the Pollefeys–Nistér linear scheme (the baseline).

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        TDOA matrix in metres, rows = receivers, complete; ``n = dim + 2`` senders and
        ``m >= 2 dim + 4`` receivers (10r/5s in 3D, 8r/4s in 2D).
    dim : int
        Dimension of the affine span of receivers and senders.

    Returns
    -------
    ndarray, shape (n,)
        Offsets in metres.

    Raises
    ------
    InputError
        Wrong shape or too few receivers; a number of senders other than ``dim + 2``.
    DegenerateError
        The linear system is rank deficient.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> r, s, o = rng.normal(size=(10, 3)), rng.normal(size=(5, 3)), 10 * rng.normal(size=5)
    >>> Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    >>> bool(np.allclose(solve_offsets_pollefeys(Z, 3), o))
    True
    """
    K = check_dim(dim)
    Z = check_matrix(Z, "solve_offsets_pollefeys")
    m, n = Z.shape
    if n != K + 2 or m < 2 * K + 4:
        raise InputError(
            f"the Pollefeys-Nister solver in {K}-D needs exactly {K + 2} senders (columns) "
            f"and at least {2 * K + 4} receivers (rows), got Z of shape {m} x {n}"
        )
    Zs, mu, scale = centre_columns(Z)  # exact offset shift, then one scale
    M = np.hstack([Zs**2, -2.0 * Zs])
    square = M.shape[0] == M.shape[1]
    if square:  # minimal: singular values for the check, LU for the solution
        sv = np.linalg.svd(M, compute_uv=False)
    else:
        U, sv, Vt = np.linalg.svd(M, full_matrices=False)
    if sv[-1] <= COND_TOL * sv[0]:
        raise DegenerateError(
            f"the Pollefeys-Nister system is rank deficient (condition {sv[-1] / sv[0]:.1e}): "
            f"the receivers or the senders are {plane_word(K)}"
        )
    u = np.linalg.solve(M, np.ones(m)) if square else Vt.T @ ((U.T @ np.ones(m)) / sv)
    w = u[:n]
    if np.min(np.abs(w)) <= 1e-12 * np.abs(u).max():
        raise DegenerateError("the Pollefeys-Nister system has a vanishing coefficient")
    return u[n:] / w * scale + mu
