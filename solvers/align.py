"""Alignment (Kabsch / Umeyama Procrustes) and error metrics against reference geometry.

Self-calibration recovers geometry only up to a gauge: translation, rotation and (TOA, TDOA)
mirroring, plus scale when the speed of sound is uncertain. Before an estimate is compared
with a reference, the gauge is removed here. When the receivers span a lower-dimensional
subspace (``Geometry.receiver_dim``), every sender can in addition be mirrored in that
subspace independently; :func:`compare` resolves that per-sender sign explicitly.

A reference may hold wrong rows (a coordinate in centimetres instead of metres, two
channels exchanged): :func:`robust_procrustes` fits the transform to the rows that agree
(the best minimal ``d``-point sample by the median error, through the generic
:func:`soundgeom.solvers.ransac.ransac`, refitted on its inliers) and names the others;
``compare(..., robust=True)`` leaves them out.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .geometry import Geometry

__all__ = [
    "Comparison",
    "RobustFit",
    "Similarity",
    "compare",
    "node_errors",
    "procrustes",
    "relative_errors",
    "rmse",
    "robust_procrustes",
]


@dataclass(frozen=True)
class Similarity:
    """The map ``x -> scale * rotation @ x + translation``.

    Attributes
    ----------
    rotation : ndarray, shape (d, d)
        Orthogonal; ``det = -1`` when a reflection was allowed and chosen.
    translation : ndarray, shape (d,)
        Metres.
    scale : float
        Unitless (1 for a rigid transform).
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float = 1.0

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Map points of shape (k, d) (or one point of shape (d,))."""
        x = np.asarray(x, dtype=float)
        return self.scale * x @ self.rotation.T + self.translation

    def apply_geometry(self, g: Geometry) -> Geometry:
        """Map every position (and offsets, covariances) of a :class:`Geometry`."""
        return g.transformed(self.rotation, self.translation, self.scale)

    @property
    def is_reflection(self) -> bool:
        """True when the rotation part has determinant -1."""
        return bool(np.linalg.det(self.rotation) < 0)


def _check_pair(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(source, dtype=float)
    Y = np.asarray(target, dtype=float)
    if X.ndim != 2 or X.shape != Y.shape:
        raise InputError(
            f"source and target must be point sets of the same shape (k, d), got "
            f"{X.shape} and {Y.shape}"
        )
    if X.shape[0] < 1:
        raise InputError("need at least one point to align")
    return X, Y


def procrustes(
    source: np.ndarray,
    target: np.ndarray,
    *,
    scale: bool = False,
    reflection: bool = False,
    weights: np.ndarray | None = None,
) -> Similarity:
    """Best rigid or similarity transform from ``source`` to ``target`` (Kabsch / Umeyama).

    Minimizes ``sum_k w_k ||T(source_k) - target_k||^2`` over rotations (and reflections if
    ``reflection``), translations and, if ``scale``, a positive scale factor.

    Parameters
    ----------
    source, target : ndarray, shape (k, d)
        Corresponding points, metres. Rows with a NaN in either set are ignored.
    scale : bool
        Also estimate a scale factor (similarity transform).
    reflection : bool
        Allow an improper orthogonal matrix (mirror). TOA and TDOA geometry is only defined
        up to mirroring, so comparisons with a reference usually allow it.
    weights : ndarray, shape (k,), optional
        Non-negative weights.

    Returns
    -------
    Similarity
        The transform; ``T.apply(source)`` is aligned to ``target``.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(5, 3))
    >>> Y = 2.0 * X[:, ::-1] + 1.0          # a mirrored, scaled, shifted copy
    >>> T = procrustes(X, Y, scale=True, reflection=True)
    >>> bool(np.allclose(T.apply(X), Y)), round(T.scale, 6)
    (True, 2.0)
    """
    X, Y = _check_pair(source, target)
    w = np.ones(len(X)) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (len(X),) or np.any(w < 0):
        raise InputError("weights must be non-negative with one entry per point")
    ok = np.isfinite(X).all(1) & np.isfinite(Y).all(1) & (w > 0)
    if not ok.any():
        raise InputError("no finite point pairs to align")
    X, Y, w = X[ok], Y[ok], w[ok] / w[ok].sum()
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    cov = (Yc * w[:, None]).T @ Xc
    U, sv, Vt = np.linalg.svd(cov)
    d = X.shape[1]
    corr = np.ones(d)
    if not reflection and np.linalg.det(U) * np.linalg.det(Vt) < 0:
        corr[-1] = -1.0
    R = (U * corr) @ Vt
    var_x = float(np.sum(w * np.einsum("ij,ij->i", Xc, Xc)))
    s = float(np.sum(sv * corr) / var_x) if scale and var_x > 0 else 1.0
    return Similarity(rotation=R, translation=my - s * R @ mx, scale=s)


@dataclass(frozen=True)
class RobustFit:
    """Outcome of :func:`robust_procrustes`.

    Attributes
    ----------
    transform : Similarity
        Fitted on the agreeing rows; maps ``source`` onto ``target``.
    inliers : ndarray of bool, shape (k,)
        Rows that agree with the transform (error below ``threshold``).
    errors : ndarray, shape (k,)
        ``||T(source_k) - target_k||`` for every row, metres (NaN where a row is not
        finite, inf where it overflows).
    threshold : float
        Metres: ``factor`` robust standard deviations of the agreeing rows' errors,
        clipped to ``[min_threshold, max_threshold]``.
    swapped : tuple of (int, int)
        Pairs of disagreeing rows that both agree once their targets are exchanged.
    """

    transform: Similarity
    inliers: np.ndarray
    errors: np.ndarray
    threshold: float
    swapped: tuple[tuple[int, int], ...] = ()

    @property
    def trusted(self) -> bool:
        """At least ``d`` (and 3) agreeing rows, and more agreeing than disagreeing."""
        finite = ~np.isnan(self.errors)
        n_in = int(self.inliers.sum())
        d = self.transform.rotation.shape[0]
        return n_in >= max(d, 3) and n_in > int(finite.sum()) - n_in


def _errors(T: Similarity, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        e = np.linalg.norm(T.apply(X) - Y, axis=1)
    e[~(np.isfinite(X).all(1) & np.isfinite(Y).all(1))] = np.nan
    return e


def _threshold(e: np.ndarray, mask: np.ndarray, lo: float, hi: float, factor: float) -> float:
    ok = mask & np.isfinite(e)
    if not ok.any():
        return float(lo)
    return float(np.clip(factor * 1.4826 * np.median(e[ok]), lo, hi))


def robust_procrustes(
    source: np.ndarray,
    target: np.ndarray,
    *,
    scale: bool = False,
    reflection: bool = False,
    min_threshold: float = 0.05,
    max_threshold: float = 0.5,
    factor: float = 5.0,
    seed: int | np.random.Generator | None = 0,
) -> RobustFit:
    """Rigid (or similarity) alignment that ignores the rows that disagree.

    Minimal samples of ``d`` rows (both the proper and, with ``reflection``, the mirrored
    fit) are scored by their median error (least median of squares: up to half the rows
    may be wrong) with :func:`soundgeom.solvers.ransac.ransac`; the best is refitted with
    :func:`procrustes` on its agreeing rows until they no longer change.

    Parameters
    ----------
    source, target : ndarray, shape (k, d)
        Corresponding points, metres; rows with a NaN in either are ignored.
    scale, reflection : bool
        As in :func:`procrustes`.
    min_threshold : float
        Metres: rows closer than this always agree.
    max_threshold : float
        Metres: rows farther than this never agree (however poor the fit is overall).
    factor : float
        A row disagrees when its error exceeds ``factor`` robust standard deviations
        (``1.4826 * median``) of the agreeing rows' errors (and ``min_threshold``).
    seed : int or Generator, optional
        Randomness of the sampling.

    Returns
    -------
    RobustFit

    Raises
    ------
    InputError
        Fewer than ``d + 1`` finite row pairs.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> X = rng.uniform(-1, 1, size=(8, 3))
    >>> Y = X + [1.0, 2.0, 3.0]
    >>> Y[2, 0] *= 100                                  # one row in centimetres
    >>> fit = robust_procrustes(X, Y)
    >>> T = fit.transform
    >>> np.flatnonzero(~fit.inliers).tolist(), bool(np.allclose(T.translation, [1, 2, 3]))
    ([2], True)
    """
    from .ransac import ransac

    X, Y = _check_pair(source, target)
    k, d = X.shape
    with np.errstate(over="ignore", invalid="ignore"):
        finite = np.isfinite(X).all(1) & np.isfinite(Y).all(1)
        finite &= np.isfinite(np.sum(Y**2, axis=1)) & np.isfinite(np.sum(X**2, axis=1))
    idx = np.flatnonzero(finite)
    if idx.size < d + 1:
        raise InputError(f"need at least {d + 1} finite point pairs for a robust alignment")
    flip = np.ones(d)
    flip[-1] = -1.0

    def fit(rows: np.ndarray) -> list[Similarity]:
        out = [procrustes(X[rows], Y[rows], scale=scale)]
        if reflection:
            T = procrustes(X[rows] * flip, Y[rows], scale=scale)
            out.append(Similarity(T.rotation * flip, T.translation, T.scale))
        return out

    def score(T: Similarity) -> tuple[float, np.ndarray]:
        e = _errors(T, X, Y)
        e_f = np.where(np.isfinite(e), e, np.inf)[idx]
        med = float(np.median(e_f))
        t = float(np.clip(factor * 1.4826 * med, min_threshold, max_threshold))
        inl = np.zeros(k, dtype=bool)
        inl[idx] = e_f < t
        return med, inl

    res = ransac(
        lambda rng: rng.choice(idx, d, replace=False),
        fit,
        score,
        sample_size=d,
        max_iter=500,
        min_iter=min(50, 4 * idx.size),
        seed=seed,
    )
    inl = res.inliers
    T = res.model
    for _ in range(5):
        if inl.sum() < d:
            break
        T = min(fit(np.flatnonzero(inl)), key=lambda S: score(S)[0])
        e = _errors(T, X, Y)
        t = _threshold(e, inl, min_threshold, max_threshold, factor)
        new = np.isfinite(e) & (e < t)
        if np.array_equal(new, inl):
            break
        inl = new
    e = _errors(T, X, Y)
    t = _threshold(e, inl, min_threshold, max_threshold, factor)
    inl = np.isfinite(e) & (e < t)
    e[~np.isnan(e) & ~finite] = np.inf  # a row that overflows (1e300) is as far as can be
    out = [int(i) for i in idx if not inl[i]]
    swapped = []
    for a, b in itertools.combinations(out, 2):
        ea = _errors(T, X[[a]], Y[[b]])[0]
        eb = _errors(T, X[[b]], Y[[a]])[0]
        if ea < t and eb < t:
            swapped.append((a, b))
    return RobustFit(T, inl, e, t, tuple(swapped))


def node_errors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance between corresponding points, shape (k,), metres."""
    A, B = _check_pair(a, b)
    return np.linalg.norm(A - B, axis=1)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square point error ``sqrt(mean_k ||a_k - b_k||^2)``, metres."""
    e = node_errors(a, b)
    return float(np.sqrt(np.mean(e**2)))


def relative_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-point relative error ``||x_k - x_k,gt|| / ||x_k,gt||``, shape (k,), unitless."""
    T = np.asarray(truth, dtype=float)
    return node_errors(estimate, T) / np.linalg.norm(T, axis=1)


