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

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..._threads import single_thread
from ..errors import InputError
from .gauge import Layout
from .model import evaluate, evaluate_devices

__all__ = ["LMResult", "NodeFit", "refine_nodes", "rho", "rho1", "robust_cost", "schur_lm"]

#: Initial Marquardt damping (relative to the diagonal) and its bounds.
LAMBDA0 = 1e-3
LAMBDA_MIN = 1e-9
#: Damping increases tried before an iteration gives up (no decrease found).
MAX_TRIES = 10
#: Embedded sender iterations after an accepted joint step (:func:`_sender_sweep`): each
#: sender's own damped Newton steps with the receivers (and devices) held, at most this
#: many per sweep, with its own damping, acceptance and stop. With 8 microphones the
#: joint steps alone needed 547 / 1,116 steps at 1,000 / 3,000 senders (several passes at
#: ``max_iter``: slowly converging senders set the count). 0 turns them off.
SENDER_ITER = 25
#: Sweeps follow the first SWEEP_STEPS joint steps only (where they matter: the joint
#: steps converge quadratically later; senders drifting in a flat valley, e.g. far-field
#: sources, would make every sweep a full one).
SWEEP_STEPS = 8
#: ... and at most this many sender-iterations per sender (a sweep costs at most about
#: SWEEP_WORK model evaluations, also when every sender drifts slowly).
SWEEP_WORK = 4
#: A sender farther than FAR_K receiver spreads (RMS distance of the receivers from their
#: centroid) from the receivers' centroid that moves farther away in a step is held where it
#: is from then on (the data barely fix its range there): a TDOA sender whose data fit a
#: plane wave best drifts towards infinity while its cost decreases without bound
#: (measured: 2 of 3,000 senders at 8 microphones, sigma = 1 cm, 5 % outliers, reached
#: 2-4 km), which kept the relative cost decrease above ``tol`` for every sender count
#: large enough to contain one. 100 spreads changed the pyramic set (senders at 13-375
#: spreads, range undetermined: microphones 0.21 -> 0.76 cm); 1,000 leaves it as it was.
FAR_K = 1000.0
#: ... and in the tail (a joint step decreased the cost by less than NEWTON_REL), a sender
#: beyond FAR_TAIL_K spreads that moves farther away is held too: there the receivers have
#: converged and the outward crawl of such a sender (its range undetermined) is all that
#: keeps the decrease above ``tol``. Measured at 8 microphones, sigma = 1 cm, 5 % outliers:
#: ``bundle_adjust`` 8 x 3,000 10.1 -> 2.1 s CPU, 8 x 10,000 94 -> 7.2 s (the passes ran
#: to ``max_iter`` with 2-6 senders crawling at 400-1,000 spreads), microphones unchanged
#: (0.098 -> 0.096 cm, 0.0607 -> 0.0607 cm); pyramic 0.23 -> 0.22 cm. Holding them from
#: the first step on (FAR_K = 100) moved the pyramic microphones to 0.76 cm.
FAR_TAIL_K = 100.0
#: Joint steps switch to Newton's (exact Hessian: weights ``rho' + 2 z rho''`` and the
#: model's curvature) once a step decreased the cost by less than this fraction; the
#: re-weighted Gauss–Newton steps converge linearly in the receivers when weakly
#: determined senders amplify their moves (0 keeps the re-weighted steps throughout).
NEWTON_REL = 1e-5
#: Floor of the Marquardt scaling, relative to the largest Gauss–Newton diagonal.
DIAG_FLOOR = 1e-4
#: Rounds of :func:`_plane_escape` after convergence, and the height (relative to the
#: scene's size) below which a sender counts as lying in the receivers' subspace.
ESCAPES = 3
ESCAPE_REL = 1e-6
#: Damping increases a Newton step gets before the re-weighted step is tried instead.
NEWTON_TRIES = 2
#: A sender whose exact (Newton) block has an LDL^T pivot (Marquardt-scaled) below
#: -NEWTON_PD is a saddle (:func:`_saddles`; rank-deficient blocks, e.g. a TDOA sender with
#: 3 entries, have pivots at the rounding level and are not): the joint Newton step gives
#: it the Gauss–Newton piece and a sweep (own damping, carried between sweeps) moves it,
#: damped by at least NEWTON_SHIFT times its most negative scaled eigenvalue. Measured on a
#: robust pass of ``calibrate`` at 8 x 10,000: one sender on a saddle made every joint
#: Newton step fail and the re-weighted fallback crawled for 40 steps (50 -> 8 steps).
NEWTON_PD = 1e-6
NEWTON_SHIFT = 2.0
#: Floor of the Newton weights relative to the IRLS weight ``rho'``.
NEWTON_FLOOR = 1e-3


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


