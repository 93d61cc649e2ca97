"""The Schur-complement Levenberg–Marquardt of solvers.refine (method="schur", refine_nodes).

It is the one bundle adjustment of the robust calibrations: tests that it reaches the
same optimum as least_squares, handles fixed / NaN / planar nodes, and that tdoa.calibrate
and toa.calibrate go through it (the real chirp data as a regression bound).
"""

from __future__ import annotations

import importlib
import importlib.util

import numpy as np
import pytest
from conftest import chirps_data1

import soundgeom.solvers.refine.schur as schur_mod
from soundgeom.solvers import Geometry, InputError
from soundgeom.solvers.align import compare, procrustes, rmse
from soundgeom.solvers.refine import bundle_adjust
from soundgeom.solvers.refine.bundle import ROBUST_C
from soundgeom.solvers.refine.schur import refine_nodes, robust_cost


def _scene(rng, m, n, tdoa):
    o = rng.uniform(-1, 1, n) if tdoa else None
    return Geometry(rng.uniform(-1, 1, (m, 3)), rng.uniform(-2, 2, (n, 3)), offsets=o)


def _start(rng, g, eps=0.03):
    o = None if g.offsets is None else g.offsets + eps * rng.normal(size=g.n)
    return Geometry(
        g.receivers + eps * rng.normal(size=g.receivers.shape),
        g.senders + eps * rng.normal(size=g.senders.shape),
        offsets=o,
    )


def _measure(g, model):
    return g.distances() if model == "toa" else g.tdoa()


@pytest.mark.parametrize("model", ["toa", "tdoa"])
def test_exact_data_recovers_ground_truth(rng, model):
    g = _scene(rng, 9, 20, model == "tdoa")
    M = _measure(g, model)
    M[rng.random(M.shape) < 0.1] = np.nan
    ref = bundle_adjust(M, _start(rng, g), model=model, method="schur")
    assert ref.success and ref.geometry.metadata["refine"]["jacobian"] == "schur"
    assert compare(ref.geometry, g).rmse < 1e-9
    assert np.nanmax(np.abs(ref.residuals)) < 1e-10
    st = _start(rng, g)
    fit = refine_nodes(M, st.receivers, st.senders, st.offsets)
    assert compare(Geometry(fit.receivers, fit.senders, offsets=fit.offsets), g).rmse < 1e-9
    assert fit.result.status > 0 and fit.result.message


@pytest.mark.parametrize(
    ("model", "loss"), [("toa", "linear"), ("tdoa", "linear"), ("tdoa", "huber")]
)
def test_same_optimum_as_least_squares(rng, model, loss):
    g = _scene(rng, 10, 30, model == "tdoa")
    M = _measure(g, model) + 1e-3 * rng.normal(size=(g.m, g.n))
    if loss != "linear":
        M[rng.random(M.shape) < 0.03] += 0.5
    start = _start(rng, g)
    a = bundle_adjust(M, start, model=model, loss=loss, method="trf")
    b = bundle_adjust(M, start, model=model, loss=loss, method="schur")
    assert b.success
    # the final pass reaches the same cost; robust scale re-estimates between the robust
    # passes agree to ~1e-5 (the MAD is sensitive to weakly determined directions)
    assert np.isclose(a.info["passes"][-1]["cost"], b.info["passes"][-1]["cost"], rtol=1e-8)
    assert np.isclose(a.cost_after, b.cost_after, rtol=1e-3)
    assert np.array_equal(a.inliers, b.inliers)
    # same geometry up to the gauge (schur leaves it free)
    T = procrustes(b.geometry.points, a.geometry.points)
    assert np.abs(T.apply(b.geometry.points) - a.geometry.points).max() < 1e-7
    assert np.isclose(a.sigma, b.sigma, rtol=1e-6)
    # covariances in the pseudo-inverse gauge: equal up to the rotation between the frames
    ta = np.trace(a.geometry.receiver_cov, axis1=1, axis2=2)
    tb = np.trace(b.geometry.receiver_cov, axis1=1, axis2=2)
    assert np.allclose(ta, tb, rtol=1e-5)


def test_error_grows_with_noise(rng):
    g = _scene(rng, 10, 25, True)
    errs = []
    for sigma in (1e-4, 1e-3, 1e-2):
        M = g.tdoa() + sigma * rng.normal(size=(g.m, g.n))
        ref = bundle_adjust(M, _start(rng, g), model="tdoa", method="schur")
        errs.append(compare(ref.geometry, g).rmse)
        assert 0.7 * sigma < ref.sigma < 1.3 * sigma
    assert errs[0] < errs[1] < errs[2] < 0.1