@dataclass
class Comparison:
    """An estimate compared with a reference after removing the gauge.

    Attributes
    ----------
    rmse : float
        RMS error over all receivers and senders, metres (in the target frame).
    receiver_rmse, sender_rmse : float
        The same over receivers / senders only, metres.
    receiver_errors : ndarray, shape (m,)
        Per-receiver error, metres.
    sender_errors : ndarray, shape (n,)
        Per-sender error, metres.
    transform : Similarity
        Maps the source (see ``direction``) into the target frame.
    sender_signs : ndarray, shape (n,)
        +1, or -1 where the estimate's sender was mirrored in the receiver subspace.
    estimate, reference : Geometry
        Both geometries expressed in the target frame, with the mirror signs applied.
    receiver_outliers, sender_outliers : ndarray of bool, shape (m,) / (n,), optional
        With ``robust=True``: reference rows that disagree and were left out of the fit
        (their errors are still given; the RMS values are over the agreeing rows only).
    swapped : tuple of (str, int, int)
        Pairs of disagreeing rows of one kind (``"receiver"`` or ``"sender"``, two
        indices) that agree once exchanged: two channels or reference rows swapped.
    threshold : float or None
        Metres: the disagreement threshold of the robust fit.
    trusted : bool
        False when the robust fit found fewer than 3 agreeing rows or more disagreeing
        than agreeing ones: the reference cannot be trusted (see :class:`RobustFit`).
    """

    rmse: float
    receiver_rmse: float
    sender_rmse: float
    receiver_errors: np.ndarray
    sender_errors: np.ndarray
    transform: Similarity
    sender_signs: np.ndarray
    estimate: Geometry
    reference: Geometry
    receiver_outliers: np.ndarray | None = None
    sender_outliers: np.ndarray | None = None
    swapped: tuple[tuple[str, int, int], ...] = ()
    threshold: float | None = None
    trusted: bool = True


