"""Robust TDOA self-calibration of any m x n matrix with missing entries and outliers.

The system of the stratified paper §3.3, made robust:

1. **RANSAC** (:func:`solvers.ransac.ransac`) over minimal sub-blocks: ``K + 2`` senders and
   ``2K + 3`` receivers that observe all of them (9r/5s in 3D; 7r/4s with the receivers in
   a plane), solved by the linear offset solver and the TOA factorization / upgrade. With
   fewer receivers the sample is a polynomial minimal block (:mod:`solvers.tdoa._small`):
   7r/6s with 7 or 8 receivers and 6r/8s with 6 in 3-D, 5r/6s with 5 or 6 in 2-D; every
   real offset solution gives a hypothesis (with 7 receivers extended linearly to the other
   senders they observe, the positions from the linear TOA factorization).
2. **Extension** of each hypothesis to all senders (TDOA trilateration from the block's
   receivers: offset and position by linear least squares, then Gauss–Newton) and then to
   the remaining receivers (TOA trilateration with the offsets removed); the hypothesis is
   scored with the MSAC cost over every observed entry.
3. **Bundle adjustment** of the best one with a robust loss (soft L1), re-classification
   of the inliers with a threshold from the robust noise estimate, and a final
   least-squares bundle adjustment on the inliers.
"""

from __future__ import annotations

import time

import numpy as np

from .._noise import free_parameters, robust_sigma
from ..errors import DegenerateError, InputError
from ..geometry import Geometry
from ..ransac import ransac
from ..refine.schur import refine_nodes
from ._common import check_dim
from ._extend import locate
from ._small import SMALL_SIZES, small_hypotheses, small_size
from .offsets_linear import min_size
from .upgrade import solve_tdoa

__all__ = ["calibrate"]

#: Default RANSAC threshold (metres) when neither ``sigma`` nor ``threshold`` is given.
DEFAULT_THRESHOLD = 0.05
#: Levenberg–Marquardt iterations of the LO-RANSAC local optimization.
LO_ITER = 10
#: Receivers per RANSAC sample with planar receivers (the 7r/4s solver is very noise
#: sensitive; more receivers give a least-squares hypothesis).
SAMPLE_ROWS_PLANAR = 9
#: Per-node RANSAC samples when extending a 7r/6s hypothesis (7 or 8 receivers: a single
#: outlier among a sender's few entries would otherwise spoil it).
SMALL_SAMPLES = 10
#: Noise estimates are floored at this fraction of the largest |Z| (exact data).
SIGMA_FLOOR = 1e-10
#: Final inliers: |residual| <= INLIER_K * sigma.
INLIER_K = 4.0
#: Huber scale of the final bundle adjustment, in units of sigma.
HUBER_K = 4.0
#: A node with fewer inliers than this fraction of its entries is placed again.
WEAK_FRACTION = 0.75
#: ... and the new place is kept when it explains at least this fraction.
STRONG_FRACTION = 0.9
#: Entries of a re-placed node beyond DROP_K inlier thresholds leave the Huber fit.
DROP_K = 8.0


def _robust_sigma(res: np.ndarray, Z: np.ndarray, n_params: int = 0) -> float:
    """:func:`solvers._noise.robust_sigma` with this module's floor."""
    return robust_sigma(res, Z, n_params, SIGMA_FLOOR)


