"""Bundle adjustment: exact data, noise, robust losses, fixed nodes, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.refine import bundle_adjust, crlb, ellipsoids
from soundgeom.solvers.refine.crlb import covariance
from soundgeom.solvers.refine.gauge import Layout


def _scene(rng, m, n, tdoa=False):
    r = rng.uniform(-1, 1, (m, 3))
    s = rng.uniform(-2, 2, (n, 3))
    o = rng.uniform(-1, 1, n) if tdoa else None
    return Geometry(r, s, offsets=o)


def _perturbed(rng, g, eps=0.03):
    o = None if g.offsets is None else g.offsets + eps * rng.normal(size=g.n)
    return Geometry(
        g.receivers + eps * rng.normal(size=g.receivers.shape),
        g.senders + eps * rng.normal(size=g.senders.shape),
        offsets=o,
    )


@pytest.mark.parametrize("model", ["toa", "tdoa"])
def test_exact_data_recovers_ground_truth(rng, model):
    g = _scene(rng, 8, 15, tdoa=model == "tdoa")
    M = g.distances() if model == "toa" else g.tdoa()
    ref = bundle_adjust(M, _perturbed(rng, g), model=model)
    assert ref.success
    assert compare(ref.geometry, g).rmse < 1e-9
    assert np.nanmax(np.abs(ref.residuals)) < 1e-10
    assert ref.cost_after < 1e-18 < ref.cost_before
    assert ref.iterations > 0 and ref.message
    if model == "tdoa":
        assert np.allclose(ref.geometry.offsets, g.offsets, atol=1e-9)


def test_tdoa_offsets_initialized_when_absent(rng):
    g = _scene(rng, 10, 20, tdoa=True)
    start = _perturbed(rng, g, 0.02)
    start.offsets = None
    ref = bundle_adjust(g.tdoa(), start, model="tdoa")
    assert compare(ref.geometry, g).rmse < 1e-9


def test_error_grows_with_noise_and_covariance_is_filled(rng):
    g = _scene(rng, 10, 20)
    errs = []
    for sigma in (1e-4, 1e-3, 1e-2):
        M = g.distances() + sigma * rng.normal(size=(g.m, g.n))
        ref = bundle_adjust(M, _perturbed(rng, g), model="toa")
        errs.append(compare(ref.geometry, g).rmse)
        # sigma estimated from the residuals is close to the truth
        assert ref.sigma_estimated and 0.7 * sigma < ref.sigma < 1.3 * sigma
        geo = ref.geometry
        assert geo.receiver_cov.shape == (10, 3, 3) and geo.sender_cov.shape == (20, 3, 3)
        assert np.all(np.linalg.eigvalsh(geo.sender_cov) > -1e-15)
        assert geo.inliers.all() and geo.residuals.shape == (10, 20)
    assert errs[0] < errs[1] < errs[2] < 0.1


def test_missing_entries(rng):
    g = _scene(rng, 12, 30, tdoa=True)
    M = g.tdoa() + 1e-3 * rng.normal(size=(12, 30))
    miss = rng.random(M.shape) < 0.2
    miss[:, :] &= ~np.eye(12, 30, dtype=bool)
    M[miss] = np.nan
    ref = bundle_adjust(M, _perturbed(rng, g), model="tdoa")
    assert ref.success
    assert np.isnan(ref.residuals[miss]).all()
    assert not ref.inliers[miss].any()
    assert compare(ref.geometry, g).rmse < 0.05


def test_schur_covariance_matches_dense_pseudo_inverse(rng):
    g = _scene(rng, 7, 12, tdoa=True)
    lay = Layout(7, 12, 3, 3, True)
    x = lay.pack(g.receivers, g.senders, g.offsets)
    mask = rng.random((7, 12)) < 0.9
    I, J = np.nonzero(mask)
    out = covariance(
        x, lay, I, J, np.ones(len(I)), np.ones(lay.size, bool), sigma=1e-3, fix_gauge=True
    )
    full = out["full"]
    for i in range(7):
        k = lay.receiver_index(i)
        assert np.allclose(out["receiver_cov"][i], full[np.ix_(k, k)], atol=1e-14)
    for j in range(12):
        k = lay.sender_index(j)
        assert np.allclose(out["sender_cov"][j], full[np.ix_(k[:3], k[:3])], atol=1e-14)
        assert np.isclose(out["offset_std"][j], np.sqrt(full[k[3], k[3]]))
    # the pseudo-inverse gauge: no covariance along the rigid motions
    from soundgeom.solvers.refine.gauge import rigid_nullspace

    Q = rigid_nullspace(x, lay)
    assert Q.shape[1] == 6
    assert np.abs(full @ Q).max() < 1e-12 * np.abs(full).max()


def test_robust_loss_rejects_outliers(rng):
    g = _scene(rng, 12, 40, tdoa=True)
    M = g.tdoa() + 1e-3 * rng.normal(size=(12, 40))
    out = rng.random(M.shape) < 0.05
    M[out] += rng.choice([-1, 1], out.sum()) * rng.uniform(0.2, 2.0, out.sum())
    start = _perturbed(rng, g, 0.02)
    clean = M.copy()
    clean[out] = np.nan
    base = compare(bundle_adjust(clean, start, model="tdoa").geometry, g).rmse
    for loss in ("huber", "soft_l1", "cauchy"):
        for sigma in (None, 1e-3):
            ref = bundle_adjust(M, start, model="tdoa", loss=loss, sigma=sigma)
            assert (~ref.inliers[out]).mean() >= 0.95
            assert ref.inliers[~out].mean() > 0.97
            assert compare(ref.geometry, g).rmse <= 1.2 * base, (loss, sigma)


def test_fixed_nodes_stay_put(rng):
    g = _scene(rng, 8, 15)
    M = g.distances() + 1e-4 * rng.normal(size=(8, 15))
    start = _perturbed(rng, g)
    start.receivers[:4] = g.receivers[:4]
    ref = bundle_adjust(M, start, model="toa", fixed={"receivers": [0, 1, 2, 3]})
    assert np.array_equal(ref.geometry.receivers[:4], g.receivers[:4])
    assert np.allclose(ref.geometry.receiver_cov[:4], 0)
    # anchors define the frame: no alignment needed
    err = np.linalg.norm(ref.geometry.senders - g.senders, axis=1)
    assert err.max() < 5e-3
    with pytest.raises(InputError, match="unknown keys"):
        bundle_adjust(M, start, model="toa", fixed={"mics": [0]})


@pytest.mark.parametrize("method", ["trf", "schur"])
def test_all_receivers_fixed_localizes_senders(rng, method):
    # every receiver an anchor: only senders (and offsets) are free; the covariance must
    # still be computed (it crashed on an empty receiver block)
    g = _scene(rng, 8, 15, tdoa=True)
    M = g.tdoa() + 1e-4 * rng.normal(size=(8, 15))
    start = _perturbed(rng, g)
    start.receivers[:] = g.receivers
    ref = bundle_adjust(M, start, model="tdoa", fixed={"receivers": np.arange(8)}, method=method)
    assert np.array_equal(ref.geometry.receivers, g.receivers)
    assert np.linalg.norm(ref.geometry.senders - g.senders, axis=1).max() < 5e-3
    assert np.isfinite(ref.geometry.sender_cov).all()
    assert np.allclose(ref.geometry.receiver_cov, 0)


def test_receiver_dim_keeps_receivers_in_plane(rng):
    r = np.column_stack([rng.uniform(-0.5, 0.5, (7, 2)), np.zeros(7)])
    s = rng.uniform(-1, 1, (5, 3))
    s[:, 2] = np.abs(s[:, 2]) + 0.3
    g = Geometry(r, s, receiver_dim=2)
    D = g.distances()
    start = Geometry(r + 0.01 * rng.normal(size=r.shape), s + 0.01, receiver_dim=None)
    start.receivers[:, 2] = 0.02 * rng.normal(size=7)  # not in a plane: re-framed
    ref = bundle_adjust(D, start, model="toa", receiver_dim=2)
    assert ref.geometry.receiver_dim == 2
    assert np.all(ref.geometry.receivers[:, 2] == 0)
    assert compare(ref.geometry, g).rmse < 1e-8
    assert np.all(ref.geometry.receiver_cov[:, 2, :] == 0)


def test_crlb_and_ellipsoids(rng):
    g = _scene(rng, 10, 20)
    b1, b2 = crlb(g, "toa", sigma=1e-3), crlb(g, "toa", sigma=2e-3)
    assert np.isclose(b2.rms, 2 * b1.rms)
    mask = rng.random((10, 20)) < 0.7
    assert crlb(g, "toa", sigma=1e-3, mask=mask).rms > b1.rms  # less data, larger bound
    radii, axes = ellipsoids(b1.sender_cov)
    assert radii.shape == (20, 3) and np.all(np.diff(radii, axis=1) <= 0)
    v = np.einsum("kd,kde,ke->k", axes[:, :, 0], b1.sender_cov, axes[:, :, 0])
    assert np.allclose(np.sqrt(v), radii[:, 0])
    with pytest.raises(InputError, match="sigma"):
        crlb(g, "toa", sigma=0.0)
    with pytest.raises(InputError, match="model"):
        crlb(g, "toe", sigma=1e-3)


def test_bad_input_raises_with_cause(rng):
    g = _scene(rng, 6, 8)
    D = g.distances()
    with pytest.raises(InputError, match="shape"):
        bundle_adjust(D[:5], g, model="toa")
    with pytest.raises(InputError, match="model"):
        bundle_adjust(D, g, model="foo")
    with pytest.raises(InputError, match="loss"):
        bundle_adjust(D, g, model="toa", loss="l2")
    with pytest.raises(InputError, match="infinite"):
        bundle_adjust(np.where(D > 1, np.inf, D), g, model="toa")
    with pytest.raises(InputError, match="sigma"):
        bundle_adjust(D, g, model="toa", sigma=-1.0)
    Dm = D.copy()
    Dm[2] = np.nan
    with pytest.raises(DegenerateError, match=r"receiver\(s\) \[2\]"):
        bundle_adjust(Dm, g, model="toa")
    Dm = D.copy()
    Dm[1:, 3] = np.nan
    with pytest.raises(DegenerateError, match=r"sender\(s\) \[3\]"):
        bundle_adjust(Dm, g, model="toa")
    line = Geometry(np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)]), g.senders)
    with pytest.raises(DegenerateError, match="collinear"):
        bundle_adjust(line.distances(), line, model="toa")


def test_unplaced_nodes_are_left_out(rng):
    g = _scene(rng, 10, 20, tdoa=True)
    M = g.tdoa() + 1e-3 * rng.normal(size=(10, 20))
    start = _perturbed(rng, g, 0.02)
    start.senders[[3, 7]] = np.nan  # a solver could not place them
    start.offsets[5] = np.nan  # unknown offset: re-initialized
    ref = bundle_adjust(M, start, model="tdoa", loss="huber", fixed={"offsets": [0]})
    geo = ref.geometry
    assert np.isnan(geo.senders[[3, 7]]).all() and np.isnan(geo.sender_cov[[3, 7]]).all()
    assert np.isnan(ref.residuals[:, [3, 7]]).all() and not ref.inliers[:, [3, 7]].any()
    assert geo.offsets[0] == start.offsets[0]
    keep = np.setdiff1d(np.arange(20), [3, 7])
    sub = Geometry(g.receivers, g.senders[keep])
    est = Geometry(geo.receivers, geo.senders[keep])
    assert compare(est, sub).rmse < 0.05
    assert ref.info["kept_senders"].tolist() == keep.tolist()


def test_sparse_path_matches_dense_and_is_robust(rng, monkeypatch):
    # the two paths of method="trf" (the default is "schur")
    import soundgeom.solvers.refine.bundle as bundle

    g = _scene(rng, 12, 40, tdoa=True)
    M = g.tdoa() + 1e-3 * rng.normal(size=(12, 40))
    M[rng.random(M.shape) < 0.1] = np.nan
    start = _perturbed(rng, g, 0.03)
    dense = bundle_adjust(M, start, model="tdoa", method="trf")
    monkeypatch.setattr(bundle, "DENSE_PARAMS", 0)  # force the sparse lsmr path
    sparse = bundle_adjust(M, start, model="tdoa", method="trf")
    assert sparse.geometry.metadata["refine"]["jacobian"] == "sparse" and sparse.success
    assert abs(sparse.cost_after - dense.cost_after) <= 1e-6 * dense.cost_after
    assert np.allclose(sparse.geometry.sender_cov, dense.geometry.sender_cov, rtol=1e-3)
    # robust (IRLS on the sparse path): same scene as test_robust_loss_rejects_outliers
    g = _scene(rng, 12, 40, tdoa=True)
    M = g.tdoa() + 1e-3 * rng.normal(size=(12, 40))
    start = _perturbed(rng, g, 0.02)
    out = rng.random(M.shape) < 0.05
    Mo = M.copy()
    Mo[out] += rng.choice([-1, 1], out.sum()) * rng.uniform(0.2, 2.0, out.sum())
    for loss in ("huber", "cauchy"):
        rob = bundle_adjust(Mo, start, model="tdoa", loss=loss, sigma=1e-3, method="trf")
        assert "IRLS" in rob.info["passes"][0]["kind"]
        assert (~rob.inliers[out]).all()
        clean = M.copy()
        clean[out] = np.nan
        base = compare(bundle_adjust(clean, start, model="tdoa", method="trf").geometry, g).rmse
        assert compare(rob.geometry, g).rmse <= 1.2 * base