def _mirror(senders: np.ndarray, signs: np.ndarray, p: int) -> np.ndarray:
    out = senders.copy()
    out[:, p:] *= signs[:, None]
    return out


def compare(
    estimate: Geometry,
    reference: Geometry,
    *,
    scale: bool = False,
    reflection: bool = True,
    direction: str = "estimate_to_reference",
    mirror_senders: bool | None = None,
    robust: bool = False,
    min_threshold: float = 0.05,
    max_threshold: float = 0.5,
    seed: int | np.random.Generator | None = 0,
) -> Comparison:
    """Align an estimate with a reference geometry and measure the errors.

    Parameters
    ----------
    estimate : Geometry
        The solution, shape (m, d) receivers and (n, d) senders.
    reference : Geometry
        Reference positions for the same nodes, same shapes. NaN rows are ignored in the fit
        and give NaN errors.
    scale : bool
        Similarity (True) or rigid (False) alignment. Use a similarity when the reference is
        only known up to scale (computer-vision reconstructions).
    reflection : bool
        Allow a global mirror.
    direction : {"estimate_to_reference", "reference_to_estimate"}
        Which geometry is moved. The errors are measured in the target frame (this matters
        only with ``scale=True``). The TOA paper aligns the reference to the solution.
    mirror_senders : bool, optional
        Resolve the per-sender mirror ambiguity in the receiver subspace. Defaults to True
        when ``estimate.receiver_dim == d - 1``.
    robust : bool
        Leave out the reference rows that disagree (:func:`robust_procrustes`: on the
        receivers when the senders' mirror images are resolved separately, else on all
        rows); they are reported in ``receiver_outliers`` / ``sender_outliers`` and
        ``swapped``.
    min_threshold, max_threshold : float
        Metres: with ``robust``, rows closer than ``min_threshold`` always agree, rows
        farther than ``max_threshold`` never do.
    seed : int or Generator, optional
        Randomness of the robust fit.

    Returns
    -------
    Comparison

    Examples
    --------
    >>> import numpy as np
    >>> from soundgeom.solvers import Geometry
    >>> r = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    >>> s = np.array([[0.2, 0.3, 1.0], [0.5, 0.1, -0.7]])
    >>> est = Geometry(r, s * [1, 1, -1], receiver_dim=2)   # both senders mirrored
    >>> round(compare(est, Geometry(r, s)).rmse, 12)
    0.0
    """
    if direction not in ("estimate_to_reference", "reference_to_estimate"):
        raise InputError(f"unknown direction {direction!r}")
    if (estimate.m, estimate.n, estimate.dim) != (reference.m, reference.n, reference.dim):
        raise InputError(
            f"estimate has {estimate.m} receivers and {estimate.n} senders in "
            f"{estimate.dim}-D but the reference has {reference.m} and {reference.n} in "
            f"{reference.dim}-D"
        )
    d, m, n = estimate.dim, estimate.m, estimate.n
    p = estimate.receiver_dim
    if mirror_senders is None:
        mirror_senders = p is not None and p == d - 1
    if mirror_senders and (p is None or p >= d):
        raise InputError("mirror_senders needs an estimate with receiver_dim < dim")
    est_r, est_s = estimate.receivers, estimate.senders
    full_reference = reference
    out_r = out_s = None
    swapped: list[tuple[str, int, int]] = []
    threshold = None
    trusted = True
    if robust:
        out_r, out_s, swapped, threshold, trusted = _robust_rows(
            estimate, reference, mirror_senders, p, scale, reflection,
            (min_threshold, max_threshold), seed,
        )  # fmt: skip
        if trusted:
            reference = reference.copy()
            reference.receivers = np.where(out_r[:, None], np.nan, reference.receivers)
            reference.senders = np.where(out_s[:, None], np.nan, reference.senders)
    ref_pts = reference.points
    to_ref = direction == "estimate_to_reference"

    def fit(signs: np.ndarray) -> tuple[Similarity, np.ndarray, float]:
        e_pts = np.vstack([est_r, _mirror(est_s, signs, p) if mirror_senders else est_s])
        src, dst = (e_pts, ref_pts) if to_ref else (ref_pts, e_pts)
        T = procrustes(src, dst, scale=scale, reflection=reflection)
        res = T.apply(src) - dst
        return T, res, float(np.nansum(res**2))

    def best_signs(T: Similarity) -> np.ndarray:
        # the better mirror image of every sender, with the transform held fixed
        cost = []
        for sign in (1.0, -1.0):
            e_s = _mirror(est_s, np.full(n, sign), p)
            if to_ref:
                r_ = T.apply(e_s) - reference.senders
            else:
                r_ = T.apply(reference.senders) - e_s
            cost.append(np.nansum(r_**2, axis=1))
        return np.where(cost[0] <= cost[1], 1.0, -1.0)

    signs = np.ones(n)
    if mirror_senders and n > 0:
        if n <= 6:  # small: exhaustive over all 2^n mirror patterns
            starts = [np.array(s, dtype=float) for s in itertools.product([1, -1], repeat=n)]
            iterate = False
        else:  # large: alternate transform fit and per-sender signs from two starts
            starts = [np.ones(n)]
            if m >= 2:
                src, dst = (est_r, reference.receivers)
                T_r = procrustes(
                    *((src, dst) if to_ref else (dst, src)), scale=scale, reflection=reflection
                )
                starts.append(best_signs(T_r))
            iterate = True
        best = None
        for sg in starts:
            T, _, cost = fit(sg)
            for _ in range(50 if iterate else 0):
                new = best_signs(T)
                if np.array_equal(new, sg):
                    break
                sg = new
                T, _, cost = fit(sg)
            if best is None or cost < best[0]:
                best = (cost, sg)
        signs = best[1]
    T, res, _ = fit(signs)
    err = np.linalg.norm(res, axis=1)
    est_m = estimate.copy()
    if mirror_senders:
        est_m.senders = _mirror(est_s, signs, p)
    reference = full_reference
    if to_ref:
        est_out, ref_out = T.apply_geometry(est_m), reference.copy()
    else:
        est_out, ref_out = est_m, T.apply_geometry(reference)
    used = np.isfinite(err)
    if robust:  # the errors of the rows left out, measured with the agreeing rows' fit
        e_pts = est_m.points
        with np.errstate(over="ignore", invalid="ignore"):
            d_all = (T.apply(e_pts) - reference.points) if to_ref else (
                T.apply(reference.points) - e_pts)  # fmt: skip
            err = np.linalg.norm(d_all, axis=1)
    rms = lambda e: (float(np.sqrt(np.nanmean(e**2)))  # noqa: E731
                     if np.isfinite(e).any() else float("nan"))  # fmt: skip
    e_used = np.where(used, err, np.nan)
    return Comparison(
        rmse=rms(e_used),
        receiver_rmse=rms(e_used[:m]),
        sender_rmse=rms(e_used[m:]),
        receiver_errors=err[:m],
        sender_errors=err[m:],
        transform=T,
        sender_signs=signs,
        estimate=est_out,
        reference=ref_out,
        receiver_outliers=out_r,
        sender_outliers=out_s,
        swapped=tuple(swapped),
        threshold=threshold,
        trusted=trusted,
    )


