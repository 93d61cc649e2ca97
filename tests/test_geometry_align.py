"""Geometry result type, Procrustes alignment and error metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundgeom.solvers import Geometry, InputError
from soundgeom.solvers.align import compare, node_errors, procrustes, relative_errors, rmse
from soundgeom.solvers.synthetic import lower_dim_scene


def random_rotation(rng, d, proper=True):
    Q, R = np.linalg.qr(rng.normal(size=(d, d)))
    Q = Q * np.sign(np.diag(R))
    if proper and np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def test_geometry_shapes_and_model():
    g = Geometry(np.zeros((3, 2)), [[3.0, 4.0]], offsets=[0.5])
    assert (g.m, g.n, g.dim) == (3, 1, 2)
    np.testing.assert_allclose(g.distances(), [[5.0]] * 3)
    np.testing.assert_allclose(g.tdoa(), [[5.5]] * 3)
    assert g.points.shape == (4, 2)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"receivers": np.zeros((3, 3)), "senders": np.zeros((2, 2))}, "same dimension"),
        ({"receivers": np.zeros((3, 3, 1)), "senders": np.zeros((2, 3))}, "shape"),
        ({"receivers": np.zeros((3, 3)), "senders": np.zeros((2, 3)), "offsets": [1.0]}, "(2,)"),
        (
            {"receivers": np.zeros((3, 3)), "senders": np.zeros((2, 3)), "receiver_dim": 4},
            "receiver_dim",
        ),
        (
            {"receivers": np.zeros((3, 3)), "senders": np.zeros((2, 3)), "sender_names": ["a"]},
            "sender_names",
        ),
    ],
)
def test_geometry_rejects_bad_input(kw, match):
    with pytest.raises(InputError, match=match):
        Geometry(**kw)


def test_tdoa_needs_offsets():
    with pytest.raises(InputError, match="no offsets"):
        Geometry(np.zeros((2, 3)), np.ones((2, 3))).tdoa()


def test_geometry_dict_roundtrip_through_json():
    g = lower_dim_scene(6, 3, 2, seed=1)
    g.offsets = np.array([0.1, np.nan, 0.3])
    g.inliers = np.ones((6, 3), bool)
    g.metadata = {"solver": "x", "n": np.int64(3)}
    back = Geometry.from_dict(json.loads(json.dumps(g.to_dict())))
    np.testing.assert_array_equal(back.receivers, g.receivers)
    np.testing.assert_array_equal(back.offsets, g.offsets)  # NaN survives as null
    assert back.inliers.dtype == bool and back.receiver_dim == 2
    assert back.metadata == {"solver": "x", "n": 3}


def test_transformed_maps_points_offsets_and_covariances(rng):
    g = Geometry(rng.normal(size=(4, 3)), rng.normal(size=(2, 3)), offsets=[1.0, 2.0])
    g.sender_cov = np.stack([np.diag([1.0, 2.0, 3.0])] * 2)
    R = random_rotation(rng, 3)
    t = rng.normal(size=3)
    h = g.transformed(R, t, 2.0)
    np.testing.assert_allclose(h.receivers, 2 * g.receivers @ R.T + t)
    np.testing.assert_allclose(h.offsets, [2.0, 4.0])
    np.testing.assert_allclose(h.sender_cov[0], 4 * R @ np.diag([1.0, 2, 3]) @ R.T)
    np.testing.assert_allclose(h.distances(), 2 * g.distances())


@settings(max_examples=30, deadline=None)
@given(
    d=st.integers(2, 4),
    k=st.integers(5, 20),
    scale=st.booleans(),
    reflect=st.booleans(),
    seed=st.integers(0, 2**31 - 1),
)
def test_procrustes_recovers_known_transform(d, k, scale, reflect, seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(k, d))
    R = random_rotation(rng, d, proper=not reflect)
    if reflect and np.linalg.det(R) > 0:
        R[:, 0] *= -1
    s = float(rng.uniform(0.5, 2.0)) if scale else 1.0
    t = rng.normal(size=d)
    Y = s * X @ R.T + t
    T = procrustes(X, Y, scale=scale, reflection=reflect)
    np.testing.assert_allclose(T.apply(X), Y, atol=1e-9)
    assert T.is_reflection == reflect
    if reflect:  # without permission to reflect, the best proper fit leaves a residual
        assert rmse(procrustes(X, Y, scale=scale, reflection=False).apply(X), Y) > 1e-3


def test_procrustes_ignores_nan_rows_and_validates(rng):
    X = rng.normal(size=(6, 3))
    Y = X + 1.0
    Y[2] = np.nan
    T = procrustes(X, Y)
    np.testing.assert_allclose(T.translation, np.ones(3), atol=1e-12)
    with pytest.raises(InputError, match="same shape"):
        procrustes(X, Y[:3])


def test_metrics():
    a = np.zeros((2, 3))
    b = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(node_errors(a, b), [5.0, 0.0])
    assert rmse(a, b) == pytest.approx(np.sqrt(12.5))
    np.testing.assert_allclose(relative_errors(b[:1] * 1.1, b[:1]), [0.1])


def test_compare_resolves_per_sender_mirror_in_rigid_and_similarity(rng):
    truth = lower_dim_scene(10, 12, 2, seed=3)  # 12 senders: iterative sign resolution
    for n_send in (4, 12):  # exhaustive (<= 6) and iterative paths
        t = Geometry(truth.receivers, truth.senders[:n_send], receiver_dim=2)
        est = t.copy()
        flip = rng.random(n_send) < 0.5
        est.senders[flip, 2] *= -1
        R = random_rotation(rng, 3)
        ref = t.transformed(R, rng.normal(size=3), 3.0)  # reference in another frame/scale
        c = compare(est, ref, scale=True, direction="reference_to_estimate")
        assert c.rmse < 1e-9
        # the recovered pattern equals the applied one up to one global mirror
        got = c.sender_signs == -1
        assert np.array_equal(got, flip) or np.array_equal(got, ~flip)
        c2 = compare(est, ref, scale=True)
        assert c2.rmse < 1e-9 and c2.transform.scale == pytest.approx(3.0)
        # without mirror resolution the error is visible
        assert flip.any() and not flip.all()  # (the seed flips some senders, not all)
        c3 = compare(est, ref, scale=True, mirror_senders=False)
        assert c3.rmse > 1e-3


def test_compare_rejects_mismatched_geometries():
    a = lower_dim_scene(6, 3, 2, seed=0)
    b = lower_dim_scene(6, 4, 2, seed=0)
    with pytest.raises(InputError, match="reference has"):
        compare(a, b)
    with pytest.raises(InputError, match="direction"):
        compare(a, a, direction="sideways")
