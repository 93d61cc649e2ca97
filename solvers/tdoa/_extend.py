"""Extension of a partial solution: batched linear trilateration + Gauss–Newton.

Used by the robust calibrations to place every remaining sender and receiver once a
minimal sub-block has been solved (stratified paper §3.3: "offsets of remaining
transmitters ... with least squares", "remaining receivers ... by trilateration").

Linear forms (derived from ``d^2 = |a|^2 - 2 a^T x + |x|^2``; anchors ``a`` centred first):

* TOA target from anchors:   ``d^2 - |a|^2 = [-2 a, 1] [x, |x|^2]``
* TDOA sender from receivers: ``z^2 - |r|^2 = [-2 r, 2 z, 1] [s, o, |s|^2 - o^2]``

With the anchors in the plane ``x_d = 0`` (``plane=True``) only their first ``d - 1``
coordinates enter; a sender's height follows from ``|s|^2`` (taken >= 0) and a receiver
is kept in the plane.
"""

from __future__ import annotations

import numpy as np


def _lstsq(A: np.ndarray, b: np.ndarray, w: np.ndarray, extra: int = 1) -> np.ndarray:
    """Batched least squares over the rows with ``w``: A (T, k, q), b (T, k) -> (T, q).

    Targets with fewer than ``q + extra`` rows get NaN.
    """
    Aw = A * w[..., None]
    x = np.einsum("tqk,tk->tq", np.linalg.pinv(Aw), b * w)
    bad = w.sum(axis=1) < A.shape[2] + extra
    x[bad] = np.nan
    return x


def _gn(
    x: np.ndarray, P: np.ndarray, Mt: np.ndarray, w: np.ndarray, tdoa: bool, free: int, iters: int
) -> np.ndarray:
    """Gauss–Newton on ``||x - P_k|| (+ o) - Mt`` per target; x (T, d [+1])."""
    d = P.shape[1]
    q = free + (1 if tdoa else 0)
    eye = 1e-9 * np.eye(q)
    for _ in range(iters):
        pos = x[:, :d]
        diff = pos[:, None, :] - P[None]  # (T, k, d)
        dist = np.maximum(np.linalg.norm(diff, axis=2), 1e-12)
        r = dist + (x[:, d : d + 1] if tdoa else 0.0) - Mt
        J = diff[:, :, :free] / dist[..., None]
        if tdoa:
            J = np.concatenate([J, np.ones_like(dist)[..., None]], axis=2)
        r = np.where(w, r, 0.0)
        Jw = J * w[..., None]
        JtJ = np.einsum("tkq,tkp->tqp", Jw, Jw)
        N = JtJ + eye * (1 + np.einsum("tqq->t", JtJ)[:, None, None])
        g = np.einsum("tkq,tk->tq", Jw, r)
        ok = np.isfinite(N).all(axis=(1, 2)) & np.isfinite(g).all(axis=1)
        step = np.zeros_like(g)
        if ok.any():
            step[ok] = np.linalg.solve(N[ok], g[ok][..., None])[..., 0]
        x = x.copy()
        x[:, :free] -= step[:, :free]
        if tdoa:
            x[:, d] -= step[:, free]
    return x


