"""Same-dimension TOA factorization solver (linear 10r/4s, companion 9r/5s) and upgrade."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.toa import solve_factorization
from soundgeom.solvers.toa.factorization import _compact, _design, n_unknowns

TRIALS = 1000 if FULL else 150


def scene(m: int, n: int, K: int, rng: np.random.Generator) -> Geometry:
    return Geometry(rng.normal(size=(m, K)), rng.normal(size=(n, K)))


def test_derivation_receiver_and_sender_equations(rng):
    # D~ = -2 X Y, r_i = B x_i, s_j - s_1 = B^-T y_j, H = B^T B, beta = B^T s_1
    g = scene(12, 7, 3, rng)
    g = g.transformed(translation=-g.receivers[0])  # gauge r_1 = 0
    D = g.distances()
    X, Y, sv = _compact(D, 3)
    assert sv[3] < 1e-10 * sv[0]  # rank K
    R = g.receivers[1:]  # (m-1, K)
    B = np.linalg.lstsq(X, R, rcond=None)[0].T  # r_i = B x_i
    assert np.allclose(X @ B.T, R)
    S = g.senders[1:] - g.senders[0]
    assert np.allclose(np.linalg.solve(B.T, Y).T, S)
    H, beta = B.T @ B, B.T @ g.senders[0]
    ia, ib = np.triu_indices(3)
    theta = np.concatenate([H[ia, ib], beta])
    D2 = D**2
    assert np.allclose(_design(X) @ theta, D2[1:, 0] - D2[0, 0])
    V = beta[:, None] + np.hstack([np.zeros((3, 1)), Y])
    assert np.allclose(np.einsum("kj,kl,lj->j", V, np.linalg.inv(H), V), D2[0])


@pytest.mark.parametrize(
    "m,n,K", [(10, 4, 3), (4, 10, 3), (9, 5, 3), (5, 9, 3), (6, 3, 2), (3, 6, 2), (5, 5, 2)]
)
def test_exact_minimal_recovers_positions(m, n, K, rng):
    errs = []
    for _ in range(TRIALS):
        g = scene(m, n, K, rng)
        sols = solve_factorization(g.distances(), K)
        errs.append(compare(sols[0], g).rmse if sols else np.inf)
    errs = np.array(errs)
    assert np.mean(errs < 1e-8) >= 0.99
    assert np.median(errs) < 1e-10


def test_overdetermined_and_noise_grows_gracefully(rng):
    g = scene(20, 20, 3, rng)
    D = g.distances()
    assert compare(solve_factorization(D, 3)[0], g).rmse < 1e-10
    prev = 0.0
    for sigma in (1e-4, 1e-3, 1e-2):
        e = []
        for _ in range(20):
            Dn = D + sigma * rng.normal(size=D.shape)
            sols = solve_factorization(Dn, 3)
            e.append(compare(sols[0], g).rmse if sols else np.inf)
        med = float(np.median(e))
        assert med < 200 * sigma  # no blow-up
        assert med > prev
        prev = med


def test_receivers_first_at_origin_and_roles_flag(rng):
    g = scene(4, 10, 3, rng)
    [est] = solve_factorization(g.distances(), 3)
    assert est.metadata["roles_exchanged"] is True
    assert est.receivers.shape == (4, 3) and est.senders.shape == (10, 3)
    [est] = solve_factorization(scene(10, 4, 3, rng).distances(), 3)
    assert np.allclose(est.receivers[0], 0)


def test_degenerate_and_bad_input(rng):
    g = scene(10, 4, 3, rng)
    g.receivers[:, 2] = 0.0
    with pytest.raises(DegenerateError, match="coplanar"):
        solve_factorization(g.distances(), 3)
    with pytest.raises(InputError, match="too few"):
        solve_factorization(scene(6, 4, 3, rng).distances(), 3)
    D = scene(10, 4, 3, rng).distances()
    D[0, 0] = np.nan
    with pytest.raises(InputError, match="missing"):
        solve_factorization(D, 3)
    with pytest.raises(InputError, match="shape"):
        solve_factorization(np.ones(5), 3)
    assert n_unknowns(3) == 9 and n_unknowns(2) == 5


@pytest.mark.parametrize("m,n", [(7, 6), (6, 8)])
def test_few_on_both_sides_local_search(m, n, rng):
    # the receiver equations leave 3-4 parameters, found by Levenberg-Marquardt (local)
    trials = 300 if FULL else 60
    ok = 0
    for _ in range(trials):
        g = scene(m, n, 3, rng)
        sols = solve_factorization(g.distances(), 3)
        ok += bool(sols) and compare(sols[0], g).rmse < 1e-8
    assert ok >= 0.97 * trials  # measured 99.5 % (7r/6s) and 99.7 % (6r/8s)
