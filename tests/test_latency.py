"""TOA with one unknown latency (issue 14, item 3): solver, model choice, process."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.errors import InputError
from soundgeom.pipeline.recording import RecordingError, parse_session
from soundgeom.solvers import Geometry, calibrate
from soundgeom.solvers.align import compare
from soundgeom.solvers.refine.schur import refine_nodes
from soundgeom.solvers.toa.latency import latency_start


def _table(rng, n=6):
    R = np.column_stack([rng.uniform(-0.8, 0.8, 7), rng.uniform(-0.45, 0.45, 7), np.zeros(7)])
    S = rng.uniform(-2, 2, (n, 3))
    S[:, 2] = rng.uniform(0.5, 2.0, n)
    return R, S


def test_refine_nodes_recovers_latency_exactly(rng):
    R, S = rng.uniform(-1, 1, (8, 3)), rng.uniform(-2, 2, (6, 3))
    D = np.linalg.norm(R[:, None] - S[None], axis=2) + 0.3
    f = refine_nodes(D, R + 0.01 * rng.standard_normal(R.shape),
                     S + 0.01 * rng.standard_normal(S.shape), latency=0.25)  # fmt: skip
    assert f.latency == pytest.approx(0.3, abs=1e-9)
    with pytest.raises(InputError, match="TOA model"):
        refine_nodes(D, R, S, np.zeros(6), latency=0.0)


def test_latency_start_search(rng):
    R, S = _table(rng)
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    assert latency_start(D + 0.4321, dim=3, receiver_dim=2) == pytest.approx(0.4321, abs=1e-6)
    assert latency_start(D - 0.2, dim=3, receiver_dim=2) == pytest.approx(-0.2, abs=1e-6)


def test_calibrate_latency_exact_noisy_degenerate(rng):
    R, S = _table(rng)
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    L = 0.4321  # metres (1.26 ms at 343 m/s)
    g = calibrate(D + L, "toa", latency=True)
    assert g.latency_m == pytest.approx(L, abs=1e-9)
    assert compare(g, Geometry(R, S)).rmse < 1e-8
    assert g.latency_std_m is not None and g.latency_std_m < 1e-6
    # the default model has no latency (the real-set figures do not move)
    assert calibrate(D, "toa").latency_m is None
    # noise: the error grows with the noise and is within a few of its 1-sigma
    errs = []
    for s in (1e-4, 1e-3):
        gn = calibrate(D + L + s * rng.standard_normal(D.shape), "toa", latency=True)
        assert abs(gn.latency_m - L) < 4 * gn.latency_std_m + 1e-6
        errs.append(abs(gn.latency_m - L) + gn.latency_std_m)
    assert errs[0] < errs[1]
    # too few entries for the extra parameter
    with pytest.raises(InputError, match="latency"):
        calibrate(D[:6, :3] + L, "toa", latency=True, receiver_dim=2)
    with pytest.raises(InputError, match="TOA model"):
        calibrate(D, "tdoa", latency=True)


def test_session_latency_key():
    assert parse_session({"latency_s": "estimate"}).latency_s == "estimate"
    assert parse_session({"latency_s": 0.0123}).latency_s == pytest.approx(0.0123)
    with pytest.raises(RecordingError, match="latency_s"):
        parse_session({"latency_s": "soon"})
    s = parse_session({"latency_s": 0.002})
    assert parse_session(s.to_toml()).latency_s == pytest.approx(0.002)


def test_process_estimates_a_latency_without_loopback(tmp_path):
    """start_s all 2 ms early (the card's latency), latency_s = "estimate": estimated."""
    from soundgeom.pipeline.process import process
    from soundgeom.pipeline.synth import make_scenario

    folder = make_scenario("table", tmp_path / "rec", layout="linear", rt60=0.2, snr_db=40)
    toml = (folder / "session.toml").read_text()
    lat = 0.002
    lines = []
    for line in toml.splitlines():
        if line.startswith("start_s = "):
            line = f"start_s = {float(line.split('=')[1]) - lat!r}"
        lines.append(line)
    (folder / "session.toml").write_text('latency_s = "estimate"\n' + "\n".join(lines) + "\n")
    res = process(folder, plots=False)
    s = res.summary
    assert s.latency_s == pytest.approx(lat, abs=2e-5)
    assert s.latency_std_s is not None and s.latency_std_s < 2e-5
    assert s.rmse_mics_m <= 0.005
    # a number fixes it
    (folder / "session.toml").write_text(f"latency_s = {lat}\n" + "\n".join(lines) + "\n")
    res2 = process(folder, plots=False)
    assert res2.summary.latency_s == lat and res2.summary.latency_std_s is None
    assert res2.summary.rmse_mics_m <= 0.005
    # no key and no loopback: the default fits it and the criterion keeps it
    (folder / "session.toml").write_text("\n".join(lines) + "\n")
    res3 = process(folder, plots=False)
    assert res3.geometry.metadata["model_choice"]["latency"]["estimated"]
    assert res3.summary.latency_s == pytest.approx(lat, abs=2e-5)
    assert res3.summary.rmse_mics_m <= 0.005
    assert any("output latency: estimated" in step for step in res3.chain)


def test_calibrate_latency_auto_kept_only_when_it_pays(rng):
    r, s = rng.uniform(-2, 2, (10, 3)), rng.uniform(-3, 3, (8, 3))
    D = Geometry(r, s).distances() + 1e-3 * rng.normal(size=(10, 8))
    g0 = calibrate(D, "toa", latency="auto")
    assert not g0.metadata["model_choice"]["latency"]["estimated"] and g0.latency_m is None
    g1 = calibrate(D + 0.5, "toa", latency="auto")
    choice = g1.metadata["model_choice"]["latency"]
    assert choice["estimated"] and choice["cost_with"] < choice["cost_without"]
    assert abs(g1.latency_m - 0.5) < 4 * g1.latency_std_m
    assert compare(g1, Geometry(r, s)).rmse < 0.01
    with pytest.raises(InputError, match="latency must be"):
        calibrate(D, "toa", latency="maybe")


def test_solve_command_latency(rng, tmp_path, capsys):
    import json

    from soundgeom.pipeline.cli import main

    R, S = _table(rng)
    D = np.linalg.norm(R[:, None] - S[None], axis=2) + 0.3
    np.savetxt(tmp_path / "toa.csv", D, delimiter=",")
    rc = main(["solve", "toa", str(tmp_path / "toa.csv"), "--latency", "--json",
               "--out", str(tmp_path / "out")])  # fmt: skip
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["latency (m)"] == pytest.approx(0.3, abs=1e-9)
    assert d["residual RMS (mm)"] < 1e-6
    geo = json.loads((tmp_path / "out" / "geometry.json").read_text())
    assert geo["latency_m"] == pytest.approx(0.3, abs=1e-9)


def test_latency_and_delays_with_more_senders_than_the_sampling_subset(monkeypatch):
    # the robust stages sample on a subset of the senders (SUBSET_SENDERS); the latency
    # models slice their raw matrix with it (this crashed with an IndexError)
    from soundgeom.solvers.robust import estimator

    monkeypatch.setattr(estimator, "SUBSET_SENDERS", 40)
    rng = np.random.default_rng(0)
    R, S = rng.uniform(0, 4, (8, 3)), rng.uniform(0, 4, (60, 3))
    D = np.linalg.norm(R[:, None] - S[None], axis=2) + 0.3
    D += 1e-3 * rng.normal(size=D.shape)
    g = calibrate(D, "toa", latency=True)
    assert abs(g.latency_m - 0.3) < 2e-3
    g = calibrate(D, "toa", receiver_delays=True)
    assert np.abs(g.receiver_delays_m - 0.3).max() < 5e-3
