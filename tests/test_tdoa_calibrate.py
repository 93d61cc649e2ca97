"""Robust TDOA calibration: real chirp data, synthetic outliers, planar receivers."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL, chirps_data1

from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare, procrustes, rmse
from soundgeom.solvers.errors import SolveError
from soundgeom.solvers.tdoa import calibrate
from soundgeom.solvers.tdoa._extend import locate


def synthetic(seed: int, m=15, n=30, sigma=0.01, miss=0.02, outl=0.02, planar=False):
    """Receivers and senders uniform in a 4 x 4 x 2.5 m room, gross outliers 0.2-2 m."""
    rng = np.random.default_rng(seed)
    box = np.array([4.0, 4.0, 2.5])
    r = rng.uniform(0, 1, (m, 3)) * box
    s = rng.uniform(0, 1, (n, 3)) * box
    if planar:
        r[:, 2] = 0.0
        s[:, 2] = rng.uniform(0.3, 2.0, n)
    g = Geometry(r, s, rng.uniform(-2, 2, n), receiver_dim=2 if planar else None)
    Z = g.tdoa() + sigma * rng.normal(size=(m, n))
    idx = rng.permutation(m * n)
    nm, no = round(miss * m * n), round(outl * m * n)
    out = np.zeros(m * n, bool)
    out[idx[nm : nm + no]] = True
    out = out.reshape(m, n)
    Z.ravel()[idx[:nm]] = np.nan
    Z[out] += rng.choice([-1, 1], no) * rng.uniform(0.2, 2, no)
    return g, Z, out


def test_real_chirps_data1():
    Z, rgt = chirps_data1()
    g = calibrate(Z, dim=3)
    T = procrustes(g.receivers, rgt, reflection=True)  # rigid, no rescaling
    err = rmse(T.apply(g.receivers), rgt)
    assert err <= 0.045, err  # acceptance: 5 cm; measured 3.7 cm
    # (its time, 0.5-0.8 s, is measured by scripts/bench_solvers.py against a baseline)
    # the entries far off even with the true microphones are mostly flagged
    X, _ = locate(rgt, Z.T, np.ones(Z.T.shape, bool), tdoa=True, threshold=0.03, samples=50)
    r_gt = np.abs(Z - (np.linalg.norm(rgt[:, None] - X[None, :, :3], axis=2) + X[:, 3]))
    gross = r_gt > 0.3
    assert (~g.inliers[gross]).mean() >= 0.7
    assert 0.8 < g.inliers.mean() < 0.97
    assert g.metadata["minimal_problem"] == "9r/5s"


@pytest.mark.parametrize("seed", range(6 if FULL else 3))
def test_synthetic_15x30_noise_missing_outliers(seed):
    truth, Z, out = synthetic(seed)
    g = calibrate(Z, dim=3)
    c = compare(g, truth)
    assert c.receiver_rmse <= 0.02
    assert not (g.inliers & out).any()  # no outlier kept
    obs = np.isfinite(Z)
    assert (g.inliers | ~obs | out).mean() > 0.99  # and almost no good entry lost
    assert np.isnan(g.residuals[~obs]).all()


def test_exact_data_with_missing_entries():
    rng = np.random.default_rng(1)
    truth = Geometry(rng.uniform(0, 4, (12, 3)), rng.uniform(0, 4, (30, 3)), rng.uniform(-1, 1, 30))
    Z = truth.tdoa()
    Z[rng.random(Z.shape) < 0.05] = np.nan
    g = calibrate(Z, dim=3)
    assert compare(g, truth).rmse < 1e-8
    assert np.abs(g.offsets - truth.offsets).max() < 1e-8  # the offsets are absolute
    assert g.inliers.sum() == np.isfinite(Z).sum()


def test_noise_error_grows():
    errs = []
    for sigma in (1e-3, 1e-2):
        truth, Z, _ = synthetic(3, sigma=sigma, outl=0.0)
        errs.append(compare(calibrate(Z, dim=3, sigma=sigma), truth).receiver_rmse)
    assert errs[0] < errs[1] < 0.03


def test_planar_receivers():
    truth, Z, out = synthetic(2, m=12, n=40, sigma=0.002, planar=True)
    g = calibrate(Z, dim=3, receiver_dim=2)
    assert g.receiver_dim == 2 and np.all(g.receivers[:, 2] == 0)
    c = compare(g, truth)
    assert c.receiver_rmse < 0.05
    assert not (g.inliers & out).any()
    exact = calibrate(truth.tdoa(), dim=3, receiver_dim=2)
    assert compare(exact, truth).rmse < 1e-8


def test_bad_input():
    _, Z, _ = synthetic(0)
    with pytest.raises(InputError, match="too few"):
        calibrate(Z[:5], dim=3)
    with pytest.raises(InputError, match="sigma"):
        calibrate(Z, dim=3, sigma=-1.0)
    with pytest.raises(InputError, match="shape"):
        calibrate(Z[0], dim=3)
    with pytest.raises(InputError, match="receiver_dim"):
        calibrate(Z, dim=3, receiver_dim=1)
    Zm = Z.copy()
    Zm[:, 4:] = np.nan
    with pytest.raises(SolveError, match=r"no solvable minimal problem.*only 4 senders"):
        calibrate(Zm, dim=3)


def test_two_dimensional():
    rng = np.random.default_rng(0)
    truth = Geometry(rng.uniform(0, 4, (10, 2)), rng.uniform(0, 4, (30, 2)), rng.uniform(-1, 1, 30))
    Z = truth.tdoa() + 0.005 * rng.normal(size=(10, 30))
    out = rng.random(Z.shape) < 0.02
    Z[out] += 1.0
    g = calibrate(Z, dim=2)
    assert g.metadata["minimal_problem"] == "7r/4s"
    assert compare(g, truth).receiver_rmse < 0.03
    assert not (g.inliers & out).any()
    assert compare(calibrate(truth.tdoa(), dim=2), truth).rmse < 1e-8


def test_coplanar_microphones_without_receiver_dim_name_the_cause():
    truth, _, _ = synthetic(4, m=10, n=30, planar=True)
    with pytest.raises(DegenerateError, match=r"coplanar.*receiver_dim=2"):
        calibrate(truth.tdoa(), dim=3)
