"""TDOA with the receivers in a p-dimensional subspace (microphones on a table, claps in 3D).

This is the critical configuration of the stratified method: with coplanar receivers the
doubly compacted matrix has rank ``p`` instead of ``p + 1`` and the 3-D offset solvers
break down. But the receivers' last coordinate is zero, so in

    z_ij^2 - 2 z_ij o_j = [1, r_i, r_i^T r_i] [s_j^T s_j - o_j^2, -2 s_j, 1]^T

only the ``p`` in-plane coordinates of ``s_j`` appear next to ``r_i`` (the height enters only
``s_j^T s_j``): ``F`` has exactly the structure of a ``p``-dimensional TDOA problem. The
offsets therefore follow from the rank-``(p + 1)`` constraints of the p-D solvers (linear
7r/4s, polynomial 5r/6s for a table), and the positions from the dimension-difference TOA
solver :func:`solvers.toa.solve_lower_dim`, which returns every sender with its mirror image
ambiguity resolved to height >= 0 (``receiver_dim = p``).
"""

from __future__ import annotations

import numpy as np

from .._input import centre_columns, check_dim, check_matrix
from ..errors import InputError
from ..geometry import Geometry

__all__ = ["solve_tdoa_planar"]


def solve_tdoa_planar(
    Z: np.ndarray, receiver_dim: int = 2, *, clamp_heights: bool = False
) -> list[Geometry]:
    """TDOA self-calibration with receivers in a p-D affine subspace, senders in p + 1.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        ``z_ij = ||r_i - s_j|| + o_j`` in metres, rows = receivers, complete, ``|z_ij| <=
        1e12`` (shift invariant, as :func:`solvers.tdoa.solve_tdoa`).
        ``m >= 2p + 3`` and ``n >= p + 2`` for the linear offsets (7r/4s for a plane), or
        the sizes of the p-D polynomial solver (5r/6s for a plane; then ``m >= 6`` is still
        needed by the TOA step when ``p = 2``).
    receiver_dim : int
        ``p``: 2 for microphones in a plane (the only supported value).
    clamp_heights : bool
        Set negative squared sender heights (noise) to 0 instead of rejecting the solution.

    Returns
    -------
    list of Geometry
        Receivers (m, p+1) with last coordinate 0, senders (n, p+1) with height >= 0,
        ``offsets`` (n,) and ``receiver_dim = p``; one per real offset solution with a real
        TOA solution, best RMS residual first.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(3)
    >>> r = np.column_stack([rng.uniform(-1, 1, (7, 2)), np.zeros(7)])
    >>> s, o = rng.normal(size=(4, 3)), 10 * rng.normal(size=4)
    >>> Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    >>> g = solve_tdoa_planar(Z, 2)[0]
    >>> bool(np.allclose(g.offsets, o)), bool(np.allclose(g.tdoa(), Z))
    (True, True)
    """
    p = check_dim(receiver_dim, "receiver_dim")
    Z = check_matrix(Z, "solve_tdoa_planar")
    return planar_centred(Z, p, clamp_heights)


def planar_centred(Z: np.ndarray, p: int, clamp_heights: bool) -> list[Geometry]:
    """:func:`solve_tdoa_planar` of a checked matrix, solved on centred columns."""
    from .offsets import offsets_centred
    from .upgrade import positions_from_offsets, screen_offsets, uncentre

    if p != 2:
        raise InputError(
            f"TDOA with receivers in a {p}-D subspace is not supported: only receivers in a "
            "plane (receiver_dim=2, senders in 3-D) are (the 1-D linear offset system is "
            "rank deficient)"
        )
    if Z.shape[0] < 1 + p + p * (p + 1) // 2:
        raise InputError(
            f"too few receivers for TDOA with receivers in a {p}-D subspace: the TOA step "
            f"needs at least {1 + p + p * (p + 1) // 2}, got {Z.shape[0]}"
        )
    Zc, mu, _ = centre_columns(Z, scale=False)
    out = []
    for o in screen_offsets(Zc, offsets_centred(Zc, p)):
        kw = {"dim": p + 1, "receiver_dim": p, "clamp_heights": clamp_heights}
        for g in positions_from_offsets(Zc, o, **kw):
            g.metadata["offset_solver"] = f"{p}-D rank constraints (planar receivers)"
            out.append(uncentre(g, mu))
    out.sort(key=lambda g: float(np.sqrt(np.mean(g.residuals**2))))
    return out
