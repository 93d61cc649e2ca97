"""Bundle adjustment of the real table experiments, the plots and ``reproduce table-ba``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import table_experiment

from soundgeom.solvers import Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.refine import bundle_adjust
from soundgeom.solvers.toa import solve_lower_dim

#: issue 4 acceptance: RMSE over all 11 points after similarity alignment (metres)
TARGET = {1: 0.0105, 2: 0.0395}
LINEAR = {1: 0.0235, 2: 0.0395}


def _load(k: int) -> tuple[np.ndarray, Geometry]:
    D, P = table_experiment(k)
    return D, Geometry(P[:7], P[7:])


@pytest.mark.parametrize("k", [1, 2])
def test_table_experiment_after_bundle_adjustment(k):
    D, ref = _load(k)
    assert D.shape == (7, 4)
    [g] = solve_lower_dim(D, 2)
    kw = {"scale": True, "direction": "reference_to_estimate"}
    lin = compare(g, ref, **kw).rmse
    assert abs(lin - LINEAR[k]) < 5e-4
    r = bundle_adjust(D, g, model="toa", receiver_dim=2)
    assert r.success and r.cost_after < r.cost_before
    assert np.all(r.geometry.receivers[:, 2] == 0)  # microphones stay on the table
    ba = compare(r.geometry, ref, **kw).rmse
    assert ba <= TARGET[k], f"experiment {k}: {100 * ba:.3f} cm"
    assert ba < lin


def test_plots_write_images(tmp_path, rng):
    from soundgeom.pipeline.plots_refine import plot_residuals, plot_uncertainty

    truth = Geometry(rng.uniform(-1, 1, (8, 3)), rng.uniform(-2, 2, (15, 3)))
    M = truth.distances() + 1e-3 * rng.normal(size=(8, 15))
    M[0, 0] = np.nan
    M[1, 2] += 0.5
    r = bundle_adjust(M, truth, model="toa", loss="huber", sigma=1e-3)
    assert not r.inliers[1, 2] and not r.inliers[0, 0]
    plot_residuals(r.geometry, tmp_path / "res.png", title="t")
    plot_uncertainty(r.geometry, tmp_path / "unc.png", reference=truth)
    for name in ("res.png", "unc.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    with pytest.raises(InputError, match="residuals"):
        plot_residuals(truth, tmp_path / "x.png")
    with pytest.raises(InputError, match="covariances"):
        plot_uncertainty(truth, tmp_path / "x.png")


def test_reproduce_table_ba(tmp_path, capsys):
    from soundgeom.pipeline.cli import main

    assert main(["-q", "reproduce", "table-ba", "--out", str(tmp_path)]) == 0
    out = Path(tmp_path) / "table-ba"
    names = {p.name for p in out.iterdir()}
    assert {"table.md", "results.json", "residuals_exp1.png", "uncertainty_exp2.png"} <= names
    text = (out / "table.md").read_text()
    assert "| 1 | 2.35 |" in text
    import json

    data = json.loads((out / "results.json").read_text())
    assert data["experiments"]["1"]["ba_rmse_m"] <= TARGET[1]
    assert "BA RMSE" in capsys.readouterr().out
