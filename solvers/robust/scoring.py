"""Scoring and the final decisions of the robust estimator: entries, then nodes.

- :func:`msac` — the truncated-quadratic RANSAC cost.
- :func:`classify` — inlier entries at two levels. An entry is an outlier when its residual
  exceeds ``INLIER_K`` times the global noise scale; but a node that this would strip of
  most of its entries (fewer than ``RELAX_FRACTION`` kept) is judged on its own residual
  spread (capped at ``NODE_CAP`` times the noise): a node whose entries share a systematic
  error (a channel latency, an acoustic centre a few mm off) is model error of that node,
  not a set of outliers, while a single gross entry of a node stays an outlier.
- :func:`node_flags` — which nodes their inliers determine (a node is NaN only when fewer
  inliers than its unknowns remain) and a reason string for every node that is not fine.
- :func:`node_covariances` — per-node covariances at the final fit and the
  "range undetermined, direction only" decision for senders.
"""

from __future__ import annotations

import numpy as np

from ..._threads import single_thread
from ..refine.crlb import covariance
from ..refine.gauge import Layout

__all__ = ["classify", "msac", "node_covariances", "node_flags", "node_spread"]

#: Final inliers: ``|residual| <= INLIER_K * max(noise, node spread)``.
INLIER_K = 4.0
#: A node's own spread raises its entries' threshold at most to NODE_CAP times the noise.
NODE_CAP = 4.0
#: A node with fewer global-scale inliers than this fraction of its entries is judged on
#: its own residual spread.
RELAX_FRACTION = 0.5
#: A sender whose 1-sigma range uncertainty exceeds this fraction of its range (from the
#: receivers' centroid) is "range undetermined, direction only".
RANGE_FRACTION = 0.05


def msac(res: np.ndarray, obs: np.ndarray, thr: float) -> tuple[float, np.ndarray]:
    """MSAC cost (m^2) and inlier mask of residuals on the entries ``obs``."""
    a = np.abs(res)
    inl = obs & (a <= thr)
    return float(np.sum(np.where(inl, a**2, thr**2)[obs])), inl


