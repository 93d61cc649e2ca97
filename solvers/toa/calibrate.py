"""Robust TOA self-calibration of any m x n distance matrix with missing entries and outliers.

The TOA counterpart of :func:`solvers.tdoa.calibrate`:

1. **RANSAC** (:func:`solvers.ransac.ransac`, with local optimization) over minimal
   complete sub-blocks — the linear factorization solver (10r/4s or 4r/10s in 3D, 6r/3s in
   2D), its one-unknown companion case (9r/5s), or with ``receiver_dim=p`` the
   dimension-difference solver (6r/3s for receivers in a plane);
2. **extension** to all senders and receivers by robust trilateration;
3. **bundle adjustment** with a soft-L1 and then a Huber loss, re-placing nodes left in a
   wrong branch, and the inliers classified with a robust noise estimate.
"""

from __future__ import annotations

import time

import numpy as np

from .._noise import free_parameters, robust_sigma
from ..errors import DegenerateError, InputError
from ..geometry import Geometry
from ..ransac import ransac
from ..refine.schur import refine_nodes
from ..tdoa._extend import locate
from .factorization import n_unknowns, solve_factorization
from .lower_dim import min_receivers, solve_lower_dim

__all__ = ["calibrate"]

#: Default RANSAC threshold (metres) when neither ``sigma`` nor ``threshold`` is given.
DEFAULT_THRESHOLD = 0.05
#: Final inliers: |residual| <= INLIER_K * sigma.
INLIER_K = 4.0
#: Huber scale of the final bundle adjustment, in units of sigma.
HUBER_K = 4.0
#: A node with fewer inliers than this fraction of its entries is placed again.
WEAK_FRACTION = 0.75
#: Noise estimates are floored at this fraction of the largest distance (exact data).
SIGMA_FLOOR = 1e-10


def _residuals(D: np.ndarray, R: np.ndarray, S: np.ndarray) -> np.ndarray:
    return D - np.linalg.norm(R[:, None] - S[None], axis=2)


def _sigma(res: np.ndarray, D: np.ndarray, n_params: int = 0) -> float:
    """:func:`solvers._noise.robust_sigma` with this module's floor."""
    return robust_sigma(res, D, n_params, SIGMA_FLOOR)


def _bundle(D, R, S, mask, p, loss, f_scale, max_iter=100):
    """Robust bundle adjustment (:func:`solvers.refine.schur.refine_nodes`; NaN nodes stay out)."""
    fit = refine_nodes(
        D, R, S, None, mask, receiver_dim=p, loss=loss, f_scale=f_scale, max_iter=max_iter
    )
    return fit.receivers, fit.senders


def _place(D, obs, R, S, thr, planar, rng, which=None):
    """Robustly place senders from receivers and receivers from senders (``which`` masks)."""
    R, S = R.copy(), S.copy()
    ws, wr = which if which is not None else (np.ones(len(S), bool), np.ones(len(R), bool))
    vr = np.isfinite(R).all(axis=1)
    if ws.any() and vr.any():
        X, _ = locate(
            R[vr],
            D[vr][:, ws].T,
            obs[vr][:, ws].T,
            plane=planar,
            threshold=thr,
            samples=30,
            seed=rng,
        )
        ok = np.isfinite(X).all(axis=1)
        idx = np.nonzero(ws)[0]
        S[idx[ok]] = X[ok]
    vs = np.isfinite(S).all(axis=1)
    if wr.any() and vs.any():
        Y, _ = locate(
            S[vs],
            D[wr][:, vs],
            obs[wr][:, vs],
            target_in_plane=planar,
            threshold=thr,
            samples=30,
            seed=rng,
        )
        ok = np.isfinite(Y).all(axis=1)
        idx = np.nonzero(wr)[0]
        R[idx[ok]] = Y[ok]
    return R, S