def test_robust_loss_without_polish_is_the_m_estimate(rng):
    g = _scene(rng, 10, 30, True)
    M = g.tdoa() + 1e-3 * rng.normal(size=(g.m, g.n))
    out = rng.random(M.shape) < 0.05
    M[out] += rng.uniform(0.2, 2, out.sum())
    start = _start(rng, g)
    kw = {"model": "tdoa", "loss": "huber", "sigma": 1e-3, "polish": False}
    ref = bundle_adjust(M, start, method="schur", **kw)
    assert [p["kind"] for p in ref.info["passes"]] == ["huber"]
    assert (~ref.inliers[out]).mean() >= 0.95
    # the same M-estimate as least_squares' Huber loss, far better than plain least squares
    trf = bundle_adjust(M, start, method="trf", **kw)
    T = procrustes(ref.geometry.points, trf.geometry.points)
    assert np.abs(T.apply(ref.geometry.points) - trf.geometry.points).max() < 1e-5
    plain = bundle_adjust(M, start, model="tdoa", method="schur")
    assert compare(ref.geometry, g).rmse < 0.2 * compare(plain.geometry, g).rmse
    # its cost is the Huber cost of the returned residuals
    f = -ref.residuals[np.isfinite(M)]
    assert np.isclose(ref.cost_after, robust_cost(f, "huber", ROBUST_C["huber"] * 1e-3))


def test_fixed_nodes_and_plane(rng):
    g = _scene(rng, 8, 15, False)
    M = g.distances() + 1e-4 * rng.normal(size=(8, 15))
    start = _start(rng, g)
    start.receivers[:4] = g.receivers[:4]
    ref = bundle_adjust(M, start, model="toa", fixed={"receivers": [0, 1, 2, 3]}, method="schur")
    assert np.array_equal(ref.geometry.receivers[:4], g.receivers[:4])
    assert np.linalg.norm(ref.geometry.senders - g.senders, axis=1).max() < 5e-3
    # receivers in the plane z = 1.5 (not 0): refine_nodes keeps that coordinate exactly
    r = np.column_stack([rng.uniform(-1, 1, (7, 2)), np.full(7, 1.5)])
    s = rng.uniform(-1, 1, (12, 3))
    s[:, 2] += 2.5
    D = Geometry(r, s).distances()
    fit = refine_nodes(D, r + np.array([0.02, -0.01, 0]), s + 0.02, receiver_dim=2)
    assert np.all(fit.receivers[:, 2] == 1.5)
    assert compare(Geometry(fit.receivers, fit.senders), Geometry(r, s)).rmse < 1e-9
    bent = r.copy()
    bent[0, 2] = 1.6
    with pytest.raises(InputError, match="share their last coordinate"):
        refine_nodes(D, bent, s, receiver_dim=2)
    with pytest.raises(InputError, match="method must be one of"):
        bundle_adjust(M, start, model="toa", method="lm")


def test_nan_nodes_and_mask_are_left_alone(rng):
    g = _scene(rng, 10, 20, True)
    Z = g.tdoa()
    R, S, o = g.receivers + 0.01, g.senders.copy(), g.offsets.copy()
    R[3], S[5], o[7] = np.nan, np.nan, np.nan
    mask = np.ones(Z.shape, bool)
    mask[:, 9] = False  # sender 9 takes no part
    S[9] += 0.3
    fit = refine_nodes(Z, R, S, o, mask)
    assert np.isnan(fit.receivers[3]).all() and np.isnan(fit.senders[5]).all()
    assert np.isnan(fit.offsets[7]) and np.array_equal(fit.senders[7], S[7])
    assert np.array_equal(fit.senders[9], S[9])
    keep_r = np.setdiff1d(np.arange(10), [3])
    keep_s = np.setdiff1d(np.arange(20), [5, 7, 9])
    sub = Geometry(fit.receivers[keep_r], fit.senders[keep_s], offsets=fit.offsets[keep_s])
    truth = Geometry(g.receivers[keep_r], g.senders[keep_s], offsets=g.offsets[keep_s])
    assert compare(sub, truth).rmse < 1e-9
    empty = refine_nodes(Z, R, S, o, np.zeros(Z.shape, bool))
    assert empty.result is None and np.array_equal(empty.senders, S, equal_nan=True)


