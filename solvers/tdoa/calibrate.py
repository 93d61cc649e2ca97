"""Robust TDOA self-calibration of any m x n matrix with missing entries and outliers.

The TDOA model of the one robust estimator (:mod:`solvers.robust`), the system of the
stratified paper §3.3 made robust. Its minimal problems, preferred first:

- the linear offset solver with the TOA factorization / upgrade: ``K + 2`` senders and
  ``2K + 3`` receivers (9r/5s in 3-D, 7r/4s in 2-D and with the receivers in a plane, then
  drawn with up to :data:`SAMPLE_ROWS_PLANAR` receivers);
- the polynomial blocks of :mod:`solvers.tdoa._small` (7r/6s and 6r/8s in 3-D, 5r/6s in
  2-D), whose offsets are extended linearly to the other senders the block's receivers
  observe.

All of them are drawn wherever their complete blocks exist (a sparse 12 x 12 pattern with
no complete 9 x 5 block is solved by the 7r/6s and 6r/8s problems). Each column is centred
on the median of its observed entries before anything (an offset shift of a column
changes nothing; offsets up to 1e6 m give the same geometry) and the offsets are restored
at the end.
"""

from __future__ import annotations

import numpy as np

from .._input import check_entries
from ..errors import DegenerateError, InputError
from ..geometry import Geometry
from ..robust import Hypothesis, MinimalProblem, NodeModel, Options, robust_calibrate
from ._common import check_dim
from ._small import SMALL_SIZES, small_hypotheses
from .offsets_linear import min_size
from .upgrade import solve_tdoa

__all__ = ["TdoaModel", "calibrate"]

#: Receivers per sample with planar receivers (the 7r/4s solver is very noise sensitive;
#: more receivers give a least-squares hypothesis).
SAMPLE_ROWS_PLANAR = 9
#: Extension of a linear-solver hypothesis (senders from the block's receivers: offsets and
#: positions by linear least squares, then Gauss–Newton).
EXTEND_LINEAR = {"samples": 0, "rounds": 1, "iters": 3}
#: Extension of a polynomial-block hypothesis (few receivers: a single outlier among a
#: sender's entries would otherwise spoil it, hence per-node RANSAC samples).
EXTEND_SMALL = {"samples": 10, "rounds": 2, "iters": 3}
#: Prior of the polynomial problems relative to the linear one when both are drawn.
SMALL_PRIOR = 1.0


class TdoaModel(NodeModel):
    """``Z_ij = ||r_i - s_j|| + o_j`` (unknown emission offset per sender)."""

    name = "tdoa"
    tdoa = True

    def prepare(self, Z: np.ndarray) -> np.ndarray:
        """Centre each column on the median of its observed entries (shift invariance)."""
        with np.errstate(all="ignore"):
            obs = np.isfinite(Z)
            med = np.array(
                [np.median(Z[obs[:, j], j]) if obs[:, j].any() else 0.0 for j in range(Z.shape[1])]
            )
        self.shift = med
        return Z - med[None]

    def restore(self, h: Hypothesis) -> Hypothesis:
        """Offsets back on the caller's clock."""
        h = h.copy()
        h.o = h.o + self.shift
        return h

    def sender_subset(self, cols: np.ndarray) -> TdoaModel:
        """The model on the senders ``cols`` (with their column shifts)."""
        sub = super().sender_subset(cols)
        sub.shift = self.shift[cols]
        return sub

    def problems(self) -> list[MinimalProblem]:
        """The linear problem first, then the polynomial ones of :data:`SMALL_SIZES`."""
        K = self.K
        Koff = self.p if self.planar else K
        mr, ns = min_size(Koff)
        out = [
            MinimalProblem(
                f"{mr}r/{ns}s" + (" (planar receivers)" if self.planar else ""),
                mr,
                ns,
                sample_rows=SAMPLE_ROWS_PLANAR if self.planar else None,
                extend=EXTEND_LINEAR,
                kind="linear",
            )
        ]
        if not self.planar:
            for r, c in sorted({v for (k, _), v in SMALL_SIZES.items() if k == K}, reverse=True):
                out.append(
                    MinimalProblem(
                        f"{r}r/{c}s", r, c, SMALL_PRIOR, extend=EXTEND_SMALL, kind="small"
                    )
                )
        return out

    def solve(
        self, problem: MinimalProblem, rows: np.ndarray, cols: np.ndarray
    ) -> list[Hypothesis]:
        """Partial hypotheses of one complete block; [] when it is degenerate."""
        try:
            if problem.kind == "small":
                found = small_hypotheses(self.M, self.obs, rows, cols, self.K)
            else:
                B = self.M[np.ix_(rows, cols)]
                sols = solve_tdoa(B, self.K, receiver_dim=self.p, clamp_heights=True)
                found = [(rows, cols, s) for s in sols[:1]]
        except (DegenerateError, InputError, np.linalg.LinAlgError) as exc:
            self.last_error = str(exc)
            return []
        out = []
        for r, c, g in found:
            h = self.empty(problem.name)
            h.R[r], h.S[c], h.o[c] = g.receivers, g.senders, g.offsets
            out.append(h)
        return out


