"""Parameter layout, gauge fixing and the rigid-motion null space for bundle adjustment.

The unknowns of a TOA / TDOA problem are packed into one vector ``x``::

    x = [receiver 0 (pr), ..., receiver m-1 (pr), sender 0 (ps), ..., sender n-1 (ps)]

followed, for the asynchronous-device model (``model="tdoa-async"``), by the device
parameters ``[u_1, ..., u_{K-1}, eps_1, ..., eps_{K-1}]`` (offsets in metres, drifts
dimensionless; device 0 is the time reference with ``u_0 = eps_0 = 0``; the drifts only
with ``drift=True``), with ``pr = d`` (free receivers) or ``pr = p`` (receivers in the
p-dimensional subspace spanned by the first ``p`` coordinates; their last ``d - p``
coordinates are zero), and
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
    devices : tuple of int, optional
        Device of each receiver (0 = the reference device), for the asynchronous-device
        model ``z_ij = (1 + eps_d) (||r_i - s_j|| + o_j) + u_d`` (needs ``tdoa``).
    drift : bool
        The devices' drifts ``eps_d`` are unknowns (else fixed at 0).
    n_devices : int
        Number of devices (default: one more than the largest of ``devices``).
    """

    m: int
    n: int
    d: int
    pr: int
    tdoa: bool
    devices: tuple[int, ...] | None = None
    drift: bool = False
    n_devices: int = 0

    @property
    def ndev(self) -> int:
        """Number of devices (1 without the device model)."""
        if not self.devices:
            return 1
        return max(self.n_devices, 1 + max(self.devices))

    @property
    def nq(self) -> int:
        """Number of device parameters (offsets, then drifts), after the senders."""
        if not self.devices:
            return 0
        return (self.ndev - 1) * (2 if self.drift else 1)

    @property
    def ng(self) -> int:
        """Index of the first device parameter in ``x``."""
        return self.nr + self.n * self.ps

    @property
    def device_array(self) -> np.ndarray:
        """Device of each receiver, (m,) int (zeros without the device model)."""
        if not self.devices:
            return np.zeros(self.m, dtype=int)
        return np.asarray(self.devices, dtype=int)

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
        return self.nr + self.n * self.ps + self.nq

    def pack(
        self,
        receivers: np.ndarray,
        senders: np.ndarray,
        offsets: np.ndarray | None,
        device_offsets: np.ndarray | None = None,
        device_drift: np.ndarray | None = None,
    ) -> np.ndarray:
        """Pack positions (metres), offsets (metres) and device parameters into ``x``.

        ``device_offsets`` / ``device_drift`` have shape (ndev,) (entry 0, the reference,
        is not packed); zeros when omitted.
        """
        s = senders
        if self.tdoa:
            s = np.column_stack([senders, offsets])
        parts = [receivers[:, : self.pr].ravel(), s.ravel()]
        if self.nq:
            k = self.ndev
            u = np.zeros(k) if device_offsets is None else np.asarray(device_offsets, float)
            parts.append(u[1:])
            if self.drift:
                e = np.zeros(k) if device_drift is None else np.asarray(device_drift, float)
                parts.append(e[1:])
        return np.concatenate(parts)

    def unpack_devices(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Device offsets (ndev,) in metres and drifts (ndev,), reference device zero."""
        k = self.ndev
        u, e = np.zeros(k), np.zeros(k)
        if self.nq:
            g = x[self.ng :]
            u[1:] = g[: k - 1]
            if self.drift:
                e[1:] = g[k - 1 : 2 * (k - 1)]
        return u, e

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Receivers (m, d) (zero-padded), senders (n, d) and offsets (n,) or None."""
        R = np.zeros((self.m, self.d))
        R[:, : self.pr] = x[: self.nr].reshape(self.m, self.pr)
        S = x[self.nr : self.ng].reshape(self.n, self.ps)
        if self.tdoa:
            return R, S[:, : self.d].copy(), S[:, self.d].copy()
        return R, S.copy(), None

    def free_mask(self, *, hold_offsets: bool = False, drift: bool = True) -> np.ndarray:
        """Which parameters of ``x`` are free, (size,) bool.

        Devices without a receiver in the layout are held (the data do not see them);
        their drifts too, and every drift unless ``drift``. ``hold_offsets``: the senders'
        offsets are held (a TOA model written in TDOA form, its delays as device offsets).
        """
        free = np.ones(self.size, dtype=bool)
        if hold_offsets:
            free[self.nr : self.ng] = np.tile(np.r_[np.ones(self.d, bool), False], self.n)
        if self.nq:
            k = self.ndev
            seen = np.zeros(k, dtype=bool)
            seen[np.asarray(self.devices, dtype=int)] = True
            free[self.ng : self.ng + k - 1] = seen[1:]
            if self.drift:
                free[self.ng + k - 1 :] = seen[1:] & bool(drift)
        return free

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