def newton_weight(z: np.ndarray, loss: str) -> np.ndarray:
    """Gauss–Newton weight ``rho' + 2 z rho''`` of the robust cost, floored at
    ``NEWTON_FLOOR rho'`` (zero or negative where the loss is linear or redescending)."""
    r1 = rho1(z, loss)
    if loss == "linear":
        return r1
    if loss == "huber":
        r2z = np.where(z <= 1, 0.0, -0.5 / np.sqrt(np.maximum(z, 1.0)))
    elif loss == "soft_l1":
        r2z = -0.5 * z / (1 + z) ** 1.5
    else:  # cauchy
        r2z = -z / (1 + z) ** 2
    return np.maximum(r1 + 2 * r2z, NEWTON_FLOOR * r1)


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


def _sender_curvature(x: np.ndarray, layout: Layout, I: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Second derivatives of the model values with respect to the sender positions,
    (K, d, d), 1/m: ``f (I - u u^T) / ||r - s||`` (``f`` the device factor ``1 + eps``;
    the offset enters linearly)."""
    R, S, _ = layout.unpack(x)
    diff = R[I] - S[J]
    dist = np.sqrt(np.einsum("kd,kd->k", diff, diff))
    inv = np.divide(1.0, dist, out=np.zeros_like(dist), where=dist > 0)
    u = diff * inv[:, None]
    if layout.nq:
        _, de = layout.unpack_devices(x)
        inv = inv * (1.0 + de[layout.device_array[I]])
    d = layout.d
    return (np.eye(d) - u[:, :, None] * u[:, None, :]) * inv[:, None, None]


def _sender_sweep(
    x: np.ndarray,
    layout: Layout,
    I: np.ndarray,
    J: np.ndarray,
    z: np.ndarray,
    e: np.ndarray,
    gs: np.ndarray,
    w: np.ndarray,
    fs: np.ndarray,
    loss: str,
    f_scale: float,
    tol: float,
    max_iter: int,
    only: np.ndarray | None = None,
    lam: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Damped Newton on every sender alone, the receivers (and devices) held.

    With the receivers fixed the cost is a sum of independent per-sender costs, so every
    sender gets its own damping, acceptance and stop. The Hessian is exact (Gauss–Newton
    part with the weights ``rho' + 2 z rho''`` plus ``rho' e`` times the model's
    curvature): the Gauss–Newton part alone converges linearly on weakly determined
    (far) senders. A sender leaves the sweep when the predicted decrease of its step, or
    the decrease of its cost, falls below ``tol`` times the larger of its cost and the mean
    sender cost, or ``MAX_TRIES``
    damping increases in a row found no decrease. Each iteration evaluates only the rows
    of the senders still active, so a few slowly converging senders cost little.

    Parameters
    ----------
    x : ndarray, shape (layout.size,)
        Packed parameters (not modified).
    layout, I, J, z
        As in :func:`schur_lm`; ``J`` sorted (non-decreasing).
    e, gs, w : ndarray, shapes (K,), (K, ps), (K,)
        Residuals, sender gradients (fixed parameters' columns zeroed) and IRLS weights
        ``rho'`` at ``x``.
    fs : ndarray, shape (n, ps)
        1 for free sender parameters, 0 for fixed ones.
    loss, f_scale, tol
        As in :func:`schur_lm`.
    max_iter : int
        Iterations of the sweep.
    only : ndarray of bool, shape (n,), optional
        Sweep only these senders (default: all).
    lam : ndarray, shape (n,), optional
        Every sender's Marquardt damping, updated in place (carried from sweep to sweep;
        default: ``LAMBDA0`` each).

    Returns
    -------
    x : ndarray, shape (layout.size,)
        Parameters with the senders moved (the others unchanged).
    evaluations : int
        Iterations made (each one model evaluation on the active senders' rows).
    """
    n, ps, nr, ng, d = layout.n, layout.ps, layout.nr, layout.ng, layout.d
    x = x.copy()
    xs = x[nr:ng].reshape(n, ps)  # a view: steps land in x
    e, gs, w = e.copy(), gs.copy(), w.copy()
    half = 0.5 * f_scale**2
    cost_s = half * np.bincount(J, rho((e / f_scale) ** 2, loss), minlength=n)
    active = np.zeros(n, dtype=bool)
    active[J] = True
    active &= fs.any(axis=1) & (cost_s > 0)
    # a decrease below tol of the sender's cost, or of the mean sender cost, is converged
    # (exactly fitted senders have costs at the rounding level)
    mean_cost = cost_s.sum() / max(int(active.sum()), 1)
    if only is not None:
        active &= only
    fixed_s = fs == 0
    if lam is None:
        lam = np.full(n, LAMBDA0)
    fails = np.zeros(n, dtype=int)
    eye = np.eye(ps)
    diag = np.arange(ps)
    it = 0
    budget = SWEEP_WORK * int(active.sum())
    while it < max_iter and budget > 0:
        rows = np.flatnonzero(active[J])
        if not rows.size:
            break
        budget -= int(active.sum())
        it += 1
        Ja = J[rows]
        first = np.flatnonzero(np.r_[True, Ja[1:] != Ja[:-1]])  # segments per sender
        act = Ja[first]
        loc = np.cumsum(np.r_[False, Ja[1:] != Ja[:-1]])
        ga, wa, ea = gs[rows], w[rows], e[rows]
        we = wa * ea
        Hgn = newton_weight((ea / f_scale) ** 2, loss)[:, None, None] * (
            ga[:, :, None] * ga[:, None, :]
        )
        dgn = np.add.reduceat(Hgn[:, diag, diag], first, axis=0)
        Hgn[:, :d, :d] += _sender_curvature(x, layout, I[rows], Ja) * we[:, None, None]
        H = np.add.reduceat(Hgn, first, axis=0)
        g = np.add.reduceat(we[:, None] * ga, first, axis=0)
        fa = fs[act]
        H *= fa[:, :, None] * fa[:, None, :]
        H[:, diag, diag] += fixed_s[act]
        dg = dgn * fa + fixed_s[act]
        # a saddle (indefinite block) is damped to positive definite at once
        lam_a = lam[act] + _saddles(H, dg)[1]
        Hd = H + (lam_a[:, None] * dg + 1e-12)[:, :, None] * eye
        try:
            step = -np.linalg.solve(Hd, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            step = -np.einsum("jab,jb->ja", np.linalg.pinv(Hd), g)
        step *= fa
        # converged: the predicted decrease of the step is below tol of the sender's cost
        pred = -np.einsum("ja,ja->j", g, step)
        small = np.abs(pred) <= tol * np.maximum(cost_s[act], mean_cost)
        if small.any():
            active[act[small]] = False
            keep = ~small
            act, step, pred = act[keep], step[keep], pred[keep]
            sel = keep[loc]
            rows = rows[sel]
            loc = np.cumsum(keep)[loc[sel]] - 1
            if not act.size:
                continue
        old = xs[act].copy()
        xs[act] = old + step
        v1, _, gs1 = evaluate(x, layout, I[rows], J[rows])
        e1 = v1 - z[rows]
        c1 = half * np.bincount(loc, rho((e1 / f_scale) ** 2, loss), minlength=act.size)
        # an uphill step (indefinite Hessian) is rejected like a cost increase
        ok = (c1 < cost_s[act]) & (pred > 0)
        xs[act[~ok]] = old[~ok]
        rel = (cost_s[act] - c1) / np.maximum(cost_s[act], mean_cost)
        took = ok[loc]
        r_ok = rows[took]
        e[r_ok], gs[r_ok] = e1[took], gs1[took] * fs[J[r_ok]]
        w[r_ok] = rho1((e1[took] / f_scale) ** 2, loss)
        cost_s[act[ok]] = c1[ok]
        lam[act[ok]] = np.maximum(lam[act[ok]] / 3, LAMBDA_MIN)
        lam[act[~ok]] *= 4
        fails[act[ok]] = 0
        fails[act[~ok]] += 1
        done = (ok & ((rel < tol) | (c1 == 0))) | (~ok & (fails[act] >= MAX_TRIES))
        active[act[done]] = False
    return x, it


def _arrow_pieces(
    gr: np.ndarray,
    gs: np.ndarray,
    wh: np.ndarray,
    Q: np.ndarray | None,
    mr: np.ndarray,
    ms: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-measurement pieces of the arrow matrix: receiver (K, pr, pr), sender (K, ps, ps)
    and coupling (K, pr, ps) blocks ``wh g g^T``, plus the curvature ``Q`` (K, d, d) (the
    Newton step; None for Gauss–Newton), and the Gauss–Newton diagonals (K, pr), (K, ps)
    of the Marquardt scaling. ``mr`` (K, pr), ``ms`` (K, ps): 1 for free parameters."""
    wr, ws = wh[:, None] * gr, wh[:, None] * gs
    Hrr_k = wr[:, :, None] * gr[:, None, :]
    Hss_k = ws[:, :, None] * gs[:, None, :]
    A_k = wr[:, :, None] * gs[:, None, :]
    if Q is not None:  # + rho' e times the model's curvature
        pr, d = gr.shape[1], Q.shape[1]
        msd = ms[:, :d]
        Hrr_k += Q[:, :pr, :pr] * (mr[:, :, None] * mr[:, None, :])
        Hss_k[:, :d, :d] += Q * (msd[:, :, None] * msd[:, None, :])
        A_k[:, :, :d] -= Q[:, :pr, :] * (mr[:, :, None] * msd[:, None, :])
    return Hrr_k, Hss_k, A_k, wr * gr, ws * gs


def _saddles(H: np.ndarray, dg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sender blocks of an exact (Newton) Hessian that are indefinite (saddles).

    Parameters
    ----------
    H : ndarray, shape (n, ps, ps)
        Symmetric blocks.
    dg : ndarray, shape (n, ps)
        Their Marquardt scaling (Gauss–Newton diagonals), positive.

    Returns
    -------
    bad : ndarray of bool, shape (n,)
        An LDL^T pivot of ``D^-1/2 H D^-1/2`` (``D = diag(dg)``) below ``-NEWTON_PD``:
        a negative eigenvalue, a saddle of the sender's cost (Sylvester: a negative
        pivot exists exactly when the block is indefinite).
    shift : ndarray, shape (n,)
        Marquardt damping that makes a bad block positive definite: ``NEWTON_SHIFT``
        times its most negative scaled eigenvalue (0 where there is none).
    """
    sc = 1.0 / np.sqrt(np.maximum(dg, 1e-300))
    Hs = H * sc[:, :, None] * sc[:, None, :]
    A = Hs.copy()
    low = np.full(len(H), np.inf)
    ps = H.shape[1]
    for k in range(ps):  # vectorized LDL^T of the small blocks
        p = A[:, k, k]
        low = np.minimum(low, p)
        if k + 1 < ps:
            col = A[:, k + 1 :, k] / np.where(p > 0, p, 1.0)[:, None]
            A[:, k + 1 :, k + 1 :] -= col[:, :, None] * A[:, None, k, k + 1 :]
    bad = ~(low >= -NEWTON_PD)
    shift = np.zeros(len(H))
    if bad.any():
        lmin = np.linalg.eigvalsh(Hs[bad])[:, 0]
        shift[bad] = np.maximum(-NEWTON_SHIFT * lmin, 0.0)
    return bad, shift


def sender_ranges(x: np.ndarray, layout: Layout) -> tuple[np.ndarray, float]:
    """Distance of every sender from the receivers' centroid (n,) and the receivers' RMS
    distance from it (their spread), metres."""
    R, S, _ = layout.unpack(x)
    c = R.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((R - c) ** 2, axis=1))))
    return np.linalg.norm(S - c, axis=1), spread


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
    res = _lm(x0, layout, I, J, z, loss=loss, f_scale=f_scale, free=free,
              max_iter=max_iter, tol=tol)  # fmt: skip
    for _ in range(ESCAPES):  # senders held in the receivers' subspace by symmetry
        x1 = _plane_escape(res.x, layout, I, J, z, res.fun, loss, f_scale, free)
        if x1 is None:
            break
        left = max(max_iter - res.iterations, 1)
        r1 = _lm(x1, layout, I, J, z, loss=loss, f_scale=f_scale, free=free,
                 max_iter=left, tol=tol)  # fmt: skip
        if not r1.cost < res.cost:
            break
        res = dataclasses.replace(r1, iterations=res.iterations + r1.iterations,
                                  nfev=res.nfev + r1.nfev + 1)  # fmt: skip
    return res


