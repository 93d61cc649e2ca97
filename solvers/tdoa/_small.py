"""Hypotheses for robust TDOA calibration with 7 or 8 receivers in 3-D (7r/6s minimal problem).

A RANSAC sample is a complete 7 x 6 sub-block. Its offsets come from the polynomial solver
(:func:`solvers.tdoa.solve_offsets_poly`, up to 5 real solutions). For each real solution the
offsets of the other senders that the 7 receivers all observe follow *linearly* from the
rank condition: ``F = [z_ij^2 - 2 z_ij o_j]`` has rank ``K + 2 = 5``, so a new column
``z_j^2 - 2 z_j o_j`` lies in the 5-D column space ``U`` of the block's ``F``; with
``P = I - U U^T`` the offset minimizes ``|P z_j^2 - 2 o_j P z_j|`` (one unknown, two
equations). The columns that fit best (the block's and those below a robust cut, at least
10) give a 7 x n TOA matrix whose sender side is overdetermined, solved by the linear
factorization (:func:`solvers.toa.solve_factorization` with the roles exchanged): global and
fast, unlike the local search that the 7r/6s TOA problem alone needs.
"""

from __future__ import annotations

import numpy as np

from ..errors import DegenerateError
from ..geometry import Geometry
from ..toa.factorization import solve_factorization
from .offsets_poly import solve_offsets_poly
from .upgrade import positions_from_offsets, screen_offsets

__all__ = ["SMALL_SIZE", "small_hypotheses"]

#: (receivers, senders) of the minimal sub-block used with 7 or 8 receivers in 3-D.
SMALL_SIZE = (7, 6)
#: Columns whose rank residual is at most this many times the median one join the TOA step.
COL_CUT = 3.0
#: Fewest columns of the linear TOA step (its sender side needs 10 in 3-D).
MIN_COLS = 10


def _extend_offsets(Zb: np.ndarray, o: np.ndarray, Zr: np.ndarray, K: int):
    """Offsets (n,) of the columns of ``Zr`` (7, n) and their relative rank residuals (n,)."""
    F = Zb**2 - 2 * Zb * o[None]
    U = np.linalg.svd(F, full_matrices=False)[0][:, : K + 2]
    P = np.eye(len(Zb)) - U @ U.T
    a = P @ Zr**2
    b = -2.0 * (P @ Zr)
    bb = np.maximum(np.sum(b * b, axis=0), 1e-300)
    oj = -np.sum(a * b, axis=0) / bb
    res = np.linalg.norm(a + b * oj[None], axis=0)
    # in metres of distance: dF ~ 2 d dz
    d = np.maximum(np.mean(np.abs(Zr - oj[None]), axis=0), 1e-9)
    return oj, res / (2 * d)


def small_hypotheses(
    Z: np.ndarray, obs: np.ndarray, rows: np.ndarray, cols: np.ndarray, K: int
) -> list[tuple[np.ndarray, np.ndarray, Geometry]]:
    """Hypotheses ``(rows, cols', Geometry)`` from a complete 7 x 6 sub-block.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        TDOA matrix in metres (NaN where missing).
    obs : ndarray of bool, shape (m, n)
        Observed entries.
    rows, cols : ndarray of int
        The sub-block: 7 receivers and 6 senders, all entries observed.
    K : int
        Dimension (3).

    Returns
    -------
    list of (rows, cols', Geometry)
        One per real offset solution with a real TOA solution: the geometry holds the 7
        receivers, the senders ``cols'`` (the block's and the best-fitting other ones) and
        their offsets.
    """
    Zb = Z[np.ix_(rows, cols)]
    sols = screen_offsets(Zb, solve_offsets_poly(Zb, K))
    full = np.nonzero(obs[rows].all(axis=0))[0]
    others = np.setdiff1d(full, cols)
    Zr = Z[np.ix_(rows, others)]
    out = []
    for o in sols:
        use, ou = cols, o
        if len(others):
            oj, res = _extend_offsets(Zb, o, Zr, K)
            ok = np.isfinite(oj) & (res <= COL_CUT * np.median(res))
            order = np.argsort(np.where(ok, res, np.inf))
            k = max(int(ok.sum()), min(MIN_COLS - len(cols), len(others)))
            pick = np.sort(order[:k])
            use = np.concatenate([cols, others[pick]])
            ou = np.concatenate([o, oj[pick]])
        D = Z[np.ix_(rows, use)] - ou[None]
        try:
            if len(use) >= MIN_COLS:
                gs = solve_factorization(D, K)
            else:  # too few columns: the local search of the minimal TOA problem
                gs = positions_from_offsets(Zb, o, K)
                use = cols
        except DegenerateError:
            continue
        for g in gs[:1]:
            g.offsets = ou.copy() if len(use) > len(cols) else o.copy()
            out.append((rows, use, g))
    return out
