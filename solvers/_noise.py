"""Robust noise estimate of a fitted calibration, shared by the robust TOA and TDOA systems."""

from __future__ import annotations

import numpy as np

__all__ = ["free_parameters", "robust_sigma"]


def robust_sigma(
    res: np.ndarray,
    M: np.ndarray,
    n_params: int = 0,
    floor: float = 1e-10,
    observed: np.ndarray | None = None,
) -> float:
    """Noise standard deviation (metres) from the residuals of a fit.

    ``1.4826 * median |res|`` over the finite residuals, times ``sqrt(N / (N - n_params))``
    (at most 2) for ``N`` residuals: a fit with few spare equations per node (e.g. 6
    receivers in a TDOA problem) leaves residuals much smaller than the noise. Floored at
    ``floor * max |M|``.

    Parameters
    ----------
    res : ndarray
        Residuals in metres (NaN where missing).
    M : ndarray
        The measurement matrix (metres), for the floor.
    n_params : int
        Free parameters of the fit (0: no correction).
    floor : float
        Relative floor (exact data).
    observed : ndarray of bool, optional
        Entries that a fit should explain. Those whose residual is not finite (their node
        was not placed) then count as unexplained (infinitely large) instead of being left
        out, so the scale cannot collapse onto a mutually consistent subset of the nodes;
        when more than half of them are unexplained the result is ``inf``.

    Returns
    -------
    float
        Metres.
    """
    if observed is not None:
        a = np.abs(np.where(np.isfinite(res), res, np.inf)[np.asarray(observed, dtype=bool)])
    else:
        a = np.abs(res[np.isfinite(res)])
    low = floor * max(float(np.nanmax(np.abs(M))), 1.0)
    if not a.size:
        return low
    # at most a factor 2 (a quarter of the entries spare): beyond, the fit has too few
    # spare equations for its residuals to say much about the noise
    dof = max(a.size - n_params, a.size / 4)
    med = float(np.median(a))
    if not np.isfinite(med):
        return float("inf")
    return max(float(1.4826 * med * np.sqrt(a.size / dof)), low)


def free_parameters(
    receivers: np.ndarray,
    senders: np.ndarray,
    offsets: np.ndarray | None,
    dim: int,
    receiver_dim: int | None = None,
) -> int:
    """Free parameters of a fit: coordinates of the determined nodes (and offsets) minus
    the rigid gauge (translations and rotations of the receivers' space)."""
    pr = receiver_dim if receiver_dim is not None else dim
    nr = int(np.isfinite(receivers).all(axis=1).sum())
    ok_s = np.isfinite(senders).all(axis=1)
    if offsets is not None:
        ok_s &= np.isfinite(offsets)
    per_sender = dim + (1 if offsets is not None else 0)
    gauge = pr + pr * (pr - 1) // 2
    return max(nr * pr + int(ok_s.sum()) * per_sender - gauge, 0)
