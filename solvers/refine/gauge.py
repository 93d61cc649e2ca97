"""Parameter layout, gauge fixing and the rigid-motion null space for bundle adjustment.

The unknowns of a TOA / TDOA problem are packed into one vector ``x``::

    x = [receiver 0 (pr), ..., receiver m-1 (pr), sender 0 (ps), ..., sender n-1 (ps)]

with ``pr = d`` (free receivers) or ``pr = p`` (receivers in the p-dimensional subspace
spanned by the first ``p`` coordinates; their last ``d - p`` coordinates are zero), and
``ps = d`` (TOA) or ``ps = d + 1`` (TDOA: the sender position followed by its offset).

Distances are invariant to rigid motions of all points (and to a mirror), so the normal
matrix is singular along the rigid-motion directions (the *gauge*). For optimization the
gauge is fixed by a linear reparametrization ``x = x0 + T theta`` that removes
``k(k+1)/2`` receiver coordinates (``k = pr``): one receiver ``a`` is held fixed, a second
receiver ``b`` may only move along ``b - a``, a third ``c`` only in the plane of ``a, b, c``,
and so on. Covariances are reported in the gauge of the Moore–Penrose pseudo-inverse, i.e.
as the error left after the best rigid alignment of all points (see :mod:`.crlb`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import DegenerateError

__all__ = ["Layout", "gauge_basis", "rigid_nullspace"]


@dataclass(frozen=True)
class Layout:
    """Sizes and offsets of the packed parameter vector.

    Attributes
    ----------
    m, n, d : int
        Receivers, senders, coordinate dimension.
    pr : int
        Coordinates per receiver (``d``, or ``p`` with ``receiver_dim=p``).
    tdoa : bool
        Senders carry an offset (``ps = d + 1``).
    """

    m: int
    n: int
    d: int
    pr: int
    tdoa: bool

    @property
    def ps(self) -> int:
        """Parameters per sender."""
        return self.d + (1 if self.tdoa else 0)

    @property
    def nr(self) -> int:
        """Number of receiver parameters."""
        return self.m * self.pr

    @property
    def size(self) -> int:
        """Length of the packed vector."""
        return self.nr + self.n * self.ps

    def pack(
        self, receivers: np.ndarray, senders: np.ndarray, offsets: np.ndarray | None
    ) -> np.ndarray:
        """Pack positions (metres) and offsets (metres) into ``x``."""
        s = senders
        if self.tdoa:
            s = np.column_stack([senders, offsets])
        return np.concatenate([receivers[:, : self.pr].ravel(), s.ravel()])

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Receivers (m, d) (zero-padded), senders (n, d) and offsets (n,) or None."""
        R = np.zeros((self.m, self.d))
        R[:, : self.pr] = x[: self.nr].reshape(self.m, self.pr)
        S = x[self.nr :].reshape(self.n, self.ps)
        if self.tdoa:
            return R, S[:, : self.d].copy(), S[:, self.d].copy()
        return R, S.copy(), None

    def receiver_index(self, i: np.ndarray | int) -> np.ndarray:
        """Parameter indices of receiver(s) ``i``, shape (..., pr)."""
        return np.asarray(i)[..., None] * self.pr + np.arange(self.pr)

    def sender_index(self, j: np.ndarray | int) -> np.ndarray:
        """Parameter indices of sender(s) ``j`` (position then offset), shape (..., ps)."""
        return self.nr + np.asarray(j)[..., None] * self.ps + np.arange(self.ps)


def rigid_nullspace(x: np.ndarray, layout: Layout) -> np.ndarray:
    """Orthonormal basis of the infinitesimal rigid motions at ``x``.

    The motions act in the ``k = pr`` coordinates the receivers live in: ``k`` translations
    and ``k(k-1)/2`` rotations, applied to every receiver and sender position; offsets do
    not move.

    Returns
    -------
    ndarray, shape (layout.size, k(k+1)/2)
        Orthonormal columns (fewer if the points are degenerate).
    """
    k = layout.pr
    R, S, _ = layout.unpack(x)
    P = np.vstack([R, S])  # (m+n, d)
    ridx = layout.receiver_index(np.arange(layout.m))  # (m, pr)
    sidx = layout.sender_index(np.arange(layout.n))[:, : layout.d]  # (n, d)
    cols = []
    for a in range(k):
        v = np.zeros(layout.size)
        v[ridx[:, a]] = 1.0
        v[sidx[:, a]] = 1.0
        cols.append(v)
    for a in range(k):
        for b in range(a + 1, k):
            v = np.zeros(layout.size)
            v[ridx[:, a]] = -R[:, b]
            v[ridx[:, b]] = R[:, a]
            v[sidx[:, a]] = -P[layout.m :, b]
            v[sidx[:, b]] = P[layout.m :, a]
            cols.append(v)
    N = np.column_stack(cols)
    U, sv, _ = np.linalg.svd(N, full_matrices=False)
    keep = sv > 1e-10 * max(sv[0], 1e-300)
    return U[:, keep]


