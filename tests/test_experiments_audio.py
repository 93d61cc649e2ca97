"""End-to-end experiments from simulated audio (pipeline acceptance)."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.pipeline.experiments import audio


@pytest.mark.slow
def test_table_audio_end_to_end_within_1cm(tmp_path):
    # table set-up at RT60 0.4 s, SNR 30 dB, 48 kHz, processed from the audio files
    res, err = audio.table_audio(tmp_path, rt60=0.4, snr_db=30.0, fs=48000)
    assert res.mode == "toa" and res.receiver_dim == 2
    assert err["all"] <= 0.01 and err["mics"] <= 0.01
    assert (tmp_path / "out" / "report.html").exists()


def test_consistency_is_zero_for_rigidly_moved_copies(rng):
    X = rng.normal(size=(8, 3))
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    copies = [X, X @ Q.T + 1.0, -X]
    c, per = audio.consistency(copies)
    assert c < 1e-12 and per.shape == (8,)
    noisy = [X + 0.01 * rng.normal(size=X.shape) for _ in range(5)]
    c2, _ = audio.consistency(noisy)
    assert 0.005 < c2 < 0.02  # about sigma * sqrt(3) * (1 - 1/5) for 1 cm noise


@pytest.mark.slow
def test_claps_protocol_accuracy_and_consistency(tmp_path):
    from conftest import FULL

    # the TDOA paper's protocol: recordings with the same 8 microphones, each solved alone
    takes, fs = (5, 48000) if FULL else (3, 16000)
    res = audio.claps(tmp_path, takes=takes, seed=0, fs=fs)
    assert len(res.mic_rmse) == takes
    assert max(res.mic_rmse) <= 0.02  # microphone RMSE vs truth <= 2 cm per recording
    assert res.consistency <= 0.01  # consistency across recordings <= 1 cm
    assert min(res.n_events) >= 25  # of the ~30 claps per recording
