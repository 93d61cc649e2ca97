"""Continuous sound end to end: ``synth talker`` / ``synth music`` through ``process``.

The targets of issue 17 (talker: 8 microphones, 60 s, RT60 0.4 s, 20 dB, microphone RMS
<= 2 cm and the source path within 5 cm median; music: 12 microphones, 60 s, RT60 0.5 s,
microphone RMS <= 2 cm) run with ``SOUNDGEOM_FULL=1``; by default the same test runs a
reduced recording (6-10 s) with bounds for that size.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import FULL

from soundgeom.errors import InputError, SolveError
from soundgeom.pipeline import ambient
from soundgeom.pipeline.process import detect, process
from soundgeom.pipeline.recording import RecordingError, Session, parse_session, read_folder
from soundgeom.pipeline.synth import make_scenario


def path_errors(res, rec) -> np.ndarray:
    return ambient.path_errors(res.geometry, res.ambient.times, rec.truth, res.ambient.reference)


def test_session_sources_key():
    assert parse_session('sources = "ambient"').sources == "ambient"
    assert parse_session("").sources is None
    s = parse_session('sources = "onsets"\nspeed_of_sound = 340.0')
    assert parse_session(s.to_toml()) == s
    with pytest.raises(RecordingError, match="sources must be one of"):
        parse_session('sources = "speech"')
    with pytest.raises(RecordingError, match="without \\[\\[speakers\\]\\]"):
        parse_session(
            'sources = "ambient"\n[[speakers]]\nname = "a"\nsignal = "s.wav"\nstart_s = 0.1'
        )
    assert Session(sources="auto").mode == "tdoa"


def test_too_few_onsets():
    a = np.full((8, 12), 1.0)
    assert not ambient.too_few_onsets(a)
    a[:3, 3:] = np.nan  # only 3 events heard on 6 or more microphones
    assert ambient.too_few_onsets(a)
    assert ambient.too_few_onsets(np.zeros((8, 0)))


@pytest.fixture(scope="module")
def talker(tmp_path_factory):
    out = tmp_path_factory.mktemp("talker") / "rec"
    return make_scenario("talker", out, seed=1, rt60=0.25, snr_db=20.0, duration=10.0, mics=8)


def test_talker_chosen_automatically_end_to_end(talker, tmp_path):
    res = process(talker, tmp_path / "out")
    s = res.summary
    assert res.mode == "tdoa" and ambient.is_ambient(res.detector)
    assert "onset events" in res.detector["reason"]
    assert s.frames == res.geometry.n and s.frames >= 30 and s.tracks >= 1
    labels = dict(s.rows())
    assert labels["ambient frames used"] == str(s.frames)
    assert s.to_dict()["frames"] == s.frames and s.to_dict()["tracks"] == s.tracks
    assert res.geometry.sender_names[0] == "frame1"
    assert s.rmse_mics_m < 0.03  # 10 s: measured 0.55 cm (60 s: 0.29 cm)
    rec = read_folder(talker)
    err = path_errors(res, rec)
    assert err.size >= 0.8 * s.frames and np.median(err) < 0.08
    out = tmp_path / "out"
    for name in ("path.png", "tracks.png", "report.html", "tdoa.csv"):
        assert (out / name).is_file()
    html = (out / "report.html").read_text()
    assert "img-path" in html and "img-tracks" in html and "ambient frames used" in html
    # the delays are relative to the first microphone: its row is zero
    assert np.all(res.arrivals[0][np.isfinite(res.arrivals[0])] == 0.0)


def test_sources_key_forces_the_path(talker, tmp_path):
    det = detect(talker, tmp_path / "d")
    info = json.loads((tmp_path / "d" / "detection.json").read_text())
    assert info["frames"] == det.arrivals.shape[1] and "_ambient" not in info
    assert len(info["frame_times_s"]) == info["frames"]
    forced = tmp_path / "forced"
    import shutil

    shutil.copytree(talker, forced)
    (forced / "session.toml").write_text(
        (talker / "session.toml").read_text() + 'sources = "onsets"\n'
    )
    with pytest.raises((SolveError, InputError)):  # a few syllable onsets: not enough
        process(forced, plots=False)
    (forced / "session.toml").write_text(
        (talker / "session.toml").read_text() + 'sources = "ambient"\n'
    )
    det = detect(forced)
    assert det.settings["reason"] == "session.toml: sources = 'ambient'"
    np.testing.assert_allclose(det.arrivals, detect(talker).arrivals)


def test_figures_are_figures(talker):
    from matplotlib.figure import Figure

    res = process(talker, plots=False)
    assert isinstance(ambient.plot_path(res.geometry, res.ambient.times), Figure)
    assert isinstance(ambient.plot_tracks(res.ambient, 48000, max_pairs=4), Figure)


CASES = {  # scenario: (full-size options, mic bound, path bound), reduced ones
    "talker": (
        dict(mics=8, duration=60.0, rt60=0.4, snr_db=20.0), 0.02, 0.05,
        dict(mics=8, duration=10.0, rt60=0.4, snr_db=20.0), 0.04, 0.08,
    ),
    "music": (
        dict(mics=12, duration=60.0, rt60=0.5, segment=0.2), 0.02, None,
        dict(mics=12, duration=6.0, rt60=0.3, segment=0.2), 0.04, None,
    ),
}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_ambient_targets(name, tmp_path):
    full, mic_bound, path_bound, small, small_mic, small_path = CASES[name]
    opts, mb, pb = (full, mic_bound, path_bound) if FULL else (small, small_mic, small_path)
    rec_dir = make_scenario(name, tmp_path / "rec", seed=0, **opts)
    res = process(rec_dir, plots=False)
    assert ambient.is_ambient(res.detector)
    assert res.summary.rmse_mics_m <= mb, res.summary.rmse_mics_m
    if pb is not None:
        assert np.median(path_errors(res, read_folder(rec_dir))) <= pb