def _check_Z(Z: np.ndarray) -> np.ndarray:
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 2:
        raise InputError(f"Z must have shape (m, n), got an array of shape {Z.shape}")
    if np.isinf(Z).any():
        raise InputError("Z has infinite entries (use NaN for missing ones)")
    return Z


def calibrate(
    Z: np.ndarray,
    *,
    dim: int = 3,
    receiver_dim: int | None = None,
    sigma: float | None = None,
    threshold: float | None = None,
    max_iter: int = 200,
    confidence: float = 0.999,
    seed: int | np.random.Generator | None = 0,
    keep: int = 3,
    receiver_delays: bool = False,
    start: Geometry | None = None,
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
    receiver_dim : int, optional
        ``dim - 1`` when the receivers lie in a plane (microphones on a table): the minimal
        problem is then the planar one (7r/4s) and the receivers stay coplanar.
    sigma : float, optional
        Measurement noise standard deviation, metres. Sets the RANSAC threshold
        (``3 sigma``) and the final inlier test; when omitted the threshold starts at
        ``threshold`` (default 5 cm) and the noise is estimated robustly.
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
    receiver_delays : bool
        Estimate a constant delay per receiver, ``z_ij = ||r_i - s_j|| + d_i + o_j``
        (receiver 0 the reference, ``d_0 = 0``; :mod:`soundgeom.solvers.tdoa.delays`),
        jointly in every bundle adjustment; the result's ``receiver_delays_m`` and
        ``receiver_delays_std_m``. Determined when the senders surround the receivers.
    start : Geometry, optional
        A solution of ``Z`` (receivers, senders, offsets) to refine instead of sampling:
        only the robust bundle adjustment, the final fit and the classification run (how
        :func:`soundgeom.solvers.calibrate` refits its chosen model with receiver delays).

    Returns
    -------
    Geometry
        Receivers (m, dim), senders (n, dim), ``offsets`` (n,) on the caller's clock,
        ``residuals`` (Z minus model, NaN where missing), ``inliers`` (m, n), ``noise_m``,
        covariances (``receiver_cov``, ``sender_cov``, ``offset_std``), flags
        (``receiver_flags``, ``sender_flags``: e.g. "range undetermined, direction only")
        and ``metadata``. Nodes their inliers do not determine are NaN.

    Raises
    ------
    InputError
        Bad shape, too few receivers or senders, values too large.
    SolveError
        No complete minimal block of any problem (the message says what is missing);
        DegenerateError when no sample gave a solution.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> truth = Geometry(rng.uniform(-2, 2, (12, 3)), rng.uniform(-2, 2, (40, 3)),
    ...                  rng.uniform(-1, 1, 40))
    >>> Z = truth.tdoa() + 1e-3 * rng.normal(size=(12, 40))
    >>> Z[0, 0] += 1.0                                   # a gross outlier
    >>> g = calibrate(Z)
    >>> bool(g.inliers[0, 0]), int(g.inliers.sum())
    (False, 479)
    """
    K = check_dim(dim)
    Z = _check_Z(Z)
    m, n = Z.shape
    p = None
    if receiver_dim is not None and int(receiver_dim) < K:
        p = int(receiver_dim)
        if p != K - 1:
            raise InputError(f"receiver_dim={p} needs dim={p + 1}, got dim={K}")
    if receiver_delays:
        from .delays import DelayTdoaModel

        check_entries(Z, K, p, m - 1, tdoa=True, what="receiver delays",
                      nodes=f"{m} receivers with a delay each, {n} senders")  # fmt: skip
        model: TdoaModel = DelayTdoaModel(Z, K, p)
    else:
        model = TdoaModel(Z, K, p)
    if not any(pb.rows <= m and pb.cols <= n for pb in model.problems()):
        raise InputError(
            f"too few receivers or senders for robust TDOA calibration in {K}-D"
            + (f" with receivers in a {p}-D subspace" if p else "")
            + f": need at least {model.too_few()}; got {m} x {n}"
        )
    opt = Options(sigma, threshold, max_iter, confidence, seed, keep)
    if start is not None:
        if start.offsets is None or start.receivers.shape != (m, K) or start.n != n:
            raise InputError(
                f"start must be a TDOA geometry of {m} receivers and {n} senders in {K}-D"
            )
        h = model.empty("start")
        h.R, h.S = np.array(start.receivers, float), np.array(start.senders, float)
        h.o = np.array(start.offsets, float) - model.shift
        opt.start = h
    return robust_calibrate(model, opt, "tdoa.calibrate")
