"""Hypotheses for robust TDOA calibration with few receivers (polynomial minimal problems).

Too few receivers for the linear 9r/5s (3-D) or 7r/4s (2-D) solvers: a RANSAC sample is a
complete minimal sub-block of :data:`SMALL_SIZES` — 7r/6s with 7 or 8 receivers and 6r/8s
with 6 receivers in 3-D, 5r/6s with 5 or 6 receivers in 2-D. Its offsets come from the
polynomial solver (:func:`solvers.tdoa.solve_offsets_poly`, every real solution).

With 7 receivers in 3-D, for each real solution the offsets of the other senders that the
receivers all observe follow *linearly* from the rank condition: ``F = [z_ij^2 - 2 z_ij
o_j]`` has rank ``K + 2 = 5``, so a new column ``z_j^2 - 2 z_j o_j`` lies in the 5-D column
space ``U`` of the block's ``F``; with ``P = I - U U^T`` the offset minimizes ``|P z_j^2 -
2 o_j P z_j|`` (one unknown, two equations). The columns that fit best (the block's and
those below a robust cut, at least 10) give a 7 x n TOA matrix whose sender side is
overdetermined, solved by the linear factorization (:func:`solvers.toa.solve_factorization`
with the roles exchanged): global and fast, unlike the local search that the 7r/6s TOA
problem alone needs. With ``K + 3`` receivers (6 in 3-D, 5 in 2-D) the complement of ``U``
is one-dimensional: the extension is exact for any column and cannot tell a good one from
an outlier, so just enough random other columns are added for the linear TOA step (two in
3-D, none in 2-D), and the RANSAC score judges the result.
"""

from __future__ import annotations

import numpy as np

from .._input import centre_columns
from ..errors import DegenerateError
from ..geometry import Geometry
from ..toa.factorization import solve_factorization
from .offsets_poly import solve_offsets_poly
from .upgrade import positions_from_offsets, screen_offsets

__all__ = ["SMALL_SIZES", "small_hypotheses", "small_size"]

#: (dim, receivers) -> (receivers, senders) of the minimal sub-block of a RANSAC sample.
SMALL_SIZES = {(3, 7): (7, 6), (3, 8): (7, 6), (3, 6): (6, 8), (2, 5): (5, 6), (2, 6): (5, 6)}
#: Columns whose rank residual is at most this many times the median one join the TOA step.
COL_CUT = 3.0
#: Local-search batches of the minimal TOA step inside RANSAC (many blocks are tried, so
#: a miss costs one hypothesis; the default 10 of solve_tdoa takes ~5x longer).
SEARCH_ROUNDS = 2
#: Fewest columns of the linear TOA step: its sender side needs 10 in 3-D, 6 in 2-D.
MIN_COLS = {3: 10, 2: 6}


def small_size(m: int, K: int) -> tuple[int, int] | None:
    """The polynomial sub-block (rows, columns) for ``m`` receivers in ``K``-D, or None."""
    return SMALL_SIZES.get((K, m))


def _extend_offsets(Zb: np.ndarray, o: np.ndarray, Zr: np.ndarray, K: int):
    """Offsets (n,) of the columns of ``Zr`` (7, n) and their relative rank residuals (n,).

    Computed on centred columns (an exact shift of each offset): the squares stay at the
    scale of the geometry however large the offsets are."""
    Zb, mu, _ = centre_columns(Zb, scale=False)
    Zr, mur, _ = centre_columns(Zr, scale=False)
    o = o - mu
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
    return oj + mur, res / (2 * d)


def small_hypotheses(
    Z: np.ndarray, obs: np.ndarray, rows: np.ndarray, cols: np.ndarray, K: int
) -> list[tuple[np.ndarray, np.ndarray, Geometry]]:
    """Hypotheses ``(rows, cols', Geometry)`` from a complete minimal sub-block.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        TDOA matrix in metres (NaN where missing).
    obs : ndarray of bool, shape (m, n)
        Observed entries.
    rows, cols : ndarray of int
        The sub-block (one of :data:`SMALL_SIZES`), all entries observed.
    K : int
        Dimension (3 or 2).

    Returns
    -------
    list of (rows, cols', Geometry)
        One per real offset solution with a real TOA solution: the geometry holds the
        block's receivers, the senders ``cols'`` (the block's and the other ones used for the
        TOA step) and their offsets.
    """
    Zb = Z[np.ix_(rows, cols)]
    sols = screen_offsets(Zb, solve_offsets_poly(Zb, K))
    full = np.nonzero(obs[rows].all(axis=0))[0]
    others = np.setdiff1d(full, cols)
    min_cols = MIN_COLS[K]
    redundant = len(rows) > K + 3  # the rank condition can screen the extended columns
    if not redundant:  # just enough random other columns for the linear TOA step
        rng = np.random.default_rng(int(np.sum(cols * 7919) + np.sum(rows)))
        k = min(max(min_cols - len(cols), 0), len(others))
        others = np.sort(rng.choice(others, k, replace=False)) if k else others[:0]
    Zr = Z[np.ix_(rows, others)]
    out = []
    for o in sols:
        use, ou = cols, o
        if len(others):
            oj, res = _extend_offsets(Zb, o, Zr, K)
            if redundant:
                ok = np.isfinite(oj) & (res <= COL_CUT * np.median(res))
                order = np.argsort(np.where(ok, res, np.inf))
                k = max(int(ok.sum()), min(min_cols - len(cols), len(others)))
                pick = np.sort(order[:k])
            else:
                pick = np.nonzero(np.isfinite(oj))[0]
            use = np.concatenate([cols, others[pick]])
            ou = np.concatenate([o, oj[pick]])
        D = Z[np.ix_(rows, use)] - ou[None]
        try:
            if len(use) >= min_cols:
                gs = solve_factorization(D, K)
            else:  # too few columns: the local search of the minimal TOA problem
                gs = positions_from_offsets(Zb, o, dim=K, search_rounds=SEARCH_ROUNDS)
                use = cols
        except DegenerateError:
            continue
        for g in gs[:1]:
            g.offsets = ou.copy() if len(use) > len(cols) else o.copy()
            out.append((rows, use, g))
    return out
