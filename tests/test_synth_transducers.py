"""Real transducers in the simulated rooms: directivity, band limits, acoustic centre, latency."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import signal as sps

from soundgeom import detectors
from soundgeom.errors import InputError
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.process import process
from soundgeom.pipeline.recording import read_folder
from soundgeom.pipeline.synth import build_scene, make_scenario
from soundgeom.pipeline.synth import transducers as tx


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "table"
    make_scenario("table", out, seed=3, transducers="real")
    return out, json.loads((out / "truth.json").read_text())


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"speaker_p": 1.5}, "speaker_p"),
        ({"mic_p": -0.1}, "mic_p"),
        ({"highpass_hz": 0.0}, "highpass_hz"),
        ({"centre_offset_m": 2.0}, "centre_offset_m"),
        ({"latency_s": -1e-3}, "latency_s"),
    ],
)
def test_settings_are_checked(kw, message):
    with pytest.raises(InputError, match=message):
        tx.Transducers(**kw)


def test_named_and_scenario_checks():
    assert tx.named(None) is tx.IDEAL and tx.named("real") is tx.REAL
    with pytest.raises(InputError, match="ideal, real"):
        tx.named("studio")
    with pytest.raises(InputError, match="table scenario"):
        build_scene("claps", transducers="real")


def test_loudspeaker_response_is_band_limited_with_group_delay():
    fs = 48000
    sos = tx.speaker_sos(tx.REAL, fs)
    _, h = sps.sosfreqz(sos, worN=[30.0, 1000.0, 5000.0, 20000.0], fs=fs)
    g = np.abs(h)
    assert g[0] < 0.1 and g[1] == pytest.approx(1.0, abs=0.02) and g[3] < 0.6
    assert 1e-5 < tx.group_delay_s(tx.REAL, fs) < 1e-3  # minimum phase: delay, not zero
    assert tx.group_delay_s(tx.IDEAL, fs) == 0.0
    assert tx.speaker_sos(tx.REAL, 16000).shape[0] == 1  # low-pass above fs/2: left out


def test_truth_records_the_transducers(real):
    folder, truth = real
    t = truth["transducers"]
    assert t["latency_s"] == pytest.approx(0.0025) and t["latency_samples"] == 120
    assert t["centre_offset_m"] == 0.03 and t["speaker_p"] < 1 and t["mic_p"] < 1
    rec = read_folder(folder)
    starts = np.array([s.start_s for s in rec.session.speakers])
    np.testing.assert_allclose(truth["emission_s"], starts + 0.0025, atol=1e-12)
    ref = {n: p for n, p in zip(rec.reference.names, rec.reference.positions, strict=True)}
    mics = np.array([m["position"] for m in truth["microphones"]])
    for j, s in enumerate(truth["sources"]):
        centre = np.array(s["acoustic_centre"])
        assert np.linalg.norm(centre - ref[s["name"]]) == pytest.approx(0.03)
        # the centre lies on the axis towards the microphones' centroid
        axis = mics.mean(0) - ref[s["name"]]
        assert np.dot(centre - ref[s["name"]], axis) > 0.0299 * np.linalg.norm(axis)
        d = np.linalg.norm(mics - centre, axis=1)
        np.testing.assert_allclose(
            np.array(truth["arrival_s"])[:, j], truth["emission_s"][j] + d / truth["speed_of_sound"]
        )


def test_detector_sees_one_constant_delay_per_speaker(real):
    """The known-signal detector on real transducers: every time of flight is the true one
    plus the output latency plus the same small loudspeaker delay (its band limits'
    group delay moves the compressed pulse's peak), so a latency parameter absorbs it."""
    folder, truth = real
    rec = read_folder(folder)
    starts = np.array([s.start_s for s in rec.session.speakers])
    tof = detectors.detect_known(rec.audio, rec.fs, rec.session.speakers[0].audio, starts)
    err = tof - (np.array(truth["arrival_s"]) - starts[None, :])  # truth includes latency
    assert np.all(np.isfinite(err))
    assert np.ptp(err) < 0.005e-3
    assert 0.0 < np.mean(err) < 0.03e-3


def test_process_estimates_the_latency_and_is_within_1_cm(real):
    """End to end (issue 14 target): with no loopback the output latency is estimated by
    default, within 0.02 ms, and the microphones come within 1 cm; told the latency is 0,
    the 2.5 ms (86 cm) latency spoils the geometry; given it, the same accuracy."""
    folder, truth = real
    lat = truth["transducers"]["latency_s"]
    rec = read_folder(folder)
    res = process(rec, plots=False)
    assert res.summary.latency_s == pytest.approx(lat, abs=2e-5)
    assert res.summary.rmse_mics_m <= 0.01
    rec.session.latency_s = 0.0
    wrong = process(rec, plots=False).summary.rmse_mics_m
    assert wrong > 2 * res.summary.rmse_mics_m
    rec.session.latency_s = None
    for s in rec.session.speakers:
        s.start_s += lat
    known = process(rec, plots=False)
    assert known.summary.rmse_mics_m <= 0.01


def test_cli_transducers(tmp_path, capsys):
    out = tmp_path / "t"
    rc = main(["synth", "table", "--transducers", "real", "--fs", "16000", "--rt60", "0",
               "--out", str(out)])  # fmt: skip
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["transducers"]["latency_samples"] == 40  # 2.5 ms at 16 kHz
    assert truth["transducers"]["lowpass_hz"] == 14000.0
    capsys.readouterr()
    rc = main(["synth", "claps", "--transducers", "real", "--out", str(tmp_path / "c")])
    assert rc == 2 and "table" in capsys.readouterr().err
