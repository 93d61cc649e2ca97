"""Choice of the TDOA offset solver from the problem size."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ._common import check_complete, check_dim
from .baseline_pollefeys import solve_offsets_pollefeys
from .offsets_linear import min_size, solve_offsets_linear

__all__ = ["solve_offsets"]


def solve_offsets(Z: np.ndarray, dim: int = 3, *, method: str = "auto") -> list[np.ndarray]:
    """All real offset solutions of a complete TDOA matrix.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        ``z_ij = ||r_i - s_j|| + o_j`` in metres, rows = receivers, complete.
    dim : int
        Dimension ``K`` of the affine span of receivers and senders.
    method : {"auto", "linear", "pollefeys"}
        "auto": the linear solver when ``m >= 2K + 3`` and ``n >= K + 2`` (9r/5s in 3D,
        7r/4s in 2D).

    Returns
    -------
    list of ndarray, each shape (n,)
        Offsets in metres (one solution for the linear solvers).

    Raises
    ------
    InputError
        Bad shape, NaN, or a size no solver handles.
    DegenerateError
        Degenerate configuration (message names the cause).
    """
    K = check_dim(dim)
    Z = check_complete(Z)
    m, n = Z.shape
    if method == "pollefeys":
        return [solve_offsets_pollefeys(Z, K)]
    mmin, nmin = min_size(K)
    if method == "linear" or (method == "auto" and m >= mmin and n >= nmin):
        return [solve_offsets_linear(Z, K)]
    if method == "auto":
        raise InputError(
            f"too few receivers or senders for the TDOA offset solvers in {K}-D: need at "
            f"least {mmin} receivers (rows) and {nmin} senders (columns), got Z of shape "
            f"{m} x {n}"
        )
    raise InputError(f"unknown offset method {method!r}: use auto, linear or pollefeys")