def calibrate(
    D: np.ndarray,
    dim: int = 3,
    receiver_dim: int | None = None,
    *,
    sigma: float | None = None,
    threshold: float | None = None,
    max_iter: int = 200,
    confidence: float = 0.999,
    seed: int | np.random.Generator | None = 0,
    keep: int = 3,
) -> Geometry:
    """Robust TOA self-calibration: RANSAC over minimal solvers, extension, bundle adjustment.

    Parameters
    ----------
    D : ndarray, shape (m, n)
        Distances ``||r_i - s_j||`` in metres (time of flight times the speed of sound),
        rows = receivers, NaN where missing; may contain gross outliers.
    dim : int
        Dimension of the senders (3: room, 2: plane).
    receiver_dim : int, optional
        ``dim - 1`` when the receivers lie in a plane (3D) or on a line (2D): the
        dimension-difference solver is used and the receivers stay in that subspace
        (senders are then known up to a mirror in it, each at height >= 0).
    sigma : float, optional
        Noise standard deviation in metres (RANSAC threshold ``3 sigma``, Huber scale and
        inlier test); estimated robustly (MAD) when omitted.
    threshold : float, optional
        RANSAC inlier threshold in metres (default ``3 sigma`` or 5 cm).
    max_iter, confidence : int, float
        RANSAC limits.
    seed : int or Generator, optional
        Randomness (reproducible by default).
    keep : int
        Number of best RANSAC hypotheses that are bundle-adjusted (lowest robust cost wins).

    Returns
    -------
    Geometry
        Receivers (m, dim), senders (n, dim), ``residuals`` (D minus model, NaN where
        missing), ``inliers`` (m, n), ``receiver_dim``, ``metadata``. Nodes that no inliers
        determine are NaN.

    Raises
    ------
    InputError
        Bad shape or arguments, too few receivers or senders, no complete minimal block.
    DegenerateError
        No sample gave a solution.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> truth = Geometry(rng.uniform(0, 4, (10, 3)), rng.uniform(0, 4, (20, 3)))
    >>> D = truth.distances() + 1e-3 * rng.normal(size=(10, 20))
    >>> D[2, 3] += 0.5                                        # a gross outlier
    >>> g = calibrate(D, 3)
    >>> bool(g.inliers[2, 3]), bool(g.inliers.mean() > 0.98)
    (False, True)
    """
    t0 = time.perf_counter()
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
        raise InputError(f"dim must be an integer >= 1, got {dim!r}")
    K = int(dim)
    D = np.asarray(D, dtype=float)
    if D.ndim != 2:
        raise InputError(f"D must have shape (m, n), got an array of shape {D.shape}")
    if np.isinf(D).any():
        raise InputError("D has infinite entries (use NaN for missing ones)")
    if (D < 0).any():
        raise InputError("D has negative distances")
    if sigma is not None and (not np.isfinite(sigma) or sigma <= 0):
        raise InputError(f"sigma must be a positive number of metres, got {sigma!r}")
    m, n = D.shape
    p = None
    if receiver_dim is not None and int(receiver_dim) < K:
        p = int(receiver_dim)
        if p != K - 1:
            raise InputError(f"receiver_dim={p} needs dim={p + 1}, got dim={K}")
    planar = p is not None
    N = n_unknowns(K)
    if planar:
        mr, ns = min_receivers(p), p + 1
    elif m >= N + 1 and n >= K + 1:
        mr, ns = N + 1, K + 1
    elif n >= N + 1 and m >= K + 1:
        mr, ns = K + 1, N + 1
    elif m >= N and n >= K + 2:
        mr, ns = N, K + 2
    elif n >= N and m >= K + 2:
        mr, ns = K + 2, N
    else:
        raise InputError(
            f"too few receivers or senders for robust TOA calibration in {K}-D: need "
            f"{N + 1} x {K + 1} (or {N} x {K + 2}) in either role, got {m} x {n}"
        )
    if m < mr or n < ns:
        raise InputError(
            f"too few receivers or senders for TOA with receivers in a {p}-D subspace: need "
            f"{mr} receivers and {ns} senders, got {m} x {n}"
        )
    thr = float(threshold) if threshold is not None else (3 * sigma if sigma else DEFAULT_THRESHOLD)
    obs = np.isfinite(D)
    cols_ok = np.nonzero(obs.sum(axis=0) >= mr)[0]
    if len(cols_ok) < ns:
        raise InputError(
            f"no complete minimal sub-block: fewer than {ns} senders are observed by at least "
            f"{mr} receivers"
        )
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    def sample(g: np.random.Generator):
        cols = g.choice(cols_ok, ns, replace=False)
        rows = np.nonzero(obs[:, cols].all(axis=1))[0]
        if len(rows) < mr:
            return None
        return np.sort(g.choice(rows, mr, replace=False)), np.sort(cols)

    last_error: list[str] = []

    def solve(smp):
        rows, cols = smp
        B = D[np.ix_(rows, cols)]
        try:
            if planar:
                sols = solve_lower_dim(B, p, clamp_heights=True)
            else:
                sols = solve_factorization(B, K)
        except DegenerateError as exc:
            last_error[:] = [str(exc)]
            raise
        out = []
        for s in sols[:1]:
            R = np.full((m, K), np.nan)
            S = np.full((n, K), np.nan)
            R[rows], S[cols] = s.receivers, s.senders
            ws = np.ones(n, bool)
            ws[cols] = False
            wr = ~np.isin(np.arange(m), rows)
            out.append(_place(D, obs, R, S, thr, planar, rng, which=(ws, wr)))
        return out

    def score(model):
        R, S = model
        res = np.abs(_residuals(D, R, S))
        inl = obs & (res <= thr)
        return float(np.sum(np.where(inl, res**2, thr**2)[obs])), inl

    def local(model):
        R, S = model
        res = np.abs(_residuals(D, R, S))
        return _bundle(D, R, S, obs & (res <= 3 * thr), p, "soft_l1", thr / 3, 10)

    try:
        rs = ransac(
            sample,
            solve,
            score,
            sample_size=mr * ns,
            max_iter=max_iter,
            confidence=confidence,
            seed=rng,
            keep=keep,
            local=local,
        )
    except DegenerateError as exc:
        cause = f"; the last sub-block failed with: {last_error[0]}" if last_error else ""
        raise DegenerateError(f"{exc}{cause}") from exc
    t_ransac = time.perf_counter() - t0
    best = None
    for model in [rs.model] + [c[1] for c in rs.runners_up]:
        R, S = _place(D, obs, *model, thr, planar, rng)
        R, S = _bundle(D, R, S, obs, p, "soft_l1", thr / 3)
        noise = float(sigma) if sigma else _sigma(_residuals(D, R, S), D)
        thr_in = INLIER_K * noise if threshold is None or not sigma else float(threshold)
        inl = obs & (np.abs(_residuals(D, R, S)) <= thr_in)
        weak_s = inl.sum(axis=0) < np.maximum(K + 1, WEAK_FRACTION * obs.sum(axis=0))
        weak_r = inl.sum(axis=1) < np.maximum(K + 1, WEAK_FRACTION * obs.sum(axis=1))
        if weak_s.any() or weak_r.any():
            R2, S2 = _place(D, obs, R, S, thr_in, planar, rng, which=(weak_s, weak_r))
            n_old = (obs & (np.abs(_residuals(D, R, S)) <= thr_in)).sum()
            if (obs & (np.abs(_residuals(D, R2, S2)) <= thr_in)).sum() > n_old:
                R, S = R2, S2
        c = HUBER_K * noise
        R, S = _bundle(D, R, S, obs, p, "huber", c)
        a = np.abs(_residuals(D, R, S))
        fin = np.isfinite(a)
        cost = float(np.sum(np.where(a[fin] <= c, a[fin] ** 2, 2 * c * a[fin] - c**2)))
        cost += 9 * c**2 * float(np.sum(obs & ~fin))
        if best is None or cost < best[0]:
            best = (cost, R, S, noise, thr_in)
    _, R, S, noise, thr_in = best
    res = _residuals(D, R, S)
    if not sigma:  # the final classification counts the fit's parameters
        noise = _sigma(res, D, free_parameters(R, S, None, K, p))
        thr_in = INLIER_K * noise
    inl = obs & np.isfinite(res) & (np.abs(res) <= thr_in)
    bad_s = np.isfinite(S).all(axis=1) & (inl.sum(axis=0) < K + 1)
    bad_r = np.isfinite(R).all(axis=1) & (inl.sum(axis=1) < K + 1)
    if bad_s.any() or bad_r.any():
        S[bad_s], R[bad_r] = np.nan, np.nan
        res = _residuals(D, R, S)
        inl = obs & np.isfinite(res) & (np.abs(res) <= thr_in)
    if not inl.any():
        raise DegenerateError("no inliers left after bundle adjustment")
    if planar:
        R[:, -1] = 0.0
    return Geometry(
        receivers=R,
        senders=S,
        receiver_dim=p,
        residuals=res,
        inliers=inl,
        metadata={
            "solver": "toa.calibrate",
            "minimal_problem": f"{mr}r/{ns}s" + (f" (receivers in {p}-D)" if planar else ""),
            "ransac_iterations": rs.iterations,
            "ransac_solved": rs.solved,
            "ransac_threshold_m": thr,
            "inlier_threshold_m": thr_in,
            "sigma_m": noise,
            "sigma_estimated": not sigma,
            "rms_inlier_residual_m": float(np.sqrt(np.mean(res[inl] ** 2))),
            "inlier_fraction": float(inl.sum() / max(obs.sum(), 1)),
            "time_ransac_s": t_ransac,
            "time_s": time.perf_counter() - t0,
        },
    )