def locate(
    P: np.ndarray,
    Mt: np.ndarray,
    mask: np.ndarray,
    *,
    tdoa: bool = False,
    plane: bool = False,
    target_in_plane: bool = False,
    threshold: float = np.inf,
    rounds: int = 2,
    samples: int = 0,
    iters: int = 5,
    seed: int | np.random.Generator | None = 0,
    redundant: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Place targets from anchors robustly.

    Parameters
    ----------
    P : ndarray, shape (k, d)
        Anchor positions (metres). With ``plane`` their last coordinate must be 0.
    Mt : ndarray, shape (T, k)
        Distances (TOA) or TDOA values (``tdoa``: target = sender with unknown offset),
        metres; NaN where missing.
    mask : ndarray of bool, shape (T, k)
        Entries that may be used.
    tdoa : bool
        Targets are senders with an unknown offset each.
    plane : bool
        Anchors lie in the plane ``x_d = 0``; targets get height >= 0 (senders).
    target_in_plane : bool
        Targets are receivers kept in the plane ``x_d = 0`` (anchors are senders).
    threshold : float
        Entries whose residual exceeds it are dropped between rounds (metres).
    rounds : int
        Robust re-weighting rounds after the linear start.
    samples : int
        With a finite threshold: for targets whose linear start explains too few entries,
        this many random minimal subsets of anchors are solved too and the start with the
        most consistent entries is kept (a per-target RANSAC).
    iters : int
        Gauss–Newton iterations per round.
    seed : int or Generator
        Randomness of the subsets.
    redundant : bool
        Require one entry more than the unknowns of the linear start and of the result
        (False: a target with exactly as many entries as the linear start has unknowns is
        placed too; its entries are then fitted, not checked).

    Returns
    -------
    X : ndarray, shape (T, d) or (T, d + 1) with ``tdoa`` (the offset last)
        NaN for targets with too few usable entries.
    used : ndarray of bool, shape (T, k)
        Entries consistent with the estimate (residual <= threshold).
    """
    T, k = Mt.shape
    d = P.shape[1]
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    low = plane or target_in_plane
    c = P.mean(axis=0)
    if low:
        c[-1] = 0.0
    Pc = P - c
    Pa = Pc[:, : d - 1] if low else Pc
    w = mask & np.isfinite(Mt)
    M0 = np.where(w, Mt, 0.0)
    nP2 = (Pc**2).sum(axis=1)
    if tdoa:
        A = np.concatenate(
            [
                np.broadcast_to(-2.0 * Pa, (T, k, Pa.shape[1])),
                2.0 * M0[..., None],
                np.ones((T, k, 1)),
            ],
            axis=2,
        )
    else:
        A = np.concatenate(
            [np.broadcast_to(-2.0 * Pa, (T, k, Pa.shape[1])), np.ones((T, k, 1))], axis=2
        )
    b = M0**2 - nP2[None]
    sol = _lstsq(A, b, w.astype(float), extra=1 if redundant else 0)
    q = Pa.shape[1]
    X = np.zeros((T, d + (1 if tdoa else 0)))
    X[:, :q] = sol[:, :q]
    if tdoa:
        o = sol[:, q]
        X[:, d] = o
        sq = sol[:, q + 1] + o**2
    else:
        sq = sol[:, q]
    if plane:
        X[:, d - 1] = np.sqrt(np.maximum(sq - (sol[:, :q] ** 2).sum(axis=1), 0.0))
    elif target_in_plane:
        X[:, d - 1] = 0.0
    free = d - 1 if target_in_plane else d
    finite = np.isfinite(X).all(axis=1)
    X[~finite] = 0.0
    wf = w.astype(float)
    if np.isfinite(threshold) and samples > 0:
        X, wf = _sample_starts(
            X, A, b, w, Pc, M0, tdoa, plane, target_in_plane, threshold, samples, rng
        )
        finite = np.isfinite(X).all(axis=1)
        X[~finite] = 0.0
    for rnd in range(rounds + 1):
        X = _gn(X, Pc, M0, wf, tdoa, free, iters=iters)
        if plane:
            X[:, d - 1] = np.abs(X[:, d - 1])
        dist = np.linalg.norm(X[:, None, :d] - Pc[None], axis=2)
        res = np.abs(dist + (X[:, d : d + 1] if tdoa else 0.0) - M0)
        if rnd < rounds:
            wf = (w & (res <= threshold)).astype(float)
    used = w & (res <= threshold)
    need = free + (1 if tdoa else 0) + (1 if redundant else 0)
    finite &= used.sum(axis=1) >= need
    X[:, :d] += c
    X[~finite] = np.nan
    used[~finite] = False
    return X, used


def _unpack_lin(
    sol: np.ndarray, d: int, q: int, tdoa: bool, plane: bool, target_in_plane: bool
) -> np.ndarray:
    X = np.zeros((*sol.shape[:-1], d + (1 if tdoa else 0)))
    X[..., :q] = sol[..., :q]
    if tdoa:
        X[..., d] = sol[..., q]
        sq = sol[..., q + 1] + sol[..., q] ** 2
    else:
        sq = sol[..., q]
    if plane:
        X[..., d - 1] = np.sqrt(np.maximum(sq - (sol[..., :q] ** 2).sum(axis=-1), 0.0))
    elif target_in_plane:
        X[..., d - 1] = 0.0
    return X


def _residuals(X: np.ndarray, Pc: np.ndarray, M0: np.ndarray, tdoa: bool) -> np.ndarray:
    """Absolute residuals (..., k) of targets X (..., d [+1]) to anchors Pc (k, d), metres.

    Distances from ``|x|^2 - 2 x.p + |p|^2`` (one matrix product, no (..., k, d)
    difference array: 185 MB and most of the time of ``reextend`` at 32 x 10,000); they
    only count the entries within the threshold, so rounding at the 1e-8 m level near
    zero distance does not matter."""
    d = Pc.shape[1]
    Xp = X[..., :d]
    d2 = np.einsum("...a,...a->...", Xp, Xp)[..., None] - 2.0 * (Xp @ Pc.T)
    d2 += np.einsum("ka,ka->k", Pc, Pc)
    dist = np.sqrt(np.maximum(d2, 0.0))
    return np.abs(dist + (X[..., d : d + 1] if tdoa else 0.0) - M0)


def _sample_starts(X, A, b, w, Pc, M0, tdoa, plane, target_in_plane, threshold, samples, rng):
    """Per-target RANSAC over minimal anchor subsets for targets the linear start misfits."""
    k, q1 = A.shape[1:]
    d = Pc.shape[1]
    res = _residuals(X, Pc, M0, tdoa)
    good = (w & (res <= threshold)).sum(axis=1)
    nobs = w.sum(axis=1)
    bad = np.nonzero((good < nobs) & (nobs >= q1 + 1))[0]
    wf = (w & (res <= threshold)).astype(float)
    if len(bad) == 0:
        return X, wf
    q = q1 - (2 if tdoa else 1)
    # random subsets of each bad target's observed anchors (q1 rows: exactly determined)
    keys = rng.random((len(bad), samples, k)) + np.where(w[bad], 0.0, 2.0)[:, None, :]
    # the q1 smallest keys (their order does not matter): O(k), not a sort of k anchors
    idx = np.sort(np.argpartition(keys, q1 - 1, axis=2)[:, :, :q1], axis=2)  # (B, s, q1)
    Ab = np.take_along_axis(A[bad][:, None], idx[..., None], axis=2)
    bb = np.take_along_axis(b[bad][:, None], idx, axis=2)
    try:
        sol = np.linalg.solve(Ab, bb[..., None])[..., 0]
    except np.linalg.LinAlgError:
        sol = np.einsum("bsqk,bsk->bsq", np.linalg.pinv(Ab), bb)
    Xs = _unpack_lin(sol, d, q, tdoa, plane, target_in_plane)  # (B, s, d[+1])
    rs = _residuals(Xs, Pc, M0[bad][:, None], tdoa)
    cnt = ((rs <= threshold) & w[bad][:, None]).sum(axis=2)
    cnt = np.where(np.isfinite(Xs).all(axis=2), cnt, -1)
    best = cnt.argmax(axis=1)
    better = cnt[np.arange(len(bad)), best] > good[bad]
    sel = bad[better]
    X = X.copy()
    X[sel] = Xs[better, best[better]]
    res = _residuals(X, Pc, M0, tdoa)
    return X, (w & (res <= threshold)).astype(float)
