"""Generic RANSAC with plug-in minimal solvers."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.solvers import DegenerateError, InputError
from soundgeom.solvers.ransac import iterations_needed, ransac


def _line_problem(rng, n=60, frac=0.3):
    x = rng.uniform(-1, 1, n)
    y = 3 * x - 0.5 + 1e-3 * rng.normal(size=n)
    bad = rng.random(n) < frac
    y[bad] += rng.uniform(1, 5, bad.sum())
    return x, y, bad


def _fit(x, y):
    return lambda idx: [np.polyfit(x[idx], y[idx], 1)]


def _score(x, y, thr=0.01):
    def score(ab):
        r = np.abs(y - np.polyval(ab, x))
        return float(np.sum(np.minimum(r, thr) ** 2)), r < thr

    return score


def test_recovers_line_and_inliers(rng):
    x, y, bad = _line_problem(rng)
    res = ransac(
        lambda g: g.choice(len(x), 2, replace=False),
        _fit(x, y),
        _score(x, y),
        sample_size=2,
    )
    assert np.allclose(res.model, [3, -0.5], atol=5e-3)
    assert np.array_equal(res.inliers, ~bad)
    assert res.iterations < 1000  # adaptive stopping


def test_keep_and_local_optimization(rng):
    x, y, _ = _line_problem(rng)
    calls = []

    def local(ab):
        calls.append(1)
        r = np.abs(y - np.polyval(ab, x)) < 0.01
        return np.polyfit(x[r], y[r], 1)

    res = ransac(
        lambda g: g.choice(len(x), 2, replace=False),
        _fit(x, y),
        _score(x, y),
        sample_size=2,
        keep=3,
        local=local,
        min_iter=20,
    )
    assert calls and len(res.runners_up) == 2
    assert res.runners_up[0][0] >= res.cost
    assert np.allclose(res.model, [3, -0.5], atol=2e-3)


def test_degenerate_samples_and_bad_arguments(rng):
    def solve(_):
        raise DegenerateError("collinear")

    with pytest.raises(DegenerateError, match="no model"):
        ransac(lambda g: 0, solve, lambda m: (0.0, np.zeros(1, bool)), sample_size=1, max_iter=5)
    with pytest.raises(InputError):
        ransac(lambda g: 0, solve, lambda m: (0.0, np.zeros(1, bool)), sample_size=0)
    assert iterations_needed(0.5, 2, 0.99) == pytest.approx(np.log(0.01) / np.log(0.75))
    assert iterations_needed(0.0, 3, 0.99) == float("inf")
    assert iterations_needed(1.0, 3, 0.99) == 1.0


def test_inlier_ratio_hook_sets_the_samples_not_the_winner(rng):
    """A model that leaves data unexplained (partial) reports its completed ratio: fewer
    samples, the same best model as a run that draws the same samples."""
    x, y, _ = _line_problem(rng, frac=0.05)
    kw = dict(sample_size=2, max_iter=500, min_iter=5, seed=3)
    draw = lambda g: g.choice(len(x), 2, replace=False)  # noqa: E731

    def partial(ab):  # a model that only scores the data with x > -0.5
        r = np.abs(y - np.polyval(ab, x))
        inl = (r < 0.01) & (x > -0.5)
        return float(np.sum(np.where(inl, r**2, 1e-4))), inl

    seen = []

    def completed(ab, inl):
        seen.append(inl.mean())
        return float(np.mean(np.abs(y - np.polyval(ab, x)) < 0.01))

    plain = ransac(draw, _fit(x, y), partial, **kw)
    hooked = ransac(draw, _fit(x, y), partial, inlier_ratio=completed, **kw)
    assert hooked.iterations < plain.iterations
    assert seen and max(seen) < 0.8  # the mask alone: ~0.75 of the data explained
    again = ransac(draw, _fit(x, y), partial, **{**kw, "max_iter": hooked.iterations})
    assert np.array_equal(hooked.model, again.model) and hooked.cost == again.cost
