"""Hidden-variable solvers of the minimal TDOA offset problems 7r/6s (3-D) and 5r/6s (2-D)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import FULL

from soundgeom.solvers import DegenerateError, InputError
from soundgeom.solvers.tdoa import solve_offsets, solve_tdoa
from soundgeom.solvers.tdoa._hidden import minor_coefficients
from soundgeom.solvers.tdoa.homotopy import abc
from soundgeom.solvers.tdoa.offsets_5r6s import solve_offsets_5r6s, solve_offsets_5r6s_batch
from soundgeom.solvers.tdoa.offsets_7r6s import solve_offsets_7r6s, solve_offsets_7r6s_batch
from soundgeom.solvers.tdoa.offsets_poly import rank_residual, solve_offsets_poly

CASES = {
    (7, 6, 3): (solve_offsets_7r6s, solve_offsets_7r6s_batch),
    (5, 6, 2): (solve_offsets_5r6s, solve_offsets_5r6s_batch),
}
TRIALS = 1000 if FULL else 300


def scenes(N, m, n, K, rng):
    r, s = rng.normal(size=(N, m, K)), rng.normal(size=(N, n, K))
    o = 10 * rng.normal(size=(N, n))
    return o, np.linalg.norm(r[:, :, None] - s[:, None], axis=3) + o[:, None, :]


def _eval(C, x):
    for v in reversed(x):
        C = C[..., 0] + v * C[..., 1]
    return C


@pytest.mark.parametrize("case", sorted(CASES))
def test_minors_are_multilinear_and_vanish_at_the_truth(case, rng):
    m, n, K = case
    o, Z = scenes(1, m, n, K, rng)
    A, B, c = abc(Z)
    C = minor_coefficients(A, B, c, K)[0]  # (E, 2, ..., 2)
    truth = [*list(o[0, 1 : K + 1]), o[0, 0]]
    assert np.abs(_eval(C, truth)).max() < 1e-9 * np.abs(C).max()
    # at a random point the coefficients reproduce the determinants themselves
    x = rng.normal(size=K + 1)
    rows = list(itertools.combinations(range(m - 1), K + 2))
    want = []
    for j in range(K, n - 1):
        wj = A[0, :, j] + c[0] * x[K]
        cols = [A[0, :, k] + B[0, :, k] * x[k] + c[0] * x[K] - wj for k in range(K)]
        M = np.column_stack([*cols, B[0, :, j], wj])
        want += [np.linalg.det(M[list(rs)]) for rs in rows]
    assert np.allclose(_eval(C, list(x)), want, rtol=1e-9, atol=1e-12 * np.abs(C).max())


@pytest.mark.parametrize("case", sorted(CASES))
def test_true_offsets_among_solutions(case, rng):
    m, n, K = case
    one, batch = CASES[case]
    o, Z = scenes(TRIALS, m, n, K, rng)
    sols = batch(Z)
    err = np.array([min((np.abs(x - o[b]).max() for x in sols[b]), default=np.inf)
                    for b in range(TRIALS)])  # fmt: skip
    assert np.mean(err < 1e-8) >= 0.99
    assert np.median(err) < 1e-10
    assert max(len(x) for x in sols) <= 5
    # the single-call entry gives the same solutions
    for b in range(5):
        a, s1 = sorted(x[0] for x in sols[b]), sorted(x[0] for x in one(Z[b]))
        assert np.allclose(a, s1, atol=1e-8)


@pytest.mark.parametrize("case", sorted(CASES))
def test_same_real_solutions_as_homotopy(case, rng):
    m, n, K = case
    one = CASES[case][0]
    _, Z = scenes(20, m, n, K, rng)
    same = 0
    for b in range(20):
        fast = one(Z[b])
        slow = solve_offsets_poly(Z[b], K, method="homotopy")
        for x in fast:  # every returned solution is a solution
            assert rank_residual(Z[b], x, K) < 1e-8
        a, h = sorted(x[0] for x in fast), sorted(x[0] for x in slow)
        same += len(a) == len(h) and np.allclose(a, h, atol=1e-6)
    assert same >= 19  # a near-double real root may be merged by one of them


@pytest.mark.parametrize("case", sorted(CASES))
def test_noise_error_grows_without_blowup(case, rng):
    m, n, K = case
    one = CASES[case][0]
    o, Z = scenes(60, m, n, K, rng)
    med = []
    for sigma in (1e-6, 1e-4, 1e-2):
        errs = []
        for b in range(60):
            sols = one(Z[b] + sigma * rng.normal(size=(m, n)))
            assert all(np.isfinite(x).all() for x in sols)
            errs.append(min((np.abs(x - o[b]).max() for x in sols), default=np.inf))
        med.append(np.median(errs))
    assert med[0] < med[1] < med[2] < 50


@pytest.mark.parametrize("case", sorted(CASES))
def test_offsets_much_larger_than_the_geometry_and_units(case, rng):
    # offsets are emission times times c: hundreds of metres against a 1 m array
    m, n, K = case
    batch = CASES[case][1]
    for sd, tol in ((1e3, 1e-8), (1e5, 1e-6)):
        r, s = rng.normal(size=(100, m, K)), rng.normal(size=(100, n, K))
        o = sd * rng.normal(size=(100, n))
        Z = np.linalg.norm(r[:, :, None] - s[:, None], axis=3) + o[:, None, :]
        sols = batch(Z)
        err = [min((np.abs(x - o[b]).max() for x in sols[b]), default=np.inf) for b in range(100)]
        assert np.mean(np.array(err) < tol) >= 0.99, sd
    # millimetres instead of metres: the same solutions, scaled
    o, Z = scenes(5, m, n, K, rng)
    for b in range(5):
        a = sorted(x[0] for x in CASES[case][0](Z[b]))
        mm = sorted(x[0] / 1000 for x in CASES[case][0](1000 * Z[b]))
        assert np.allclose(a, mm, atol=1e-9)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("kind", ["flat receivers", "flat senders", "two senders at one place"])
def test_degenerate_input_names_the_cause(case, kind, rng):
    m, n, K = case
    one, batch = CASES[case]
    r, s = rng.normal(size=(m, K)), rng.normal(size=(n, K))
    if kind == "flat receivers":
        r[:, -1] = 0.3
    elif kind == "flat senders":
        s[:, -1] = -0.2
    else:
        s[3] = s[1]
    Z = np.linalg.norm(r[:, None] - s[None], axis=2) + 10 * rng.normal(size=n)
    flat = "coplanar" if K == 3 else "collinear"
    flat = "senders 2 and 4 are at one place" if kind.startswith("two") else flat
    for fn in (one, lambda Z: solve_offsets(Z, K), lambda Z: solve_tdoa(Z, K)):
        with pytest.raises(DegenerateError, match=flat):
            fn(Z)
    assert batch(Z[None]) == [[]]  # the batch form (RANSAC) returns no solution


def test_homotopy_agrees_at_offsets_far_larger_than_the_array(rng):
    for m, n, K in sorted(CASES):
        r, s = rng.normal(size=(8, m, K)), rng.normal(size=(8, n, K))
        o = 1e4 * rng.normal(size=(8, n))
        Z = np.linalg.norm(r[:, :, None] - s[:, None], axis=3) + o[:, None, :]
        for b in range(8):
            slow = solve_offsets_poly(Z[b], K, method="homotopy")
            assert min(np.abs(x - o[b]).max() for x in slow) < 1e-6
            fast = CASES[(m, n, K)][0](Z[b])
            a, h = sorted(x[0] for x in fast), sorted(x[0] for x in slow)
            assert len(a) >= len(h)


def test_bad_input(rng):
    with pytest.raises(InputError, match=r"shape \(N, 7, 6\)"):
        solve_offsets_7r6s(np.ones((7, 5)))
    with pytest.raises(InputError, match=r"shape \(N, 5, 6\)"):
        solve_offsets_5r6s_batch(np.ones((5, 6)))
    Z = scenes(1, 5, 6, 2, rng)[1][0]
    Z[0, 0] = np.nan
    with pytest.raises(InputError, match="missing"):
        solve_offsets_5r6s(Z)
    with pytest.raises(InputError, match="unknown method"):
        solve_offsets_poly(np.ones((7, 6)), 3, method="magic")
