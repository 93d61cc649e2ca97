"""Ambient synthetic scenarios: speech- and music-like signals, cross-faded moving sources,
diffuse background noise, ``synth talker`` / ``synth music`` folders."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.signal import coherence

from soundgeom.errors import InputError
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import read_folder
from soundgeom.pipeline.synth import build_scene, rooms, signals, synthesize
from soundgeom.pipeline.synth.ambient import segments


@pytest.mark.parametrize("n", [16000, 16037, 16000 + 790, 801])
def test_segments_sum_back_to_the_signal(n, rng):
    x = rng.standard_normal(n)
    parts = segments(x, 8000, 0.1, 0.02)
    y = np.zeros(n)
    for a, piece, _ in parts:
        y[a : a + piece.size] += piece
    np.testing.assert_allclose(y, x, atol=1e-12)
    starts = [a for a, _, _ in parts]
    centres = [c for _, _, c in parts]
    assert starts[0] == 0 and np.all(np.diff(starts) > 0) and np.all(np.diff(centres) > 0)
    # neighbours overlap by the cross-fade (80 samples at 8 kHz), no more
    ends = [a + p.size for a, p, _ in parts]
    assert all(e - s == 160 for e, s in zip(ends[:-1], starts[1:], strict=True)) or n < 1600


def test_segments_reject_a_crossfade_longer_than_a_segment():
    with pytest.raises(InputError, match="cross-fade"):
        segments(np.ones(1000), 8000, 0.01, 0.05)


def test_speech_has_pauses_voicing_and_is_deterministic():
    a = signals.speech(np.random.default_rng(3), 16000, 6.0)
    b = signals.speech(np.random.default_rng(3), 16000, 6.0)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (96000,) and np.max(np.abs(a)) == pytest.approx(1.0)
    silent = np.mean(a == 0.0)
    assert 0.1 < silent < 0.7  # pauses, but mostly talk
    # voiced: the spectrum of the loud part peaks below 1 kHz (f0 and F1), and has highs
    loud = a[np.abs(a) > 0.05]
    spec = np.abs(np.fft.rfft(loud))
    f = np.fft.rfftfreq(loud.size, 1 / 16000)
    assert f[np.argmax(spec)] < 1000
    assert spec[f > 3000].sum() > 0.01 * spec.sum()
    with pytest.raises(InputError):
        signals.speech(np.random.default_rng(0), 16000, 1.0, f0=(300.0, 100.0))


def test_music_is_continuous_with_beats():
    x = signals.music(np.random.default_rng(5), 16000, 6.0)
    assert x.shape == (96000,) and np.max(np.abs(x)) == pytest.approx(1.0)
    # no pause: every 0.5 s holds sound
    rms = np.sqrt(np.mean(x[: 12 * 8000].reshape(12, 8000) ** 2, axis=1))
    assert rms.min() > 0.02
    # a beat: the onset envelope repeats (autocorrelation peak at 0.45-0.72 s)
    env = np.abs(x).reshape(-1, 160).max(axis=1)  # 10 ms
    d = np.maximum(np.diff(env), 0)
    ac = np.correlate(d - d.mean(), d - d.mean(), "full")[d.size - 1 :]
    lag = 45 + int(np.argmax(ac[45:73]))
    assert ac[lag] > 0.2 * ac[0]


def test_orbit_path_walks_around_the_centre():
    t = np.linspace(0, 60, 601)
    centre = np.array([3.0, 3.0, 1.3])
    p = signals.orbit_path(np.random.default_rng(1), t, centre, radius=(1.2, 2.0), speed=0.4)
    r = np.linalg.norm(p[:, :2] - centre[:2], axis=1)
    assert r.min() >= 1.2 - 1e-9 and r.max() <= 2.0 + 1e-9
    assert p[:, 2].min() >= 0.9 - 1e-9 and p[:, 2].max() <= 1.9 + 1e-9
    step = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.1
    assert 0.2 < np.median(step) < 0.8  # walking speed, m/s
    with pytest.raises(InputError):
        signals.orbit_path(np.random.default_rng(1), t[::-1], centre)


def test_diffuse_noise_power_coherence_and_blocks():
    rng = np.random.default_rng(0)
    mics = np.array([[0, 0, 0], [0.05, 0, 0], [2.0, 0, 0], [0, 2.0, 0.5]], dtype=float)
    fs = 16000
    x = np.concatenate(list(rooms.DiffuseNoise(mics, fs, 343.0, rng).blocks(160000, 30000)), 1)
    assert x.shape == (4, 160000)
    np.testing.assert_allclose(np.std(x, axis=1), 1.0, atol=0.08)
    f, near = coherence(x[0], x[1], fs, nperseg=1024)
    _, far = coherence(x[0], x[2], fs, nperseg=1024)
    low = (f > 50) & (f < 400)
    assert near[low].mean() > 0.8  # 5 cm apart: coherent at low frequencies
    assert far[low].mean() < 0.3  # 2 m apart: nearly independent
    # the same generator state gives the same noise, block by block
    y = np.concatenate(
        list(rooms.DiffuseNoise(mics, fs, 343.0, np.random.default_rng(0)).blocks(160000, 30000)),
        axis=1,
    )
    np.testing.assert_array_equal(x, y)
    with pytest.raises(InputError):
        rooms.DiffuseNoise(mics, fs, 343.0, rng, directions=0)


@pytest.mark.parametrize("name", ["talker", "music"])
def test_ambient_scene_truth_and_streamed_render(name, tmp_path):
    scene = build_scene(name, seed=2, fs=8000, rt60=0.2, max_order=3, duration=1.5, mics=6)
    path = scene.truth["path"]
    assert path["segment_s"] == 0.1 and path["crossfade_s"] == 0.02
    assert len(path["times_s"]) == len(path["positions"]) == 15
    assert sum(path["emitted"]) == len(scene.sources)
    emitted = np.array(path["positions"])[np.array(path["emitted"])]
    np.testing.assert_allclose([s.position for s in scene.sources], emitted)
    syn = synthesize(scene, snr_db=20.0)
    assert syn.audio.shape == (6, 12000)
    sensor = syn.truth["sensor"]
    assert sensor["background"] == "diffuse" and sensor["background_rms"] > 0
    assert sensor["noise_rms"] == 0.0
    assert syn.truth["path"] == path
    streamed = synthesize(scene, snr_db=20.0, stream=True)
    from soundgeom.pipeline.recording import write_folder

    write_folder(tmp_path / "s", streamed.audio, streamed.fs, session=streamed.session,
                 truth=streamed.truth, audio_format="wav", subtype="FLOAT")  # fmt: skip
    np.testing.assert_allclose(read_folder(tmp_path / "s").audio, syn.audio, atol=1e-6)
    assert streamed.truth["sensor"]["background_rms"] == pytest.approx(sensor["background_rms"])


def test_background_snr_is_measured_against_the_source():
    scene = build_scene("talker", seed=1, fs=8000, rt60=0.0, duration=1.5, mics=6)
    quiet = synthesize(scene, snr_db=40.0).audio
    noisy = synthesize(scene, snr_db=10.0).audio
    clean = synthesize(scene, snr_db=np.inf).audio
    for audio, snr in ((quiet, 40.0), (noisy, 10.0)):
        k = np.max(np.abs(audio)) / np.max(np.abs(clean))  # rescaled to the same peak
        n = audio / k - clean
        r = clean != 0
        measured = 10 * np.log10(np.mean(clean[r] ** 2) / np.mean(n**2))
        assert abs(measured - snr) < 1.5


def test_ambient_options_are_checked():
    with pytest.raises(InputError, match="continuously"):
        build_scene("talker", sounds=10)
    with pytest.raises(InputError, match="segment"):
        build_scene("claps", segment=0.1)
    with pytest.raises(InputError, match="6 microphones"):
        build_scene("music", mics=4)


def test_cli_synth_talker(tmp_path, capsys):
    out = tmp_path / "talk"
    args = ["-q", "synth", "talker", "--out", str(out), "--fs", "8000", "--rt60", "0",
            "--duration", "1", "--mics", "6", "--segment", "0.2", "--snr-db", "25"]  # fmt: skip
    assert main(args) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["scenario"] == "talker" and truth["path"]["segment_s"] == 0.2
    assert truth["sensor"]["snr_db"] == 25.0
    assert "static segments" in truth["path"]["rendering"]
    rec = read_folder(out)
    assert rec.n_channels == 6 and rec.n_samples == 8000
    assert main(["-q", "synth", "claps", "--out", str(tmp_path / "c"), "--segment", "1"]) == 2