def _replace_weak(Z, obs, R, S, o, thr, K, planar, rng, accept=None):
    """Place again the senders / receivers whose entries are poorly explained.

    A node is weak when fewer than ``WEAK_FRACTION`` of its observed entries (or fewer than
    the minimum needed to place it) are inliers: it probably sits in the wrong branch of its
    trilateration problem. It is placed again from the other nodes by a per-node RANSAC
    (:func:`solvers.tdoa._extend.locate`) and the new position is kept when it explains
    at least two more entries and at least ``accept`` of its entries (a clear
    improvement, not a reshuffle); its entries beyond ``DROP_K`` thresholds are returned in
    ``drop`` (a Huber fit would otherwise pull the node back into the wrong branch).
    """
    R, S, o = R.copy(), S.copy(), o.copy()
    accept = WEAK_FRACTION if accept is None else accept
    changed = False
    drop = np.zeros(obs.shape, dtype=bool)

    def counts():
        res = np.abs(_residuals(Z, R, S, o))
        return obs & (res <= thr)

    def gross():
        return obs & (np.abs(_residuals(Z, R, S, o)) > DROP_K * thr)

    inl = counts()
    nobs_s = obs.sum(axis=0)
    need_s = K + 1 if planar else K + 2
    weak_s = ~np.isfinite(o) | (inl.sum(axis=0) < np.maximum(need_s, WEAK_FRACTION * nobs_s))
    vr = np.isfinite(R).all(axis=1)
    if weak_s.any() and vr.sum() >= need_s + 1:
        X, used = locate(
            R[vr],
            Z[vr][:, weak_s].T,
            obs[vr][:, weak_s].T,
            tdoa=True,
            plane=planar,
            threshold=thr,
            samples=50,
            seed=rng,
        )
        idx = np.nonzero(weak_s)[0]
        nu = used.sum(axis=1)
        better = (
            np.isfinite(X).all(axis=1)
            & (nu >= inl[:, idx].sum(axis=0) + 2)
            & (nu >= accept * nobs_s[idx])
        )
        S[idx[better]], o[idx[better]] = X[better, :K], X[better, K]
        changed |= bool(better.any())
        inl = counts()
        drop[:, idx[better]] |= gross()[:, idx[better]]
    vs = np.isfinite(o)
    nobs_r = obs.sum(axis=1)
    weak_r = ~vr | (inl.sum(axis=1) < np.maximum(K + 2, WEAK_FRACTION * nobs_r))
    if weak_r.any() and vs.sum() >= K + 2:
        Y, used = locate(
            S[vs],
            (Z - o[None])[weak_r][:, vs],
            obs[weak_r][:, vs],
            target_in_plane=planar,
            threshold=thr,
            samples=50,
            seed=rng,
        )
        idx = np.nonzero(weak_r)[0]
        nu = used.sum(axis=1)
        better = (
            np.isfinite(Y).all(axis=1)
            & (nu >= inl[idx].sum(axis=1) + 2)
            & (nu >= accept * nobs_r[idx])
        )
        R[idx[better]] = Y[better]
        changed |= bool(better.any())
        inl = counts()
        drop[idx[better]] |= gross()[idx[better]]
    return R, S, o, changed, drop


def _check_Z(Z: np.ndarray) -> np.ndarray:
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 2:
        raise InputError(f"Z must have shape (m, n), got an array of shape {Z.shape}")
    if np.isinf(Z).any():
        raise InputError("Z has infinite entries (use NaN for missing ones)")
    return Z


def _bundle(Z, R, S, o, mask, p, loss, f_scale, max_iter=100):
    """Robust bundle adjustment of the determined nodes (NaN nodes stay out).

    The shared Schur-complement Levenberg–Marquardt of :mod:`solvers.refine.schur` (the
    ``method="schur"`` of :func:`solvers.refine.bundle_adjust`).
    """
    fit = refine_nodes(
        Z, R, S, o, mask, receiver_dim=p, loss=loss, f_scale=f_scale, max_iter=max_iter
    )
    return fit.receivers, fit.senders, fit.offsets


