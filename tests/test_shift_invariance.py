"""Shift invariance of every TDOA offset solver, solve_tdoa, solve_tdoa_planar and calibrate.

Adding ``c_j`` to column ``j`` of Z (a later emission time of sender ``j``: offsets grow by
``c t`` through a recording, ~1.2e6 m after an hour) must add exactly ``c_j`` to offset ``j``
and change nothing else. Hypothesis draws the geometry (a seed) and the shifts in
``[0, 1e6]`` m. To test the solvers and not the rounding of the input, the exact TDOA
matrix is rounded to multiples of 2^-32 m and the shifts to multiples of 2^-10 m, so that
``Z + c`` is exact: the column shift of :func:`soundgeom.solvers._input.centre_columns`
then gives the solvers the same numbers bit for bit, and the results may differ only by
the rounding of the final ``o' + mu`` (a few ulps of 1e6 m). How much the rounding of a
real shifted input costs is measured by ``test_long_recordings_*`` below.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare
from soundgeom.solvers.tdoa import (
    calibrate,
    solve_offsets,
    solve_offsets_linear,
    solve_offsets_pollefeys,
    solve_offsets_poly,
    solve_tdoa,
    solve_tdoa_planar,
)
from soundgeom.solvers.tdoa.offsets_poly import rank_residual

#: Largest shift drawn, metres (an hour of recording at 343 m/s).
MAX_SHIFT = 1e6
#: Error (metres) of the unshifted solution against the truth: only a check that the base
#: solution is the true one (the rounding to Q_Z is amplified by the condition of the
#: instance, up to ~1e5 for some random minimal 9r/5s scenes: 9e-6 m); the tight assertions
#: are those between the shifted and the unshifted solutions.
TRUTH_TOL = 1e-3

#: Quantum of the rounded exact matrices and of the shifts, metres.
Q_Z, Q_SHIFT = 2.0**-32, 2.0**-10

SEEDS = st.integers(0, 2**32 - 1)
SHIFTS = st.lists(st.integers(0, int(MAX_SHIFT / Q_SHIFT)), min_size=12, max_size=12).map(
    lambda k: np.array(k, dtype=float) * Q_SHIFT
)
FAST = settings(max_examples=20, deadline=None)


def scene(seed: int, m: int, n: int, dim: int, planar: bool = False) -> Geometry:
    """Receivers in a 4 m box (or on a 4 m table), senders in a 6 m box, offsets +-5 m."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(-2, 2, (m, dim))
    if planar:
        r[:, -1] = 0.0
    s = rng.uniform(-3, 3, (n, dim))
    return Geometry(r, s, rng.uniform(-5, 5, n), receiver_dim=dim - 1 if planar else None)


def exact_tdoa(g: Geometry) -> np.ndarray:
    """``g.tdoa()`` rounded to multiples of :data:`Q_Z` (so that adding shifts is exact)."""
    return np.round(g.tdoa() / Q_Z) * Q_Z


def tol(Z: np.ndarray) -> float:
    """The rounding of ``o' + mu``: a few ulps of the largest entry."""
    return 1e-12 + 8 * np.finfo(float).eps * float(np.abs(Z).max())


def nearest(sols: list[np.ndarray], o: np.ndarray) -> float:
    """Distance (max abs, metres) of the solution closest to ``o``; inf for none."""
    return min((float(np.abs(x - o).max()) for x in sols), default=np.inf)


# (name, solver returning a list of offset vectors, m, n, dim, planar receivers)
OFFSET_CASES = [
    ("linear 9r/5s", lambda Z: [solve_offsets_linear(Z, 3)], 9, 5, 3, False),
    ("linear 7r/4s (2-D)", lambda Z: [solve_offsets_linear(Z, 2)], 7, 4, 2, False),
    ("linear LS 12r/9s", lambda Z: [solve_offsets_linear(Z, 3)], 12, 9, 3, False),
    ("pollefeys 10r/5s", lambda Z: [solve_offsets_pollefeys(Z, 3)], 10, 5, 3, False),
    ("poly 7r/6s", lambda Z: solve_offsets_poly(Z, 3), 7, 6, 3, False),
    ("poly 6r/8s", lambda Z: solve_offsets_poly(Z, 3), 6, 8, 3, False),
    ("poly 5r/6s (2-D)", lambda Z: solve_offsets_poly(Z, 2), 5, 6, 2, False),
    ("homotopy 7r/6s", lambda Z: solve_offsets_poly(Z, 3, method="homotopy"), 7, 6, 3, False),
    ("solve_offsets 9r/5s", lambda Z: solve_offsets(Z, 3), 9, 5, 3, False),
    ("solve_offsets 8r/6s", lambda Z: solve_offsets(Z, 3), 8, 6, 3, False),
    ("solve_offsets table 7r/4s", lambda Z: solve_offsets(Z, 2), 7, 4, 3, True),
]


