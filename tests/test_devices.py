"""Asynchronous devices (issue 13): device offsets and drift in the solver, BA and CRLB."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL

from soundgeom import solvers
from soundgeom.errors import InputError
from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare
from soundgeom.solvers.refine import bundle_adjust
from soundgeom.solvers.refine.crlb import crlb
from soundgeom.solvers.tdoa.devices import calibrate_devices, coarse_clocks

C = 343.0


def scene(seed: int, K: int = 4, per: int = 2, n: int = 30, drift: bool = True):
    """K devices x per microphones, n claps over 60 s, offsets up to 5 s, drift 50 ppm."""
    rng = np.random.default_rng(seed)
    m = K * per
    R = rng.uniform(-2, 2, (m, 3))
    S = rng.uniform(-3, 3, (n, 3))
    o = np.sort(rng.uniform(0, 60 * C, n))
    dev = np.repeat(np.arange(K), per)
    u = np.r_[0.0, rng.uniform(-5, 5, K - 1) * C]
    eps = np.r_[0.0, rng.uniform(-50, 50, K - 1) * 1e-6] if drift else np.zeros(K)
    truth = Geometry(R, S, o, receiver_devices=dev, device_offsets=u, device_drift=eps)
    D = truth.distances()
    Z = (1 + eps[dev])[:, None] * (D + o) + u[dev][:, None]
    return truth, Z


@pytest.mark.parametrize("drift", [True, False])
def test_exact_recovery(drift):
    truth, Z = scene(1, drift=drift)
    names = [f"phone{d}" for d in truth.receiver_devices]
    g = solvers.calibrate(Z, model="tdoa", devices=names, drift=drift)
    assert g.model == "tdoa-async"
    assert g.device_names == ["phone0", "phone1", "phone2", "phone3"]
    assert compare(g, truth).rmse < 1e-9
    assert np.abs(g.device_offsets - truth.device_offsets).max() < 1e-8
    assert np.abs(g.device_drift - truth.device_drift).max() < 1e-12
    assert np.abs(g.offsets - truth.offsets).max() < 1e-8
    if not drift:
        assert np.all(g.device_drift == 0)


def test_error_grows_with_noise():
    truth, Z = scene(2)
    noise = np.random.default_rng(0).normal(size=Z.shape)
    errs = []
    for s in (1e-4, 1e-3):
        g = calibrate_devices(Z + s * noise, truth.receiver_devices, drift=True)
        c = compare(g, truth)
        du = np.abs(g.device_offsets - truth.device_offsets).max()
        de = np.abs(g.device_drift - truth.device_drift).max()
        errs.append((c.receiver_rmse, du, de))
        # 1-sigma reported for every device but the reference
        assert g.device_offset_std[0] == 0 and np.all(g.device_offset_std[1:] > 0)
        assert du < 10 * s and de < 1e-6 * s / 1e-3
    assert all(b > 3 * a for a, b in zip(errs[0], errs[1]))


def test_too_few_refused():
    truth, Z = scene(3, K=5, per=1, n=30)  # 5 microphones: no minimal TDOA block
    with pytest.raises(InputError, match="too few microphones or sounds"):
        calibrate_devices(Z, truth.receiver_devices)
    truth, Z = scene(3, K=8, per=1, n=8)  # 64 entries, 64 unknowns
    with pytest.raises(InputError, match="unknowns"):
        calibrate_devices(Z, truth.receiver_devices, drift=True)
    truth, Z = scene(3)
    Z[truth.receiver_devices == 0, 2:] = np.nan  # the reference hears only 2 sounds ...
    Z[truth.receiver_devices != 0, :2] = np.nan  # ... that no other device hears
    with pytest.raises(InputError, match="shares 0 sounds"):
        calibrate_devices(Z, truth.receiver_devices)
    # one microphone per device (the xtdoa set-up): 12 x 5 has 60 entries for 61 unknowns;
    # refused, not fitted by the coplanar sub-model instead
    truth, Z = scene(3, K=12, per=1, n=5, drift=False)
    with pytest.raises(InputError, match="60 observed entries for 61 unknowns"):
        solvers.calibrate(Z, model="tdoa", devices=truth.receiver_devices)
    with pytest.raises(InputError, match="one entry per receiver"):
        calibrate_devices(Z, [0, 1])
    with pytest.raises(InputError, match="model='tdoa'"):
        solvers.calibrate(np.abs(Z), model="toa", devices=truth.receiver_devices)


def test_missing_and_outliers():
    truth, Z = scene(4, K=4, per=3, n=40)
    rng = np.random.default_rng(1)
    Zn = Z + 1e-3 * rng.normal(size=Z.shape)
    Zn[rng.random(Z.shape) < 0.1] = np.nan
    bad = [(0, 5), (4, 17), (9, 30)]
    for i, j in bad:
        Zn[i, j] += 0.8
    g = calibrate_devices(Zn, truth.receiver_devices, drift=True)
    for i, j in bad:
        assert not g.inliers[i, j]
    assert compare(g, truth).receiver_rmse < 5e-3
    assert np.abs(g.device_offsets - truth.device_offsets).max() < 5e-3
    assert np.abs(g.device_drift - truth.device_drift).max() < 0.5e-6


def test_coarse_clocks_within_array_size():
    truth, Z = scene(5)
    u, e = coarse_clocks(Z, truth.receiver_devices, True)
    assert np.abs(u - truth.device_offsets).max() < 1.0
    assert np.abs(e - truth.device_drift).max() < 2e-5


def test_bundle_adjust_async_exact_and_covariance():
    truth, Z = scene(6)
    rng = np.random.default_rng(2)
    start = Geometry(
        truth.receivers + 0.02 * rng.normal(size=truth.receivers.shape),
        truth.senders + 0.02 * rng.normal(size=truth.senders.shape),
        truth.offsets + 0.01,
        receiver_devices=truth.receiver_devices,
        device_offsets=truth.device_offsets + 0.05,
    )
    for method in ("schur", "trf"):
        r = bundle_adjust(Z, start, model="tdoa-async", drift=True, method=method)
        g = r.geometry
        assert r.success
        assert np.abs(g.device_offsets - truth.device_offsets).max() < 1e-9
        assert np.abs(g.device_drift - truth.device_drift).max() < 1e-13
        assert compare(g, truth).rmse < 1e-9
    # covariances at the optimum equal the CRLB at the truth (exact data, same sigma)
    r = bundle_adjust(Z, start, model="tdoa-async", drift=True, method="schur", sigma=1e-3)
    b = crlb(truth, "tdoa-async", sigma=1e-3, drift=True)
    np.testing.assert_allclose(r.geometry.device_offset_std, b.device_offset_std, rtol=1e-6)
    np.testing.assert_allclose(r.geometry.device_drift_std, b.device_drift_std, rtol=1e-6)
    # (the refined frame is rotated against the truth's: compare rotation invariants)
    tr = np.trace(r.geometry.receiver_cov, axis1=1, axis2=2)
    np.testing.assert_allclose(tr, np.trace(b.receiver_cov, axis1=1, axis2=2), rtol=1e-5)
    # the Schur-complement blocks equal the dense pseudo-inverse
    full = b.covariance
    np.testing.assert_allclose(full[:3, :3], b.receiver_cov[0], rtol=2e-3)  # dense: ill-conditioned
    ng = truth.m * 3 + truth.n * 4
    np.testing.assert_allclose(
        np.sqrt(np.diag(full)[ng : ng + 3]), b.device_offset_std[1:], rtol=2e-3
    )
    with pytest.raises(InputError, match="devices"):
        bundle_adjust(Z, Geometry(truth.receivers, truth.senders), model="tdoa-async")


def test_geometry_device_fields_roundtrip():
    truth, _ = scene(7)
    truth.device_names = ["a", "b", "c", "d"]
    g = Geometry.from_dict(truth.to_dict())
    assert g.device_names == truth.device_names
    np.testing.assert_array_equal(g.receiver_devices, truth.receiver_devices)
    np.testing.assert_allclose(g.device_drift, truth.device_drift)
    t = truth.transformed(scale=2.0)
    np.testing.assert_allclose(t.device_offsets, 2 * truth.device_offsets)
    np.testing.assert_allclose(t.device_drift, truth.device_drift)
    assert "device_offsets" not in Geometry(truth.receivers, truth.senders).to_dict()
    with pytest.raises(InputError, match="device_names"):
        Geometry(truth.receivers, truth.senders, device_offsets=np.zeros(4), device_names=["x"])


@pytest.mark.slow
def test_monte_carlo_ba_reaches_crlb():
    """Bundle-adjustment RMS (positions after rigid alignment, offsets, drift) is within
    10 % of the Cramér–Rao bound, for each of the three.

    How many trials 10 % needs: the RMS over ``N`` trials of ``k`` squared errors has a
    relative standard error of about ``1 / sqrt(2 N k)``; the three device offsets (and
    drifts) of this 4-device scene have ``k = 3``, so a 10 % tolerance at three standard
    errors needs ``2 N k >= 900``, i.e. ``N >= 150`` (the positions, ``k = 24``, far
    fewer). The reduced run is those 150 trials (Schur-complement BA, a few seconds);
    ``SOUNDGEOM_FULL=1`` runs 400."""
    truth, Z = scene(8)
    sigma = 1e-3
    trials = 400 if FULL else 150
    rng = np.random.default_rng(3)
    b = crlb(truth, "tdoa-async", sigma=sigma, drift=True)
    pos, du, de = [], [], []
    for _ in range(trials):
        Zn = Z + sigma * rng.normal(size=Z.shape)
        r = bundle_adjust(Zn, truth, model="tdoa-async", drift=True, method="schur")
        g = r.geometry
        c = compare(g, truth)
        pos.append(c.receiver_errors**2)
        du.append((g.device_offsets - truth.device_offsets)[1:] ** 2)
        de.append((g.device_drift - truth.device_drift)[1:] ** 2)
    rms = np.sqrt(np.mean(pos))
    assert abs(rms / b.receiver_rms - 1) < 0.1
    for est, bound in ((du, b.device_offset_std[1:]), (de, b.device_drift_std[1:])):
        ratio = np.sqrt(np.mean(est)) / np.sqrt(np.mean(bound**2))
        assert abs(ratio - 1) < 0.1, ratio


def test_one_microphone_per_device_restarts_keep_the_lowest_cost():
    """Every microphone on its own clock (the xtdoa set-up): RESTARTS seeded runs, the
    lowest robust cost wins; devices with several microphones run once."""
    from soundgeom.solvers.tdoa.devices import RESTARTS

    truth, Z = scene(9, K=12, per=1, n=20, drift=False)
    Zn = Z + 1e-3 * np.random.default_rng(0).normal(size=Z.shape)
    g = solvers.calibrate(Zn, model="tdoa", devices=truth.receiver_devices)
    meta = g.metadata["devices"]
    assert meta["restarts"] == RESTARTS > 1
    assert len(meta["restart_costs"]) == RESTARTS
    assert meta["restart_costs"][meta["restart_chosen"]] == min(meta["restart_costs"])
    assert compare(g, truth).receiver_rmse < 5e-3
    truth, Z = scene(9, K=6, per=2, n=20, drift=False)
    g = calibrate_devices(Z, truth.receiver_devices)
    assert g.metadata["devices"]["restarts"] == 1