def _polish(Z, obs, start, thr, sigma, threshold, K, p, rng):
    """Robust bundle adjustment of one hypothesis.

    Returns (cost, (R, S, o), sigma, inlier threshold, dropped entries, Huber scale).
    """
    R, S, o = start
    # 1. soft-L1 bundle adjustment at the RANSAC scale
    R, S, o = _bundle(Z, R, S, o, obs, p, "soft_l1", thr / 3)
    res = _residuals(Z, R, S, o)
    noise = float(sigma) if sigma else _robust_sigma(res, Z, free_parameters(R, S, o, K, p))
    # the Huber scale stays with the raw residual spread (HUBER_K was chosen that way)
    raw = float(sigma) if sigma else _robust_sigma(res, Z)
    # 2. nodes that too few entries explain are placed again from the others
    thr_in = float(threshold) if (threshold is not None and sigma) else INLIER_K * noise
    R, S, o, _, _ = _replace_weak(Z, obs, R, S, o, thr_in, K, p is not None, rng)
    drop = np.zeros(obs.shape, dtype=bool)
    # 3. Huber bundle adjustment on every entry (gross outliers get bounded influence),
    #    again after placing nodes that it left in a wrong branch
    c = HUBER_K * raw
    R, S, o = _bundle(Z, R, S, o, obs & ~drop, p, "huber", c)
    for _ in range(2):
        R, S, o, changed, d2 = _replace_weak(
            Z, obs, R, S, o, thr_in, K, p is not None, rng, accept=STRONG_FRACTION
        )
        if not changed:
            break
        drop |= d2
        R, S, o = _bundle(Z, R, S, o, obs & ~drop, p, "huber", c)
    a = np.abs(_residuals(Z, R, S, o))
    fin = np.isfinite(a)
    cost = float(np.sum(np.where(a[fin] <= c, a[fin] ** 2, 2 * c * a[fin] - c**2)))
    # entries of dropped nodes and dropped entries count as gross outliers
    cost += 9 * c**2 * float(np.sum(obs & ~fin))
    return cost, (R, S, o), noise, thr_in, drop, c


def _residuals(Z: np.ndarray, R: np.ndarray, S: np.ndarray, o: np.ndarray) -> np.ndarray:
    return Z - (np.linalg.norm(R[:, None] - S[None], axis=2) + o[None])


