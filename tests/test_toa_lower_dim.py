"""The lower-dimensional TOA solver (Burgess, Kuang, Åström, Algorithm 1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare, relative_errors
from soundgeom.solvers.synthetic import lower_dim_scene, toa_matrix
from soundgeom.solvers.toa import min_receivers, solve_lower_dim, solve_lower_dim_batch


def rel_errors(g: Geometry, truth: Geometry) -> np.ndarray:
    c = compare(g, truth, reflection=True)
    e = np.concatenate(
        [
            relative_errors(c.estimate.receivers, truth.receivers),
            relative_errors(c.estimate.senders, truth.senders),
        ]
    )
    return e[np.isfinite(e)]  # a receiver exactly at the origin has no relative error


def scene(p: int, extra_m: int, extra_n: int, seed: int) -> Geometry:
    return lower_dim_scene(min_receivers(p) + extra_m, p + 1 + extra_n, p, seed=seed)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    p=st.integers(1, 4),
    extra_m=st.integers(0, 5),
    extra_n=st.integers(0, 4),
    seed=st.integers(0, 2**31 - 1),
)
def test_exact_data_recovers_ground_truth(p, extra_m, extra_n, seed):
    truth = scene(p, extra_m, extra_n, seed)
    D = toa_matrix(truth)
    sols = solve_lower_dim(D, p)
    assert len(sols) == 1  # exact data from a real configuration: one real solution
    g = sols[0]
    assert g.receivers.shape == (truth.m, p + 1) and g.senders.shape == (truth.n, p + 1)
    assert np.all(g.receivers[:, -1] == 0) and np.all(g.receivers[0] == 0)
    assert np.all(g.senders[:, -1] >= 0)
    assert g.receiver_dim == p
    np.testing.assert_allclose(g.distances(), D, atol=1e-9)
    assert np.median(rel_errors(g, truth)) < 1e-9


@pytest.mark.parametrize("p", [1, 2, 3, 4])
def test_minimal_median_error_over_many_seeds(p):
    errs = []
    for seed in range(60):
        truth = scene(p, 0, 0, seed)
        sols = solve_lower_dim(toa_matrix(truth), p)
        errs.append(np.median(rel_errors(sols[0], truth)))
    assert np.median(errs) < 1e-9


def test_noise_grows_smoothly_without_blowups():
    p, sigmas = 2, [0.0, 1e-6, 1e-5, 1e-4, 1e-3]
    med = []
    for sigma in sigmas:
        errs = []
        for seed in range(40):
            truth = lower_dim_scene(15, 8, p, seed=seed)
            sols = solve_lower_dim(toa_matrix(truth, sigma=sigma, seed=1000 + seed), p)
            if sols:
                errs.append(np.median(rel_errors(sols[0], truth)))
        # most instances stay real; senders close to the plane can get a negative squared
        # height under noise (a complex solution, counted in the paper's Fig. 2)
        assert len(errs) >= (40 if sigma < 1e-4 else 28)
        med.append(np.median(errs))
        if sigma:  # no blow-ups: error proportional to the noise, also in the tail
            assert np.median(errs) < 30 * sigma and np.percentile(errs, 95) < 300 * sigma
            assert np.max(errs) < 3000 * sigma
    assert med[0] < 1e-10
    # monotone growth, roughly linear in sigma
    assert np.all(np.diff(med) > 0)
    ratios = np.array(med[2:]) / np.array(med[1:-1])
    assert np.all((ratios > 3) & (ratios < 30))
    assert med[-1] < 0.05  # sigma = 1e-3 of a ~1 m scene: percent-level error


def test_complex_solution_is_not_returned_as_real():
    # noisy instances whose only failure is a negative squared sender height (step 8)
    found = 0
    for seed in range(300):
        D = np.abs(toa_matrix(lower_dim_scene(8, 4, 2, seed=seed), sigma=0.02, seed=seed))
        strict = solve_lower_dim(D, 2)
        clamped = solve_lower_dim(D, 2, clamp_heights=True)
        if strict or not clamped:
            continue
        found += 1
        assert not solve_lower_dim_batch(D[None], 2).real[0]
        assert solve_lower_dim_batch(D[None], 2, clamp_heights=True).real[0]
        assert (clamped[0].senders[:, 2] == 0.0).any()  # the clamped height
        assert np.isfinite(clamped[0].points).all()
    assert found >= 3


def test_c_not_positive_definite_is_complex():
    found = 0
    for seed in range(300):
        D = np.abs(toa_matrix(lower_dim_scene(6, 3, 2, seed=seed), sigma=0.05, seed=seed))
        if solve_lower_dim_batch(D[None], 2, clamp_heights=True).real[0]:
            continue  # C was positive definite
        found += 1
        assert solve_lower_dim(D, 2) == [] and solve_lower_dim(D, 2, clamp_heights=True) == []
    assert found > 0


@pytest.mark.parametrize(("extra_m", "extra_n"), [(0, 0), (1, 1), (0, 2), (3, 0)])
def test_batch_agrees_with_single_form(extra_m, extra_n):
    rng = np.random.default_rng(7)
    for p in (1, 2, 3):
        Ds, truths = [], []
        for seed in range(50):
            t = scene(p, extra_m, extra_n, 100 * p + seed)
            truths.append(t)
            Ds.append(toa_matrix(t, sigma=1e-3 * (seed % 3), seed=rng))
        Ds = np.stack(Ds)
        b = solve_lower_dim_batch(Ds, p)
        assert b.receivers.shape == (50, truths[0].m, p + 1)
        assert b.senders.shape == (50, truths[0].n, p + 1)
        for k in range(50):
            single = solve_lower_dim(Ds[k], p)
            assert b.real[k] == bool(single)
            if single:
                # the same solution up to the free rotation in the receiver subspace
                bg = Geometry(b.receivers[k], b.senders[k], receiver_dim=p)
                assert compare(bg, single[0], reflection=True).rmse < 1e-9
                np.testing.assert_allclose(bg.distances(), single[0].distances(), atol=1e-9)
                assert np.all(b.receivers[k][:, -1] == 0) and np.all(b.senders[k][:, -1] >= 0)
            else:
                assert np.isnan(b.receivers[k]).all()


def test_batch_flags_degenerate_instances_without_raising():
    t = lower_dim_scene(6, 3, 2, seed=0)
    bad = t.copy()
    bad.receivers[:, 1] = 0.0  # collinear
    D = np.stack([toa_matrix(t), toa_matrix(bad), toa_matrix(t)])
    b = solve_lower_dim_batch(D, 2)
    assert b.real.tolist() == [True, False, True]
    assert solve_lower_dim_batch(np.zeros((0, 6, 3)), 2).real.shape == (0,)


# ----------------------------------------------------------------- degenerate cases
def test_collinear_receivers_suggest_p1():
    t = lower_dim_scene(8, 4, 2, seed=1)
    t.receivers[:, 1] = 0.5 * t.receivers[:, 0]  # on a line through the plane
    with pytest.raises(DegenerateError, match=r"receivers are collinear.*use p=1"):
        solve_lower_dim(toa_matrix(t), 2)


def test_coplanar_receivers_suggest_p2():
    t = lower_dim_scene(12, 5, 3, seed=2)
    t.receivers[:, 2] = 0.3 * t.receivers[:, 0] - 0.2 * t.receivers[:, 1]
    with pytest.raises(DegenerateError, match=r"receivers are coplanar.*use p=2"):
        solve_lower_dim(toa_matrix(t), 3)


def test_coincident_receivers_p1():
    t = lower_dim_scene(4, 2, 1, seed=3)
    t.receivers[:] = t.receivers[0]
    with pytest.raises(DegenerateError, match="receivers coincide"):
        solve_lower_dim(toa_matrix(t), 1)


def test_collinear_sender_projections():
    t = lower_dim_scene(8, 4, 2, seed=4)
    t.senders[:, 1] = 0.2 + 0.7 * t.senders[:, 0]  # projections on a line, heights free
    with pytest.raises(DegenerateError, match="senders' projections onto the receiver plane"):
        solve_lower_dim(toa_matrix(t), 2)


def test_coincident_sender_projections_p1():
    t = lower_dim_scene(4, 3, 1, seed=5)
    t.senders[:, 0] = 0.25
    with pytest.raises(DegenerateError, match="senders' projections onto the receiver line"):
        solve_lower_dim(toa_matrix(t), 1)


def test_receivers_on_a_conic_make_step5_rank_deficient():
    t = lower_dim_scene(6, 3, 2, seed=6)
    ang = np.linspace(0.1, 5.9, 6)
    t.receivers[:, 0] = 0.4 * np.cos(ang)
    t.receivers[:, 1] = 0.25 * np.sin(ang)  # all six on an ellipse
    with pytest.raises(DegenerateError, match="conic"):
        solve_lower_dim(toa_matrix(t), 2)


# ----------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("D", "p", "match"),
    [
        (np.ones(6), 2, "shape"),
        (np.ones((5, 3)), 2, "too few receivers or senders for p=2: need at least 6"),
        (np.ones((6, 2)), 2, "need at least 6 receivers .* and 3 senders"),
        (np.full((6, 3), np.nan), 2, "missing entries"),
        (np.full((6, 3), np.inf), 2, "infinite"),
        (-np.ones((6, 3)), 2, "negative"),
        (np.ones((6, 3)), 0, "p must be an integer >= 1"),
        (np.ones((6, 3)), 1.5, "p must be an integer"),
    ],
)
def test_bad_input_is_rejected_clearly(D, p, match):
    with pytest.raises(InputError, match=match):
        solve_lower_dim(D, p)


def test_batch_bad_shape():
    with pytest.raises(InputError, match=r"\(N, m, n\)"):
        solve_lower_dim_batch(np.ones((6, 3)), 2)


@pytest.mark.parametrize("p", [2, 3, 4])
@pytest.mark.parametrize("extra", [0, 4])
def test_rank_deficiency_cause_for_every_p(p, extra):
    m, n = min_receivers(p) + extra, p + 1 + extra
    rng = np.random.default_rng(p + 10 * extra)
    t = lower_dim_scene(m, n, p, seed=rng)
    t.receivers[:, p - 1] = t.receivers[:, : p - 1] @ rng.normal(size=p - 1)  # (p-1)-D
    with pytest.raises(DegenerateError, match=rf"receivers .*use p={p - 1}"):
        solve_lower_dim(toa_matrix(t), p)
    t = lower_dim_scene(m, n, p, seed=rng)
    t.senders[:, p - 1] = 0.1 + t.senders[:, : p - 1] @ rng.normal(size=p - 1)
    with pytest.raises(DegenerateError, match="senders' projections"):
        solve_lower_dim(toa_matrix(t), p)


def test_diagnose_flags_data_that_span_more_dimensions():
    from soundgeom.solvers.toa import diagnose_lower_dim

    rng = np.random.default_rng(4)
    D = np.linalg.norm(rng.uniform(-1, 1, (10, 1, 3)) - rng.uniform(-2, 2, (1, 6, 3)), axis=2)
    msg = diagnose_lower_dim(D, 2)  # receivers in 3-D, not on a plane
    assert msg is not None and "try p=3" in msg
    planar = lower_dim_scene(10, 6, 2, seed=4)
    assert diagnose_lower_dim(toa_matrix(planar, sigma=1e-3, seed=1), 2) is None


def test_diagnose_flags_nearly_degenerate_noisy_data():
    from soundgeom.solvers.toa import diagnose_lower_dim

    t = lower_dim_scene(10, 5, 2, seed=8)
    assert diagnose_lower_dim(toa_matrix(t, sigma=1e-4, seed=1), 2) is None
    t.receivers[:, 1] = 0.5 * t.receivers[:, 0]
    msg = diagnose_lower_dim(toa_matrix(t, sigma=1e-7, seed=1), 2)
    assert msg is not None and "nearly degenerate" in msg and "collinear" in msg
