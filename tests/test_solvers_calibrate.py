"""``soundgeom.solvers.calibrate``: the sub-model chosen by evidence, recorded, overridable."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from soundgeom.errors import DegenerateError, InputError
from soundgeom.solvers import Geometry, calibrate
from soundgeom.solvers.align import compare, procrustes

FIX = Path(__file__).resolve().parents[1] / "fixtures"


def table(i):
    return np.load(FIX / "table-experiment" / f"experiment{i}.npz")


@pytest.mark.parametrize("i", [1, 2])
def test_real_table_chooses_coplanar_microphones(i):
    # 7 microphones on a table x 4 speakers: no 3-D solver takes 7 x 4, the planar one
    # explains the data to ~mm, the collinear one does not
    d = table(i)
    g = calibrate(d["D"], "toa")
    assert g.model == "toa-receivers-planar" and g.receiver_dim == 2
    mc = g.metadata["model_choice"]
    assert mc["chosen"] == g.model and not mc["forced"]
    by = {c["model"]: c for c in mc["candidates"]}
    assert "error" in by["toa"] and "error" in by["toa-senders-planar"]
    assert by["toa-receivers-planar"]["cost"] < by["toa-receivers-collinear"]["cost"]
    # similarity alignment to the vision reconstruction (up to scale): published 2.35 /
    # 3.95 cm over all 11 points
    X = d["reference"]
    Y = np.vstack([g.receivers, g.senders])
    Xc, Yc = X - X.mean(0), Y - Y.mean(0)
    U, S, Vt = np.linalg.svd(Yc.T @ Xc)
    b = S.sum() / (Yc**2).sum()
    err = np.sqrt(np.mean(np.sum((b * Yc @ U @ Vt - Xc) ** 2, axis=1)))
    assert err < 0.05
    assert g.noise_m is not None and 0 < g.noise_m < 0.02
    assert g.receiver_cov is not None and np.isfinite(g.receiver_cov).all()


def test_real_tdoa_data1_is_3d():
    d = np.load(FIX / "tdoa-chirps" / "data1.npz")
    g = calibrate(d["z"], "tdoa")
    assert g.model == "tdoa" and g.receiver_dim is None
    ref = d["rgt"].T
    T = procrustes(g.receivers, ref, reflection=True)
    err = np.sqrt(np.mean(np.sum((T.apply(g.receivers) - ref) ** 2, axis=1)))
    assert err < 0.06  # 3.7 cm measured (the authors' system: 5.2 cm)


def scene(kind, rng, noise):
    if kind == "3-D":
        t = Geometry(rng.uniform(-2, 2, (12, 3)), rng.uniform(-2, 2, (8, 3)))
    elif kind == "receivers planar":
        mics = np.column_stack([rng.uniform(-1, 1, (10, 2)), np.zeros(10)])
        t = Geometry(mics, rng.uniform(-2, 2, (6, 3)), receiver_dim=2)
    elif kind == "senders planar":
        spk = np.column_stack([rng.uniform(-1.5, 1.5, (8, 2)), np.full(8, 1.7)])
        t = Geometry(rng.uniform(-1, 1, (7, 3)), spk)
    D = t.distances()
    return t, D + noise * rng.normal(size=D.shape)


@pytest.mark.parametrize(
    ("kind", "model"),
    [("3-D", "toa"), ("receivers planar", "toa-receivers-planar"),
     ("senders planar", "toa-senders-planar")],
)  # fmt: skip
@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_synthetic_toa_choice(kind, model, noise):
    rng = np.random.default_rng(1)
    truth, D = scene(kind, rng, noise)
    g = calibrate(D, "toa")
    assert g.model == model
    err = compare(g, truth, reflection=True).rmse
    assert err < (1e-8 if noise == 0 else 20 * noise)
    # the evidence: every candidate was tried, the chosen one has the lowest cost
    costs = {c["model"]: c["cost"] for c in g.metadata["model_choice"]["candidates"] if "cost" in c}
    assert min(costs, key=costs.get) == model


def test_synthetic_collinear_microphones():
    rng = np.random.default_rng(0)
    mics = np.column_stack([rng.uniform(-1, 1, 7), np.zeros((7, 2))])
    truth = Geometry(mics, rng.uniform(-2, 2, (4, 3)))
    g = calibrate(truth.distances(), "toa")
    assert g.model == "toa-receivers-collinear" and g.receiver_dim == 1 and g.dim == 3
    # along the line, the receivers are exact; each sender keeps its distance to the line
    x = g.receivers[:, 0]
    np.testing.assert_allclose(np.abs(x[:, None] - x[None]), np.abs(mics[:, :1] - mics[:, 0]),
                               atol=1e-8)  # fmt: skip
    np.testing.assert_allclose(g.distances(), truth.distances(), atol=1e-8)


def test_synthetic_tdoa_planar_receivers():
    rng = np.random.default_rng(1)
    mics = np.column_stack([rng.uniform(-1, 1, (10, 2)), np.zeros(10)])
    t = Geometry(mics, rng.uniform(-3, 3, (25, 3)), rng.uniform(0, 2, 25), receiver_dim=2)
    g = calibrate(t.tdoa(), "tdoa")
    assert g.model == "tdoa-receivers-planar"
    assert compare(g, t, reflection=True).receiver_rmse < 1e-8
    # the 3-D model was tried first (exact coplanar microphones: it is degenerate), then
    # the thin receivers' models: coplanar, and every node in one plane (it loses: the
    # senders are in 3-D)
    names = [c["model"] for c in g.metadata["model_choice"]["candidates"]]
    assert names == ["tdoa", "tdoa-receivers-planar", "tdoa-planar-scene"]


def test_synthetic_tdoa_planar_receivers_noisy():
    rng = np.random.default_rng(1)
    mics = np.column_stack([rng.uniform(-1, 1, (10, 2)), np.zeros(10)])
    t = Geometry(mics, rng.uniform(-3, 3, (25, 3)), rng.uniform(0, 2, 25), receiver_dim=2)
    calibrate(t.tdoa(), "tdoa")  # the same random draws as the exact case above
    # with noise both fit, the 3-D one loses on its extra parameters (the coplanar fit
    # reaches the ML optimum, 0.65 mm, since the Schur LM changes of issue 14 (floored
    # Marquardt scaling, Newton tail with linear device parameters); it
    # stopped at 0.72 mm before)
    Z = t.tdoa() + 1e-3 * rng.normal(size=(10, 25))
    g = calibrate(Z, "tdoa")
    by = {c["model"]: c for c in g.metadata["model_choice"]["candidates"]}
    assert g.model == "tdoa-receivers-planar"
    assert by["tdoa"]["free_parameters"] > by["tdoa-receivers-planar"]["free_parameters"]


def test_user_receiver_dim_is_obeyed():
    rng = np.random.default_rng(1)
    _truth, D = scene("3-D", rng, 0.0)
    g = calibrate(D, "toa", receiver_dim=3)
    assert g.model == "toa" and g.metadata["model_choice"]["forced"]
    assert [c["model"] for c in g.metadata["model_choice"]["candidates"]] == ["toa"]
    # coplanar microphones asserted on a 7 x 4 table: only that model, its own error
    with pytest.raises(InputError, match="too few receivers"):
        calibrate(table(1)["D"], "toa", receiver_dim=3)
    # collinear microphones told "coplanar": the planar solver's diagnosis, not a guess
    mics = np.column_stack([rng.uniform(-1, 1, 8), np.zeros((8, 2))])
    D = Geometry(mics, rng.uniform(-2, 2, (5, 3))).distances()
    with pytest.raises(DegenerateError, match="collinear"):
        calibrate(D, "toa", receiver_dim=2)


def test_bad_arguments():
    D = np.ones((8, 5))
    with pytest.raises(InputError, match="model"):
        calibrate(D, "xyz")
    with pytest.raises(InputError, match="receiver_dim"):
        calibrate(D, "tdoa", receiver_dim=1)
    with pytest.raises(InputError, match="shape"):
        calibrate(np.ones(5), "toa")
    with pytest.raises(InputError, match="no TOA model can be fitted"):
        calibrate(np.ones((2, 2)), "toa")
