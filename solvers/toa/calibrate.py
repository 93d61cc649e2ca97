"""Robust TOA self-calibration of any m x n distance matrix with missing entries and outliers.

The TOA model of the one robust estimator (:mod:`solvers.robust`): its minimal problems are
the linear factorization (10r/4s or 4r/10s in 3-D, 6r/3s or 3r/6s in 2-D), its
one-unknown companion case (9r/5s, 5r/9s) and, with ``receiver_dim=p``, the
dimension-difference solver (6r/3s for receivers in a plane, 3r/2s on a line). The
estimator samples the complete blocks of the pattern, extends, refines and classifies.
"""

from __future__ import annotations

import numpy as np

from .._input import check_entries
from ..errors import DegenerateError, InputError
from ..geometry import Geometry
from ..robust import Hypothesis, MinimalProblem, NodeModel, Options, robust_calibrate
from .factorization import n_unknowns, solve_factorization
from .lower_dim import min_receivers, solve_lower_dim

__all__ = ["ToaModel", "calibrate"]

#: Extension of a TOA hypothesis: per-node RANSAC samples, robust rounds, Gauss–Newton steps.
EXTEND = {"samples": 30, "rounds": 2, "iters": 5}


class ToaModel(NodeModel):
    """``D_ij = ||r_i - s_j||`` (known emission times)."""

    name = "toa"
    tdoa = False

    def problems(self) -> list[MinimalProblem]:
        """Minimal problems for the shape: the receivers' role first, then the swapped one."""
        K = self.K
        if self.planar:
            p = self.p
            return [
                MinimalProblem(
                    f"{min_receivers(p)}r/{p + 1}s (receivers in {p}-D)",
                    min_receivers(p),
                    p + 1,
                    extend=EXTEND,
                    kind="lower_dim",
                )
            ]
        N = n_unknowns(K)
        shapes = [(N + 1, K + 1), (K + 1, N + 1), (N, K + 2), (K + 2, N)]
        m, n = self.m, self.n
        # prefer the shapes the matrix can hold in the role it has most of
        fits = [s for s in shapes if s[0] <= m and s[1] <= n]
        rest = [s for s in shapes if s not in fits]
        return [
            MinimalProblem(f"{r}r/{c}s", r, c, extend=EXTEND, kind="factorization")
            for r, c in fits + rest
        ]

    def solve(
        self, problem: MinimalProblem, rows: np.ndarray, cols: np.ndarray
    ) -> list[Hypothesis]:
        """Solve the complete block (first solution); [] when it is degenerate."""
        B = self.M[np.ix_(rows, cols)]
        try:
            if problem.kind == "lower_dim":
                sols = solve_lower_dim(B, self.p, clamp_heights=True)
            else:
                sols = solve_factorization(B, self.K)
        except (DegenerateError, InputError, np.linalg.LinAlgError) as exc:
            self.last_error = str(exc)
            return []
        out = []
        for s in sols[:1]:
            h = self.empty(problem.name)
            h.R[rows], h.S[cols] = s.receivers, s.senders
            out.append(h)
        return out


