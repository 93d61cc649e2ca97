"""Faults real set-ups have (issue 12): a real recording folder with one fault injected each.

Each case asserts the exit code, the one-line warning or error naming the channel, and that
the geometry is right where the fault allows it.
"""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
import soundfile as sf

from soundgeom import detectors
from soundgeom.detectors.gcc import channel_polarity
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.synth import make_scenario


@pytest.fixture(scope="module")
def claps(tmp_path_factory):
    """8 microphones, 30 claps, 16 kHz, a short reverberation (fast to render and solve)."""
    folder = tmp_path_factory.mktemp("claps") / "rec"
    make_scenario("claps", folder, seed=0, fs=16000, max_order=3)
    return folder


def _with_audio(src, dest, change):
    shutil.copytree(src, dest)
    x, fs = sf.read(src / "audio.flac")
    sf.write(dest / "audio.flac", change(x.copy()), fs, subtype="PCM_24")
    return dest


def _process(folder, out, capsys, caplog):
    """Run the CLI; returns (exit code, stdout, stderr plus the warnings it logged)."""
    caplog.clear()
    rc = main(["process", str(folder), "--out", str(out), "-q"])
    cap = capsys.readouterr()
    logged = "".join(f"{r.getMessage()}\n" for r in caplog.records if r.levelname == "WARNING")
    return rc, cap.out, cap.err + logged


def _rmse(stdout: str) -> float:
    for line in stdout.splitlines():
        if "RMSE vs reference, mics (cm)" in line:
            return float(line.split()[-1])
    raise AssertionError(stdout)


@pytest.fixture(scope="module")
def baseline(claps, tmp_path_factory):
    rc = main(["process", str(claps), "--out", str(tmp_path_factory.mktemp("b") / "o"), "-q"])
    assert rc == 0
    return claps


def test_channel_polarity_majority():
    m = 6
    ia, ib = np.triu_indices(m, 1)
    p_true = np.array([1, 1, -1, 1, 1, 1.0])
    vote = p_true[ia] * p_true[ib]
    assert np.array_equal(channel_polarity(m, ia, ib, vote, np.ones(ia.size)), p_true)
    vote[0] = -vote[0]  # one wrong vote does not change the answer
    assert np.array_equal(channel_polarity(m, ia, ib, vote, np.ones(ia.size)), p_true)
    # only the relative polarity is observable: the majority is normal
    p2 = np.array([-1, -1, -1, -1, 1, 1.0])
    got = channel_polarity(m, ia, ib, p2[ia] * p2[ib], np.ones(ia.size))
    assert np.array_equal(got, -p2)


def test_detector_times_do_not_depend_on_polarity():
    rng = np.random.default_rng(1)
    fs, m = 16000, 6
    x = np.zeros((m, fs))
    delays = rng.uniform(0, 40, m)
    for k in range(5):
        burst = rng.standard_normal(64) * np.hanning(64)
        for i in range(m):
            t0 = 2000 + 2500 * k + delays[i]
            n = np.arange(64)
            x[i] += np.interp(np.arange(fs) - t0, n, burst, left=0, right=0)
    x += 1e-4 * rng.standard_normal(x.shape)
    a = detectors.detect_events(x, fs, max_delay=0.005)
    y = x.copy()
    y[2] *= -1
    with pytest.warns(detectors.PolarityWarning, match=r"channel\(s\) \[2\]"):
        b = detectors.detect_events(y, fs, max_delay=0.005)
    assert a.times.shape == b.times.shape == (m, 5)
    np.testing.assert_allclose(b.times, a.times, atol=1e-9)
    assert b.inverted[2].all() and not np.delete(b.inverted, 2, axis=0).any()
    assert not a.inverted.any()


def test_polarity_inverted_microphone(baseline, tmp_path, capsys, caplog):
    def invert(x):
        x[:, 2] *= -1
        return x

    rec = _with_audio(baseline, tmp_path / "inv", invert)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "mic3 arrives with inverted polarity" in err and err.count("\n") == 1
    assert _rmse(out) <= 1.0


def test_silent_channel_is_left_out_and_names_stay_tied(baseline, tmp_path, capsys, caplog):
    def silence(x):
        x[:, 3] = 0.0
        return x

    rec = _with_audio(baseline, tmp_path / "sil", silence)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "mic4 silent (all samples zero): left out" in err
    assert "microphones                        7" in out
    names = [r["name"] for r in csv.DictReader(open(tmp_path / "o" / "positions.csv"))]
    assert "mic4" not in names and {"mic3", "mic5", "mic8"} <= set(names)
    assert _rmse(out) <= 1.0  # mic5..mic8 still matched to their reference rows


def test_excluding_a_channel_by_hand_keeps_the_reference_names(baseline, tmp_path, capsys, caplog):
    rec = tmp_path / "sub"
    shutil.copytree(baseline, rec)
    with open(rec / "session.toml", "a") as fh:
        fh.write("\nmicrophones = [0, 1, 2, 4, 5, 6, 7]\n")
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert _rmse(out) <= 1.0  # was 48 cm: every later name shifted by one


def test_duplicated_channel_is_named_and_left_out(baseline, tmp_path, capsys, caplog):
    def duplicate(x):
        x[:, 5] = x[:, 4]
        return x

    rec = _with_audio(baseline, tmp_path / "dup", duplicate)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "mic6 carries the same audio as mic5" in err
    assert _rmse(out) <= 1.0  # was 17-45 cm with no hint


def test_quiet_fixed_point_audio_is_not_called_clipped():
    from soundgeom.detectors._validate import warn_clipping

    t = np.arange(48000) / 48000
    quiet = np.round(3.4 * np.sin(2 * np.pi * 100 * t))[None] / 32768  # a few LSB: steps
    assert warn_clipping(quiet) == []
    loud = np.round(32767 * np.clip(1.5 * np.sin(2 * np.pi * 100 * t), -1, 1))[None] / 32768
    with pytest.warns(detectors.ClippingWarning):
        assert warn_clipping(loud) == [0]


def test_start_s_beyond_the_recording_names_the_speaker(tmp_path, capsys):
    from soundgeom.pipeline.process import DEMO

    rec = tmp_path / "late"
    shutil.copytree(DEMO, rec)
    toml = (rec / "session.toml").read_text().replace("start_s = 0.3", "start_s = 30.0", 1)
    (rec / "session.toml").write_text(toml)
    rc = main(["process", str(rec), "--out", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "speaker spk1: start_s = 30 s lies outside the recording" in err


def test_signal_file_at_the_top_level_is_explained(tmp_path, capsys):
    from soundgeom.pipeline.process import DEMO

    rec = tmp_path / "sig"
    shutil.copytree(DEMO, rec)
    shutil.copy(rec / "signals" / "sweep.wav", rec / "sweep.wav")
    rc = main(["process", str(rec), "--out", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "a speaker signal belongs in signals/" in err and "sweep.wav" in err
