"""Robust noise estimate with the degrees-of-freedom correction (solvers._noise)."""

from __future__ import annotations

import numpy as np

from soundgeom.solvers._noise import free_parameters, robust_sigma


def test_correction_recovers_the_noise_of_a_least_squares_fit(rng):
    # residuals of a linear least-squares fit with 60 spare equations out of 240
    N, P, sigma = 240, 180, 0.01
    raw, fixed = [], []
    for _ in range(30):
        X = rng.normal(size=(N, P))
        y = X @ rng.normal(size=P) + sigma * rng.normal(size=N)
        res = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
        raw.append(robust_sigma(res, y))
        fixed.append(robust_sigma(res, y, P))
    assert 0.4 * sigma < np.median(raw) < 0.6 * sigma  # sqrt(60/240) = 0.5
    assert 0.9 * sigma < np.median(fixed) < 1.1 * sigma


def test_correction_is_capped():
    res = np.array([1.0, -1.0, 1.0, -1.0])
    assert robust_sigma(res, res, 100) == robust_sigma(res, res) * 2


def test_floor_nan_and_parameter_count():
    M = np.full((3, 4), 100.0)
    assert robust_sigma(np.zeros((3, 4)), M) == 1e-10 * 100
    assert robust_sigma(np.full((3, 4), np.nan), M) == 1e-10 * 100
    R, S, o = np.zeros((6, 3)), np.zeros((24, 3)), np.zeros(24)
    assert free_parameters(R, S, o, 3) == 6 * 3 + 24 * 4 - 6
    assert free_parameters(R, S, None, 3) == 6 * 3 + 24 * 3 - 6
    assert free_parameters(R[:, :2], S, None, 3, receiver_dim=2) == 6 * 2 + 24 * 3 - 3
    S[0] = np.nan  # undetermined nodes do not count
    assert free_parameters(R, S, o, 3) == 6 * 3 + 23 * 4 - 6


def test_unexplained_entries_keep_the_scale_from_collapsing():
    # 8 consistent nodes fit to 0.1 mm, the entries of 22 unplaced ones are NaN residuals:
    # left out, the scale would collapse onto the consistent subset
    res = np.full((30, 4), np.nan)
    res[:8] = 1e-4 * np.random.default_rng(0).normal(size=(8, 4))
    M = np.ones((30, 4))
    obs = np.ones((30, 4), bool)
    assert robust_sigma(res, M) < 2e-4
    assert robust_sigma(res, M, observed=obs) == np.inf
    res[8:20] = 0.01  # 20 of 30 nodes explained: the median is one of theirs
    assert robust_sigma(res, M, observed=obs) > 0.005
    # entries that are not observed do not count
    res[20:] = np.nan
    assert robust_sigma(res, M, observed=obs & np.isfinite(res)) == robust_sigma(res, M)
