"""Choice of the TDOA offset solver from the problem size."""

from __future__ import annotations

import numpy as np

from .._input import centre_columns, check_dim, check_matrix
from ..errors import InputError
from .baseline_pollefeys import solve_offsets_pollefeys
from .offsets_linear import min_size, solve_offsets_linear

__all__ = ["solve_offsets"]


def solve_offsets(Z: np.ndarray, dim: int = 3, *, method: str = "auto") -> list[np.ndarray]:
    """All real offset solutions of a complete TDOA matrix.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        ``z_ij = ||r_i - s_j|| + o_j`` in metres, rows = receivers, complete, ``|z_ij| <=
        1e12``. Shift invariant: adding ``c_j`` to column ``j`` adds ``c_j`` to ``o_j`` in
        every solution and changes nothing else (the columns are centred first).
    dim : int
        Dimension ``K`` of the affine span of receivers and senders.
    method : {"auto", "linear", "poly", "homotopy", "pollefeys"}
        "auto": the linear solver when ``m >= 2K + 3`` and ``n >= K + 2`` (9r/5s in 3D,
        7r/4s in 2D), else the polynomial rank-constraint solver (7r/6s or 6r/8s in 3D,
        5r/6s in 2D; with more receivers than that, on the first rows, solutions ordered by
        the rank residual of the whole matrix). "poly" is the fastest polynomial solver,
        "homotopy" the polynomial one by homotopy continuation (see
        :mod:`solvers.tdoa.offsets_poly`).

    Returns
    -------
    list of ndarray, each shape (n,)
        Offsets in metres: one solution for the linear solvers, every real solution of the
        polynomial system otherwise (possibly none).

    Raises
    ------
    InputError
        Bad shape, NaN/inf, an entry beyond 1e12 m, or a size no solver handles.
    DegenerateError
        Degenerate configuration (message names the cause).
    """
    K = check_dim(dim)
    Z = check_matrix(Z, "solve_offsets")
    Zc, mu, _ = centre_columns(Z, scale=False)
    return [o + mu for o in offsets_centred(Zc, K, method)]


def offsets_centred(Z: np.ndarray, K: int, method: str = "auto") -> list[np.ndarray]:
    """:func:`solve_offsets` of an already checked matrix with centred columns (the offsets
    of that matrix: callers add the column shift back)."""
    m, n = Z.shape
    if method == "pollefeys":
        return [solve_offsets_pollefeys(Z, K)]
    mmin, nmin = min_size(K)
    if method == "linear" or (method == "auto" and m >= mmin and n >= nmin):
        return [solve_offsets_linear(Z, K)]
    if method in ("auto", "poly", "homotopy"):
        from .offsets_poly import POLY_CASES, rank_residual, solve_offsets_poly

        for m0, n0, k0 in POLY_CASES:
            if k0 == K and n == n0 and m >= m0:
                how = "homotopy" if method == "homotopy" else "auto"
                sols = solve_offsets_poly(Z[:m0], K, method=how)
                if m > m0:  # more receivers: best fit of the full rank condition first
                    sols.sort(key=lambda o: rank_residual(Z, o, K))
                return sols
        sizes = ", ".join(f"{a}r/{b}s" for a, b, k in POLY_CASES if k == K)
        raise InputError(
            f"too few receivers or senders for the TDOA offset solvers in {K}-D: need at "
            f"least {mmin} receivers (rows) and {nmin} senders (columns) for the linear "
            f"solver, or the sizes of the polynomial ones ({sizes or 'none'}); got Z of "
            f"shape {m} x {n}"
        )
    raise InputError(
        f"unknown offset method {method!r}: use auto, linear, poly, homotopy or pollefeys"
    )
