"""Minimal TDOA offset problem 7r/6s in 3-D (5 complex solutions), hidden-variable solver.

The 6 x 5 doubly compacted matrix has rank 3. With the first three columns as a basis, the
other two columns give 2 x 6 minors of size 5 that are multilinear in ``(o_1, o_2, o_3)``
and ``t = o_0`` (:mod:`solvers.tdoa._hidden`); they form a 12 x 8 pencil over the
multilinear monomials of ``(o_1, o_2, o_3)``, whose eigenvalues contain the five solutions
for ``t``. Each real one gets a Gauss–Newton step on the minors, the other offsets by least
squares, three Newton steps on the bilinear system
(:func:`solvers.tdoa.homotopy.newton_bilinear`), and is kept if the full matrix has rank 3.
A degenerate matrix (coplanar receivers or senders, coincident senders) is detected from a
singular pencil and reported.
"""

from __future__ import annotations

import numpy as np

from ._hidden import solve_hidden_retry

__all__ = ["solve_offsets_7r6s", "solve_offsets_7r6s_batch"]

_SHIFTS = ((0, 0, 0),)


def solve_offsets_7r6s_batch(Z: np.ndarray) -> list[list[np.ndarray]]:
    """:func:`solve_offsets_7r6s` for a stack Z (N, 7, 6), vectorized over instances."""
    return solve_hidden_retry(Z, (7, 6), 3, _SHIFTS)


def solve_offsets_7r6s(Z: np.ndarray) -> list[np.ndarray]:
    """Every real sender offset vector of a complete 7 x 6 TDOA matrix in 3-D.

    Parameters
    ----------
    Z : ndarray, shape (7, 6)
        ``z_ij = ||r_i - s_j|| + o_j``, metres (rows = receivers), complete.

    Returns
    -------
    list of ndarray, shape (6,)
        The real solutions (at most 5), metres, best rank fit first.

    Raises
    ------
    InputError
        Wrong shape or NaN/inf entries.
    DegenerateError
        The rank condition does not determine the offsets (coplanar / collinear receivers
        or senders, coincident senders). The batch form returns no solution instead.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> r, s, o = rng.normal(size=(7, 3)), rng.normal(size=(6, 3)), 10 * rng.normal(size=6)
    >>> Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    >>> sols = solve_offsets_7r6s(Z)
    >>> 1 <= len(sols) <= 5, min(float(np.abs(x - o).max()) for x in sols) < 1e-8
    (True, True)
    """
    Z = np.asarray(Z, dtype=float)[None]
    return solve_hidden_retry(Z, (7, 6), 3, _SHIFTS, strict=True)[0]
