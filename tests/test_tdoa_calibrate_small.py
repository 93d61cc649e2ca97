"""Robust TDOA calibration with few receivers: polynomial minimal problems in RANSAC.

7 or 8 receivers in 3-D (7r/6s), 6 in 3-D (6r/8s), 5 or 6 in 2-D (5r/6s).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL

from soundgeom.solvers import Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.tdoa import calibrate
from soundgeom.solvers.tdoa._small import _extend_offsets, small_hypotheses


def small_case(seed: int, m=8, n=30, noise=1e-3, outl=0.0):
    """Receivers 0.3-1.5 m apart in a 1.2 m cube, senders 1-2 m from its centre."""
    rng = np.random.default_rng(seed)
    while True:
        r = rng.uniform(-0.6, 0.6, (m, 3))
        dd = np.linalg.norm(r[:, None] - r[None], axis=2)[np.triu_indices(m, 1)]
        if dd.min() >= 0.3 and dd.max() <= 1.5:
            break
    u = rng.normal(size=(n, 3))
    s = u / np.linalg.norm(u, axis=1)[:, None] * rng.uniform(1, 2, (n, 1))
    g = Geometry(r, s, rng.uniform(-3, 3, n))
    Z = g.tdoa() + noise * rng.normal(size=(m, n))
    out = np.zeros((m, n), bool)
    no = round(outl * m * n)
    out.ravel()[rng.permutation(m * n)[:no]] = True
    Z[out] += rng.choice([-1, 1], no) * rng.uniform(0.2, 2, no)
    return g, Z, out


def mic_rmse(est: Geometry, truth: Geometry) -> float:
    """Microphone RMS error (metres) after a rigid alignment (mirror allowed) of the mics."""
    none = np.zeros((0, truth.receivers.shape[1]))
    return compare(
        Geometry(est.receivers, none), Geometry(truth.receivers, none), reflection=True
    ).receiver_rmse


def test_offset_extension_is_exact():
    g, Z, _ = small_case(0, m=7, n=12, noise=0.0)
    oj, res = _extend_offsets(Z[:, :6], g.offsets[:6], Z[:, 6:], 3)
    assert np.abs(oj - g.offsets[6:]).max() < 1e-9
    assert res.max() < 1e-9
    hyps = small_hypotheses(Z, np.isfinite(Z), np.arange(7), np.arange(6), 3)
    assert hyps, "no hypothesis from an exact block"
    best = min(np.abs(h[2].offsets - g.offsets[h[1]]).max() for h in hyps)
    assert best < 1e-8


@pytest.mark.parametrize("m", [8, 7])
def test_exact(m):
    g, Z, _ = small_case(1, m=m, noise=0.0)
    e = calibrate(Z, dim=3)
    assert e.metadata["minimal_problem"] == "7r/6s"
    assert mic_rmse(e, g) <= 1e-6
    assert np.abs(e.residuals).max() < 1e-6


@pytest.mark.parametrize("seed", range(4 if FULL else 2))
def test_noise_8x30(seed):
    g, Z, _ = small_case(seed, noise=1e-3)
    e = calibrate(Z, dim=3)
    err = mic_rmse(e, g)
    assert err <= 0.01, err  # measured 1.5-6 mm
    # error grows with the noise, no blow-up
    _, Z2, _ = small_case(seed, noise=1e-4)
    assert mic_rmse(calibrate(Z2, dim=3), g) < err


@pytest.mark.parametrize("seed", range(4 if FULL else 2))
def test_outliers_8x30(seed):
    g, Z, out = small_case(seed, noise=1e-3, outl=0.03)
    e = calibrate(Z, dim=3)
    err = mic_rmse(e, g)
    assert err <= 0.02, err
    assert not (e.inliers & out).any()
    assert e.inliers.sum() >= 0.85 * (~out).sum()


def test_too_few_receivers_or_senders():
    _, Z, _ = small_case(0, m=8, n=30, noise=0.0)
    with pytest.raises(InputError, match="7 receivers and 6 senders, or 6 receivers and 8"):
        calibrate(Z[:5], dim=3)
    with pytest.raises(InputError, match="need at least"):
        calibrate(Z[:, :5], dim=3)
    with pytest.raises(InputError, match="need at least"):
        calibrate(Z[:6, :7], dim=3)  # 6 receivers need 8 senders
    with pytest.raises(InputError, match="5 receivers and 6 senders"):
        calibrate(Z[:4, :10], dim=2)


@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_six_receivers_6r8s(noise):
    g, Z, _ = small_case(1, m=6, n=24, noise=noise)
    e = calibrate(Z, dim=3)
    assert e.metadata["minimal_problem"] == "6r/8s"
    err = mic_rmse(e, g)
    if noise == 0:
        assert err <= 1e-6 and np.abs(e.residuals).max() < 1e-6
    else:
        assert err <= 0.01, err  # measured 0.8-1.1 mm at 1 mm noise
        assert e.inliers.mean() >= 0.95


@pytest.mark.parametrize("size", [(7, 6), (6, 8), (8, 8)])
def test_few_senders_solve_each_block_once(size, monkeypatch):
    # with the minimal number of senders the RANSAC draws repeat a few blocks: each is
    # solved once (solving every draw again took 20-70 s)
    import importlib
    import math

    cal = importlib.import_module(
        "soundgeom.solvers.tdoa.calibrate"
    )  # the module, not the function

    calls = []
    real = cal.small_hypotheses
    monkeypatch.setattr(cal, "small_hypotheses", lambda *a: calls.append(1) or real(*a))
    m, n = size
    g, Z, _ = small_case(2, m=m, n=n, noise=1e-3)
    e = calibrate(Z, dim=3)
    mr, ns = importlib.import_module("soundgeom.solvers.tdoa._small").small_size(m, 3)
    blocks = math.comb(m, mr) * math.comb(n, ns)
    assert 0 < len(calls) <= min(blocks, e.metadata["ransac_iterations"])
    if blocks == 1:  # 7 x 6, 6 x 8: one block, drawn every iteration, solved once
        assert len(calls) == 1 < e.metadata["ransac_iterations"]
    assert mic_rmse(e, g) < 0.03


@pytest.mark.parametrize("m", [6, 8])
def test_noise_estimate_counts_the_spare_equations(m):
    # 6 x 24: 144 entries, 108 parameters; the residuals are half the noise, so a raw
    # robust sigma (0.38 mm here) flagged 9 % of clean entries and dropped two senders
    g, Z, _ = small_case(0, m=m, n=24, noise=1e-3)
    e = calibrate(Z, dim=3)
    assert mic_rmse(e, g) <= 0.005
    assert 0.6e-3 <= e.metadata["sigma_m"] <= 1.5e-3, e.metadata["sigma_m"]
    assert e.inliers.mean() >= 0.98
    assert np.isfinite(e.senders).all()


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(2 if FULL else 1))
def test_six_receivers_outliers(seed):
    g, Z, out = small_case(seed, m=6, n=30, noise=1e-3, outl=0.03)
    e = calibrate(Z, dim=3)
    assert mic_rmse(e, g) <= 0.02  # measured 2.4-4.8 mm
    assert not (e.inliers & out).any()


@pytest.mark.parametrize("m", [5, 6])
def test_plane_5r6s(m, rng):
    r = rng.uniform(-1, 1, (m, 2))
    g = Geometry(r, rng.uniform(-3, 3, (30, 2)), rng.uniform(-2, 2, 30))
    errs = []
    for noise in (0.0, 1e-4, 1e-3):
        e = calibrate(g.tdoa() + noise * rng.normal(size=(m, 30)), dim=2)
        assert e.metadata["minimal_problem"] == "5r/6s"
        errs.append(mic_rmse(e, g))
    assert errs[0] < 1e-6
    assert errs[1] < errs[2] < 0.01


@pytest.mark.slow
def test_claps_end_to_end(tmp_path):
    from soundgeom.pipeline.process import process
    from soundgeom.pipeline.synth import make_scenario

    make_scenario("claps", tmp_path / "claps", seed=0, fs=16000)
    res = process(tmp_path / "claps", plots=False)
    err = res.summary.rmse_mics_m
    assert err <= 0.02, err  # measured 0.10 cm


@pytest.mark.slow
def test_claps_six_microphones_end_to_end(tmp_path):
    from soundgeom.pipeline.process import process
    from soundgeom.pipeline.synth import make_scenario

    rec = make_scenario("claps", tmp_path / "claps", seed=0, fs=16000)
    s = (rec / "session.toml").read_text()
    (rec / "session.toml").write_text("microphones = [0, 1, 2, 3, 4, 5]\n" + s)
    res = process(rec, plots=False)
    assert res.geometry.metadata["minimal_problem"] == "6r/8s"
    assert res.geometry.receivers.shape[0] == 6
    err = res.summary.rmse_mics_m
    assert err <= 0.02, err