def _plane_escape(
    x: np.ndarray,
    layout: Layout,
    I: np.ndarray,
    J: np.ndarray,
    z: np.ndarray,
    e: np.ndarray,
    loss: str,
    f_scale: float,
    free: np.ndarray | None,
) -> np.ndarray | None:
    """Move senders stuck in the receivers' subspace off it, when that lowers the cost.

    With receivers in a ``d - 1``-dimensional subspace (``pr = d - 1``) a sender's height
    above it enters the model only through its square: height 0 is a stationary point of
    the cost in that coordinate (the gradient and the Gauss–Newton curvature vanish), which
    no Levenberg–Marquardt step leaves, even when the cost falls along it (a saddle). The
    linear solvers put senders exactly there when they clamp a negative squared height
    (:func:`soundgeom.solvers.toa.lower_dim.solve_lower_dim`), and a step can land there.
    Along ``u = h^2`` the model is ``d + u / (2 d)`` to first order, so the cost of sender
    j's entries is quadratic in ``u`` with minimum
    ``u* = -2 sum(w e / d) / sum(w / d^2)`` (``e`` model minus measurement, ``w`` the
    robust weights); senders with ``u* > 0`` get height ``sqrt(u*)``.

    Returns
    -------
    ndarray or None
        The moved parameters, or None when no sender is stuck with ``u* > 0``.
    """
    pr, d = layout.pr, layout.d
    if pr != d - 1 or layout.drift:
        return None
    R, S, _ = layout.unpack(x)
    hcol = layout.nr + np.arange(layout.n) * layout.ps + (d - 1)
    if free is not None:
        movable = free[hcol].astype(bool)
    else:
        movable = np.ones(layout.n, dtype=bool)
    scale = max(float(np.abs(R).max()), float(np.abs(S[:, :d]).max()), 1e-300)
    stuck = movable & (np.abs(S[:, d - 1]) <= ESCAPE_REL * scale)
    if not stuck.any():
        return None
    dist = np.linalg.norm(R[I] - S[J, :d], axis=1)
    if layout.nq:  # the devices' drift factor (1 without drift)
        dist = dist * (1.0 + layout.unpack_devices(x)[1][layout.device_array[I]])
    w = rho1((e / f_scale) ** 2, loss)
    ok = dist > 0
    inv = np.where(ok, 1.0 / np.where(ok, dist, 1.0), 0.0)
    num = np.bincount(J, w * e * inv, minlength=layout.n)
    den = np.bincount(J, w * inv * inv, minlength=layout.n)
    u = np.where(den > 0, -2.0 * num / np.where(den > 0, den, 1.0), 0.0)
    move = stuck & (u > 0)
    if not move.any():
        return None
    x1 = np.array(x, dtype=float)
    x1[hcol[move]] = np.sqrt(u[move])
    return x1