def calibrate(
    D: np.ndarray,
    *,
    dim: int = 3,
    receiver_dim: int | None = None,
    sigma: float | None = None,
    threshold: float | None = None,
    max_iter: int = 200,
    confidence: float = 0.999,
    seed: int | np.random.Generator | None = 0,
    keep: int = 3,
    latency: bool = False,
    receiver_delays: bool = False,
    start: Geometry | None = None,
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
        inlier test); estimated robustly when omitted.
    threshold : float, optional
        RANSAC inlier threshold in metres (default ``3 sigma`` or 5 cm).
    max_iter, confidence : int, float
        RANSAC limits.
    seed : int or Generator, optional
        Randomness (reproducible by default).
    keep : int
        Number of best RANSAC hypotheses that are bundle-adjusted (lowest robust cost wins).
    latency : bool
        Estimate one delay common to every entry, ``D_ij = ||r_i - s_j|| + l``
        (:mod:`soundgeom.solvers.toa.latency`: started by a 1-D search, refined jointly in
        every bundle adjustment); the result's ``latency_m`` and ``latency_std_m``.
    receiver_delays : bool
        Estimate one delay per receiver instead, ``D_ij = ||r_i - s_j|| + d_i``
        (:class:`soundgeom.solvers.toa.latency.DelayToaModel`, started from the common
        latency); the result's ``receiver_delays_m`` and ``receiver_delays_std_m``.
    start : Geometry, optional
        A solution of ``D`` (with no latency) to refine instead of sampling: only the
        robust bundle adjustment, the final fit and the classification run (the latency
        or every delay starts at the start's ``latency_m``, else 0; how
        :func:`soundgeom.solvers.calibrate` refits its chosen model with receiver delays).

    Returns
    -------
    Geometry
        Receivers (m, dim), senders (n, dim), ``residuals`` (D minus model, NaN where
        missing), ``inliers`` (m, n), ``receiver_dim``, ``noise_m``, ``receiver_cov``,
        ``sender_cov``, ``receiver_flags``, ``sender_flags`` and ``metadata``. Nodes their
        inliers do not determine are NaN, with the reason in their flag.

    Raises
    ------
    InputError
        Bad shape or arguments, too few receivers or senders, values too large.
    SolveError
        No complete minimal block (the message says what is missing); DegenerateError
        when no sample gave a solution.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> truth = Geometry(rng.uniform(0, 4, (10, 3)), rng.uniform(0, 4, (20, 3)))
    >>> D = truth.distances() + 1e-3 * rng.normal(size=(10, 20))
    >>> D[2, 3] += 0.5                                        # a gross outlier
    >>> g = calibrate(D)
    >>> bool(g.inliers[2, 3]), bool(g.inliers.mean() > 0.98)
    (False, True)
    """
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
    p = None
    if receiver_dim is not None and int(receiver_dim) < K:
        p = int(receiver_dim)
        if p != K - 1:
            raise InputError(f"receiver_dim={p} needs dim={p + 1}, got dim={K}")
    if latency or receiver_delays:
        from .latency import DelayToaModel, LatencyToaModel, latency_start

        m, n = D.shape
        what = "receiver delays" if receiver_delays else "a latency"
        check_entries(D, K, p, m if receiver_delays else 1, tdoa=False, what=what,
                      nodes=f"{m} receivers, {n} senders and {what}",
                      hint="; add receivers or senders, or give the latency")  # fmt: skip
        cls = DelayToaModel if receiver_delays else LatencyToaModel
        # a warm start brings its latency: no 1-D search
        if start is not None:
            l0 = float(start.latency_m or 0.0)
        else:
            l0 = latency_start(D, dim=K, receiver_dim=p)
        model: ToaModel = cls(D, K, p, l0)
    else:
        model = ToaModel(D, K, p)
    m, n = D.shape
    if not any(pb.rows <= m and pb.cols <= n for pb in model.problems()):
        where = f" with receivers in a {p}-D subspace" if p else f" in {K}-D"
        raise InputError(
            f"too few receivers or senders for robust TOA calibration{where}: need "
            f"{model.too_few()}; got {m} x {n}"
        )
    opt = Options(sigma, threshold, max_iter, confidence, seed, keep)
    if start is not None:
        if start.receivers.shape != (m, K) or start.n != n:
            raise InputError(f"start must be a geometry of {m} receivers and {n} senders in {K}-D")
        h = model.empty("start")
        h.R, h.S = np.array(start.receivers, float), np.array(start.senders, float)
        if h.u is not None:  # the start's latency (or none) for the latency or every delay
            h.u = np.zeros_like(h.u)
            h.u[1:] = start.latency_m or 0.0
        opt.start = h
    return robust_calibrate(model, opt, "toa.calibrate")