def _counting(monkeypatch):
    calls = []
    orig = schur_mod.schur_lm

    def wrapped(*a, **k):
        calls.append(k.get("loss"))
        return orig(*a, **k)

    monkeypatch.setattr(schur_mod, "schur_lm", wrapped)
    return calls


def test_calibrations_refine_through_solvers_refine(rng, monkeypatch):
    assert importlib.util.find_spec("soundgeom.solvers.tdoa._refine") is None  # no private BA left
    tdoa_cal = importlib.import_module("soundgeom.solvers.tdoa.calibrate")
    toa_cal = importlib.import_module("soundgeom.solvers.toa.calibrate")
    # both calibrations are models of the one robust estimator, which refines through it
    assert importlib.import_module("soundgeom.solvers.robust.model").refine_nodes is refine_nodes
    calls = _counting(monkeypatch)
    g = _scene(rng, 12, 30, True)
    out = tdoa_cal.calibrate(g.tdoa() + 1e-3 * rng.normal(size=(12, 30)), dim=3)
    assert compare(out, g).receiver_rmse < 1e-2  # measured 5.2 mm
    assert {"soft_l1", "huber"} <= set(calls)
    calls.clear()
    h = _scene(rng, 12, 20, False)
    out = toa_cal.calibrate(h.distances() + 1e-3 * rng.normal(size=(12, 20)), dim=3)
    assert compare(out, h).receiver_rmse < 5e-3
    assert {"soft_l1", "huber"} <= set(calls)


def test_real_chirps_data1_regression():
    """data1 (12 x 89): the shared refinement keeps calibrate at 3.65-3.68 cm (seed 0)."""
    from soundgeom.solvers.tdoa import calibrate

    Z, rgt = chirps_data1()
    g = calibrate(Z, dim=3, seed=0)
    T = procrustes(g.receivers, rgt, reflection=True)
    err = rmse(T.apply(g.receivers), rgt)
    assert err <= 0.0385, err  # measured 3.649 cm before and after the merge, now 3.680
    # (its time is measured by scripts/bench_solvers.py against a baseline, not here)
    # the public bundle_adjust from calibrate's output: the robust (unpolished) Huber
    # estimate stays close; the Gaussian inlier polish is worse on this data
    sigma = g.metadata["huber_scale_m"] / ROBUST_C["huber"]  # calibrate's own Huber scale
    errs = {}
    for polish in (False, True):
        r = bundle_adjust(
            Z, g, model="tdoa", loss="huber", sigma=sigma, method="schur", polish=polish
        )
        assert r.success
        T = procrustes(r.geometry.receivers, rgt, reflection=True)
        errs[polish] = rmse(T.apply(r.geometry.receivers), rgt)
    assert errs[False] <= 0.040, errs  # measured 3.68-3.80 cm
    assert errs[True] > errs[False]  # measured 5.32 cm


@pytest.mark.parametrize("noise", [0.0, 1e-3])
@pytest.mark.parametrize("model", ["toa", "tdoa"])
def test_default_is_schur_and_reaches_the_trf_cost(rng, model, noise):
    # the decision of issue 15: the default is the faster optimizer, and on the same
    # objective both reach the same cost (exact data: both reach zero to rounding)
    g = _scene(rng, 10, 40, model == "tdoa")
    M = _measure(g, model) + noise * rng.normal(size=(g.m, g.n))
    start = _start(rng, g)
    d = bundle_adjust(M, start, model=model)
    a = bundle_adjust(M, start, model=model, method="trf")
    assert d.geometry.metadata["refine"]["method"] == "schur" and d.success
    scale = float(np.sum(M[np.isfinite(M)] ** 2))
    if noise:
        assert np.isclose(d.cost_after, a.cost_after, rtol=1e-9, atol=0)
    else:  # exact: both reach rounding level; the geometry is the truth to 1e-9
        assert d.cost_after <= 1e-20 * scale and a.cost_after <= 1e-20 * scale
        T = procrustes(d.geometry.receivers, g.receivers, reflection=True)
        assert np.abs(T.apply(d.geometry.receivers) - g.receivers).max() < 1e-9