def _lm(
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
    """The Levenberg–Marquardt iterations of :func:`schur_lm` (no plane escape)."""
    m, n, pr, ps = layout.m, layout.n, layout.pr, layout.ps
    nr, nq, ng = layout.nr, layout.nq, layout.ng
    x = np.array(x0, dtype=float)
    perm = None
    if len(J) > 1 and np.any(np.diff(J) < 0):  # the sender sweep needs sender-major rows
        perm = np.argsort(J, kind="stable")
        I, J, z = I[perm], J[perm], z[perm]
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
        return e, gr * fr[I], gs * fs[J], w, gg

    e, gr, gs, w, gg = residual(x)
    cost = robust_cost(e, loss, f_scale)
    dist0 = sender_ranges(x, layout)[0]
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
    rel = np.inf
    lam_s = np.full(n, LAMBDA0)  # the sweeps' per-sender damping, carried between them
    while it < max_iter:
        if cost == 0.0:
            status = 3
            break
        we = w * e
        g_r = Pr @ (we[:, None] * gr)
        g_s = Ps @ (we[:, None] * gs)
        g_g = gg.T @ we if nq else None
        # Newton steps (exact Hessian) once the re-weighted ones converge slowly; a
        # Newton step that fails falls back to the re-weighted one at the same damping
        # (device offsets and the TOA latency enter linearly: the curvature is the
        # senders' alone; drifts multiply the distances and are left to Gauss-Newton)
        newton_ok = NEWTON_REL and rel < NEWTON_REL and (nq == 0 or not layout.drift)
        modes = [True, False] if newton_ok else [False]
        accepted = False
        lam_start = lam
        bad = None
        for newton in modes:
            lam = lam_start
            wh = newton_weight((e / f_scale) ** 2, loss) if newton else w
            Q = _sender_curvature(x, layout, I, J) * we[:, None, None] if newton else None
            Hrr_k, Hss_k, A_k, d_r, d_s = _arrow_pieces(gr, gs, wh, Q, fr[I], fs[J])
            Hss = (Ps @ Hss_k.reshape(K, -1)).reshape(n, ps, ps)
            if newton:
                # a sender whose exact block is indefinite (a saddle of its own cost)
                # gets the re-weighted Gauss-Newton piece: else it spoils every joint step
                bad, _ = _saddles(Hss + fixed_s[:, :, None] * eye_s, Ps @ d_s + fixed_s)
                if bad.any():
                    rb = bad[J]
                    wh = np.where(rb, w, wh)
                    Q[rb] = 0.0
                    Hrr_k, Hss_k, A_k, d_r, d_s = _arrow_pieces(gr, gs, wh, Q, fr[I], fs[J])
                    Hss = (Ps @ Hss_k.reshape(K, -1)).reshape(n, ps, ps)
            d_r, d_s = Pr @ d_r + fixed_r, Ps @ d_s + fixed_s
            # floored: a coordinate the model does not see to first order (a sender's
            # height at 0 above the receivers' subspace) would get no damping at all
            floor = DIAG_FLOOR * max(float(d_r.max(initial=0.0)), float(d_s.max(initial=0.0)))
            d_r, d_s = np.maximum(d_r, floor), np.maximum(d_s, floor)
            wr = wh[:, None] * gr
            Hrr = (Pr @ Hrr_k.reshape(K, -1)).reshape(m, pr, pr)
            A = np.zeros((n * m, pr, ps))  # couplings, sender-major
            A[flat] = A_k
            A = A.reshape(n, mr, ps)
            if nq:  # device parameters join the receivers in the reduced system
                wg = wh[:, None] * gg
                Hrg = (Pr @ (wr[:, :, None] * gg[:, None, :]).reshape(K, -1)).reshape(mr, nq)
                Hgg = gg.T @ wg + np.diag(fixed_g.astype(float))
                Ags = (Ps @ (wg[:, :, None] * gs[:, None, :]).reshape(K, -1)).reshape(n, nq, ps)
                A = np.concatenate([A, Ags], axis=1)
            ny = mr + nq
            Af = A.transpose(1, 0, 2).reshape(ny, n * ps)
            # fixed parameters (zero Jacobian columns): unit diagonal, zero step
            Hrr[:, np.arange(pr), np.arange(pr)] += fixed_r
            Hss[:, np.arange(ps), np.arange(ps)] += fixed_s
            for _try in range(NEWTON_TRIES if newton else MAX_TRIES):
                try:
                    Hss_inv = np.linalg.inv(Hss + (lam * d_s + 1e-12)[:, :, None] * eye_s)
                except np.linalg.LinAlgError:
                    lam *= 4
                    continue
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
                    accepted = True
                    break
                lam *= 4
            if accepted:
                break
        if not accepted:
            status = 2
            break
        k = 0
        # a Newton step has the senders' curvature already; after a failed one (a flat
        # valley, e.g. senders drifting towards the far field) the sweep would only follow
        # the senders a Newton step gave their Gauss-Newton piece (saddles) are swept
        # alone: their own damping finds the way down a negative curvature direction
        only = bad if (newton and bad is not None and bad.any()) else None
        if SENDER_ITER and ((len(modes) == 1 and it < SWEEP_STEPS) or only is not None):
            x1, k = _sender_sweep(
                x1,
                layout,
                I,
                J,
                z,
                e1,
                gs1,
                w1,
                fs,
                loss,
                f_scale,
                tol,
                SENDER_ITER,
                only,
                lam_s,
            )
            if k:
                e1, gr1, gs1, w1, gg1 = residual(x1)
                nfev += k
                cost1 = robust_cost(e1, loss, f_scale)
        rel = (cost - cost1) / max(cost, 1e-300)
        dist, spread = sender_ranges(x1, layout)
        kfar = FAR_TAIL_K if rel < NEWTON_REL else FAR_K
        far = (dist > kfar * spread) & (dist > dist0) & fs.any(axis=1)
        dist0 = dist
        if far.any():  # held from now on (see FAR_K)
            fs[far] = 0.0
            fixed_s = fs == 0
            gs1 = gs1 * fs[J]
        x, e, gr, gs, w, gg, cost = x1, e1, gr1, gs1, w1, gg1, cost1
        lam = max(lam / 3, LAMBDA_MIN)
        it += 1
        if rel < tol:
            status = 1
            break
    if perm is not None:
        e0, e = e, np.empty_like(e)
        e[perm] = e0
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
    latency: float | np.ndarray | None = None


def _plane_shift(R: np.ndarray, pr: int) -> np.ndarray:
    """Translation (d,) that puts receivers ``R`` (k, d), kept in ``pr < d`` coordinates, on
    the plane ``x_d = 0`` of the packed layout (zeros when ``pr = d``); raises when they do
    not share their last coordinates."""
    d = R.shape[1]
    shift = np.zeros(d)
    if pr < d:
        h = R[:, pr:]
        scale = max(float(np.abs(R).max()), 1.0)
        if np.ptp(h, axis=0).max() > 1e-9 * scale:
            raise InputError(
                f"receiver_dim={pr}: the receivers must share their last coordinate "
                "(lie in a plane x_d = const)"
            )
        shift[pr:] = h.mean(axis=0)
    return shift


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
    latency: float | np.ndarray | None = None,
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
        the speed of sound), refined jointly; the result's ``latency``. An array (m,): one
        delay per receiver, ``M_ij = ||r_i - s_j|| + latency_i`` (the result's ``latency``
        is then an array too; receivers without a fitted entry keep theirs).

    Returns
    -------
    NodeFit
        ``receivers`` (m, d), ``senders`` (n, d), ``offsets`` (n,) or None, the
        :class:`LMResult` (None when no entry was fitted) and, with ``devices``,
        ``device_offsets`` / ``device_drift`` (ndev,).
    """
    lat = None  # TOA with delays: written as the device model (see below)
    if latency is not None:
        if offsets is not None or devices is not None:
            raise InputError("latency is a parameter of the TOA model (no offsets, no devices)")
        lat = float(latency) if np.ndim(latency) == 0 else np.array(latency, float)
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
    du = de = None
    if dev is not None:
        if not tdoa:
            raise InputError("devices need the TDOA model (offsets)")
        k = int(dev.max()) + 1
        du = np.zeros(k) if device_offsets is None else np.array(device_offsets, float)
        de = np.zeros(k) if device_drift is None else np.array(device_drift, float)
    res = None
    if use.any():
        pr = receiver_dim if receiver_dim is not None and receiver_dim < d else d
        nr, ns = int(rows.sum()), int(cols.sum())
        per = np.ndim(lat) == 1  # one delay per receiver
        if lat is not None:
            # the delays are the offsets of devices (one holding every fitted receiver, or
            # one each) without drifts, the senders' offsets held at zero: TDOA form
            devs = tuple(range(1, nr + 1)) if per else (1,) * nr
            layout = Layout(nr, ns, d, pr, True, devs, False, nr + 1 if per else 2)
            off0, u0 = np.zeros(ns), (np.r_[0.0, lat[rows]] if per else np.array([0.0, lat]))
        elif dev is not None:
            sub_dev = tuple(int(v) for v in dev[rows])
            layout = Layout(nr, ns, d, pr, tdoa, sub_dev, True, k)
            off0, u0 = o[cols], du
        else:
            layout = Layout(nr, ns, d, pr, tdoa)
            off0, u0 = (o[cols] if tdoa else None), None
        sub = use[np.ix_(rows, cols)]
        Jk, Ik = np.nonzero(sub.T)
        z = M[np.ix_(rows, cols)][Ik, Jk]
        shift = _plane_shift(R[rows], pr)  # the packed layout has their plane at x_d = 0
        x0 = layout.pack(R[rows] - shift, S[cols] - shift, off0, u0, de)
        free = None
        if lat is not None:  # the senders' offsets stay 0
            free = layout.free_mask(hold_offsets=True)
        elif dev is not None:  # devices without a fitted entry (and drifts unless asked) held
            free = layout.free_mask(drift=bool(drift))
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
        if layout.nq:
            u1, e1 = layout.unpack_devices(res.x)
            if lat is None:
                du, de = u1, e1
            elif per:
                lat[rows] = u1[1:]
            else:
                lat = float(u1[1])
    if lat is not None:
        return NodeFit(R, S, None, res, latency=lat)
    if dev is not None:
        return NodeFit(R, S, o, res, du, de)
    return NodeFit(R, S, o, res)
