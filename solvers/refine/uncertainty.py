"""Uncertainty helpers: 1-sigma ellipsoids and the normalized estimation error squared."""

from __future__ import annotations

import numpy as np

from ..._threads import single_thread
from ..align import procrustes
from ..errors import InputError
from ..geometry import Geometry
from .gauge import Layout

__all__ = ["ellipsoids", "nees", "position_indices"]


def ellipsoids(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma ellipsoids of per-node covariances.

    Parameters
    ----------
    cov : ndarray, shape (k, d, d)
        Covariances, m^2 (e.g. ``Geometry.receiver_cov``).

    Returns
    -------
    radii : ndarray, shape (k, d)
        Semi-axis lengths (standard deviations along the principal axes), metres,
        largest first.
    axes : ndarray, shape (k, d, d)
        ``axes[i, :, a]`` is the unit direction of semi-axis ``a`` of node ``i``.

    Examples
    --------
    >>> import numpy as np
    >>> r, a = ellipsoids(np.diag([4.0, 1.0])[None])
    >>> r.tolist()
    [[2.0, 1.0]]
    """
    C = np.asarray(cov, dtype=float)
    if C.ndim != 3 or C.shape[1] != C.shape[2]:
        raise InputError(f"cov must have shape (k, d, d), got {C.shape}")
    w, V = np.linalg.eigh(0.5 * (C + np.swapaxes(C, 1, 2)))
    order = np.argsort(-w, axis=1)
    w = np.take_along_axis(w, order, axis=1)
    V = np.take_along_axis(V, order[:, None, :], axis=2)
    return np.sqrt(np.maximum(w, 0.0)), V


def position_indices(layout: Layout) -> np.ndarray:
    """Indices of the position coordinates in the packed vector (receivers, then senders)."""
    r = layout.receiver_index(np.arange(layout.m)).ravel()
    s = layout.sender_index(np.arange(layout.n))[:, : layout.d].ravel()
    return np.concatenate([r, s])


def nees(
    estimate: Geometry, truth: Geometry, covariance: np.ndarray, layout: Layout
) -> tuple[float, int]:
    """Normalized estimation error squared of the positions after rigid alignment.

    The truth is aligned rigidly (rotation, reflection, translation) to the estimate over
    all points; the error ``e`` (estimate minus aligned truth, in the packed order) is
    normalized by the pseudo-inverse of the predicted position covariance.

    Parameters
    ----------
    estimate, truth : Geometry
        Same m, n and d.
    covariance : ndarray, shape (P, P)
        Full covariance of the packed parameters (``Refinement.covariance``), m^2.
    layout : Layout
        Its layout (``Refinement.layout``).

    Returns
    -------
    value : float
        ``e^T C^+ e``; its expectation for a consistent estimator is ``dof``.
    dof : int
        Rank of the position covariance (positions minus the gauge).
    """
    if covariance is None:
        raise InputError("no full covariance (the problem is too large); use per-node blocks")
    T = procrustes(truth.points, estimate.points, reflection=True)
    aligned = T.apply(truth.points)
    err = estimate.points - aligned
    e = np.concatenate([err[: layout.m, : layout.pr].ravel(), err[layout.m :].ravel()])
    idx = position_indices(layout)
    C = covariance[np.ix_(idx, idx)]
    with single_thread():
        w, V = np.linalg.eigh(0.5 * (C + C.T))
    keep = w > 1e-9 * w.max()
    y = V[:, keep].T @ e
    return float(np.sum(y**2 / w[keep])), int(keep.sum())
