"""Minimal TDOA offset problem 5r/6s in 2-D (5 complex solutions), hidden-variable solver.

The 4 x 5 doubly compacted matrix has rank 2. With the first two columns as a basis, each
of the other three columns gives one 4 x 4 determinant, multilinear in ``(o_1, o_2)`` and
``t = o_0`` (:mod:`solvers.tdoa._hidden`). Multiplied by ``{1, o_2}`` they form a square
6 x 6 pencil (a Sylvester-type resultant) over ``o_1^a o_2^b`` (a <= 1, b <= 2); its six
eigenvalues are the five solutions for ``t`` and one extraneous value, removed by the rank
check of the full matrix.
"""

from __future__ import annotations

import numpy as np

from ._hidden import solve_hidden_retry

__all__ = ["solve_offsets_5r6s", "solve_offsets_5r6s_batch"]

_SHIFTS = ((0, 0), (0, 1))


def solve_offsets_5r6s_batch(Z: np.ndarray) -> list[list[np.ndarray]]:
    """:func:`solve_offsets_5r6s` for a stack Z (N, 5, 6), vectorized over instances."""
    return solve_hidden_retry(Z, (5, 6), 2, _SHIFTS)


def solve_offsets_5r6s(Z: np.ndarray) -> list[np.ndarray]:
    """Every real sender offset vector of a complete 5 x 6 TDOA matrix in 2-D.

    Parameters
    ----------
    Z : ndarray, shape (5, 6)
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
    >>> rng = np.random.default_rng(1)
    >>> r, s, o = rng.normal(size=(5, 2)), rng.normal(size=(6, 2)), 10 * rng.normal(size=6)
    >>> Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    >>> sols = solve_offsets_5r6s(Z)
    >>> 1 <= len(sols) <= 5, min(float(np.abs(x - o).max()) for x in sols) < 1e-8
    (True, True)
    """
    Z = np.asarray(Z, dtype=float)[None]
    return solve_hidden_retry(Z, (5, 6), 2, _SHIFTS, strict=True)[0]
