"""Fast 6r/8s TDOA offset solver (hidden-variable eigenvalue problem, 14 solutions)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL

from soundgeom.solvers import DegenerateError, InputError
from soundgeom.solvers.tdoa.offsets_6r8s import (
    _CUBE,
    _RATIO,
    _coefficients,
    _pencil,
    solve_offsets_6r8s,
    solve_offsets_6r8s_batch,
)
from soundgeom.solvers.tdoa.offsets_poly import rank_residual, solve_offsets_poly_batch

TRIALS = 1000 if FULL else 200


def scenes(N, rng, plane=None, offset_sd=10.0):
    r, s = rng.normal(size=(N, 6, 3)), rng.normal(size=(N, 8, 3))
    if plane == "receivers":
        r[..., 2] = 0.0
    elif plane == "senders":
        s[..., 2] = 0.0
    o = offset_sd * rng.normal(size=(N, 8))
    Z = np.linalg.norm(r[:, :, None] - s[:, None], axis=3) + o[:, None, :]
    return o, Z


def nearest(sols, o):
    return np.array(
        [min((np.abs(x - ob).max() for x in xs), default=np.inf) for xs, ob in zip(sols, o)]
    )


def test_pencil_drops_rank_exactly_at_the_true_offset(rng):
    o, Z = scenes(5, rng)
    mu, sd = Z.mean(axis=(1, 2)), Z.std(axis=(1, 2))
    Zn = (Z - mu[:, None, None]) / sd[:, None, None]
    A, B, c = _coefficients(Zn)
    M0, M1, alpha, _, _ = _pencil(A, B, c)
    for b in range(5):
        t = alpha[b] * (o[b, 0] - mu[b]) / sd[b]
        sv = np.linalg.svd(M0[b] + t * M1[b], compute_uv=False)
        sv_off = np.linalg.svd(M0[b] + (t + 0.05) * M1[b], compute_uv=False)
        assert sv[-1] / sv[0] < 1e-13
        assert sv_off[-1] / sv_off[0] > 1e-11


def test_eigenproblem_holds_all_14_complex_solutions(rng):
    """14 of the 20 eigenpairs give offsets (complex) that satisfy the rank condition."""
    _, Z = scenes(5, rng)
    mu, sd = Z.mean(axis=(1, 2)), Z.std(axis=(1, 2))
    A, B, c = _coefficients((Z - mu[:, None, None]) / sd[:, None, None])
    M0, M1, alpha, a, b = _pencil(A, B, c)
    for n in range(5):
        ev, V = np.linalg.eig(-np.linalg.pinv(M1[n]) @ M0[n])
        good = []
        for k in range(20):
            v = V[:, k]
            y = v[_RATIO[np.argmax(np.abs(v[_CUBE]))]]
            o = np.concatenate([[ev[k] / alpha[n]], -(y @ a[n]) / (y @ b[n])])
            sv = np.linalg.svd(
                A[n] + B[n] * o[1:] + np.outer(c[n], np.full(7, o[0])), compute_uv=False
            )
            if np.hypot(sv[3], sv[4]) / sv[0] < 1e-6:
                good.append(o)
        assert len(good) == 14  # the count of the homotopy monodromy (paper: 14)
        d = np.abs(np.array(good)[:, None] - np.array(good)[None]).max(axis=2) + np.eye(14)
        assert d.min() > 1e-6  # distinct


def test_true_offsets_among_solutions(rng):
    o, Z = scenes(TRIALS, rng)
    sols = solve_offsets_6r8s_batch(Z)
    err = nearest(sols, o)
    assert np.mean(err < 1e-8) >= 0.99
    assert np.median(err) < 1e-8
    counts = np.array([len(x) for x in sols])
    assert counts.max() <= 14 and counts.min() >= 1
    assert (
        np.mean(counts % 2 == 0) >= 0.99
    )  # real solutions of a real system come in an even number
    for b in range(10):  # every returned solution satisfies the rank condition
        assert all(rank_residual(Z[b], x, 3) < 1e-9 for x in sols[b])
    # the single-instance entry agrees with the batch
    one = solve_offsets_6r8s(Z[0])
    assert len(one) == len(sols[0])
    assert min(np.abs(x - o[0]).max() for x in one) < 1e-8


def test_offsets_much_larger_than_the_geometry(rng):
    """Offsets ~1 km, positions ~1 m: the per-sender centring keeps the problem conditioned."""
    o, Z = scenes(100, rng, offset_sd=1000.0)
    err = nearest(solve_offsets_6r8s_batch(Z), o)
    assert np.mean(err < 1e-7) >= 0.98
    assert np.median(err) < 1e-9


@pytest.mark.parametrize("sigma", [0.0, 1e-3])
def test_same_real_solutions_as_homotopy(sigma, rng):
    _, Z = scenes(10, rng)
    Z = Z + sigma * rng.normal(size=Z.shape)
    ours = solve_offsets_6r8s_batch(Z)
    ref = solve_offsets_poly_batch(Z, 3)
    for xs, hs in zip(ours, ref):
        assert len(xs) == len(hs)
        for u in hs:
            assert min(np.abs(x - u).max() for x in xs) < 1e-6 * (1 + np.abs(u).max())


def test_noisy_error_grows_with_noise_without_blowups(rng):
    o, Z = scenes(100, rng)
    med = []
    for sigma in (1e-9, 1e-7, 1e-5):
        sols = solve_offsets_6r8s_batch(Z + sigma * rng.normal(size=Z.shape))
        assert all(np.isfinite(x).all() for xs in sols for x in xs)
        err = nearest(sols, o)
        assert np.percentile(err, 90) < 1e4 * sigma  # the minimal 6r/8s problem amplifies ~300x
        med.append(np.median(err))
    assert med[0] < med[1] < med[2]
    assert med[0] > 1e-12  # the noise is felt


def test_units_scale_with_the_input(rng):
    _, Z = scenes(1, rng)
    a = solve_offsets_6r8s(Z[0])
    b = solve_offsets_6r8s(1000.0 * Z[0] + 5.0)  # millimetres, plus a common offset
    assert len(a) == len(b)
    for x in a:
        assert min(np.abs(1000.0 * x + 5.0 - y).max() for y in b) < 1e-6 * (
            1 + 1000 * np.abs(x).max()
        )


def test_bad_input():
    Z = np.ones((6, 8)) + np.arange(8)
    with pytest.raises(InputError, match=r"shape \(6, 8\)"):
        solve_offsets_6r8s(np.zeros((7, 8)))
    with pytest.raises(InputError, match=r"shape \(N, 6, 8\)"):
        solve_offsets_6r8s_batch(np.zeros((6, 8)))
    Zn = Z.copy()
    Zn[2, 3] = np.nan
    with pytest.raises(InputError, match="missing"):
        solve_offsets_6r8s(Zn)
    Zn[2, 3] = np.inf
    with pytest.raises(InputError, match="infinite"):
        solve_offsets_6r8s(Zn)
    with pytest.raises(DegenerateError, match="constant"):
        solve_offsets_6r8s(np.full((6, 8), 3.0))
    assert solve_offsets_6r8s_batch(np.full((2, 6, 8), 3.0)) == [[], []]
    assert solve_offsets_6r8s_batch(np.zeros((0, 6, 8))) == []


@pytest.mark.parametrize("plane", ["receivers", "senders"])
def test_coplanar_configuration_is_named(plane, rng):
    _, Z = scenes(3, rng, plane=plane)
    for b in range(3):
        with pytest.raises(DegenerateError, match="coplanar"):
            solve_offsets_6r8s(Z[b])
