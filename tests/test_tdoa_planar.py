"""TDOA with the receivers in a plane (or on a line): the critical configuration."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.tdoa import solve_offsets, solve_tdoa, solve_tdoa_planar
from soundgeom.solvers.tdoa.homotopy import abc

TRIALS = 500 if FULL else 100


def table_scene(m: int, n: int, rng: np.random.Generator, p: int = 2) -> Geometry:
    r = np.zeros((m, p + 1))
    r[:, :p] = rng.uniform(-1, 1, (m, p))
    s = rng.normal(size=(n, p + 1))
    return Geometry(r, s, 10 * rng.normal(size=n), receiver_dim=p)


def test_rank_drops_to_p_and_F_has_the_p_dimensional_structure(rng):
    g = table_scene(9, 6, rng)
    Z, o = g.tdoa(), g.offsets
    A, B, c = abc(Z)
    F = A + B * o[None, 1:] + c[:, None] * o[0]
    sv = np.linalg.svd(F, compute_uv=False)
    assert sv[2] < 1e-10 * sv[0] and sv[1] > 1e-6 * sv[0]  # rank p = 2, not 3
    # z^2 - 2 z o = [1, r_xy, |r|^2] . [|s|^2 - o^2, -2 s_xy, 1]: a 2-D problem
    Fz = Z**2 - 2 * Z * o
    R = np.column_stack([np.ones(9), g.receivers[:, :2], (g.receivers**2).sum(1)])
    S = np.column_stack([(g.senders**2).sum(1) - o**2, -2 * g.senders[:, :2], np.ones(6)])
    assert np.allclose(Fz, R @ S.T)


@pytest.mark.parametrize("m,n", [(7, 4), (6, 6), (12, 20)])
def test_exact_table_recovers_offsets_and_positions(m, n, rng):
    ok_o = ok_p = 0
    trials = TRIALS if (m, n) == (7, 4) else TRIALS // 5
    for _ in range(trials):
        g = table_scene(m, n, rng)
        sols = solve_tdoa(g.tdoa(), 3, receiver_dim=2)
        if sols:
            ok_o += np.abs(sols[0].offsets - g.offsets).max() < 1e-8
            ok_p += compare(sols[0], g).rmse < 1e-8
    assert ok_o >= 0.99 * trials and ok_p >= 0.99 * trials
    [best] = solve_tdoa(g.tdoa(), 3, receiver_dim=2)[:1]
    assert best.receiver_dim == 2 and np.all(best.receivers[:, 2] == 0)
    assert np.all(best.senders[:, 2] >= 0)


def test_receivers_on_a_line_are_refused(rng):
    g = table_scene(5, 3, rng, p=1)
    with pytest.raises(InputError, match="only receivers in a plane"):
        solve_tdoa_planar(g.tdoa(), 1)


def test_the_3d_solver_fails_there_and_says_why(rng):
    g = table_scene(9, 5, rng)
    with pytest.raises(DegenerateError, match=r"coplanar.*receiver_dim=2"):
        solve_offsets(g.tdoa(), 3)


def test_noise_grows_gracefully(rng):
    g = table_scene(12, 20, rng)
    prev = 0.0
    for sigma in (1e-6, 1e-5, 1e-4):
        e = []
        for _ in range(10):
            Zn = g.tdoa() + sigma * rng.normal(size=g.tdoa().shape)
            sols = solve_tdoa(Zn, 3, receiver_dim=2, clamp_heights=True)
            e.append(compare(sols[0], g).rmse if sols else np.inf)
        med = float(np.median(e))
        assert prev < med < 1e4 * sigma
        prev = med


def test_bad_input(rng):
    g = table_scene(5, 4, rng)
    with pytest.raises(InputError, match="too few receivers"):
        solve_tdoa_planar(g.tdoa(), 2)
    with pytest.raises(InputError, match="receiver_dim"):
        solve_tdoa(table_scene(7, 4, rng).tdoa(), 3, receiver_dim=1)
