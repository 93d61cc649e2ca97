"""Reproductions of the TOA dimension-difference paper (real data and simulations)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FULL, table_experiment

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.experiments import toa_paper
from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare
from soundgeom.solvers.toa import solve_lower_dim


@pytest.mark.parametrize(("k", "published"), [(1, 0.0235), (2, 0.0395)])
def test_table_experiment_reproduces_published_rmse(k, published):
    res = toa_paper.table_experiment(k)
    assert res.rmse == pytest.approx(published, abs=0.0005)  # ±0.05 cm
    assert res.estimate.receiver_dim == 2


def test_loader_reads_the_bundled_files():
    """toa_paper.load_table_experiment returns the bundled arrays (checked against the
    authors' files in tests/test_fixtures.py); solved directly, experiment 2 gives 3.95 cm."""
    for k in (1, 2):
        D, ref = toa_paper.load_table_experiment(k)
        D0, R0 = table_experiment(k)
        np.testing.assert_array_equal(D, D0)
        np.testing.assert_array_equal(ref.points, R0)
    [g] = solve_lower_dim(D0, 2)
    c = compare(g, Geometry(R0[:7], R0[7:]), scale=True, direction="reference_to_estimate")
    assert c.rmse == pytest.approx(0.0395, abs=0.0005)


def test_reproduce_table_experiment_cli(tmp_path, capsys):
    assert main(["reproduce", "table-experiment", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| 1 | 2.35 |" in out and "| 2 | 3.95 |" in out
    assert "| 1.01 |" in out and "| 3.93 |" in out  # after bundle adjustment
    d = tmp_path / "table-experiment"
    assert (d / "table-experiment.png").stat().st_size > 10_000
    assert (d / "table.md").exists() and (d / "results.json").exists()


@pytest.mark.slow
def test_fig1_minimal_solver_errors_are_tiny(tmp_path):
    runs = 1000 if FULL else 150
    res = toa_paper.fig1(runs=runs, seed=1)
    for p in (2, 3, 4):
        assert res.complex_count[p] == 0
        assert np.median(res.receivers[p]) < -11 and np.median(res.senders[p]) < -11
        assert np.percentile(res.receivers[p], 99) < -8
    toa_paper.plot_fig1(res, tmp_path / "f1.png")
    assert (tmp_path / "f1.png").stat().st_size > 10_000


@pytest.mark.slow
def test_fig2_error_grows_with_noise(tmp_path):
    runs = 1000 if FULL else 60
    sigmas = (1e-5, 1e-4, 1e-3, 1e-2)
    res = toa_paper.fig2(runs=runs, sizes=((6, 3), (20, 10)), sigmas=sigmas, seed=2)
    for a in range(2):
        med = res.receiver_median[a]
        assert np.all(np.diff(np.log10(med)) > 0)
        # about a decade of error per decade of noise while the noise is small (the
        # minimal 6r/3s median over real solutions only grows 0.93 then 0.72 decades in a
        # 1000-run reference: measure both decades together at this reduced size)
        assert np.log10(med[2] / med[0]) > 1.3
        # the share of complex solutions grows with the noise (from a few % to most)
        assert res.complex_pct[a][-1] > res.complex_pct[a][0] + 20
    # more receivers and senders: smaller errors at the same noise
    assert np.all(res.receiver_median[1] < res.receiver_median[0])
    toa_paper.plot_fig2(res, tmp_path / "f2.png")
    assert (tmp_path / "f2.png").stat().st_size > 10_000
