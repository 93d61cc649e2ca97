"""detect_events on band-limited sources (linear chirps): found with default settings.

A 5 ms slice of a 500-4000 Hz chirp is nearly a sinusoid: its PHAT peak is ~0.05 however
clean it is (it occupies a few % of the band) and its correlation has cycle-slip side peaks
one period away. The detector lowers the peak threshold relative to the event and grows the
window for such events; these tests pin both down.
"""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom import detectors
from soundgeom.detectors import DetectorError

FS = 48000
F0, F1, DUR = 500.0, 4000.0, 0.05  # Hz, Hz, seconds
M, N = 8, 10
MAX_DELAY = 0.005  # s


def _chirp(t: np.ndarray) -> np.ndarray:
    """Linear chirp F0 -> F1 over DUR seconds at times t (s from its start), 1 ms tapers."""
    k = (F1 - F0) / DUR
    x = np.sin(2 * np.pi * (F0 * t + 0.5 * k * t * t))
    ramp = 0.001
    w = np.clip(np.minimum(t, DUR - t) / ramp, 0.0, 1.0)
    return x * (0.5 - 0.5 * np.cos(np.pi * w)) * ((t >= 0) & (t <= DUR))


def _scene(snr_db: float | None, seed: int = 0):
    """(M, samples) audio with N chirps at exact fractional delays; true arrivals (M, N)."""
    rng = np.random.default_rng(seed)
    n = int(0.3 * FS + N * 0.25 * FS)
    t = np.arange(n) / FS
    emit = 0.3 + 0.25 * np.arange(N) + rng.uniform(0, 0.02, N)
    arr = emit[None, :] + rng.uniform(0, MAX_DELAY * 0.9, (M, N))
    gain = rng.uniform(0.3, 1.0, (M, N))
    audio = np.zeros((M, n))
    for i in range(M):
        for j in range(N):
            lo = int(arr[i, j] * FS) - 2
            seg = slice(lo, lo + int(DUR * FS) + 4)
            audio[i, seg] += gain[i, j] * _chirp(t[seg] - arr[i, j])  # exact, analytic
    if snr_db is not None:
        sig = np.sqrt(np.mean(gain**2) / 2)  # RMS of the chirps while on
        audio += rng.normal(0, sig * 10 ** (-snr_db / 20), audio.shape)
    return audio, arr


def _tdoa_err(times: np.ndarray, arr: np.ndarray) -> np.ndarray:
    """Errors in samples after removing each event's common offset (finite entries)."""
    d = (times - arr) * FS
    d -= np.nanmean(d, axis=0, keepdims=True)
    return d[np.isfinite(d)]


@pytest.mark.parametrize("snr_db", [None, 30.0])
def test_chirps_found_with_defaults(snr_db):
    audio, arr = _scene(snr_db)
    ev = detectors.detect_events(audio, FS, max_delay=MAX_DELAY)
    assert ev.n == N and ev.rejected == 0
    assert np.isfinite(ev.times).all()
    # events in order: each column is the matching chirp, common offset within a few samples
    off = (ev.times - arr) * FS
    assert np.abs(off).max() < 20
    err = _tdoa_err(ev.times, arr)
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms <= (0.01 if snr_db is None else 0.05), rms
    assert (ev.confidence > 0).all()


def test_error_grows_with_noise():
    rms = []
    for snr in (40.0, 20.0):
        audio, arr = _scene(snr, seed=1)
        ev = detectors.detect_events(audio, FS, max_delay=MAX_DELAY)
        assert ev.n == N
        err = _tdoa_err(ev.times, arr)
        rms.append(float(np.sqrt(np.mean(err**2))))
    assert rms[0] < rms[1] < 0.5, rms


def test_window_growth_matters():
    """The 5 ms slices alone are ~20x less accurate (on the reverberant ``chirps`` scenario
    they slip by whole periods); the grown window is what makes 0.05 samples."""
    audio, arr = _scene(30.0)
    rms = []
    for mw in (0.005, 0.08):
        ev = detectors.detect_events(audio, FS, max_delay=MAX_DELAY, max_window_s=mw)
        err = _tdoa_err(ev.times, arr)
        rms.append(float(np.sqrt(np.mean(err**2))))
    assert rms[0] > 5 * rms[1], rms


def test_noise_channel_rejected():
    """The relative peak threshold does not let a channel without the chirps through."""
    audio, arr = _scene(30.0, seed=2)
    rng = np.random.default_rng(5)
    audio[3] = rng.normal(0, 0.05, audio.shape[1])
    ev = detectors.detect_events(audio, FS, max_delay=MAX_DELAY)
    assert ev.n == N
    assert np.isnan(ev.times[3]).all()
    keep = np.arange(M) != 3
    err = _tdoa_err(ev.times[keep], arr[keep])
    assert np.sqrt(np.mean(err**2)) <= 0.05


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_max_window(bad):
    with pytest.raises(DetectorError, match="max_window_s"):
        detectors.StreamingDetector(FS, M, max_window_s=bad)
