"""Covariance from the Gauss–Newton information, and the Cramér–Rao bound.

The information matrix ``H = J^T J / sigma^2`` of a TOA / TDOA problem is singular along
the rigid motions (the gauge). Its Moore–Penrose pseudo-inverse ``H^+`` is the covariance
of the error that remains after the *best rigid alignment of all points* (receivers and
senders, equally weighted, to first order), which is how errors of self-calibration are
measured. It is computed without forming ``H`` densely: the gauge is first fixed by a
reparametrization ``x = x0 + T theta`` (see :mod:`.gauge`), the gauge-fixed information is
inverted with a Schur complement on the receivers (the sender blocks are block diagonal,
so the cost is linear in the number of senders), and the result is projected,
``H^+ = P (T H_theta^-1 T^T) P`` with ``P = I - Q Q^T`` and ``Q`` an orthonormal basis of
the rigid motions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ..._threads import single_thread
from ..errors import InputError
from ..geometry import Geometry
from .gauge import Layout, gauge_basis, rigid_nullspace
from .model import evaluate, evaluate_devices, jacobian

__all__ = ["CRLB", "covariance", "crlb"]

#: Problems with at most this many parameters also get the full dense covariance.
DENSE_LIMIT = 3000


def _group_sum(values: np.ndarray, groups: np.ndarray, n: int) -> np.ndarray:
    """Sum ``values`` (K, ...) into ``n`` groups given by ``groups`` (K,)."""
    shape = values.shape[1:]
    c = int(np.prod(shape)) if shape else 1
    flat = values.reshape(len(values), c)
    idx = (groups[:, None] * c + np.arange(c)).ravel()
    out = np.bincount(idx, weights=flat.ravel(), minlength=n * c)
    return out.reshape((n, *shape))


def covariance(
    x: np.ndarray,
    layout: Layout,
    I: np.ndarray,
    J: np.ndarray,
    weights: np.ndarray,
    free: np.ndarray,
    *,
    sigma: float,
    fix_gauge: bool,
    dense: bool | None = None,
) -> dict[str, np.ndarray | None]:
    """Per-node covariances from the Gauss–Newton information at ``x``.

    Parameters
    ----------
    x : ndarray, shape (layout.size,)
        Packed parameters at the optimum.
    layout : Layout
    I, J : ndarray of int, shape (K,)
        Observed entries (receiver, sender).
    weights : ndarray, shape (K,)
        Weight of each observation in the information (1 used, 0 ignored).
    free : ndarray of bool, shape (layout.size,)
        Parameters that were estimated (False: held fixed by the user, zero covariance).
    sigma : float
        Standard deviation of one measurement, metres.
    fix_gauge : bool
        True when nothing is held fixed: covariances are then those of the error after
        the best rigid alignment (pseudo-inverse gauge). False: relative to the fixed
        nodes (pseudo-inverse of the free-parameter information).
    dense : bool, optional
        Also return the full covariance matrix (default: when the problem is small).

    Returns
    -------
    dict
        ``receiver_cov`` (m, d, d), ``sender_cov`` (n, d, d), ``offset_std`` (n,) or None,
        ``position_trace`` (float, m^2: expected sum of squared position errors),
        ``full`` (layout.size, layout.size) or None, all in metres / m^2, and
        ``device_cov`` (nq, nq) or None: covariance of the device parameters (offsets in
        m^2, drifts dimensionless, in the order of :mod:`.gauge`).
    """
    m, n, d, pr, ps, nr = layout.m, layout.n, layout.d, layout.pr, layout.ps, layout.nr
    if dense is None:
        dense = layout.size <= DENSE_LIMIT
    _, gr, gs = evaluate(x, layout, I, J)
    nq, ng = layout.nq, layout.ng
    gg = evaluate_devices(x, layout, I, J)
    w = np.asarray(weights, dtype=float)
    T, _ = gauge_basis(x, layout, free, fix_gauge=fix_gauge)
    Q = rigid_nullspace(x, layout) if fix_gauge else None
    Tr = T[:nr].tocsc()
    nthr = int(Tr.indices.max()) + 1 if Tr.nnz else 0
    Tr = Tr[:, :nthr].toarray()  # (nr, nthr)
    fs = free[nr:ng].reshape(n, ps)
    fg = free[ng:]
    # information blocks
    Hrr = _group_sum(w[:, None, None] * gr[:, :, None] * gr[:, None, :], I, m)  # (m, pr, pr)
    Hss = _group_sum(w[:, None, None] * gs[:, :, None] * gs[:, None, :], J, n)  # (n, ps, ps)
    Hrs = np.zeros((m, n, pr, ps))
    Hrs[I, J] = w[:, None, None] * gr[:, :, None] * gs[:, None, :]
    Hrr_full = sla.block_diag(*Hrr) if m else np.zeros((0, 0))
    A = Tr.T @ Hrr_full @ Tr
    B = (Tr.T @ Hrs.transpose(0, 2, 1, 3).reshape(nr, n * ps)).reshape(nthr, n, ps)
    if nq:  # device parameters join the receivers' side of the Schur complement
        wg = w[:, None] * gg * fg[None]
        Hrg = _group_sum(gr[:, :, None] * wg[:, None, :], I, m).reshape(nr, nq)
        Hgg = (gg * fg[None]).T @ wg + np.diag((~fg).astype(float))
        Bg = _group_sum(wg[:, :, None] * gs[:, None, :], J, n).transpose(1, 0, 2)
        TH = Tr.T @ Hrg
        A = np.block([[A, TH], [TH.T, Hgg]])
        B = np.concatenate([B, Bg], axis=0)
        nthr_x = nthr
        nthr = nthr + nq
    else:
        nthr_x = nthr
    B = B * fs[None]
    ff = fs[:, :, None] & fs[:, None, :]
    Hss = np.where(ff, Hss, 0.0) + np.eye(ps)[None] * (~fs)[:, :, None]
    Dinv = np.linalg.pinv(Hss, hermitian=True) * ff
    E = np.einsum("anq,npq->anp", B, Dinv)  # B_j Dinv_j, (nthr, n, ps)
    S = A - E.reshape(nthr, n * ps) @ B.reshape(nthr, n * ps).T
    Crr = sla.pinvh(S) if nthr else np.zeros((0, 0))
    F = (Crr @ E.reshape(nthr, n * ps)).reshape(nthr, n, ps)
    Css = Dinv + np.einsum("anp,anq->npq", E, F, optimize=True)
    Cr_x = Tr @ Crr[:nthr_x, :nthr_x] @ Tr.T  # (nr, nr)
    rec_blocks = np.stack([Cr_x[i * pr : (i + 1) * pr, i * pr : (i + 1) * pr] for i in range(m)])
    if Q is not None:
        Qr = Q[:nr]
        Qs = Q[nr:ng].reshape(n, ps, -1)
        Yr = np.vstack([Tr.T @ Qr, np.zeros((nq, Q.shape[1]))])
        Ys = Qs * fs[:, :, None]
        xr = Crr @ (Yr - np.einsum("anp,npg->ag", E, Ys))
        xs = np.einsum("npq,nqg->npg", Dinv, Ys - np.einsum("anq,ag->nqg", B, xr))
        Wr = Tr @ xr[:nthr_x]
        M = Qr.T @ Wr + np.einsum("npg,nph->gh", Qs, xs)
        Qrb = Qr.reshape(m, pr, -1)
        Wrb = Wr.reshape(m, pr, -1)
        rec_blocks = (
            rec_blocks
            - np.einsum("ipg,iqg->ipq", Qrb, Wrb)
            - np.einsum("ipg,iqg->ipq", Wrb, Qrb)
            + np.einsum("ipg,gh,iqh->ipq", Qrb, M, Qrb, optimize=True)
        )
        Css = (
            Css
            - np.einsum("npg,nqg->npq", Qs, xs)
            - np.einsum("npg,nqg->npq", xs, Qs)
            + np.einsum("npg,gh,nqh->npq", Qs, M, Qs, optimize=True)
        )
    s2 = float(sigma) ** 2
    receiver_cov = np.zeros((m, d, d))
    receiver_cov[:, :pr, :pr] = s2 * rec_blocks
    sender_cov = s2 * Css[:, :d, :d]
    offset_std = np.sqrt(np.maximum(s2 * Css[:, d, d], 0.0)) if layout.tdoa else None
    device_cov = None
    if nq:  # device parameters do not move with the gauge: their block needs no projection
        device_cov = s2 * Crr[nthr_x:, nthr_x:] * (fg[:, None] & fg[None, :])
    trace = float(np.trace(receiver_cov, axis1=1, axis2=2).sum())
    trace += float(np.trace(sender_cov, axis1=1, axis2=2).sum())
    full = None
    if dense:
        Jx = jacobian(layout, I, J, gr, gs, np.sqrt(w), grad_g=gg)
        Jt = (Jx @ T).toarray()
        Ct = sla.pinvh(Jt.T @ Jt)
        Td = T.toarray()
        C = Td @ Ct @ Td.T
        if Q is not None:
            P = np.eye(layout.size) - Q @ Q.T
            C = P @ C @ P
        full = s2 * C
    return {
        "receiver_cov": receiver_cov,
        "sender_cov": sender_cov,
        "offset_std": offset_std,
        "position_trace": trace,
        "full": full,
        "device_cov": device_cov,
    }


@dataclass
class CRLB:
    """Cramér–Rao bound of a geometry for Gaussian measurement noise.

    All covariances are of the error after the best rigid alignment of all points
    (receivers and senders equally weighted), i.e. the pseudo-inverse of the Fisher
    information, in the frame of the given geometry.

    Attributes
    ----------
    receiver_cov : ndarray, shape (m, d, d)
        Lower bound on each receiver's position covariance, m^2.
    sender_cov : ndarray, shape (n, d, d)
        Same for each sender, m^2.
    offset_std : ndarray, shape (n,) or None
        Bound on the 1-sigma offset error (TDOA), metres.
    rms : float
        Predicted RMS position error over all m + n points,
        ``sqrt(trace(cov) / (m + n))``, metres.
    receiver_rms, sender_rms : float
        The same over receivers / senders only, metres.
    covariance : ndarray, shape (P, P) or None
        Full bound over the packed parameters (see :mod:`solvers.refine.gauge`) when the
        problem is small (P <= ``DENSE_LIMIT``), m^2.
    device_offset_std, device_drift_std : ndarray, shape (K,) or None
        ``model="tdoa-async"``: bound on the 1-sigma error of each device's offset
        (metres) and drift (dimensionless; zeros without ``drift``), 0 for the reference.
    """

    receiver_cov: np.ndarray
    sender_cov: np.ndarray
    offset_std: np.ndarray | None
    rms: float
    receiver_rms: float
    sender_rms: float
    covariance: np.ndarray | None
    device_offset_std: np.ndarray | None = None
    device_drift_std: np.ndarray | None = None


def _layout_for(geometry: Geometry, model: str, drift: bool = False) -> Layout:
    if model not in ("toa", "tdoa", "tdoa-async"):
        raise InputError(f"model must be 'toa', 'tdoa' or 'tdoa-async', got {model!r}")
    d = geometry.dim
    p = geometry.receiver_dim
    pr = d if p is None or p >= d else p
    if pr < d:
        if pr != d - 1:
            raise InputError(f"receiver_dim={p} needs {p + 1}-D coordinates, got {d}-D")
        last = np.abs(geometry.receivers[:, pr:]).max()
        scale = max(float(np.abs(geometry.points).max()), 1e-300)
        if last > 1e-9 * scale:
            raise InputError(
                f"geometry has receiver_dim={p} but the receivers' last coordinate is not "
                f"zero (max |z| = {last:.3g} m)"
            )
    if model == "tdoa-async":
        if geometry.receiver_devices is None:
            raise InputError("model='tdoa-async' needs geometry.receiver_devices")
        dev = tuple(int(v) for v in geometry.receiver_devices)
        k = max(dev) + 1 if dev else 1
        if geometry.device_offsets is not None:
            k = max(k, geometry.device_offsets.size)
        return Layout(geometry.m, geometry.n, d, pr, True, dev, bool(drift), k)
    return Layout(geometry.m, geometry.n, d, pr, model == "tdoa")


def crlb(
    geometry: Geometry,
    model: str,
    *,
    sigma: float,
    mask: np.ndarray | None = None,
    drift: bool = False,
) -> CRLB:
    """Cramér–Rao bound on the positions for a geometry, noise level and missing data.

    Parameters
    ----------
    geometry : Geometry
        True receivers (m, d) and senders (n, d), metres; with ``receiver_dim = d - 1`` the
        receivers are taken to be known to lie in the plane of the first ``d - 1``
        coordinates (the bound then uses the in-plane parametrization).
    model : {"toa", "tdoa", "tdoa-async"}
        ``d_ij = ||r_i - s_j||``, ``z_ij = ||r_i - s_j|| + o_j`` (offsets are nuisance
        parameters; their values do not affect the bound) or the asynchronous-device model
        ``z_ij = (1 + eps_d) (||r_i - s_j|| + o_j) + u_d`` (needs
        ``geometry.receiver_devices``; ``device_offsets`` / ``device_drift`` default to 0).
    sigma : float
        Standard deviation of every measurement, metres (i.i.d. Gaussian).
    mask : ndarray of bool, shape (m, n), optional
        True where an entry is observed (default: all).
    drift : bool
        ``model="tdoa-async"``: the drifts are unknown too.

    Returns
    -------
    CRLB
        Per-node covariance bounds and the predicted RMS error after rigid alignment.

    Raises
    ------
    InputError
        Bad model, sigma, mask shape, or a receiver_dim tag the coordinates do not follow.

    Examples
    --------
    >>> import numpy as np
    >>> from soundgeom.solvers import Geometry
    >>> rng = np.random.default_rng(0)
    >>> g = Geometry(rng.uniform(-1, 1, (8, 3)), rng.uniform(-2, 2, (12, 3)))
    >>> b = crlb(g, "toa", sigma=1e-3)
    >>> b.receiver_cov.shape, bool(0 < b.rms < 1e-2)
    ((8, 3, 3), True)
    """
    layout = _layout_for(geometry, model, drift)
    if not np.isfinite(sigma) or sigma <= 0:
        raise InputError(f"sigma must be a positive number of metres, got {sigma!r}")
    if mask is None:
        mask = np.ones((layout.m, layout.n), dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (layout.m, layout.n):
        raise InputError(f"mask must have shape ({layout.m}, {layout.n}), got {mask.shape}")
    I, J = np.nonzero(mask)
    offsets = geometry.offsets if geometry.offsets is not None else np.zeros(layout.n)
    x = layout.pack(
        geometry.receivers,
        geometry.senders,
        offsets,
        geometry.device_offsets,
        geometry.device_drift,
    )
    free = np.ones(layout.size, dtype=bool)
    with single_thread():
        w = np.ones(len(I))
        out = covariance(x, layout, I, J, w, free, sigma=float(sigma), fix_gauge=True)
    rtr = np.trace(out["receiver_cov"], axis1=1, axis2=2)
    st = np.trace(out["sender_cov"], axis1=1, axis2=2)
    return CRLB(
        receiver_cov=out["receiver_cov"],
        sender_cov=out["sender_cov"],
        offset_std=out["offset_std"],
        rms=float(np.sqrt((rtr.sum() + st.sum()) / (layout.m + layout.n))),
        receiver_rms=float(np.sqrt(rtr.mean())),
        sender_rms=float(np.sqrt(st.mean())),
        covariance=out["full"],
        **_device_std(layout, out["device_cov"], float(sigma)),
    )


def _device_std(layout: Layout, dc: np.ndarray | None, sigma: float) -> dict[str, np.ndarray]:
    """1-sigma of the device offsets and drifts (reference 0) from their covariance."""
    if dc is None:
        return {}
    k = layout.ndev
    sd = np.sqrt(np.maximum(np.diag(dc), 0.0))
    u, e = np.zeros(k), np.zeros(k)
    u[1:] = sd[: k - 1]
    if layout.drift:
        e[1:] = sd[k - 1 :]
    return {"device_offset_std": u, "device_drift_std": e}