@pytest.mark.parametrize("case", OFFSET_CASES, ids=[c[0] for c in OFFSET_CASES])
@FAST
@given(seed=SEEDS, shifts=SHIFTS)
def test_offset_solvers_shift_the_offsets_by_exactly_the_added_constants(case, seed, shifts):
    _name, solve, m, n, dim, planar = case
    g = scene(seed, m, n, dim, planar)
    Z, c = exact_tdoa(g), shifts[:n]
    base = solve(Z)
    assert nearest(base, g.offsets) <= TRUTH_TOL
    moved = solve(Z + c)
    assert len(moved) == len(base)
    for a, b in zip(moved, base, strict=True):
        assert np.abs(a - (b + c)).max() <= tol(Z + c)


@FAST
@given(seed=SEEDS, shifts=SHIFTS)
def test_rank_residual_is_shift_invariant(seed, shifts):
    g = scene(seed, 8, 6, 3)
    Z, o, c = exact_tdoa(g), g.offsets, shifts[:6]
    assert rank_residual(Z + c, o + c, 3) <= 1e-9
    wrong = o + 0.01 * np.arange(6)
    assert rank_residual(Z + c, wrong + c, 3) == pytest.approx(rank_residual(Z, wrong, 3), 1e-6)


TDOA_CASES = [
    ("solve_tdoa 9r/5s", lambda Z: solve_tdoa(Z, 3), 9, 5, 3, False),
    ("solve_tdoa 10r/12s", lambda Z: solve_tdoa(Z, 3), 10, 12, 3, False),
    ("solve_tdoa_planar 8r/5s", lambda Z: solve_tdoa_planar(Z, 2), 8, 5, 3, True),
    (
        "solve_tdoa receiver_dim=2 10r/6s",
        lambda Z: solve_tdoa(Z, 3, receiver_dim=2),
        10,
        6,
        3,
        True,
    ),
]


@pytest.mark.parametrize("case", TDOA_CASES, ids=[c[0] for c in TDOA_CASES])
@FAST
@given(seed=SEEDS, shifts=SHIFTS)
def test_tdoa_pipelines_give_the_same_geometry_after_a_shift(case, seed, shifts):
    _name, solve, m, n, dim, planar = case
    g = scene(seed, m, n, dim, planar)
    Z, c = exact_tdoa(g), shifts[:n]
    base = solve(Z)[0]  # exact data: the best-fitting solution is the true one
    assert compare(base, g).rmse <= TRUTH_TOL
    moved = solve(Z + c)[0]
    assert np.abs(moved.offsets - (base.offsets + c)).max() <= tol(Z + c)
    assert np.array_equal(moved.receivers, base.receivers)
    assert np.array_equal(moved.senders, base.senders)
    assert np.abs(moved.residuals - base.residuals).max() <= tol(Z + c)


CAL_CASES = [
    ("calibrate 10r/12s (linear 9r/5s samples)", 10, 12),
    ("calibrate 7r/12s (polynomial 7r/6s samples)", 7, 12),
]


@pytest.mark.parametrize("case", CAL_CASES, ids=[c[0] for c in CAL_CASES])
@settings(max_examples=3, deadline=None)
@given(seed=SEEDS, shifts=SHIFTS)
def test_calibrate_gives_the_same_geometry_after_a_shift(case, seed, shifts):
    _name, m, n = case
    sigma = 1e-3
    g = scene(seed, m, n, 3)
    noise = sigma * np.random.default_rng(seed).normal(size=(m, n))
    Z = exact_tdoa(g) + np.round(noise / Q_Z) * Q_Z
    c = shifts[:n]
    base = calibrate(Z, dim=3, sigma=sigma)
    moved = calibrate(Z + c, dim=3, sigma=sigma)
    # the same estimate (far within the noise), offsets moved by exactly c (measured:
    # differences <= 4e-7 m; the extension and the bundle adjustment see the raw matrix)
    assert compare(moved, base).rmse <= 0.01 * sigma
    assert np.abs(moved.offsets - (base.offsets + c)).max() <= 0.01 * sigma
    assert compare(base, g).rmse <= 50 * sigma  # a sanity check of the scene


@pytest.mark.parametrize("span_s", [60.0, 600.0])
def test_long_recordings_solve_offsets_9r5s(span_s):
    """The measurement of issue 11 (exact 9 x 5 instances, emissions spread over
    ``span_s`` seconds at 343 m/s, real float rounding of the input): on main the linear
    solver failed 167/200 at 60 s and 200/200 at 600 s."""
    rng = np.random.default_rng(11)
    errs = []
    for _ in range(50):
        r = rng.uniform([0, 0, 0], [6, 5, 3], (9, 3))
        s = rng.uniform([0, 0, 0], [6, 5, 3], (5, 3))
        o = 343.0 * np.sort(rng.uniform(0, span_s, 5))
        Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
        errs.append(nearest(solve_offsets(Z, 3), o))
        g = solve_tdoa(Z, 3)[0]
        errs.append(compare(g, Geometry(r, s, o)).rmse)
    assert max(errs) <= 1e-6
