"""Alignment (Kabsch / Umeyama Procrustes) and error metrics against reference geometry.

Self-calibration recovers geometry only up to a gauge: translation, rotation and (TOA, TDOA)
mirroring, plus scale when the speed of sound is uncertain. Before an estimate is compared
with a reference, the gauge is removed here. When the receivers span a lower-dimensional
subspace (``Geometry.receiver_dim``), every sender can in addition be mirrored in that
subspace independently; :func:`compare` resolves that per-sender sign explicitly.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .geometry import Geometry

__all__ = [
    "Comparison",
    "Similarity",
    "compare",
    "node_errors",
    "procrustes",
    "relative_errors",
    "rmse",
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
    if to_ref:
        est_out, ref_out = T.apply_geometry(est_m), reference.copy()
    else:
        est_out, ref_out = est_m, T.apply_geometry(reference)
    rms = lambda e: float(np.sqrt(np.nanmean(e**2))) if e.size else float("nan")  # noqa: E731
    return Comparison(
        rmse=rms(err),
        receiver_rmse=rms(err[:m]),
        sender_rmse=rms(err[m:]),
        receiver_errors=err[:m],
        sender_errors=err[m:],
        transform=T,
        sender_signs=signs,
        estimate=est_out,
        reference=ref_out,
    )
