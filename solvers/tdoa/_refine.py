"""Small private bundle adjustment used by the robust calibrations.

Levenberg–Marquardt with iteratively re-weighted robust losses (Huber, soft L1, Cauchy)
and the Schur complement on the senders, the classical bundle-adjustment structure: each
measurement couples one receiver and one sender, so the sender blocks (position and offset,
``d + 1`` parameters) are eliminated and only a ``(m p_r) x (m p_r)`` system is solved per
iteration. The gauge (translation, rotation) is left free; the Marquardt damping keeps the
steps well defined along it. It converges in a few tens of iterations where a generic
sparse trust-region solver needs thousands of function evaluations on the weakly
conditioned real data sets (see ``docs/tdoa.md``). :func:`solvers.refine.bundle_adjust` is
the full-featured one (gauge fixing, covariances, Cramér–Rao bound).
"""

from __future__ import annotations

import numpy as np


def _weights(e: np.ndarray, loss: str, c: float) -> tuple[np.ndarray, float]:
    """IRLS weights and the robust cost ``sum rho(e)`` (rho(e) = e^2 near 0)."""
    a = np.abs(e)
    if loss == "linear":
        return np.ones_like(e), float(np.sum(e**2))
    if loss == "huber":
        w = np.where(a <= c, 1.0, c / np.maximum(a, 1e-300))
        return w, float(np.sum(np.where(a <= c, a**2, 2 * c * a - c**2)))
    if loss == "soft_l1":
        t = 1 + (e / c) ** 2
        return 1 / np.sqrt(t), float(np.sum(2 * c**2 * (np.sqrt(t) - 1)))
    if loss == "cauchy":
        t = 1 + (e / c) ** 2
        return 1 / t, float(np.sum(c**2 * np.log(t)))
    raise ValueError(f"unknown loss {loss!r}")


def refine(
    M: np.ndarray,
    receivers: np.ndarray,
    senders: np.ndarray,
    offsets: np.ndarray | None,
    mask: np.ndarray,
    *,
    receiver_dim: int | None = None,
    loss: str = "linear",
    f_scale: float = 1.0,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Refine positions (and offsets) on the entries ``mask`` of ``M``.

    Parameters
    ----------
    M : ndarray, shape (m, n)
        Distances (``offsets is None``) or TDOA values, metres.
    receivers : ndarray, shape (m, d)
        Start, metres (finite).
    senders : ndarray, shape (n, d)
        Start, metres (finite).
    offsets : ndarray, shape (n,), optional
        TDOA offsets (metres); None for TOA.
    mask : ndarray of bool, shape (m, n)
        Entries to fit; nodes without entries keep their values.
    receiver_dim : int, optional
        ``d - 1`` keeps the receivers' last coordinate fixed (they stay in that plane).
    loss, f_scale : str, float
        Robust loss ("linear", "huber", "soft_l1", "cauchy") and its scale (metres).
    max_iter : int
        Maximum Levenberg–Marquardt iterations.
    tol : float
        Stop when the relative decrease of the cost falls below it.

    Returns
    -------
    receivers, senders, offsets
        Refined copies.
    """
    R = np.array(receivers, dtype=float)
    S = np.array(senders, dtype=float)
    tdoa = offsets is not None
    o = np.array(offsets, dtype=float) if tdoa else np.zeros(S.shape[0])
    m, d = R.shape
    n = S.shape[0]
    pr = receiver_dim if receiver_dim is not None and receiver_dim < d else d
    q = d + (1 if tdoa else 0)
    mask = np.asarray(mask, dtype=bool) & np.isfinite(M)
    if not mask.any():
        return R, S, (o if tdoa else None)
    z = np.where(mask, M, 0.0)
    fmask = mask.astype(float)

    def resid(R, S, o):
        diff = R[:, None, :] - S[None, :, :]  # (m, n, d)
        dist = np.sqrt(np.einsum("ijd,ijd->ij", diff, diff))
        e = (dist + (o[None, :] if tdoa else 0.0) - z) * fmask
        return e, diff, dist

    def weights(e):
        w, c = _weights(e[mask], loss, f_scale)
        W = np.zeros((m, n))
        W[mask] = w
        return W, c

    e, diff, dist = resid(R, S, o)
    W, cost = weights(e)
    lam = 1e-3
    eye_r, eye_s = np.eye(pr), np.eye(q)
    rel = np.inf
    for _ in range(max_iter):
        u = diff / np.maximum(dist, 1e-12)[..., None]  # (m, n, d)
        Jr = u[..., :pr]
        Js = -u if not tdoa else np.concatenate([-u, np.ones((m, n, 1))], axis=2)
        WJr = W[..., None] * Jr
        WJs = W[..., None] * Js
        Hrr = np.einsum("ija,ijb->iab", WJr, Jr)
        Hss = np.einsum("ija,ijb->jab", WJs, Js)
        Hrs = np.einsum("ija,ijb->ijab", WJr, Js)  # (m, n, pr, q)
        gr = np.einsum("ija,ij->ia", WJr, e)
        gs = np.einsum("ija,ij->ja", WJs, e)
        A = Hrs.transpose(1, 0, 2, 3).reshape(n, m * pr, q)  # sender-major couplings
        Af = A.transpose(1, 0, 2).reshape(m * pr, n * q)
        dr_ = np.einsum("kaa->ka", Hrr)
        ds_ = np.einsum("kaa->ka", Hss)
        improved = False
        for _try in range(10):
            Hrr_d = Hrr + (lam * dr_ + 1e-12)[:, :, None] * eye_r
            Hss_d = Hss + (lam * ds_ + 1e-12)[:, :, None] * eye_s
            Hss_inv = np.linalg.inv(Hss_d)
            HW = A @ Hss_inv  # (n, m pr, q)
            HWf = HW.transpose(1, 0, 2).reshape(m * pr, n * q)
            Sch = -(HWf @ Af.T)
            for i in range(m):
                Sch[i * pr : (i + 1) * pr, i * pr : (i + 1) * pr] += Hrr_d[i]
            rhs = -gr.reshape(-1) + HWf @ gs.reshape(-1)
            try:
                dr = np.linalg.solve(Sch, rhs)
            except np.linalg.LinAlgError:
                dr = np.linalg.lstsq(Sch, rhs, rcond=None)[0]
            t = -gs - (Af.T @ dr).reshape(n, q)
            dsx = np.einsum("jcb,jb->jc", Hss_inv, t)
            dr = dr.reshape(m, pr)
            R1 = R.copy()
            R1[:, :pr] += dr
            S1 = S + dsx[:, :d]
            o1 = o + dsx[:, d] if tdoa else o
            e1, diff1, dist1 = resid(R1, S1, o1)
            W1, cost1 = weights(e1)
            if cost1 < cost:
                rel = (cost - cost1) / max(cost, 1e-300)
                R, S, o, e, diff, dist, W, cost = R1, S1, o1, e1, diff1, dist1, W1, cost1
                lam = max(lam / 3, 1e-9)
                improved = True
                break
            lam *= 4
        if not improved or rel < tol:
            break
    return R, S, (o if tdoa else None)
