"""Polynomial (rank-constraint) TDOA offset solvers: 7r/6s, 6r/8s in 3D, 5r/6s in 2D."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from conftest import FULL, ROOT

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.tdoa import solve_offsets, solve_tdoa
from soundgeom.solvers.tdoa._start_systems import START
from soundgeom.solvers.tdoa.homotopy import abc, residual
from soundgeom.solvers.tdoa.offsets_poly import (
    POLY_CASES,
    rank_residual,
    solve_offsets_poly,
    solve_offsets_poly_batch,
)

TRIALS = 1000 if FULL else 100


def scenes(N, m, n, K, rng):
    r, s = rng.normal(size=(N, m, K)), rng.normal(size=(N, n, K))
    o = 10 * rng.normal(size=(N, n))
    Z = np.linalg.norm(r[:, :, None] - s[:, None], axis=3) + o[:, None, :]
    return r, s, o, Z


def test_compacted_matrix_is_affine_in_offsets_and_rank_K(rng):
    m, n, K = 8, 7, 3
    r, s, o, Z = scenes(1, m, n, K, rng)
    A, B, c = abc(Z[0])
    F = A + B * o[0, None, 1:] + c[:, None] * o[0, 0]
    # Ft = -2 (r_i - r_1)^T (s_j - s_1): the printed form of the paper
    assert np.allclose(F, -2 * (r[0, 1:] - r[0, 0]) @ (s[0, 1:] - s[0, 0]).T)
    assert rank_residual(Z[0], o[0], K) < 1e-12
    assert rank_residual(Z[0], o[0] + 0.1, K) > 1e-6


@pytest.mark.parametrize("case", sorted(POLY_CASES))
def test_stored_start_systems_are_complete(case):
    for Z0, X0 in START[case]:
        assert len(X0) == POLY_CASES[case]
        assert np.abs(residual(X0, np.broadcast_to(Z0, (len(X0), *Z0.shape)), case[2])).max() < 1e-9
        d = np.abs(X0[:, None] - X0[None]).max(axis=2) + np.eye(len(X0))
        assert d.min() > 1e-6  # distinct


@pytest.mark.parametrize("case", sorted(POLY_CASES))
def test_true_offsets_among_solutions(case, rng):
    m, n, K = case
    _, _, o, Z = scenes(TRIALS, m, n, K, rng)
    sols = solve_offsets_poly_batch(Z, K)
    err = np.array(
        [min((np.abs(x - o[b]).max() for x in sols[b]), default=np.inf) for b in range(TRIALS)]
    )
    assert np.mean(err < 1e-8) >= 0.99
    assert np.median(err) < 1e-8
    assert max(len(x) for x in sols) <= POLY_CASES[case]
    # the single-instance entry agrees
    one = solve_offsets_poly(Z[0], K)
    assert min(np.abs(x - o[0]).max() for x in one) < 1e-8


@pytest.mark.parametrize("case", [(7, 6, 3), (6, 8, 3), (5, 6, 2)])
def test_full_pipeline_positions(case, rng):
    m, n, K = case
    ok = 0
    trials = 100 if FULL else 20
    for _ in range(trials):
        g = Geometry(rng.normal(size=(m, K)), rng.normal(size=(n, K)), 10 * rng.normal(size=n))
        sols = solve_tdoa(g.tdoa(), K)
        ok += bool(sols) and compare(sols[0], g).rmse < 1e-8
    assert ok >= 0.9 * trials  # the TOA step of 7r/6s / 6r/8s is a local search (~99.5 %)


def test_dispatch_more_receivers_and_noise(rng):
    g = Geometry(rng.normal(size=(8, 3)), rng.normal(size=(6, 3)), 10 * rng.normal(size=6))
    sols = solve_offsets(g.tdoa(), 3)
    assert np.abs(sols[0] - g.offsets).max() < 1e-8  # best full-matrix fit first
    errs = []
    for sigma in (1e-6, 1e-4):
        Zn = g.tdoa()[:7] + sigma * rng.normal(size=(7, 6))
        errs.append(min(np.abs(x - g.offsets).max() for x in solve_offsets(Zn, 3)))
    assert errs[0] < errs[1] < 10.0


def test_bad_input_and_degenerate(rng):
    with pytest.raises(InputError, match="no polynomial offset solver"):
        solve_offsets_poly(np.ones((8, 6)), 3)
    with pytest.raises(InputError, match="too few"):
        solve_offsets(np.ones((6, 6)), 3)
    Z = scenes(1, 7, 6, 3, rng)[3][0]
    Z[1, 1] = np.nan
    with pytest.raises(InputError, match="missing"):
        solve_offsets_poly(Z, 3)
    r = rng.normal(size=(7, 3))
    r[:, 2] = 0.3  # coplanar receivers with dim=3
    g = Geometry(r, rng.normal(size=(6, 3)), rng.normal(size=6))
    with pytest.raises(DegenerateError, match="coplanar"):
        solve_tdoa(g.tdoa(), 3)


@pytest.mark.slow
def test_start_systems_regenerate_from_script():
    spec = importlib.util.spec_from_file_location(
        "gen", ROOT / "scripts" / "gen_tdoa_start_systems.py"
    )
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    m, n, K = 5, 6, 2
    Z0, X0 = gen.monodromy(m, n, K, POLY_CASES[(m, n, K)], seed=1000 * m + 10 * n + K)
    Zs, Xs = START[(m, n, K)][0]
    assert np.allclose(Z0, Zs, atol=1e-12)
    d = np.abs(Xs[:, None] - X0[None]).max(axis=2)
    assert len(X0) == len(Xs) and (d.min(axis=1) < 1e-8).all()  # same set (any order)
