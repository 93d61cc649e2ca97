"""Monte-Carlo reproductions on the Dask engine give the serial numbers (reduced runs)."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.experiments import load_all, tdoa_paper, toa_paper
from soundgeom.pipeline.experiments.crlb_montecarlo import montecarlo


def test_toa_fig2_same_on_a_cluster(dask_client):
    kw = {"runs": 12, "sizes": ((6, 3), (10, 6)), "sigmas": (1e-4, 1e-2), "seed": 5}
    serial = toa_paper.fig2(**kw)
    dist = toa_paper.fig2(**kw, client=dask_client)
    for name in ("receiver_median", "sender_median", "complex_pct", "c_not_pd_pct"):
        assert np.array_equal(getattr(serial, name), getattr(dist, name), equal_nan=True)
    assert np.isfinite(serial.receiver_median).all()
    other = toa_paper.fig2(**{**kw, "seed": 6})  # the seed matters
    assert not np.array_equal(other.receiver_median, serial.receiver_median)


def test_tdoa_fig2_same_on_a_cluster(dask_client):
    kw = {"runs": 2, "noise": (0.0, 1e-3), "solvers": ("9r/5s",), "sizes": ("minimal",)}
    serial = tdoa_paper.fig2(**kw)
    dist = tdoa_paper.fig2(**kw, client=dask_client)
    assert serial.rows == dist.rows and len(serial.rows) == 2
    assert serial.curves == dist.curves
    assert serial.rows[0][-1] == "2/2" and float(serial.rows[0][4]) < 1e-6  # exact data


def test_crlb_montecarlo_same_on_a_cluster(dask_client):
    serial = montecarlo("toa", 10, 20, 1e-3, trials=4, seed=3)
    dist = montecarlo("toa", 10, 20, 1e-3, trials=4, seed=3, client=dask_client)
    assert np.array_equal(serial.errors, dist.errors)
    assert (serial.rms, serial.nees, serial.dof) == (dist.rms, dist.nees, dist.dof)
    # fewer trials repeat the first ones
    assert np.array_equal(montecarlo("toa", 10, 20, 1e-3, trials=2, seed=3).errors,
                          serial.errors[:2])  # fmt: skip
    assert 0.3 < serial.ratio < 3


def test_reproduce_engine_options(tmp_path, capsys):
    exps = load_all()
    assert {n for n, e in exps.items() if e.trials} == {
        "toa-fig2",
        "tdoa-fig2",
        "crlb-montecarlo",
        "async",
    }
    out = ["--out", str(tmp_path)]
    assert main(["reproduce", "toa-fig1", "--workers", "2", *out]) == 2
    err = capsys.readouterr().err
    assert "no Monte-Carlo trials" in err and "toa-fig2" in err
    assert main(["reproduce", "toa-fig2", "--workers", "0", *out]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "toa-fig2", "--workers", "2", "--scheduler", "tcp://x:1", *out])
    assert exc.value.code == 2
    assert not any(tmp_path.iterdir())