def node_spread(res: np.ndarray, obs: np.ndarray, axis: int) -> np.ndarray:
    """Robust spread ``1.4826 median |res|`` of each node's entries (NaN: none), metres."""
    a = np.where(obs & np.isfinite(res), np.abs(res), np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return 1.4826 * np.nanmedian(a, axis=axis)


def classify(
    res: np.ndarray, obs: np.ndarray, noise: float, fixed_threshold: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inlier entries from the global noise scale and the nodes' own spreads.

    Parameters
    ----------
    res : ndarray, shape (m, n)
        Residuals, metres (NaN where missing or a node is not placed).
    obs : ndarray of bool, shape (m, n)
        Entries that may be inliers.
    noise : float
        Global noise scale (1 sigma), metres.
    fixed_threshold : float, optional
        A user-given threshold (metres): used as is, without node-level scales.

    Returns
    -------
    inliers : ndarray of bool, shape (m, n)
    receiver_spread, sender_spread : ndarray, shapes (m,), (n,)
        Each node's robust residual spread (metres) where the node was judged on it
        (systematic error), else NaN.
    """
    s_r = node_spread(res, obs, axis=1)
    s_s = node_spread(res, obs, axis=0)
    fin = obs & np.isfinite(res)
    if fixed_threshold is not None:
        nan_r, nan_s = np.full(len(s_r), np.nan), np.full(len(s_s), np.nan)
        return fin & (np.abs(res) <= fixed_threshold), nan_r, nan_s
    # node level: a node that the global scale would strip of most of its entries is
    # judged on its own spread (model error of that node) instead
    inl0 = fin & (np.abs(res) <= INLIER_K * noise)
    with np.errstate(invalid="ignore", divide="ignore"):
        relax_r = inl0.sum(axis=1) < RELAX_FRACTION * obs.sum(axis=1)
        relax_s = inl0.sum(axis=0) < RELAX_FRACTION * obs.sum(axis=0)
    node = np.fmax(
        np.where(relax_r, np.nan_to_num(s_r, nan=0.0), 0.0)[:, None],
        np.where(relax_s, np.nan_to_num(s_s, nan=0.0), 0.0)[None],
    )
    scale = np.maximum(noise, np.minimum(node, NODE_CAP * noise))
    sys_r = np.where(relax_r & (s_r > noise), s_r, np.nan)
    sys_s = np.where(relax_s & (s_s > noise), s_s, np.nan)
    return fin & (np.abs(res) <= INLIER_K * scale), sys_r, sys_s


def node_flags(
    inl: np.ndarray,
    obs: np.ndarray,
    placed: np.ndarray,
    need: int,
    spread: np.ndarray,
    noise: float,
    axis: int,
) -> tuple[np.ndarray, list[str]]:
    """Which placed nodes the inliers still determine, and a reason for every other one.

    Parameters
    ----------
    inl, obs : ndarray of bool, shape (m, n)
        Inlier and observed entries.
    placed : ndarray of bool
        Nodes (along ``axis``: 1 receivers, 0 senders) with a position.
    need : int
        Unknowns of one node: fewer inliers leave it undetermined.
    spread : ndarray
        Residual spread (metres) of the nodes judged on their own spread (systematic
        error, flagged), NaN for the others.
    noise : float
        Noise scale, metres.
    axis : int
        1 for receivers (rows), 0 for senders (columns).

    Returns
    -------
    undetermined : ndarray of bool
        Placed nodes to report as NaN.
    flags : list of str
        ``""`` for a fine node, else the reason.
    """
    k = inl.sum(axis=axis)
    nobs = obs.sum(axis=axis)
    und = placed & (k < need)
    flags = []
    for i in range(len(k)):
        if not nobs[i]:
            flags.append("undetermined: no entries")
        elif not placed[i]:
            flags.append(
                f"undetermined: its {int(nobs[i])} entries do not place it consistently "
                f"({need} unknowns)"
            )
        elif und[i]:
            flags.append(
                f"undetermined: {int(nobs[i] - k[i])} of {int(nobs[i])} entries rejected "
                f"(needs {need} consistent entries)"
            )
        elif np.isfinite(spread[i]):
            flags.append(
                f"systematic error: residual spread {1e3 * spread[i]:.1f} mm = "
                f"{spread[i] / noise:.1f} x the noise (model error of this node, kept)"
            )
        elif k[i] == need:
            flags.append(f"no redundancy: {int(k[i])} entries for {need} unknowns (unchecked)")
        else:
            flags.append("")
    return und, flags


def node_covariances(
    R: np.ndarray,
    S: np.ndarray,
    o: np.ndarray | None,
    inl: np.ndarray,
    noise: float,
    receiver_dim: int | None,
    *,
    devices: np.ndarray | None = None,
    n_devices: int = 0,
    drift: bool = False,
    device_offsets: np.ndarray | None = None,
    device_drift: np.ndarray | None = None,
    fixed_offsets: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Per-node covariances (m^2) of the placed nodes at the final fit (NaN elsewhere).

    Gauss–Newton information of the inlier entries times ``noise^2``
    (:func:`solvers.refine.crlb.covariance`, error after the best rigid alignment). Device
    parameters (the asynchronous-device clocks, or a TOA latency written as the offset of
    a second "device") are nuisance parameters of the same joint information.

    Parameters
    ----------
    R, S : ndarray, shapes (m, d), (n, d)
        Receivers and senders (metres; NaN = not placed).
    o : ndarray, shape (n,), or None
        Sender offsets (metres) of a TDOA model; None for TOA.
    inl : ndarray of bool, shape (m, n)
        Inlier entries.
    noise : float
        Noise scale (metres).
    receiver_dim : int or None
        ``p`` when the receivers span a lower-dimensional space.
    devices : ndarray of int, shape (m,), optional
        Device of each receiver (0 = reference), for device parameters ``u_k`` (and drifts
        ``eps_k`` with ``drift``) entering as in :class:`solvers.refine.gauge.Layout`.
    n_devices : int
        Number of devices.
    drift : bool
        Device drifts are unknowns.
    device_offsets, device_drift : ndarray, shape (n_devices,), optional
        Their values at the fit (metres; dimensionless).
    fixed_offsets : bool
        The offsets ``o`` are known (held fixed): a TOA model written in TDOA form.

    Returns
    -------
    receiver_cov : ndarray, shape (m, d, d)
    sender_cov : ndarray, shape (n, d, d)
    offset_std : ndarray, shape (n,), or None
        Offset 1-sigma (metres); None for TOA.
    device_cov : ndarray, shape (q, q), or None
        Covariance of the device parameters (offsets of devices 1.., then drifts; NaN rows
        and columns for a device without a placed receiver); None without devices or when
        the information is singular.
    """
    m, d = R.shape
    n = S.shape[0]
    rc = np.full((m, d, d), np.nan)
    sc = np.full((n, d, d), np.nan)
    os_ = np.full(n, np.nan) if o is not None and not fixed_offsets else None
    vr = np.isfinite(R).all(axis=1) & inl.any(axis=1)
    vs = np.isfinite(S).all(axis=1) & inl.any(axis=0)
    if o is not None:
        vs &= np.isfinite(o)
    if vr.sum() < 2 or not vs.any():
        return rc, sc, os_, None
    pr = receiver_dim if receiver_dim is not None and receiver_dim < d else d
    shift = np.zeros(d)
    if pr < d:
        shift[pr:] = R[vr][:, pr:].mean(axis=0)
    sub_dev = None if devices is None else tuple(int(v) for v in np.asarray(devices)[vr])
    layout = Layout(int(vr.sum()), int(vs.sum()), d, pr, o is not None, sub_dev, drift, n_devices)
    sub = inl[np.ix_(vr, vs)]
    Jk, Ik = np.nonzero(sub.T)
    ov = o[vs] if o is not None else None
    x = layout.pack(R[vr] - shift, S[vs] - shift, ov, device_offsets, device_drift)
    free = layout.free_mask(hold_offsets=fixed_offsets)
    with single_thread(), np.errstate(all="ignore"):
        try:
            cov = covariance(
                x, layout, Ik, Jk, np.ones(len(Ik)), free, sigma=noise, fix_gauge=True, dense=False
            )
        except (np.linalg.LinAlgError, ValueError):
            return rc, sc, os_, None
    rc[vr] = cov["receiver_cov"]
    sc[vs] = cov["sender_cov"]
    if os_ is not None:
        os_[vs] = cov["offset_std"]
    dc = cov.get("device_cov")
    if dc is not None:  # a device without a placed receiver is not determined: NaN
        fixed = ~free[layout.ng :]
        dc = np.array(dc, dtype=float)
        dc[fixed, :] = np.nan
        dc[:, fixed] = np.nan
    return rc, sc, os_, dc


def range_undetermined(R: np.ndarray, S: np.ndarray, sender_cov: np.ndarray) -> np.ndarray:
    """Senders whose range from the receivers' centroid is not determined, (n,) bool."""
    vr = np.isfinite(R).all(axis=1)
    if not vr.any():
        return np.zeros(len(S), dtype=bool)
    c = R[vr].mean(axis=0)
    v = S - c
    rng = np.linalg.norm(v, axis=1)
    u = v / np.where(rng > 0, rng, 1.0)[:, None]
    var = np.einsum("ja,jab,jb->j", u, sender_cov, u)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(var) | (np.sqrt(np.maximum(var, 0.0)) > RANGE_FRACTION * rng)
    return bad & np.isfinite(S).all(axis=1)
