"""Linear TDOA offsets (§3.1.1), the Pollefeys–Nistér baseline and the exact pipeline."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.tdoa import (
    solve_offsets,
    solve_offsets_linear,
    solve_offsets_pollefeys,
    solve_tdoa,
)

TRIALS = 1000 if FULL else 150


def scene(m: int, n: int, K: int, rng: np.random.Generator) -> Geometry:
    """Paper §4.1: Gaussian positions, offsets N(0, 10^2)."""
    return Geometry(rng.normal(size=(m, K)), rng.normal(size=(n, K)), 10 * rng.normal(size=n))


def test_derivation_of_linear_system(rng):
    K, m, n = 3, 9, 5
    g = scene(m, n, K, rng)
    Z, o, r, s = g.tdoa(), g.offsets, g.receivers, g.senders
    # F = R^T S has rank K + 2
    F = Z**2 - 2 * Z * o
    R = np.column_stack([np.ones(m), r, (r**2).sum(1)])
    S = np.column_stack([(s**2).sum(1) - o**2, -2 * s, np.ones(n)])
    assert np.allclose(F, R @ S.T)
    # Fbar = F C_n has rank K + 1 and ones in its column space
    Fbar = F[:, 1:] - F[:, :1]
    w = np.linalg.solve(Fbar[: K + 1], np.ones(K + 1))
    assert np.allclose(Fbar @ w, 1.0)
    # [A B c] u = 1 with u = [w, T w, o_1 sum w]
    A, B, c = Z[:, 1:] ** 2 - Z[:, :1] ** 2, -2 * Z[:, 1:], 2 * Z[:, :1]
    u = np.concatenate([w, o[1:] * w, [o[0] * w.sum()]])
    assert np.allclose(np.hstack([A, B, c]) @ u, 1.0)
    # the printed recovery formulas (1-based): o_1 = u_{2K+3}/sum u_{1..K+1}, o_j = u_{j+K}/u_{j-1}
    assert np.isclose(u[2 * K + 2] / u[: K + 1].sum(), o[0])
    for j in range(2, K + 3):
        assert np.isclose(u[j + K - 1] / u[j - 2], o[j - 1])


@pytest.mark.parametrize(
    "solver,m,n,K",
    [
        (solve_offsets_linear, 9, 5, 3),
        (solve_offsets_linear, 7, 4, 2),
        (solve_offsets_pollefeys, 10, 5, 3),
        (solve_offsets_pollefeys, 8, 4, 2),
    ],
)
def test_exact_minimal_offsets_and_positions(solver, m, n, K, rng):
    eo, ep = [], []
    method = "pollefeys" if solver is solve_offsets_pollefeys else "linear"
    for _ in range(TRIALS):
        g = scene(m, n, K, rng)
        Z = g.tdoa()
        eo.append(np.max(np.abs(solver(Z, K) - g.offsets)))
        sols = solve_tdoa(Z, K, method=method)
        ep.append(compare(sols[0], g).rmse if sols else np.inf)
    eo, ep = np.array(eo), np.array(ep)
    assert np.mean(eo < 1e-8) >= 0.99 and np.median(eo) < 1e-8
    assert np.mean(ep < 1e-8) >= 0.99 and np.median(ep) < 1e-8


def test_overdetermined_and_more_senders(rng):
    for m, n in ((20, 20), (12, 5), (9, 13)):
        g = scene(m, n, 3, rng)
        Z = g.tdoa()
        [o] = solve_offsets(Z, 3)
        assert np.allclose(o, g.offsets, atol=1e-8)
        assert compare(solve_tdoa(Z, 3)[0], g).rmse < 1e-8


def test_noise_error_grows_without_blowup(rng):
    prev = 0.0
    for sigma in (1e-5, 1e-4, 1e-3):
        e = []
        for _ in range(30):
            g = scene(20, 8, 3, rng)
            Z = g.tdoa() + sigma * rng.normal(size=(20, 8))
            sols = solve_tdoa(Z, 3)
            e.append(compare(sols[0], g).rmse if sols else np.inf)
        med = float(np.median(e))
        # offsets N(0, 10^2) against unit positions amplify the noise ~20x (cf. paper Fig. 2)
        assert prev < med < 100 * sigma
        prev = med


def test_degenerate_and_bad_input(rng):
    g = scene(9, 5, 3, rng)
    g.receivers[:, 2] = 0.5  # coplanar receivers with dim=3
    with pytest.raises(DegenerateError, match=r"coplanar.*receiver_dim=2"):
        solve_offsets_linear(g.tdoa(), 3)
    with pytest.raises(DegenerateError, match="coplanar"):
        solve_tdoa(g.tdoa(), 3)
    with pytest.raises(DegenerateError, match="coplanar"):
        solve_offsets_pollefeys(_flat(rng), 3)
    with pytest.raises(InputError, match="too few"):
        solve_offsets_linear(scene(9, 4, 3, rng).tdoa(), 3)
    with pytest.raises(InputError, match="exactly 5 senders"):
        solve_offsets_pollefeys(scene(10, 6, 3, rng).tdoa(), 3)
    Z = scene(9, 5, 3, rng).tdoa()
    Z[2, 3] = np.nan
    with pytest.raises(InputError, match="missing"):
        solve_offsets(Z, 3)
    with pytest.raises(InputError, match="dim"):
        solve_offsets(scene(9, 5, 3, rng).tdoa(), 0)
    with pytest.raises(InputError, match="unknown offset method"):
        solve_offsets(scene(9, 5, 3, rng).tdoa(), 3, method="magic")


def _flat(rng: np.random.Generator) -> np.ndarray:
    g = scene(10, 5, 3, rng)
    g.senders[:, 0] = 0.3  # coplanar senders
    return g.tdoa()