def calibrate(
    Z: np.ndarray,
    dim: int = 3,
    sigma: float | None = None,
    *,
    receiver_dim: int | None = None,
    threshold: float | None = None,
    max_iter: int = 200,
    confidence: float = 0.999,
    seed: int | np.random.Generator | None = 0,
    keep: int = 3,
) -> Geometry:
    """Robust TDOA self-calibration: RANSAC, extension, robust bundle adjustment.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        ``z_ij = ||r_i - s_j|| + o_j`` in metres (arrival time times the speed of sound),
        rows = receivers, columns = senders (sound events); NaN where missing. May contain
        gross outliers.
    dim : int
        Dimension of the senders (3: room, 2: plane).
    sigma : float, optional
        Measurement noise standard deviation, metres. Sets the RANSAC threshold
        (``3 sigma``) and the final inlier test; when omitted the threshold starts at
        ``threshold`` (default 5 cm) and the final one comes from a robust (MAD) estimate
        of the noise after the robust bundle adjustment.
    receiver_dim : int, optional
        ``dim - 1`` when the receivers lie in a plane (microphones on a table): the minimal
        problem is then the planar one (7r/4s) and the receivers stay coplanar.
    threshold : float, optional
        RANSAC inlier threshold in metres (overrides the one from ``sigma``).
    max_iter : int
        Maximum RANSAC samples (the count adapts to the inlier ratio).
    confidence : float
        RANSAC confidence of having drawn an all-inlier sample.
    seed : int or Generator, optional
        Randomness (reproducible by default).
    keep : int
        Number of best RANSAC hypotheses that are bundle-adjusted; the one with the lowest
        robust cost wins (guards against a local minimum).

    Returns
    -------
    Geometry
        Receivers (m, dim), senders (n, dim), ``offsets`` (n,), ``residuals`` (m, n) (Z minus
        model, NaN where missing), ``inliers`` (m, n) (entries kept in the final fit) and
        ``metadata`` (RANSAC iterations, noise estimate, thresholds, time). Senders or
        receivers that no inlier determines are NaN.

    Raises
    ------
    InputError
        Bad shape, too few receivers or senders, no complete minimal sub-block.
    DegenerateError
        No sample gave a solution (degenerate configuration or too many outliers).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> truth = Geometry(rng.uniform(-2, 2, (12, 3)), rng.uniform(-2, 2, (40, 3)),
    ...                  rng.uniform(-1, 1, 40))
    >>> Z = truth.tdoa() + 1e-3 * rng.normal(size=(12, 40))
    >>> Z[0, 0] += 1.0                                   # a gross outlier
    >>> g = calibrate(Z, 3)
    >>> bool(g.inliers[0, 0]), int(g.inliers.sum())
    (False, 479)
    """
    t0 = time.perf_counter()
    K = check_dim(dim)
    Z = _check_Z(Z)
    m, n = Z.shape
    p = None
    if receiver_dim is not None and int(receiver_dim) < K:
        p = int(receiver_dim)
        if p != K - 1:
            raise InputError(f"receiver_dim={p} needs dim={p + 1}, got dim={K}")
    if sigma is not None and (not np.isfinite(sigma) or sigma <= 0):
        raise InputError(f"sigma must be a positive number of metres, got {sigma!r}")
    Koff = p if p is not None else K
    mr, ns = min_size(Koff)
    sm = small_size(m, K) if p is None and m < mr else None
    small = sm is not None
    if small:  # too few receivers for the linear solver: a polynomial minimal problem
        mr, ns = sm
    if m < mr or n < ns:
        big = min_size(Koff)
        need = f"{big[0]} receivers (rows) and {big[1]} senders (columns)"
        if p is None:
            alts = sorted({v for (k, _), v in SMALL_SIZES.items() if k == K}, reverse=True)
            need += "".join(f", or {a} receivers and {b} senders" for a, b in alts)
        raise InputError(
            f"too few receivers or senders for robust TDOA calibration in {K}-D"
            + (f" with receivers in a {p}-D subspace" if p else "")
            + f": need at least {need}; got {m} x {n}"
        )
    thr = float(threshold) if threshold is not None else (3 * sigma if sigma else DEFAULT_THRESHOLD)
    obs = np.isfinite(Z)
    cols_ok = np.nonzero(obs.sum(axis=0) >= mr)[0]
    if len(cols_ok) < ns:
        raise InputError(
            f"no complete minimal sub-block: fewer than {ns} senders are observed by at least "
            f"{mr} receivers"
        )
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    planar = p is not None

    def sample(g: np.random.Generator):
        cols = g.choice(cols_ok, ns, replace=False)
        rows = np.nonzero(obs[:, cols].all(axis=1))[0]
        if len(rows) < mr:
            return None
        k = min(len(rows), SAMPLE_ROWS_PLANAR) if planar else mr
        return np.sort(g.choice(rows, k, replace=False)), np.sort(cols)

    last_error: list[str] = []

    solved: dict[tuple, list] = {}  # block -> hypotheses: few senders repeat the blocks

    def solve(smp):
        rows, cols = smp
        key = (tuple(rows), tuple(cols))
        if key not in solved:
            try:
                solved[key] = solve_block(rows, cols)
            except DegenerateError as exc:
                solved[key] = exc
        if isinstance(solved[key], DegenerateError):
            raise solved[key]
        return solved[key]

    def solve_block(rows, cols):
        try:
            if small:
                hyps = small_hypotheses(Z, obs, rows, cols, K)
                return [extend(h, samples=SMALL_SAMPLES, rounds=2, iters=3) for h in hyps]
            sols = solve_tdoa(Z[np.ix_(rows, cols)], K, receiver_dim=p, clamp_heights=True)
        except DegenerateError as exc:
            last_error[:] = [str(exc)]
            raise
        return [extend((rows, cols, s), samples=0, rounds=1, iters=3) for s in sols[:1]]

    def extend(model, samples: int, rounds: int = 2, iters: int = 5):
        rows, cols, g = model
        R = np.full((m, K), np.nan)
        R[rows] = g.receivers
        X, _ = locate(
            R[rows],
            Z[rows].T,
            obs[rows].T,
            tdoa=True,
            plane=planar,
            threshold=thr,
            samples=samples,
            rounds=rounds,
            iters=iters,
            seed=rng,
        )
        S, o = X[:, :K], X[:, K]
        S[cols], o[cols] = g.senders, g.offsets
        others = np.setdiff1d(np.arange(m), rows)
        if len(others):
            vs = np.isfinite(o)
            Y, _ = locate(
                np.where(vs[:, None], S, 0.0),
                (Z - o[None])[others],
                obs[others] & vs[None],
                target_in_plane=planar,
                threshold=thr,
                samples=samples,
                rounds=rounds,
                iters=iters,
                seed=rng,
            )
            R[others] = Y
        return R, S, o

    def score(model):
        R, S, o = model
        res = np.abs(_residuals(Z, R, S, o))
        inl = obs & (res <= thr)
        cost = float(np.sum(np.where(inl, res**2, thr**2)[obs]))
        return cost, inl

    def reextend(model):
        """Place every sender again from the receivers, then every receiver (robustly)."""
        R, S, o = (a.copy() for a in model)
        vr = np.isfinite(R).all(axis=1)
        X, _ = locate(
            R[vr],
            Z[vr].T,
            obs[vr].T,
            tdoa=True,
            plane=planar,
            threshold=thr,
            samples=30,
            seed=rng,
        )
        ok = np.isfinite(X).all(axis=1)
        S[ok], o[ok] = X[ok, :K], X[ok, K]
        vs = np.isfinite(o)
        Y, _ = locate(
            np.where(vs[:, None], S, 0.0),
            Z - o[None],
            obs & vs[None],
            target_in_plane=planar,
            threshold=thr,
            samples=30,
            seed=rng,
        )
        ok = np.isfinite(Y).all(axis=1)
        R[ok] = Y[ok]
        return R, S, o

    def local(model):
        R, S, o = model
        res = np.abs(_residuals(Z, R, S, o))
        return _bundle(Z, R, S, o, obs & (res <= 3 * thr), p, "soft_l1", thr / 3, LO_ITER)

    try:
        rs = ransac(
            local=local,
            keep=keep,
            sample=sample,
            solve=solve,
            score=score,
            sample_size=mr * ns,
            max_iter=max_iter,
            confidence=confidence,
            seed=rng,
        )
    except DegenerateError as exc:
        cause = f"; the last sub-block failed with: {last_error[0]}" if last_error else ""
        raise DegenerateError(f"{exc}{cause}") from exc
    t_ransac = time.perf_counter() - t0
    # local optimization of the best hypotheses; keep the one with the lowest robust cost
    best = None
    for model in [rs.model] + [c[1] for c in rs.runners_up]:
        cand = _polish(Z, obs, reextend(model), thr, sigma, threshold, K, p, rng)
        if best is None or cand[0] < best[0]:
            best = cand
    _, (R, S, o), noise, thr_in, _, huber_c = best
    res = _residuals(Z, R, S, o)
    if not sigma:
        noise = _robust_sigma(res, Z, free_parameters(R, S, o, K, p))
        thr_in = INLIER_K * noise
    inl = obs & np.isfinite(res) & (np.abs(res) <= thr_in)
    # nodes that the inliers do not determine are reported as NaN (and leave the fit)
    bad_s = np.isfinite(o) & (inl.sum(axis=0) < (p if planar else K) + 2)
    bad_r = np.isfinite(R).all(axis=1) & (inl.sum(axis=1) < K + 1)
    if bad_s.any() or bad_r.any():
        # (they stay out of the result; their entries had bounded influence on the fit)
        S[bad_s], o[bad_s], R[bad_r] = np.nan, np.nan, np.nan
        res = _residuals(Z, R, S, o)
    inl = obs & np.isfinite(res) & (np.abs(res) <= thr_in)
    if not inl.any():
        raise DegenerateError("no inliers left after bundle adjustment")
    used = np.abs(res[inl])
    sig_final = float(np.sqrt(np.mean(used**2)))
    return Geometry(
        receivers=R,
        senders=S,
        offsets=o,
        receiver_dim=p,
        residuals=res,
        inliers=inl,
        metadata={
            "solver": "tdoa.calibrate",
            "minimal_problem": f"{mr}r/{ns}s" + (" (planar receivers)" if planar else ""),
            "ransac_iterations": rs.iterations,
            "ransac_solved": rs.solved,
            "ransac_threshold_m": thr,
            "inlier_threshold_m": thr_in,
            "sigma_m": noise,
            "huber_scale_m": huber_c,
            "sigma_estimated": not sigma,
            "rms_inlier_residual_m": sig_final,
            "inlier_fraction": float(inl.sum() / max(obs.sum(), 1)),
            "time_ransac_s": t_ransac,
            "time_s": time.perf_counter() - t0,
        },
    )