def test_saddles_flags_indefinite_sender_blocks_only():
    # PD, rank-deficient PSD (a TDOA sender with 3 entries: its pivots are rounding-level,
    # not a saddle) and indefinite blocks, under a non-trivial Marquardt scaling
    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    dg = np.array([[2.0, 0.5, 1.0, 3.0]] * 3)
    eig = np.array([[0.3, 1.0, 2.0, 4.0], [1e-13, 1.0, 2.0, 4.0], [-0.25, 1.0, 2.0, 4.0]])
    Hs = np.einsum("ab,kb,cb->kac", Q, eig, Q)  # scaled blocks with these eigenvalues
    H = Hs * np.sqrt(dg)[:, :, None] * np.sqrt(dg)[:, None, :]
    bad, shift = schur_mod._saddles(H, dg)
    assert bad.tolist() == [False, False, True]
    assert np.allclose(shift, [0.0, 0.0, schur_mod.NEWTON_SHIFT * 0.25], rtol=1e-9, atol=0)
    # the shifted block is positive definite
    Hd = H[2] + shift[2] * np.diag(dg[2])
    assert np.linalg.eigvalsh(Hd).min() > 0


def test_sender_started_on_a_saddle_reaches_its_minimum():
    # TDOA sender alone (receivers held), started near a receiver where its exact block is
    # indefinite: the sweep's damping is shifted to positive definite at once. Without the
    # shift (NEWTON_SHIFT = 0) one of these starts ran off to 778 m.
    from soundgeom.solvers.refine.gauge import Layout
    from soundgeom.solvers.refine.model import evaluate

    rng = np.random.default_rng(1)
    m = 8
    R = rng.uniform(-1, 1, (m, 3))
    s_true = np.array([0.3, -0.2, 0.4])
    z = np.linalg.norm(R - s_true, axis=1) + 0.5
    layout = Layout(m, 1, 3, 3, True)
    I, J = np.arange(m), np.zeros(m, dtype=int)
    free = np.zeros(layout.size, dtype=bool)
    free[layout.nr : layout.ng] = True
    saddles = 0
    while saddles < 11:
        s0 = R[rng.integers(m)] + 0.3 * rng.normal(size=3)
        o0 = np.median(z - np.linalg.norm(R - s0, axis=1))
        x = layout.pack(R, s0[None], np.array([o0]))
        v, _, gs = evaluate(x, layout, I, J)
        H = np.einsum("ka,kb->ab", gs, gs)
        dg = np.diag(H).copy()
        H[:3, :3] += np.einsum("kab,k->ab", schur_mod._sender_curvature(x, layout, I, J), v - z)
        if not schur_mod._saddles(H[None], dg[None])[0][0]:
            continue
        saddles += 1
        r = schur_mod.schur_lm(x, layout, I, J, z, free=free, max_iter=100, tol=1e-14)
        assert np.abs(r.fun).max() < 1e-9
        assert np.linalg.norm(layout.unpack(r.x)[1][0] - s_true) < 1e-9


def test_far_field_sender_is_held_in_the_tail(rng):
    # one sender's TDOAs are a plane wave: its cost decreases all the way to infinity. In
    # the tail it is held beyond FAR_TAIL_K receiver spreads: 12 steps (with the hold at
    # FAR_K alone the pass ran to max_iter = 200, the sender crawling outward)
    m, n = 8, 40
    R = rng.uniform(-1, 1, (m, 3))
    S = rng.uniform(-2, 2, (n, 3))
    o = rng.uniform(-1, 1, n)
    Z = np.linalg.norm(R[:, None] - S[None], axis=2) + o + 1e-3 * rng.normal(size=(m, n))
    u = np.array([0.6, 0.8, 0.0])
    Z[:, 0] = -R @ u + 0.3 + 1e-3 * rng.normal(size=m)
    S0 = S + 0.03 * rng.normal(size=S.shape)
    S0[0] = 20 * u
    o0 = o.copy()
    o0[0] = 0.3 - 20
    R0 = R + 0.03 * rng.normal(size=R.shape)
    fit = refine_nodes(Z, R0, S0, o0, loss="huber", f_scale=1.345e-3, max_iter=200, tol=1e-12)
    assert fit.result.status in (1, 2) and fit.result.iterations <= 40
    c = fit.receivers.mean(axis=0)
    spread = np.sqrt(np.mean(np.sum((fit.receivers - c) ** 2, axis=1)))
    assert np.linalg.norm(fit.senders[0] - c) > schur_mod.FAR_TAIL_K * spread
    # its direction is the plane wave's, the rest is fitted to the noise
    T = procrustes(fit.receivers, R, reflection=True)
    assert rmse(T.apply(fit.receivers), R) < 5e-3
    d = T.apply(fit.senders[:1])[0] - T.apply(c[None])[0]
    assert np.dot(d / np.linalg.norm(d), u) > 0.99
