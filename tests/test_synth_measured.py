"""Recording folders from measured impulse responses (``soundgeom synth measured``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.signal import oaconvolve

from soundgeom.errors import InputError
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import read_folder
from soundgeom.pipeline.synth.measured import (
    DECHORATE,
    load_rirs,
    make_measured,
    measured_signal,
    synthesize_measured,
)


def _toy(tmp_path, **over):
    """Two microphones x two loudspeakers: impulses at known lags."""
    fs = 16000
    h = np.zeros((2, 2, 400))
    lags = np.array([[40, 90], [65, 120]])
    for i in range(2):
        for j in range(2):
            h[i, j, lags[i, j]] = 1.0
            h[i, j, lags[i, j] + 150] = 0.3  # a reflection
    data = {
        "rirs": h,
        "fs": fs,
        "mics": np.array([[0.0, 0, 1], [1, 0, 1]]),
        "sources": np.array([[0.0, 2, 1], [1, 2, 1]]),
        "speed_of_sound": 340.0,
        "direct_s": lags / fs,
    }
    data.update(over)
    path = tmp_path / "toy.npz"
    np.savez(path, **{k: v for k, v in data.items() if v is not None})
    return path, lags, fs


def test_bundled_responses_load(tmp_path):
    r = load_rirs(DECHORATE)
    assert r.rirs.shape == (12, 1, 12000) and r.fs == 48000
    assert r.mics.shape == (12, 3) and r.sources.shape == (1, 3)
    assert r.speed_of_sound == pytest.approx(345.844)
    # the annotated direct paths agree with the geometry to the dataset's 2.4 cm
    d = np.linalg.norm(r.mics - r.sources[0], axis=1)
    assert np.sqrt(np.mean((r.direct_s[:, 0] * r.speed_of_sound - d) ** 2)) < 0.04


def test_recording_is_the_convolution_at_the_start_times(tmp_path):
    path, lags, fs = _toy(tmp_path)
    syn = synthesize_measured(load_rirs(path), signal="mls", snr_db=np.inf, level_dbfs=-6)
    s = measured_signal("mls", fs)
    starts = [round(sp.start_s * fs) for sp in syn.session.speakers]
    assert starts[0] == round(0.3 * fs) and starts[1] > starts[0] + len(s) + 400
    expect = np.zeros_like(syn.audio)
    h = load_rirs(path).rirs
    for j, a in enumerate(starts):
        for i in range(2):
            y = oaconvolve(h[i, j], s)
            expect[i, a : a + y.size] += y
    expect *= 10 ** (-6 / 20) / np.abs(expect).max()  # peak at level_dbfs
    np.testing.assert_allclose(syn.audio, expect, atol=1e-12)
    emit = np.array(syn.truth["emission_s"])
    np.testing.assert_allclose(syn.truth["annotated_arrival_s"], emit + lags / fs)
    d = np.linalg.norm(load_rirs(path).mics[:, None] - load_rirs(path).sources[None], axis=2)
    np.testing.assert_allclose(syn.truth["arrival_s"], emit + d / 340.0)


def test_snr_and_seed(tmp_path):
    path, _, _ = _toy(tmp_path)
    r = load_rirs(path)
    a = synthesize_measured(r, signal="chirp", snr_db=20.0, seed=1).audio
    b = synthesize_measured(r, signal="chirp", snr_db=20.0, seed=1).audio
    c = synthesize_measured(r, signal="chirp", snr_db=20.0, seed=2).audio
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    quiet = synthesize_measured(r, signal="chirp", snr_db=20.0, seed=1)
    noise = quiet.truth["sensor"]["noise_rms"]
    assert noise > 0 and np.std(quiet.audio[:, :1000]) == pytest.approx(noise, rel=0.1)


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"fs": None}, "lacks fs"),
        ({"mics": np.zeros((3, 3))}, "3 microphone"),
        ({"rirs": np.full((2, 2, 10), np.nan)}, "finite"),
        ({"direct_s": np.zeros(2)}, "direct_s"),
        ({"fs": 44.1}, "fs must be"),
    ],
)
def test_bad_responses_files_are_named(tmp_path, over, message):
    path, _, _ = _toy(tmp_path, **over)
    with pytest.raises(InputError, match=message):
        load_rirs(path)


def test_missing_or_unreadable_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_rirs(tmp_path / "none.npz")
    (tmp_path / "bad.npz").write_text("not a zip")
    with pytest.raises(InputError, match="cannot read"):
        load_rirs(tmp_path / "bad.npz")
    with pytest.raises(InputError, match="signal must be"):
        measured_signal("clap", 48000)


def test_folder_round_trips_and_is_a_toa_recording(tmp_path):
    out = make_measured(DECHORATE, tmp_path / "m", signal="sweep", snr_db=30.0)
    rec = read_folder(out)
    assert rec.session.mode == "toa" and rec.audio.shape[0] == 12
    truth = json.loads((out / "truth.json").read_text())
    assert truth["scenario"] == "measured" and "rirs.npz" in truth["params"]["responses"]
    assert len(truth["annotated_arrival_s"]) == 12
    with pytest.raises(Exception, match="not empty"):
        make_measured(DECHORATE, out)


def test_cli_synth_measured(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["synth", "measured", "--rirs", str(DECHORATE), "--out", str(out),
               "--signal", "mls", "--snr-db", "25", "-q"])  # fmt: skip
    assert rc == 0 and (out / "signals" / "mls.wav").is_file()
    truth = json.loads((out / "truth.json").read_text())
    assert truth["sensor"]["snr_db"] == 25.0 and truth["params"]["signal"] == "mls"
    rc = main(["synth", "measured", "--out", str(tmp_path / "x")])
    assert rc == 2 and "--rirs" in capsys.readouterr().err
    rc = main(["synth", "table", "--rirs", str(DECHORATE), "--out", str(tmp_path / "y")])
    assert rc == 2
