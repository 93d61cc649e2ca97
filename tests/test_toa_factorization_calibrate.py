"""Robust TOA calibration (solvers.toa.calibrate): synthetic outliers, planar, real table data."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import table_experiment

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.toa import calibrate


def scene(seed: int, planar: bool, m=12, n=30, sigma=0.01, outl=0.03, miss=0.03):
    rng = np.random.default_rng(seed)
    r, s = rng.uniform(0, 4, (m, 3)), rng.uniform(0, 4, (n, 3))
    if planar:
        r[:, 2] = 0.0
        s[:, 2] = rng.uniform(0.3, 2.0, n)
    g = Geometry(r, s, receiver_dim=2 if planar else None)
    D = g.distances() + sigma * rng.normal(size=(m, n))
    out = rng.random(D.shape) < outl
    D[out] += rng.uniform(0.2, 2.0, out.sum())
    D[rng.random(D.shape) < miss] = np.nan
    out &= np.isfinite(D)
    return g, D, out


@pytest.mark.parametrize("planar", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_outliers_missing_noise(seed, planar):
    truth, D, out = scene(seed, planar)
    g = calibrate(D, dim=3, receiver_dim=2 if planar else None)
    c = compare(g, truth)
    assert c.receiver_rmse < 0.03
    assert not (g.inliers & out).any()
    assert (g.inliers | out | ~np.isfinite(D)).mean() > 0.99
    if planar:
        assert g.receiver_dim == 2 and np.all(g.receivers[:, 2] == 0)


@pytest.mark.parametrize("planar", [False, True])
def test_exact(planar):
    truth, _, _ = scene(4, planar)
    g = calibrate(truth.distances(), dim=3, receiver_dim=2 if planar else None)
    assert compare(g, truth).rmse < 1e-8
    # either role: few receivers, many senders
    t2 = Geometry(truth.senders[:4], truth.receivers) if not planar else None
    if t2 is not None:
        g2 = calibrate(t2.distances(), dim=3)
        assert g2.metadata["minimal_problem"] == "4r/10s"
        assert compare(g2, t2).rmse < 1e-8


def test_table_experiments():
    for k, paper in ((1, 0.0235), (2, 0.0395)):
        D, V = table_experiment(k)
        g = calibrate(D, dim=3, receiver_dim=2)
        ref = Geometry(V[:7], V[7:])
        c = compare(g, ref, scale=True, direction="reference_to_estimate")
        assert c.rmse <= 1.05 * paper  # paper's RMSE over all 11 points


def test_bad_input():
    _, D, _ = scene(0, False)
    with pytest.raises(InputError, match="too few"):
        calibrate(D[:5, :5], dim=3)
    with pytest.raises(InputError, match="negative"):
        calibrate(-D, dim=3)
    with pytest.raises(InputError, match="receiver_dim"):
        calibrate(D, dim=3, receiver_dim=1)
    with pytest.raises(InputError, match="sigma"):
        calibrate(D, dim=3, sigma=0.0)


def test_coplanar_receivers_without_receiver_dim_name_the_cause():
    truth, _, _ = scene(2, True)
    with pytest.raises(DegenerateError, match="coplanar"):
        calibrate(truth.distances(), dim=3)
