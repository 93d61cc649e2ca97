"""From offsets to positions: TDOA -> TOA -> Euclidean (paper §3.2–3.3).

Once the offsets are known, ``d_ij = z_ij - o_j`` is a TOA matrix, solved by the
factorization solver (:func:`solvers.toa.solve_factorization`: linear 10r/4s, companion
matrix 9r/5s in 3D) or, for receivers in a p-dimensional subspace, by the
dimension-difference solver (:func:`solvers.toa.solve_lower_dim`).
"""

from __future__ import annotations

import numpy as np

from .._input import centre_columns, check_dim, check_matrix
from ..errors import InputError
from ..geometry import Geometry
from ..toa.factorization import solve_factorization
from ..toa.lower_dim import solve_lower_dim

__all__ = ["positions_from_offsets", "screen_offsets", "solve_tdoa"]

#: Relative tolerance on negative distances ``z_ij - o_j`` when screening offset solutions.
NEG_TOL = 1e-3


def screen_offsets(Z: np.ndarray, cands: list[np.ndarray]) -> list[np.ndarray]:
    """Drop offset solutions that make some distance ``z_ij - o_j`` negative.

    Only applied when there are several candidates (the polynomial solvers); it removes
    most spurious real solutions before the more expensive TOA step.
    """
    if len(cands) <= 1:
        return list(cands)
    tol = NEG_TOL * max(float(np.abs(Z).max()), 1.0)
    kept = [o for o in cands if (Z - o[None]).min() >= -tol]
    if not kept:  # noisy data: keep them all, least negative first
        kept = sorted(cands, key=lambda o: -float((Z - o[None]).min()))
    return kept


def positions_from_offsets(
    Z: np.ndarray,
    offsets: np.ndarray,
    *,
    dim: int = 3,
    receiver_dim: int | None = None,
    clamp_heights: bool = False,
    search_rounds: int = 10,
) -> list[Geometry]:
    """Positions from a complete TDOA matrix and known sender offsets.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        TDOA matrix in metres, rows = receivers.
    offsets : ndarray, shape (n,)
        Sender offsets in metres.
    dim : int
        Dimension of the senders.
    receiver_dim : int, optional
        ``p < dim`` when the receivers lie in a p-D affine subspace (then ``dim = p + 1``).
    clamp_heights : bool
        With ``receiver_dim``: set slightly negative squared sender heights (noise) to 0
        instead of rejecting the solution (see :func:`solvers.toa.solve_lower_dim`).
    search_rounds : int
        Local-search effort of the small TOA cases (see
        :func:`solvers.toa.solve_factorization`).

    Returns
    -------
    list of Geometry
        Zero or one solutions, with ``offsets`` set and ``residuals = Z - model``.
    """
    K = check_dim(dim)
    Z = check_matrix(Z, "positions_from_offsets")
    o = np.asarray(offsets, dtype=float).reshape(-1)
    if o.shape != (Z.shape[1],):
        raise InputError(f"offsets must have shape ({Z.shape[1]},), got {o.shape}")
    D = Z - o[None, :]
    if receiver_dim is not None and receiver_dim < K:
        if receiver_dim != K - 1:
            raise InputError(
                f"receiver_dim={receiver_dim} needs dim={receiver_dim + 1}, got dim={K}"
            )
        if D.min() < 0.0:  # negative distances: these offsets admit no solution here
            return []
        sols = solve_lower_dim(D, receiver_dim, clamp_heights=clamp_heights)
    else:
        sols = solve_factorization(D, K, search_rounds=search_rounds)
    out = []
    for g in sols:
        g.offsets = o.copy()
        g.residuals = Z - g.tdoa()
        g.metadata["toa_solver"] = g.metadata.pop("solver", None)
        out.append(g)
    return out


def _poly_case(shape: tuple[int, int], K: int) -> bool:
    """Whether ``solve_offsets(method="auto")`` uses a polynomial solver for this size."""
    from .offsets_linear import min_size

    mmin, nmin = min_size(K)
    return not (shape[0] >= mmin and shape[1] >= nmin)


def solve_tdoa(
    Z: np.ndarray,
    dim: int = 3,
    *,
    receiver_dim: int | None = None,
    method: str = "auto",
    clamp_heights: bool = False,
) -> list[Geometry]:
    """Full non-iterative TDOA self-calibration of a complete matrix: offsets, TOA, upgrade.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        ``z_ij = ||r_i - s_j|| + o_j`` in metres, rows = receivers, complete, ``|z_ij| <=
        1e12``. Shift invariant: the columns are centred first (an exact shift of the
        offsets, added back to the result), so adding ``c_j`` to column ``j`` adds ``c_j``
        to ``offsets[j]`` and changes nothing else.
    dim : int
        Dimension of the senders (and of the receivers unless ``receiver_dim`` is given).
    receiver_dim : int, optional
        ``2`` (with ``dim=3``) when the receivers lie in a plane: the offsets
        then come from the rank-(p+1) constraints of a p-D problem and the positions from the
        dimension-difference TOA solver (see :mod:`solvers.tdoa.planar`).
    method : {"auto", "linear", "poly", "homotopy", "pollefeys"}
        Offset solver; "auto" chooses from (m, n, dim) as :func:`solve_offsets` does (when
        the fast polynomial solver finds nothing, the homotopy one is tried).
    clamp_heights : bool
        With ``receiver_dim``: clamp negative squared sender heights to 0 (noisy data).

    Returns
    -------
    list of Geometry
        One geometry per real offset solution that gives a real TOA solution, ordered by
        RMS residual (best first). Each has ``offsets`` and ``residuals``.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> r, s, o = rng.normal(size=(9, 3)), rng.normal(size=(5, 3)), 10 * rng.normal(size=5)
    >>> Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    >>> g = solve_tdoa(Z, 3)[0]
    >>> bool(np.allclose(g.offsets, o)), bool(np.allclose(g.tdoa(), Z))
    (True, True)
    """
    K = check_dim(dim)
    Z = check_matrix(Z, "solve_tdoa")
    if receiver_dim is not None and receiver_dim < K:
        from .planar import planar_centred

        if receiver_dim != K - 1:
            raise InputError(
                f"receiver_dim={receiver_dim} needs dim={receiver_dim + 1}, got dim={K}"
            )
        return planar_centred(Z, check_dim(receiver_dim, "receiver_dim"), clamp_heights)
    return _tdoa_centred(Z, K, method)


def _tdoa_centred(Z: np.ndarray, K: int, method: str) -> list[Geometry]:
    """:func:`solve_tdoa` (receivers in ``K``-D) of a checked matrix, on centred columns."""
    from .offsets import offsets_centred

    Zc, mu, _ = centre_columns(Z, scale=False)
    out = []
    for how in (method, "homotopy"):
        for o in screen_offsets(Zc, offsets_centred(Zc, K, how)):
            for g in positions_from_offsets(Zc, o, dim=K):
                g.metadata["offset_solver"] = how
                out.append(uncentre(g, mu))
        # nothing from the fast polynomial solvers (a degenerate configuration has a
        # positive-dimensional solution set): the homotopy's points let the TOA step name
        # the cause, e.g. coplanar receivers
        if out or method not in ("auto", "poly") or not _poly_case(Z.shape, K):
            break
    out.sort(key=lambda g: float(np.sqrt(np.mean(g.residuals**2))))
    return out


def uncentre(g: Geometry, mu: np.ndarray) -> Geometry:
    """A solution of the centred matrix ``Z - mu`` as one of ``Z``: offsets ``+ mu`` (the
    residuals, computed on the centred matrix, are the same)."""
    g.offsets = g.offsets + mu
    return g
