"""``soundgeom process`` / ``detect`` end to end, and the command-line error contract."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
import soundfile as sf

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.process import DEMO, detect, format_summary, process
from soundgeom.solvers.synthetic import lower_dim_scene


def run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def tree(folder):
    return sorted((str(p.relative_to(folder)), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in folder.rglob("*"))  # fmt: skip


DEMO_TREE = tree(DEMO)


@pytest.fixture(scope="module")
def demo_result(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    return process(DEMO, out), out


def test_demo_toa_end_to_end_is_accurate(demo_result):
    res, _ = demo_result
    assert res.mode == "toa" and res.receiver_dim == 2
    s = res.summary
    assert s.rmse_all_m <= 0.01
    assert s.rmse_mics_m <= 0.01
    assert s.inliers == 28
    # in the frame of reference.csv: the microphones sit on the table (z = 0.75 m)
    np.testing.assert_allclose(res.geometry.receivers[:, 2], 0.75, atol=0.01)
    assert res.geometry.receiver_cov is not None


def test_demo_outputs_are_complete(demo_result):
    _, out = demo_result
    for name in (
        "positions.csv", "geometry.json", "arrivals.csv", "toa.csv", "confidence.csv",
        "geometry.png", "residuals.png", "timeline.png", "uncertainty.png", "report.html",
    ):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(out / "positions.csv")))
    assert [r["name"] for r in rows[:2]] == ["mic1", "mic2"]
    assert [r["name"] for r in rows[7:]] == ["spk1", "spk2", "spk3", "spk4"]
    assert {"sx", "sy", "sz"} <= set(rows[0])
    html = (out / "report.html").read_text()
    for img in ("geometry", "residuals", "timeline"):  # embedded: the page can be mailed
        assert f"id='img-{img}' alt='{img}.png' src='data:image/png;base64," in html
    assert "href='positions.csv'" in html and "href='view3d.html'" in html
    assert "RMSE vs reference" in html
    # nothing was written into the input folder
    assert tree(DEMO) == DEMO_TREE


def test_cli_process_defaults_to_the_demo(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = run(["process", "--no-plots"], capsys)
    assert rc == 0, err
    assert "RMSE vs reference, all (cm)" in out
    assert (tmp_path / "soundgeom-out" / "positions.csv").exists()


def test_detect_then_solve_by_hand(tmp_path, capsys):
    rc, out, err = run(["detect", str(DEMO), "--out", str(tmp_path / "det")], capsys)
    assert rc == 0, err
    assert "7 microphones x 4 speakers" in out
    rc, out, err = run(
        ["solve", "toa", str(tmp_path / "det" / "toa.csv"), "--receiver-dim", "2",
         "--out", str(tmp_path / "sol")], capsys,
    )  # fmt: skip
    assert rc == 0, err
    assert (tmp_path / "sol" / "positions.csv").exists()


# ------------------------------------------------------------------ bad input
def copy_demo(tmp_path):
    dst = tmp_path / "rec"
    shutil.copytree(DEMO, dst)
    return dst


def expect_error(capsys, argv, code, message, out):
    rc, _, err = run(argv, capsys)
    assert rc == code, err
    assert message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_missing_folder(tmp_path, capsys):
    out = tmp_path / "out"
    expect_error(capsys, ["process", str(tmp_path / "nope"), "--out", str(out)], 2,
                 "not found", out)  # fmt: skip


def test_no_audio(tmp_path, capsys):
    (tmp_path / "rec").mkdir()
    out = tmp_path / "out"
    expect_error(capsys, ["process", str(tmp_path / "rec"), "--out", str(out)], 2,
                 "no audio", out)  # fmt: skip


def test_invalid_session_key_is_named(tmp_path, capsys):
    rec = copy_demo(tmp_path)
    (rec / "session.toml").write_text((rec / "session.toml").read_text() + "\nbogus = 1\n")
    out = tmp_path / "out"
    expect_error(capsys, ["process", str(rec), "--out", str(out)], 2, "bogus", out)


def test_mismatched_sample_rates(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    x = np.random.default_rng(0).normal(0, 0.1, 8000)
    sf.write(rec / "a.wav", x, 8000)
    sf.write(rec / "b.wav", x, 16000)
    out = tmp_path / "out"
    expect_error(capsys, ["process", str(rec), "--out", str(out)], 2, "sample rate", out)


def test_mismatched_lengths(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    x = np.random.default_rng(0).normal(0, 0.1, 8000)
    sf.write(rec / "a.wav", x, 8000)
    sf.write(rec / "b.wav", x[:7000], 8000)
    out = tmp_path / "out"
    expect_error(capsys, ["process", str(rec), "--out", str(out)], 2, "length", out)


def _collinear_detection(monkeypatch):
    import soundgeom.pipeline.process as proc

    real = proc.detect(DEMO)
    g = lower_dim_scene(7, 4, 2, seed=5)
    g.receivers[:, 1] = 0.5 * g.receivers[:, 0]
    fake = proc.Detection(real.recording, real.mics, "toa", real.c, g.distances() / real.c,
                          real.confidence, dict(real.settings))  # fmt: skip
    monkeypatch.setattr(proc, "detect", lambda *a, **k: fake)
    return g


def test_degenerate_geometry_through_process(tmp_path, capsys, monkeypatch):
    # 7 microphones on one line, told they are coplanar: exit 1 naming the cause
    _collinear_detection(monkeypatch)
    out = tmp_path / "out"
    expect_error(capsys, ["process", "--receiver-dim", "2", "--out", str(out)], 1,
                 "collinear", out)  # fmt: skip


def test_collinear_microphones_are_recognized_by_process(monkeypatch):
    import soundgeom.pipeline.process as proc

    truth = _collinear_detection(monkeypatch)
    proc.detect().recording.session.receiver_dim = None  # the demo says "coplanar"
    res = process(plots=False)
    assert res.geometry.model == "toa-receivers-collinear" and res.receiver_dim == 1
    assert "toa-receivers-collinear" in res.chain[0]
    # positions along the line: the inter-microphone distances are exact
    d = lambda X: np.linalg.norm(X[:, None] - X[None], axis=2)  # noqa: E731
    np.testing.assert_allclose(d(res.geometry.receivers), d(truth.receivers), atol=1e-6)


def test_collinear_reference_is_converted_to_the_axial_frame_once(monkeypatch):
    """The reference goes into the axial frame once (in ``compare_axial``), with the fit."""
    import soundgeom.pipeline.process as proc
    from soundgeom.pipeline import lowdim

    _collinear_detection(monkeypatch)
    proc.detect().recording.session.receiver_dim = None
    calls = []
    real = lowdim.axial_frame

    def spy(R, S):
        calls.append(np.array(R, float))
        return real(R, S)

    monkeypatch.setattr(lowdim, "axial_frame", spy)
    monkeypatch.setattr(proc, "axial_frame", spy, raising=False)
    res = process(plots=False)
    assert res.geometry.model == "toa-receivers-collinear"
    assert len(calls) == 2  # the estimate's and the reference's: each once


def test_too_few_microphones(tmp_path, capsys):
    rec = copy_demo(tmp_path)
    s = (rec / "session.toml").read_text()
    (rec / "session.toml").write_text("microphones = [0, 1, 2]\n" + s)
    out = tmp_path / "out"
    expect_error(capsys, ["process", str(rec), "--out", str(out)], 2, "too few microphones", out)


def test_no_events_detected(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    noise = np.random.default_rng(1).normal(0, 0.01, (8, 16000 * 3))
    sf.write(rec / "audio.flac", noise.T, 16000)
    out = tmp_path / "out"
    expect_error(capsys, ["process", str(rec), "--out", str(out)], 1, "no events detected", out)


def test_degenerate_collinear_microphones(tmp_path, capsys):
    # microphones on a line, speakers around: the planar TOA solver must refuse clearly
    g = lower_dim_scene(7, 4, 2, seed=3)
    g.receivers[:, 1] = 0.3 * g.receivers[:, 0]
    from soundgeom.pipeline.tables import write_matrix

    write_matrix(tmp_path / "D.csv", g.distances())
    out = tmp_path / "out"
    expect_error(capsys, ["solve", "toa", str(tmp_path / "D.csv"), "--receiver-dim", "2",
                          "--out", str(out)], 1, "collinear", out)  # fmt: skip


def test_output_inside_input_is_refused(tmp_path, capsys):
    rec = copy_demo(tmp_path)
    expect_error(capsys, ["process", str(rec), "--out", str(rec / "out")], 2,
                 "must not be inside", rec / "out")  # fmt: skip


def test_clipped_audio_warns_once(tmp_path, caplog):
    rec = copy_demo(tmp_path)
    audio, fs = sf.read(rec / "audio.flac")
    sf.write(rec / "audio.flac", np.clip(audio * 8, -1, 1), fs, subtype="PCM_16")
    with caplog.at_level("WARNING", logger="soundgeom"):
        det = detect(rec)
    assert len(det.settings["warnings"]) == 1 and "clipped" in det.settings["warnings"][0]
    assert sum("clipped" in r.getMessage() for r in caplog.records) == 1


def test_reference_with_other_names_is_reported(tmp_path, caplog):
    rec = copy_demo(tmp_path)
    text = (rec / "reference.csv").read_text().replace("mic", "M").replace(",M,", ",mic,")
    (rec / "reference.csv").write_text(text)
    with caplog.at_level("WARNING", logger="soundgeom"):
        res = process(rec, plots=False)
    assert res.summary.rmse_mics_m is None
    assert "RMSE vs reference" not in format_summary(res)
    assert any("reference.csv is not used" in w for w in res.summary.warnings)


def test_stale_outputs_of_an_earlier_run_are_removed(tmp_path):
    out = tmp_path / "out"
    process(DEMO, out)
    assert (out / "report.html").exists()
    (out / "notes.txt").write_text("mine")
    process(DEMO, out, plots=False)
    assert not (out / "report.html").exists() and not (out / "geometry.png").exists()
    assert (out / "positions.csv").exists() and (out / "notes.txt").read_text() == "mine"


def test_receiver_dim_hint_3_is_honoured(tmp_path, capsys):
    # 7 x 4 is too small for the 3-D solver: the hint must not be replaced by a guess
    rc, _, err = run(["process", "--receiver-dim", "3", "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "7 microphones x 4 speakers: " in err and "cannot solve" not in err


def test_process_records_the_model_choice(demo_result):
    res, _out = demo_result
    g = res.geometry
    # the demo's session.toml says receiver_dim = 2: obeyed, and recorded as given
    assert g.model == "toa-receivers-planar" and g.metadata["model_choice"]["forced"]
    assert res.chain[0] == "solvers.calibrate: toa-receivers-planar (given)"


def test_quiet_and_verbose_after_the_command(tmp_path, capsys, caplog):
    rc, _, err = run(["process", "-q", "--no-plots", "--out", str(tmp_path / "o")], capsys)
    assert rc == 0, err
    with caplog.at_level("ERROR", logger="soundgeom"):
        rc, _, err = run(["process", str(tmp_path / "nope"), "-v"], capsys)
    assert rc == 2 and any(r.exc_info for r in caplog.records)  # -v: the traceback
    assert err.strip().endswith(f"recording folder not found: {tmp_path / 'nope'}")


def test_output_that_is_a_file_is_refused_before_work(tmp_path, capsys):
    (tmp_path / "o").write_text("x")
    rc, _, err = run(["process", "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "not a folder" in err


def test_reference_csv_with_a_bom_is_read(tmp_path):
    rec = copy_demo(tmp_path)
    (rec / "reference.csv").write_bytes(b"\xef\xbb\xbf" + (rec / "reference.csv").read_bytes())
    res = process(rec, plots=False)
    assert res.summary.rmse_all_m < 0.01
