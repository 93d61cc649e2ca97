"""Generic RANSAC (MSAC scoring) with minimal solvers as plug-ins.

Robust estimation lives apart from the solvers: a problem supplies three callables —
draw a minimal sample, solve it (any number of candidate models, possibly none), and score
a model on all the data — and :func:`ransac` keeps the best-scoring model. The number of
iterations adapts to the best inlier ratio seen so far (Fischler and Bolles).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

from .errors import DegenerateError, InputError

__all__ = ["RansacResult", "iterations_needed", "ransac"]

S = TypeVar("S")
M = TypeVar("M")


@dataclass
class RansacResult(Generic[M]):
    """Outcome of :func:`ransac`.

    Attributes
    ----------
    model : object
        The best model (as returned by the solver).
    inliers : ndarray of bool
        Inlier mask returned by the scorer for that model.
    cost : float
        Its MSAC cost (lower is better).
    iterations : int
        Samples drawn.
    solved : int
        Samples for which the solver returned at least one model.
    runners_up : list of (cost, model, inliers)
        The next best models, best first (at most ``keep - 1`` of them).
    """

    model: M
    inliers: np.ndarray
    cost: float
    iterations: int
    solved: int
    runners_up: list = field(default_factory=list)


def iterations_needed(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Samples needed to draw one all-inlier sample with probability ``confidence``."""
    w = float(np.clip(inlier_ratio, 0.0, 1.0)) ** sample_size
    if w <= 0.0:
        return float("inf")
    if w >= 1.0:
        return 1.0
    return float(np.log(1.0 - confidence) / np.log1p(-w))


def ransac(
    sample: Callable[[np.random.Generator], S | None],
    solve: Callable[[S], Sequence[M]],
    score: Callable[[M], tuple[float, np.ndarray]],
    *,
    sample_size: int,
    max_iter: int = 1000,
    min_iter: int = 10,
    confidence: float = 0.999,
    seed: int | np.random.Generator | None = 0,
    keep: int = 1,
    local: Callable[[M], M] | None = None,
    inlier_ratio: Callable[[M, np.ndarray], float] | None = None,
) -> RansacResult[M]:
    """Random sample consensus over a minimal solver.

    Parameters
    ----------
    sample : callable(rng) -> sample or None
        Draws a minimal sample (None when no valid sample could be drawn this time).
    solve : callable(sample) -> sequence of models
        The minimal solver; may return several candidates or none, and may raise
        :class:`solvers.InputError` / :class:`solvers.DegenerateError` for a degenerate
        sample (that sample is then skipped).
    score : callable(model) -> (cost, inlier mask)
        MSAC cost of a model on all the data (lower is better) and its inlier mask.
    sample_size : int
        Number of measurements in a minimal sample (for the adaptive stopping rule).
    max_iter, min_iter : int
        Bounds on the number of samples.
    confidence : float
        Probability of having drawn at least one all-inlier sample when stopping.
    seed : int or Generator, optional
        Randomness (reproducible by default).
    keep : int
        Also return the ``keep - 1`` next best models (for multi-start local optimization).
    local : callable(model) -> model, optional
        Local optimization (LO-RANSAC): applied to every model that beats the best so far;
        the optimized model replaces it when it scores better.
    inlier_ratio : callable(model, inlier mask) -> float, optional
        The inlier fraction of the data the stopping rule assumes, from the best model so
        far (default: the mean of its inlier mask). The rule needs the fraction of inliers
        among the data (a lower bound of it): a problem whose models may leave part of the
        data unexplained (not yet evaluated, rather than found wrong) supplies the fraction
        its best model classifies as inliers once completed. It changes only the number of
        samples, never which model wins.

    Returns
    -------
    RansacResult

    Raises
    ------
    DegenerateError
        When no sample gave a model.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> x = np.linspace(0, 1, 50); y = 2 * x + 1; y[::10] += 5   # a line with outliers
    >>> def score(ab):
    ...     r = np.minimum((y - ab[0] * x - ab[1]) ** 2, 0.01)
    ...     return float(r.sum()), r < 0.01
    >>> res = ransac(lambda g: g.choice(50, 2, replace=False),
    ...              lambda i: [np.polyfit(x[i], y[i], 1)], score, sample_size=2)
    >>> np.round(res.model, 6).tolist(), int(res.inliers.sum())
    ([2.0, 1.0], 45)
    """
    if sample_size < 1 or max_iter < 1 or not 0 < confidence < 1:
        raise InputError("need sample_size >= 1, max_iter >= 1 and 0 < confidence < 1")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    best: tuple[float, Any, np.ndarray] | None = None
    top: list[tuple[float, Any, np.ndarray]] = []
    need = float(max_iter)
    it = solved = 0
    while it < max_iter and (it < min_iter or it < need):
        it += 1
        smp = sample(rng)
        if smp is None:
            continue
        try:
            models = solve(smp)
        except (DegenerateError, np.linalg.LinAlgError):
            continue
        if len(models):
            solved += 1
        for mdl in models:
            cost, inl = score(mdl)
            if local is not None and (best is None or cost < best[0]):
                lmdl = local(mdl)
                lcost, linl = score(lmdl)
                if lcost < cost:
                    mdl, cost, inl = lmdl, lcost, linl
            if keep > 1:
                top.append((cost, mdl, inl))
                top.sort(key=lambda c: c[0])
                del top[keep:]
            if best is None or cost < best[0]:
                best = (cost, mdl, inl)
                if inlier_ratio is not None:
                    ratio = float(inlier_ratio(mdl, inl))
                else:
                    ratio = float(np.mean(inl)) if np.size(inl) else 0.0
                need = iterations_needed(ratio, sample_size, confidence)
    if best is None:
        raise DegenerateError(
            f"RANSAC found no model in {it} samples: every minimal sample was degenerate "
            "or had no real solution"
        )
    return RansacResult(
        model=best[1],
        inliers=best[2],
        cost=best[0],
        iterations=it,
        solved=solved,
        runners_up=top[1:],
    )