def _gauge_receivers(R: np.ndarray, k: int, free: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Pick ``k`` well-spread free receivers and the Gram–Schmidt directions they span."""
    idx = np.flatnonzero(free)
    if idx.size < k:
        raise DegenerateError(
            f"cannot fix the gauge: need {k} free receivers, only {idx.size} are not fixed"
        )
    X = R[idx, :k]
    scale = max(float(np.ptp(X, axis=0).max()), 1e-300)
    c = X.mean(0)
    chosen = [int(np.argmax(np.linalg.norm(X - c, axis=1)))]
    basis = np.zeros((0, k))
    for _t in range(1, k):
        a = X[chosen[0]]
        V = X - a
        V = V - (V @ basis.T) @ basis
        dist = np.linalg.norm(V, axis=1)
        dist[chosen] = -1.0
        b = int(np.argmax(dist))
        if dist[b] <= 1e-9 * scale:
            what = {1: "coincide", 2: "are collinear", 3: "are coplanar"}.get(
                len(chosen), f"span fewer than {len(chosen)} dimensions"
            )
            raise DegenerateError(
                f"cannot fix the gauge: the free receivers {what} in {k}-D "
                f"(fix receivers with `fixed` or use receiver_dim)"
            )
        basis = np.vstack([basis, V[b] / dist[b]])
        chosen.append(b)
    # the last Gram-Schmidt direction completes the frame (only needed for bookkeeping)
    return [int(idx[c_]) for c_ in chosen], basis


def gauge_basis(
    x0: np.ndarray, layout: Layout, free: np.ndarray, *, fix_gauge: bool
) -> tuple[sp.csr_matrix, list[int]]:
    """The map ``theta -> x = x0 + T theta`` over the free, gauge-fixed parameters.

    Parameters
    ----------
    x0 : ndarray, shape (layout.size,)
        Starting point.
    layout : Layout
    free : ndarray of bool, shape (layout.size,)
        False for parameters the user holds fixed.
    fix_gauge : bool
        Also remove the rigid-motion gauge (``k(k+1)/2`` receiver coordinates).

    Returns
    -------
    T : scipy.sparse.csr_matrix, shape (layout.size, n_theta)
    gauge_nodes : list of int
        The receivers that carry the gauge constraints (empty without ``fix_gauge``).
    """
    k = layout.pr
    free = free.copy()
    special: dict[int, np.ndarray] = {}
    nodes: list[int] = []
    if fix_gauge:
        R, _, _ = layout.unpack(x0)
        rfree = free[: layout.nr].reshape(layout.m, layout.pr).all(1)
        nodes, basis = _gauge_receivers(R, k, rfree)
        for t, i in enumerate(nodes):
            free[layout.receiver_index(i)] = False
            if t > 0:
                special[i] = basis[:t]  # (t, k): allowed displacement directions
    rows, cols, vals = [], [], []
    col = 0
    # receivers first (keeps the column order of x), then senders
    for i in range(layout.m):
        ids = layout.receiver_index(i)
        if i in special:
            B = special[i]
            for t in range(B.shape[0]):
                rows.extend(ids.tolist())
                cols.extend([col] * k)
                vals.extend(B[t].tolist())
                col += 1
        else:
            f = ids[free[ids]]
            rows.extend(f.tolist())
            cols.extend(range(col, col + f.size))
            vals.extend([1.0] * f.size)
            col += f.size
    sf = np.flatnonzero(free[layout.nr :]) + layout.nr
    rows.extend(sf.tolist())
    cols.extend(range(col, col + sf.size))
    vals.extend([1.0] * sf.size)
    col += sf.size
    T = sp.csr_matrix((vals, (rows, cols)), shape=(layout.size, col))
    return T, nodes
