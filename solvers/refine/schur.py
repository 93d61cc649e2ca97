"""Levenberg–Marquardt with the Schur complement on the senders (``method="schur"``).

Each TOA / TDOA measurement couples one receiver and one sender, so the Gauss–Newton
matrix has the classical bundle-adjustment arrow structure: block-diagonal sender blocks
(``ps = d`` or ``d + 1`` parameters each), block-diagonal receiver blocks and the
receiver–sender couplings. Eliminating the senders leaves a dense ``(m pr) x (m pr)``
system per iteration (36 x 36 for 12 receivers in 3-D) plus ``n`` tiny inverses, i.e.
work linear in the number of senders.

Why this exists next to ``scipy.optimize.least_squares`` (measured on the real chirp data
``fixtures/tdoa-chirps/data1.npz``, 12 x 89, 386 parameters, see ``docs/refine.md``):

* ``least_squares(method="trf", tr_solver="exact")`` reaches the **same** robust optimum
  (Huber and soft-L1 costs equal to 6 digits, status 2 = genuine ``ftol`` convergence),
  but every iteration is an SVD of the dense 1068 x 386 Jacobian: 0.5–3.8 s per call
  where this solver takes 25–37 ms, and ``tdoa.calibrate`` calls it 9 times.
* ``tr_solver="lsmr"`` (sparse) is cheap per iteration but its inexact steps need 20–80
  evaluations for soft-L1 and do not reach the Huber optimum within 200 evaluations
  (scipy's loss rescaling of the Jacobian with Huber's kink), with or without
  ``x_scale="jac"``, tighter ``lsmr`` tolerances or block-Jacobi preconditioning.

Robust losses are handled by iteratively re-weighted least squares: at every iteration the
rows are weighted by ``rho'((e / f_scale)^2)`` (the same ``rho`` as ``least_squares``,
so the cost ``0.5 f_scale^2 sum rho`` is scipy's). The gauge (translation, rotation) is
left free: the Marquardt damping keeps the steps defined along it, and distances do not
depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ._threads import single_thread
from .gauge import Layout
from .model import evaluate, evaluate_devices

__all__ = ["LMResult", "NodeFit", "refine_nodes", "rho", "rho1", "robust_cost", "schur_lm"]

#: Initial Marquardt damping (relative to the diagonal) and its bounds.
LAMBDA0 = 1e-3
LAMBDA_MIN = 1e-9
#: Damping increases tried before an iteration gives up (no decrease found).
MAX_TRIES = 10


def rho(z: np.ndarray, loss: str) -> np.ndarray:
    """Robust loss of the squared scaled residual ``z = (e / f_scale)^2`` (scipy's rho)."""
    if loss == "linear":
        return z
    if loss == "huber":
        return np.where(z <= 1, z, 2 * np.sqrt(np.maximum(z, 1.0)) - 1)
    if loss == "soft_l1":
        return 2 * (np.sqrt(1 + z) - 1)
    if loss == "cauchy":
        return np.log1p(z)
    raise InputError(f"unknown loss {loss!r}")


def rho1(z: np.ndarray, loss: str) -> np.ndarray:
    """Derivative of :func:`rho` with respect to ``z`` (the IRLS weight)."""
    if loss == "huber":
        return np.where(z <= 1, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1 + z)
    if loss == "cauchy":
        return 1.0 / (1 + z)
    if loss == "linear":
        return np.ones_like(z)
    raise InputError(f"unknown loss {loss!r}")


def robust_cost(e: np.ndarray, loss: str, f_scale: float) -> float:
    """``0.5 f_scale^2 sum rho((e / f_scale)^2)`` (m^2), the cost of ``least_squares``."""
    return float(0.5 * f_scale**2 * np.sum(rho((e / f_scale) ** 2, loss)))


@dataclass
class LMResult:
    """Result of :func:`schur_lm`.

    Attributes
    ----------
    x : ndarray, shape (layout.size,)
        Refined packed parameters.
    fun : ndarray, shape (K,)
        Model minus measurement at ``x``, metres.
    cost : float
        Robust cost at ``x`` (:func:`robust_cost`), m^2.
    iterations : int
        Accepted Levenberg–Marquardt steps.
    nfev : int
        Model evaluations.
    status : int
        1: relative cost decrease below ``tol``; 2: no damped step decreases the cost any
        more (converged to working precision); 3: zero cost; 0: ``max_iter`` reached.
    message : str
        Its stopping reason.
    """

    x: np.ndarray
    fun: np.ndarray
    cost: float
    iterations: int
    nfev: int
    status: int
    message: str


_MESSAGES = {
    0: "the maximum number of iterations is reached",
    1: "the relative decrease of the cost is below tol",
    2: "no damped step decreases the cost (converged to working precision)",
    3: "the cost is zero",
}


def schur_lm(
    x0: np.ndarray,
    layout: Layout,
    I: np.ndarray,
    J: np.ndarray,
    z: np.ndarray,
    *,
    loss: str = "linear",
    f_scale: float = 1.0,
    free: np.ndarray | None = None,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> LMResult:
    """Minimize ``0.5 f_scale^2 sum_k rho(((model_k(x) - z_k) / f_scale)^2)``.

    Parameters
    ----------
    x0 : ndarray, shape (layout.size,)
        Start (packed, see :mod:`solvers.refine.gauge`), metres.
    layout : Layout
    I, J : ndarray of int, shape (K,)
        Receiver and sender of each measurement.
    z : ndarray, shape (K,)
        Measurements, metres (finite).
    loss : str
        "linear", "huber", "soft_l1" or "cauchy".
    f_scale : float
        Scale of the robust loss, metres.
    free : ndarray of bool, shape (layout.size,), optional
        False for parameters held fixed.
    max_iter : int
        Maximum accepted steps.
    tol : float
        Stop when the relative decrease of the cost falls below it.

    Returns
    -------
    LMResult
    """
    m, n, pr, ps = layout.m, layout.n, layout.pr, layout.ps
    nr, nq, ng = layout.nr, layout.nq, layout.ng
    x = np.array(x0, dtype=float)
    fr = np.ones((m, pr)) if free is None else free[:nr].reshape(m, pr).astype(float)
    fs = np.ones((n, ps)) if free is None else free[nr:ng].reshape(n, ps).astype(float)
    fg = np.ones(nq) if free is None else free[ng:].astype(float)
    fixed_r, fixed_s, fixed_g = fr == 0, fs == 0, fg == 0

    def residual(
        x: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        v, gr, gs = evaluate(x, layout, I, J)
        gg = evaluate_devices(x, layout, I, J) * fg[None] if nq else None
        e = v - z
        w = rho1((e / f_scale) ** 2, loss)
        if free is None:
            return e, gr, gs, w, gg
        return e, gr * fr[I], gs * fs[J], w, gg

    e, gr, gs, w, gg = residual(x)
    cost = robust_cost(e, loss, f_scale)
    K = len(z)
    ones = np.ones(K)
    Pr = sp.csr_matrix((ones, (I, np.arange(K))), shape=(m, K))  # sums per receiver
    Ps = sp.csr_matrix((ones, (J, np.arange(K))), shape=(n, K))  # sums per sender
    flat = J * m + I
    nfev, it, status = 1, 0, 0
    lam = LAMBDA0
    eye_r, eye_s = np.eye(pr), np.eye(ps)
    mr = m * pr
    if not len(z):
        return LMResult(x, e, cost, 0, nfev, 3, _MESSAGES[3])
    while it < max_iter:
        if cost == 0.0:
            status = 3
            break
        wr, ws = w[:, None] * gr, w[:, None] * gs
        Hrr = (Pr @ (wr[:, :, None] * gr[:, None, :]).reshape(K, -1)).reshape(m, pr, pr)
        Hss = (Ps @ (ws[:, :, None] * gs[:, None, :]).reshape(K, -1)).reshape(n, ps, ps)
        g_r = Pr @ (wr * e[:, None])
        g_s = Ps @ (ws * e[:, None])
        A = np.zeros((n * m, pr, ps))  # couplings, sender-major
        A[flat] = wr[:, :, None] * gs[:, None, :]
        A = A.reshape(n, mr, ps)
        if nq:  # device parameters join the receivers in the reduced system
            wg = w[:, None] * gg
            Hrg = (Pr @ (wr[:, :, None] * gg[:, None, :]).reshape(K, -1)).reshape(mr, nq)
            Hgg = gg.T @ wg + np.diag(fixed_g.astype(float))
            g_g = wg.T @ e
            Ags = (Ps @ (wg[:, :, None] * gs[:, None, :]).reshape(K, -1)).reshape(n, nq, ps)
            A = np.concatenate([A, Ags], axis=1)
        ny = mr + nq
        Af = A.transpose(1, 0, 2).reshape(ny, n * ps)
        # fixed parameters (zero Jacobian columns): unit diagonal, zero step
        Hrr[:, np.arange(pr), np.arange(pr)] += fixed_r
        Hss[:, np.arange(ps), np.arange(ps)] += fixed_s
        d_r = np.einsum("kaa->ka", Hrr)
        d_s = np.einsum("kaa->ka", Hss)
        accepted = False
        for _try in range(MAX_TRIES):
            Hss_inv = np.linalg.inv(Hss + (lam * d_s + 1e-12)[:, :, None] * eye_s)
            HW = A @ Hss_inv  # (n, ny, ps)
            HWf = HW.transpose(1, 0, 2).reshape(ny, n * ps)
            Sch = -(HWf @ Af.T)
            Hd = Hrr + (lam * d_r + 1e-12)[:, :, None] * eye_r
            for i in range(m):
                Sch[i * pr : (i + 1) * pr, i * pr : (i + 1) * pr] += Hd[i]
            g_y = g_r.reshape(-1)
            if nq:
                Sch[:mr, mr:] += Hrg
                Sch[mr:, :mr] += Hrg.T
                Sch[mr:, mr:] += Hgg + np.diag(lam * np.diag(Hgg) + 1e-12)
                g_y = np.concatenate([g_y, g_g])
            rhs = -g_y + HWf @ g_s.reshape(-1)
            try:
                dy = np.linalg.solve(Sch, rhs)
            except np.linalg.LinAlgError:
                dy = np.linalg.lstsq(Sch, rhs, rcond=None)[0]
            t = -g_s - (Af.T @ dy).reshape(n, ps)
            dsx = np.einsum("jcb,jb->jc", Hss_inv, t)
            x1 = x + np.concatenate([dy[:mr], dsx.reshape(-1), dy[mr:]])
            e1, gr1, gs1, w1, gg1 = residual(x1)
            nfev += 1
            cost1 = robust_cost(e1, loss, f_scale)
            if cost1 < cost:
                rel = (cost - cost1) / max(cost, 1e-300)
                x, e, gr, gs, w, gg, cost = x1, e1, gr1, gs1, w1, gg1, cost1
                lam = max(lam / 3, LAMBDA_MIN)
                accepted = True
                break
            lam *= 4
        if not accepted:
            status = 2
            break
        it += 1
        if rel < tol:
            status = 1
            break
    return LMResult(x, e, cost, it, nfev, status, _MESSAGES[status])


@dataclass
class NodeFit:
    """Result of :func:`refine_nodes`: refined copies and the optimizer's report."""

    receivers: np.ndarray
    senders: np.ndarray
    offsets: np.ndarray | None
    result: LMResult | None
    device_offsets: np.ndarray | None = None
    device_drift: np.ndarray | None = None
    latency: float | None = None


def refine_nodes(
    M: np.ndarray,
    receivers: np.ndarray,
    senders: np.ndarray,
    offsets: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    *,
    receiver_dim: int | None = None,
    loss: str = "linear",
    f_scale: float = 1.0,
    max_iter: int = 100,
    tol: float = 1e-10,
    devices: np.ndarray | None = None,
    device_offsets: np.ndarray | None = None,
    device_drift: np.ndarray | None = None,
    drift: bool = False,
    latency: float | None = None,
) -> NodeFit:
    """Refine positions (and offsets) on the entries ``mask`` of ``M`` (lean, no covariances).

    The building block of the robust calibrations (:func:`solvers.tdoa.calibrate`,
    :func:`solvers.toa.calibrate`): :func:`schur_lm` on raw arrays. Nodes with a NaN
    position (or offset) and nodes without a masked entry keep their values; the gauge is
    not fixed (the result stays near the start's frame).

    Parameters
    ----------
    M : ndarray, shape (m, n)
        Distances (``offsets is None``) or TDOA values, metres; NaN entries are ignored.
    receivers : ndarray, shape (m, d)
        Start, metres.
    senders : ndarray, shape (n, d)
        Start, metres.
    offsets : ndarray, shape (n,), optional
        TDOA offsets, metres; None for TOA.
    mask : ndarray of bool, shape (m, n), optional
        Entries to fit (default: all finite ones).
    receiver_dim : int, optional
        ``d - 1`` moves only the receivers' first ``d - 1`` coordinates; they must share
        their last coordinate and stay in that plane ``x_d = const``.
    loss, f_scale : str, float
        Robust loss and its scale (metres), as in :func:`scipy.optimize.least_squares`.
    max_iter, tol : int, float
        See :func:`schur_lm`.
    devices : ndarray of int, shape (m,), optional
        Device of each receiver (0 = the time reference): the asynchronous-device model
        ``z_ij = (1 + eps_d) (||r_i - s_j|| + o_j) + u_d`` (needs ``offsets``).
    device_offsets, device_drift : ndarray, shape (ndev,), optional
        Start of ``u_d`` (metres) and ``eps_d`` (zeros when omitted; entry 0 stays 0).
    drift : bool
        Estimate the drifts too (else they stay at ``device_drift``).
    latency : float, optional
        TOA only: the start (metres) of one delay common to every entry,
        ``M_ij = ||r_i - s_j|| + latency`` (a sound card's output-to-input latency times
        the speed of sound), refined jointly; the result's ``latency``.

    Returns
    -------
    NodeFit
        ``receivers`` (m, d), ``senders`` (n, d), ``offsets`` (n,) or None, the
        :class:`LMResult` (None when no entry was fitted) and, with ``devices``,
        ``device_offsets`` / ``device_drift`` (ndev,).
    """
    if latency is not None:
        if offsets is not None or devices is not None:
            raise InputError("latency is a parameter of the TOA model (no offsets, no devices)")
        return _refine_latency(M, receivers, senders, mask, float(latency), receiver_dim,
                               loss, f_scale, max_iter, tol)  # fmt: skip
    M = np.asarray(M, dtype=float)
    R = np.array(receivers, dtype=float)
    S = np.array(senders, dtype=float)
    tdoa = offsets is not None
    o = np.array(offsets, dtype=float) if tdoa else None
    d = R.shape[1]
    vr = np.isfinite(R).all(axis=1)
    vs = np.isfinite(S).all(axis=1) & (np.isfinite(o) if tdoa else True)
    use = np.isfinite(M) & vr[:, None] & vs[None, :]
    if mask is not None:
        use &= np.asarray(mask, dtype=bool)
    rows, cols = use.any(axis=1), use.any(axis=0)
    dev = None if devices is None else np.asarray(devices, dtype=int)
    if dev is not None:
        if not tdoa:
            raise InputError("devices need the TDOA model (offsets)")
        k = int(dev.max()) + 1
        du = np.zeros(k) if device_offsets is None else np.array(device_offsets, float)
        de = np.zeros(k) if device_drift is None else np.array(device_drift, float)
    if not use.any():
        if dev is not None:
            return NodeFit(R, S, o, None, du, de)
        return NodeFit(R, S, o, None)
    pr = receiver_dim if receiver_dim is not None and receiver_dim < d else d
    if dev is not None:
        sub_dev = tuple(int(v) for v in dev[rows])
        layout = Layout(int(rows.sum()), int(cols.sum()), d, pr, tdoa, sub_dev, True, k)
    else:
        layout = Layout(int(rows.sum()), int(cols.sum()), d, pr, tdoa)
    sub = use[np.ix_(rows, cols)]
    Jk, Ik = np.nonzero(sub.T)
    z = M[np.ix_(rows, cols)][Ik, Jk]
    shift = np.zeros(d)
    if pr < d:  # the packed layout has the receivers' plane at x_d = 0
        h = R[rows][:, pr:]
        scale = max(float(np.abs(R[rows]).max()), 1.0)
        if np.ptp(h, axis=0).max() > 1e-9 * scale:
            raise InputError(
                f"receiver_dim={pr}: the receivers must share their last coordinate "
                "(lie in a plane x_d = const)"
            )
        shift[pr:] = h.mean(axis=0)
    free = None
    if dev is not None:
        x0 = layout.pack(R[rows] - shift, S[cols] - shift, o[cols], du, de)
        # devices without a fitted entry (and the drifts, unless asked) keep their values
        seen = np.zeros(k, dtype=bool)
        seen[list(set(sub_dev))] = True
        free = np.ones(layout.size, dtype=bool)
        free[layout.ng : layout.ng + k - 1] = seen[1:]
        free[layout.ng + k - 1 :] = seen[1:] & bool(drift)
    else:
        x0 = layout.pack(R[rows] - shift, S[cols] - shift, o[cols] if tdoa else None)
    with single_thread():  # small dense algebra: threads only contend on a loaded machine
        res = schur_lm(
            x0,
            layout,
            Ik,
            Jk,
            z,
            loss=loss,
            f_scale=f_scale,
            free=free,
            max_iter=max_iter,
            tol=tol,
        )
    R1, S1, o1 = layout.unpack(res.x)
    R[rows], S[cols] = R1 + shift, S1 + shift
    if tdoa:
        o[cols] = o1
    if dev is not None:
        du, de = layout.unpack_devices(res.x)
        return NodeFit(R, S, o, res, du, de)
    return NodeFit(R, S, o, res)


def _refine_latency(M, receivers, senders, mask, latency, receiver_dim, loss, f_scale,
                    max_iter, tol) -> NodeFit:  # fmt: skip
    """TOA with one shared delay: the device layout with every receiver on one device whose
    offset is the delay, the senders' offsets held at zero (no second optimizer)."""
    M = np.asarray(M, dtype=float)
    R = np.array(receivers, dtype=float)
    S = np.array(senders, dtype=float)
    d = R.shape[1]
    vr, vs = np.isfinite(R).all(axis=1), np.isfinite(S).all(axis=1)
    use = np.isfinite(M) & vr[:, None] & vs[None, :]
    if mask is not None:
        use &= np.asarray(mask, dtype=bool)
    if not use.any():
        return NodeFit(R, S, None, None, latency=latency)
    rows, cols = use.any(axis=1), use.any(axis=0)
    pr = receiver_dim if receiver_dim is not None and receiver_dim < d else d
    layout = Layout(int(rows.sum()), int(cols.sum()), d, pr, True, (1,) * int(rows.sum()),
                    False, 2)  # fmt: skip
    sub = use[np.ix_(rows, cols)]
    Jk, Ik = np.nonzero(sub.T)
    z = M[np.ix_(rows, cols)][Ik, Jk]
    shift = np.zeros(d)
    if pr < d:
        h = R[rows][:, pr:]
        scale = max(float(np.abs(R[rows]).max()), 1.0)
        if np.ptp(h, axis=0).max() > 1e-9 * scale:
            raise InputError(
                f"receiver_dim={pr}: the receivers must share their last coordinate "
                "(lie in a plane x_d = const)"
            )
        shift[pr:] = h.mean(axis=0)
    ns = int(cols.sum())
    x0 = layout.pack(R[rows] - shift, S[cols] - shift, np.zeros(ns), np.array([0.0, latency]))
    free = np.ones(layout.size, dtype=bool)
    free[layout.nr : layout.ng] = np.tile(np.r_[np.ones(d, bool), False], ns)  # offsets 0
    with single_thread():
        res = schur_lm(x0, layout, Ik, Jk, z, loss=loss, f_scale=f_scale, free=free,
                       max_iter=max_iter, tol=tol)  # fmt: skip
    R1, S1, _ = layout.unpack(res.x)
    R[rows], S[cols] = R1 + shift, S1 + shift
    u, _ = layout.unpack_devices(res.x)
    return NodeFit(R, S, None, res, latency=float(u[1]))
