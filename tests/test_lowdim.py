"""Collinear microphones and planar scenes (issue 14, item 1): solver, model choice, process."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.errors import DegenerateError, InputError
from soundgeom.pipeline.lowdim import axial_frame
from soundgeom.pipeline.recording import RecordingError, parse_session
from soundgeom.solvers import Geometry, calibrate
from soundgeom.solvers.align import compare
from soundgeom.solvers.calibrate import ROTATION_FLAG
from soundgeom.solvers.refine.schur import refine_nodes


def _line_scene(rng, m=8, n=6, pitch=0.1):
    R = np.zeros((m, 3))
    R[:, 0] = pitch * np.arange(m)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(-0.3, 0.3, n)
    r = rng.uniform(1.2, 2.2, n)
    S = np.column_stack([R[:, 0].mean() + r * np.cos(ang), r * np.sin(ang), rng.uniform(-1, 1, n)])
    return R, S


def _axial(R, S):
    Ra, Sa = axial_frame(R, S)
    return Geometry(Ra, Sa)


def test_axial_frame_is_position_along_and_distance_from_the_line():
    u = np.array([1.0, 2.0, 2.0]) / 3
    R = np.outer(np.arange(4.0), u) + np.ones(3)
    S = np.array([[1, 1, 1.0]]) + 1.5 * u + 2.0 * np.array([2.0, -1.0, 0.0]) / np.sqrt(5)
    Ra, Sa = axial_frame(R, S)
    assert np.allclose(np.abs(Ra[:, 0]), [1.5, 0.5, 0.5, 1.5])
    assert np.allclose(Ra[:, 1:], 0)
    assert np.allclose(Sa[0], [0.0, 2.0, 0.0])


def test_collinear_receivers_chosen_on_exact_data_and_flagged(rng):
    R, S = _line_scene(rng)
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    g = calibrate(D, "toa")
    assert g.model == "toa-receivers-collinear" and g.receiver_dim == 1 and g.dim == 3
    assert all(f.startswith(ROTATION_FLAG) for f in g.sender_flags)
    assert "rotation_undetermined" in g.metadata
    c = compare(g, _axial(R, S), reflection=True)
    assert c.rmse < 1e-7
    assert np.abs(g.residuals).max() < 1e-8


def test_collinear_chain_ends_at_the_fit_started_from_the_truth(rng):
    """32 microphones 3 cm apart, 9 speakers in 3-D, 5 mm noise: the robust chain ends where
    a least-squares fit started from the true positions ends (the ML optimum for a line)."""
    R, S = _line_scene(rng, m=32, n=9, pitch=0.03)
    D = np.linalg.norm(R[:, None] - S[None], axis=2) + 0.005 * rng.standard_normal((32, 9))
    g = calibrate(D, "toa", receiver_dim=1)
    ref = _axial(R, S)
    f = refine_nodes(D, ref.receivers[:, :2], ref.senders[:, :2], receiver_dim=1, max_iter=200)
    truth_fit = Geometry(np.pad(f.receivers, ((0, 0), (0, 1))), np.pad(f.senders, ((0, 0), (0, 1))))
    c_est = compare(g, truth_fit, reflection=True)
    assert c_est.receiver_rmse < 2e-4  # metres: the same optimum (Huber vs least squares)
    res_g = np.sqrt(np.mean(g.residuals**2))
    res_t = np.sqrt(np.mean((D - truth_fit.distances()) ** 2))
    assert res_g == pytest.approx(res_t, rel=0.02)
    # the error against the truth grows with the noise and stays at its scale
    err = compare(g, ref, reflection=True).receiver_rmse
    assert 1e-4 < err < 0.01


def test_collinear_degenerate_senders_at_one_position_along_the_axis(rng):
    R = np.zeros((6, 3))
    R[:, 0] = np.arange(6) * 0.1
    S = np.array([[0.25, 2.0, 0], [0.25, -1.0, 1.0], [0.25, 0.0, 3.0]])  # one plane across it
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    with pytest.raises(DegenerateError, match="projections"):
        calibrate(D, "toa", receiver_dim=1)


def test_planar_scene_chosen_solved_in_2d(rng):
    R = np.column_stack([rng.uniform(-0.8, 0.8, 7), rng.uniform(-0.45, 0.45, 7), np.zeros(7)])
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False) + rng.uniform(-0.3, 0.3, 6)
    S = np.column_stack([2 * np.cos(ang), 2 * np.sin(ang), np.zeros(6)])
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    g = calibrate(D, "toa")
    assert g.model == "toa-planar-scene" and g.metadata["scene_dim"] == 2
    assert np.all(g.receivers[:, 2] == 0) and np.all(g.senders[:, 2] == 0)
    assert compare(g, Geometry(R, S), reflection=True).rmse < 1e-7
    # noise: still the planar scene, error at the noise's scale
    Dn = D + 1e-3 * rng.standard_normal(D.shape)
    gn = calibrate(Dn, "toa")
    assert gn.model == "toa-planar-scene"
    assert 1e-5 < compare(gn, Geometry(R, S), reflection=True).rmse < 5e-3
    # speakers lifted off the plane: not a planar scene any more
    S3 = S.copy()
    S3[:, 2] = rng.uniform(0.4, 1.5, 6)
    D3 = np.linalg.norm(R[:, None] - S3[None], axis=2) + 1e-3 * rng.standard_normal(D.shape)
    assert calibrate(D3, "toa").model == "toa-receivers-planar"


def test_session_dim_key():
    assert parse_session({"dim": 2}).dim == 2
    with pytest.raises(RecordingError, match="dim must be 2"):
        parse_session({"dim": 1})
    with pytest.raises(RecordingError, match="exceeds dim"):
        parse_session({"dim": 2, "receiver_dim": 3})
    assert parse_session(parse_session({"dim": 2, "receiver_dim": 1}).to_toml()).dim == 2
    assert isinstance(RecordingError("x"), InputError)


def _synth(tmp_path, layout):
    from soundgeom.pipeline.synth import make_scenario

    return make_scenario("table", tmp_path / layout, layout=layout, rt60=0.4, snr_db=30)


def test_process_linear_array_end_to_end(tmp_path):
    """8 microphones on a line, 6 speakers in 3-D, RT60 0.4 s, 30 dB: <= 5 mm."""
    from soundgeom.pipeline.process import format_summary, process

    folder = _synth(tmp_path, "linear")
    res = process(folder, tmp_path / "out")
    s = res.summary
    assert s.model == "toa-receivers-collinear" and s.collinear_microphones
    assert s.rmse_mics_m is not None and s.rmse_mics_m <= 0.005
    assert s.rmse_sources_m <= 0.02
    assert any(ROTATION_FLAG in u for u in s.undetermined)
    assert "collinear microphones" in format_summary(res)
    assert (tmp_path / "out" / "geometry.png").is_file()
    # the hint gives the same model
    res1 = process(folder, receiver_dim=1, plots=False)
    assert res1.summary.rmse_mics_m <= 0.005


def test_process_planar_scene_end_to_end(tmp_path):
    """Every node at one height: processed as 2-D (z = 0), <= 5 mm; also with dim = 2."""
    from soundgeom.pipeline.process import process

    folder = _synth(tmp_path, "planar")
    res = process(folder, plots=False)
    s = res.summary
    assert s.scene_dim == 2 and s.model == "toa-planar-scene"
    assert s.rmse_mics_m <= 0.005 and s.rmse_all_m <= 0.005
    toml = (folder / "session.toml").read_text()
    (folder / "session.toml").write_text("dim = 2\n" + toml)
    res2 = process(folder, tmp_path / "out2")
    assert res2.summary.scene_dim == 2 and res2.summary.rmse_mics_m <= 0.005
    assert "scene dimension" in dict(res2.summary.rows())


def test_solve_command_linear_array(rng, tmp_path):
    from soundgeom.pipeline.solving import solve

    R, S = _line_scene(rng)
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    res = solve(D, "toa", out=tmp_path / "s")
    assert res.geometry.model == "toa-receivers-collinear"
    assert any("rotation about it" in w for w in res.warnings)
    assert compare(res.geometry, _axial(R, S), reflection=True).rmse < 1e-7


def test_tdoa_planar_scene_chosen(rng):
    mics = np.column_stack([rng.uniform(-1, 1, (10, 2)), np.zeros(10)])
    S = np.column_stack([rng.uniform(-3, 3, (25, 2)), np.zeros(25)])
    t = Geometry(mics, S, rng.uniform(0, 2, 25))
    g = calibrate(t.tdoa(), "tdoa")
    assert g.model == "tdoa-planar-scene" and g.metadata["scene_dim"] == 2
    assert compare(g, t, reflection=True).receiver_rmse < 1e-8
    gn = calibrate(t.tdoa() + 1e-3 * rng.standard_normal((10, 25)), "tdoa")
    assert gn.model == "tdoa-planar-scene"
    assert compare(gn, t, reflection=True).receiver_rmse < 5e-3


def test_dechorate_linear_arrays_real():
    """The six 5-microphone linear arrays of dEchorate, each alone with the 4 loudspeakers
    (hand-annotated direct paths): chosen collinear by evidence; measured microphone RMS
    against the reference along the axis 0.56-5.9 cm (median 1.5 cm)."""
    import csv

    from soundgeom._resources import fixture

    c = 345.844
    D = np.full((30, 4), np.nan)
    with open(fixture("dechorate", "echo_pickpeaking.csv")) as f:
        for r in csv.DictReader(f):
            D[int(float(r["mic"])), int(float(r["src"]))] = float(r["direct"]) * c
    with open(fixture("dechorate", "mic_positions_30.csv")) as f:
        rows = list(csv.DictReader(f))
    mics = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in rows])
    arr = np.array([int(r["array_id"]) for r in rows])
    src = {}
    with open(fixture("dechorate", "source_positions.csv")) as f:
        for r in csv.DictReader(f):
            if r["src_type"] == "directional":
                src[int(r["pickpeak_src_index"])] = [float(r[k]) for k in ("x_m", "y_m", "z_m")]
    S = np.array([src[k] for k in range(4)])
    errs = []
    for a in sorted(set(arr)):
        g = calibrate(D[arr == a], "toa")
        assert g.model == "toa-receivers-collinear", (a, g.model)
        errs.append(compare(g, _axial(mics[arr == a], S), reflection=True).receiver_rmse)
    assert np.median(errs) < 0.02 and max(errs) < 0.07
