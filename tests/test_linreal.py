"""Issue 14's held-out case in reduced form: a linear MEMS array (3 cm pitch) and loudspeakers
in one horizontal plane, real-level detection noise, real transducers in an office."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from soundgeom.pipeline.lowdim import axial_frame, compare_axial
from soundgeom.solvers import Geometry, calibrate
from soundgeom.solvers.align import compare
from soundgeom.solvers.refine.schur import refine_nodes

LATENCY_M = 0.0025 * 343.0


def _detections(rng, D, sd=0.01, k=3):
    """Detected distances: ~1 cm RMS per entry and a few 3-4 cm errors (issue 14's level)."""
    E = sd * rng.standard_normal(D.shape)
    idx = rng.choice(D.size, k, replace=False)
    E.flat[idx] = rng.uniform(0.03, 0.04, k) * rng.choice([-1, 1], k)
    return D + E


def _scene(m, n, dz, seed):
    from soundgeom.pipeline.synth.simrirs import linear_office

    return linear_office(m, n, speaker_height=1.0 + dz, seed=seed)


def _ls_from_truth(D, R, S, latency, mask):
    """Least squares of the collinear model (and the latency) started from the truth."""
    Ra, Sa = axial_frame(R, S)
    m, n = D.shape
    I, J = np.nonzero(mask)

    def fun(x):
        t, a, rho = x[:m], x[m : m + n], x[m + n : m + 2 * n]
        return np.hypot(t[I] - a[J], rho[J]) + x[-1] - D[I, J]

    x0 = np.r_[Ra[:, 0], Sa[:, 0], Sa[:, 1], latency]
    r = least_squares(fun, x0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    x = r.x
    z = np.zeros(m)
    senders = np.column_stack([x[m : m + n], np.abs(x[m + n : m + 2 * n]), np.zeros(n)])
    g = Geometry(np.column_stack([x[:m], z, z]), senders)
    return g, float(np.sqrt(np.mean(r.fun**2))), float(x[-1])


@pytest.mark.parametrize("dz", [0.0, 0.5])
def test_linear_array_chain_reaches_the_least_squares_optimum(dz):
    """20 microphones 3 cm apart, 7 speakers in a plane (that of the line, or 0.5 m above),
    5 mm detection noise with 3-4 cm errors and a 2.5 ms latency: the robust chain ends at
    the least-squares optimum started from the truth on the same entries: a least-squares
    refinement from its (Huber) result reaches it, and the Huber loss moves it within the
    latency's 1-sigma along the flat latency-scale valley of a line. Measured: microphones
    0.40 vs 0.35 cm (1 cm noise at this size leaves the latency undetermined, 1-sigma
    0.7-40 m, and the optimum 1.5-18 cm off)."""
    rng = np.random.default_rng(7)
    R, S = _scene(20, 7, dz, seed=3)
    D = _detections(rng, np.linalg.norm(R[:, None] - S[None], axis=2), sd=0.005) + LATENCY_M
    g = calibrate(D, "toa", receiver_dim=1, latency=True)
    assert g.model == "toa-receivers-collinear"
    ls, res_ls, lat_ls = _ls_from_truth(D, R, S, LATENCY_M, g.inliers)
    # the chain's (Huber) fit is in the basin of the least-squares optimum ...
    f = refine_nodes(D, g.receivers[:, :2], g.senders[:, :2], mask=g.inliers, receiver_dim=1,
                     latency=g.latency_m, max_iter=500)  # fmt: skip
    res_f = D - np.linalg.norm(f.receivers[:, None] - f.senders[None], axis=2) - f.latency
    assert np.sqrt(np.mean(res_f[g.inliers] ** 2)) == pytest.approx(res_ls, rel=1e-6)
    assert f.latency == pytest.approx(lat_ls, abs=1e-4)
    # ... and close to it
    assert abs(g.latency_m - lat_ls) < g.latency_std_m
    err_g = compare_axial(g, R, S).receiver_rmse
    err_ls = compare_axial(ls, R, S).receiver_rmse
    assert err_g == pytest.approx(err_ls, abs=1e-3)
    assert err_g < 0.006


def test_sender_clamped_into_the_receivers_line_is_not_held_there():
    """A sender at height 0 above the receivers' line (where the linear solver clamps a
    negative squared height) is a stationary point of the cost in its height; the bundle
    adjustment leaves it and reaches the least-squares optimum of the latency model."""
    rng = np.random.default_rng(1)
    R = np.column_stack([0.03 * np.arange(24), np.zeros(24)])
    S = np.array([[1.7, 0.25], [0.3, 1.6], [-0.9, 1.1], [0.4, -1.9], [1.5, -1.2], [-1.2, -0.6]])
    D = np.linalg.norm(R[:, None] - S[None], axis=2) + 0.5 + 0.005 * rng.standard_normal((24, 6))
    S0 = np.abs(S)
    S0[0, 1] = 0.0  # clamped into the line
    f = refine_nodes(D, R, S0, receiver_dim=1, latency=0.5, max_iter=500)
    res = D - np.linalg.norm(f.receivers[:, None] - f.senders[None], axis=2) - f.latency
    _, res_ls, _ = _ls_from_truth(
        D, np.pad(R, ((0, 0), (0, 1))), np.pad(S, ((0, 0), (0, 1))), 0.5, np.ones(D.shape, bool)
    )
    assert abs(f.senders[0, 1]) > 0.05
    assert np.sqrt(np.mean(res**2)) == pytest.approx(res_ls, rel=1e-6)


def test_compare_axial_keeps_the_axis():
    """Speakers' reference points 3 cm off their acoustic centres do not tilt the line: the
    collinear gauge is a shift along the axis and its reversal only."""
    rng = np.random.default_rng(2)
    R, S = _scene(12, 5, 0.3, seed=1)
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    g = calibrate(D, "toa", receiver_dim=1)
    towards = R.mean(axis=0) - S
    S_ref = S - 0.03 * towards / np.linalg.norm(towards, axis=1, keepdims=True)  # reference points
    S_ref[:, :2] += 0.005 * rng.standard_normal((5, 2))
    c = compare_axial(g, R, S_ref)
    assert c.receiver_rmse < 2e-4  # the speakers shift it along the axis only
    assert 0.02 < c.sender_rmse < 0.05
    assert np.allclose(c.estimate.receivers[:, 1:], 0.0)
    Ra, Sa = axial_frame(R, S_ref)
    rigid = compare(g, Geometry(Ra, Sa), reflection=True)
    assert rigid.receiver_rmse > 10 * c.receiver_rmse  # what the 3-D rigid alignment did


def test_latency_auto_chooses_the_collinear_model_with_the_latency():
    """With the latency left out, only the freer 3-D model absorbs it: the sub-model is
    chosen with the latency fitted (12 x 5, exact distances plus a 2.5 ms delay)."""
    R, S = _scene(12, 5, 0.0, seed=0)
    D = np.linalg.norm(R[:, None] - S[None], axis=2) + LATENCY_M
    g = calibrate(D, "toa", latency="auto")
    assert g.model == "toa-receivers-collinear"
    assert g.metadata["model_choice"]["latency"]["estimated"]
    assert g.latency_m == pytest.approx(LATENCY_M, abs=1e-6)
    assert compare_axial(g, R, S).receiver_rmse < 1e-5


@pytest.mark.slow
def test_linear_office_measured_responses_end_to_end(tmp_path):
    """Simulated office responses with real transducers (directivity, band-limited
    loudspeaker, acoustic centre 3 cm off, 2.5 ms latency) in the measured-responses format,
    a sweep per speaker at 40 dB, ``process`` with default settings: collinear, the latency
    estimated, microphones within 3 mm."""
    from soundgeom.pipeline.process import process
    from soundgeom.pipeline.synth.measured import make_measured
    from soundgeom.pipeline.synth.simrirs import save_rirs, simulate_rirs

    R, S = _scene(12, 5, 0.4, seed=0)
    rirs = simulate_rirs(R, S, rt60=0.6, max_order=3, length_s=0.1)
    save_rirs(rirs, tmp_path / "rirs.npz")
    make_measured(tmp_path / "rirs.npz", tmp_path / "rec", snr_db=40.0)
    s = process(tmp_path / "rec", out=tmp_path / "out", plots=False).summary
    assert s.model == "toa-receivers-collinear"
    assert s.latency_s == pytest.approx(0.0025, abs=5e-5)
    assert s.rmse_mics_m < 0.003