def _robust_rows(estimate, reference, mirror_senders, p, scale, reflection, limits, seed):
    """Reference rows that disagree: (receiver mask, sender mask, swaps, threshold, trusted)."""
    m, n = estimate.m, estimate.n
    est_r, est_s = estimate.receivers, estimate.senders
    nr = int((np.isfinite(est_r).all(1) & np.isfinite(reference.receivers).all(1)).sum())
    on_receivers = mirror_senders and nr >= estimate.dim + 1
    if on_receivers:  # senders' mirror images are free: fit on the receivers
        fit = robust_procrustes(est_r, reference.receivers, scale=scale, reflection=reflection,
                                min_threshold=limits[0], max_threshold=limits[1],
                                seed=seed)  # fmt: skip
        T, t = fit.transform, fit.threshold
        e_s = np.full(n, np.nan)
        for sign in (1.0, -1.0):
            e_s = np.fmin(e_s, _errors(T, _mirror(est_s, np.full(n, sign), p), reference.senders))
        out_r = ~np.isnan(fit.errors) & ~fit.inliers
        out_s = ~np.isnan(e_s) & ~(e_s < t)
        swaps = [("receiver", a, b) for a, b in fit.swapped]
        trusted = fit.trusted
    else:
        fit = robust_procrustes(np.vstack([est_r, est_s]), reference.points, scale=scale,
                                reflection=reflection, min_threshold=limits[0],
                                max_threshold=limits[1], seed=seed)  # fmt: skip
        bad = ~np.isnan(fit.errors) & ~fit.inliers
        out_r, out_s, t = bad[:m], bad[m:], fit.threshold
        swaps = [("receiver" if a < m else "sender", a if a < m else a - m, b if b < m else b - m)
                 for a, b in fit.swapped if (a < m) == (b < m)]  # fmt: skip
        trusted = fit.trusted
    return out_r, out_s, swaps, t, trusted
