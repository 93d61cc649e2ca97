"""The TDOA paper reproductions, in reduced form."""

from __future__ import annotations

import json

import numpy as np
import pytest

from soundgeom.pipeline.experiments import load_all
from soundgeom.pipeline.experiments.tdoa_paper import fig2, fig3, plot_fig2, plot_fig3


@pytest.mark.slow
def test_fig2_reduced(tmp_path):
    res = fig2(runs=3, noise=(0.0, 1e-5, 1e-3), solvers=("9r/5s", "7r/6s"))
    for (_, _), (_, offs, poss) in res.curves.items():
        assert offs[0] < 1e-8 and poss[0] < 1e-8  # exact data
        assert offs[0] < offs[1] < offs[2] or not np.isfinite(offs[2])
    plot_fig2(res, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000


@pytest.mark.slow
def test_fig3_reduced(tmp_path):
    res = fig3(runs=3, ms=(8, 12))
    assert np.all(np.array(res.curves["ok_ours"]) == 1.0)
    assert max(res.curves["ours"]) < 1e-2
    plot_fig3(res, tmp_path / "f.png")


def test_registered_and_chirps_writes_outputs(tmp_path):
    exps = load_all()
    assert {"tdoa-fig2", "tdoa-fig3", "tdoa-chirps"} <= set(exps)
    res = exps["tdoa-chirps"].run(tmp_path, quick=True, seed=0)
    assert res.mic_rmse < 0.045
    data = json.loads((tmp_path / "tdoa-chirps" / "results.json").read_text())
    assert data["rows"][0][0].startswith("soundgeom.solvers.tdoa.calibrate")
    assert (tmp_path / "tdoa-chirps" / "chirps.png").exists()
