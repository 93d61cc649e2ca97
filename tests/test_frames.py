"""detectors.tdoa_frames against the plain per-pair, per-frame gcc_phat loop.

The vectorised path keeps only the correlation lags its peak search and local refinement
read (compact rows) unless the frame is too short for that; both regimes must give the
numbers of ``gcc_phat`` on the same tapered frames.
"""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom import detectors as D
from soundgeom.detectors import frames


def _delayed(rng, m: int, n: int, delays: np.ndarray) -> np.ndarray:
    """White noise reaching channel i ``delays[i]`` samples late (exact band-limited)."""
    s = rng.normal(size=n)
    f = np.fft.rfftfreq(n)
    S = np.fft.rfft(s)
    return np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * d), n) for d in delays])


@pytest.mark.parametrize(
    ("fs", "frame_s", "max_delay", "compact"),
    [
        (16000, 0.04, 0.002, True),  # 640-sample frames, 32-sample delays: compact rows
        (16000, 0.01, 0.009, False),  # 160-sample frames, 144-sample delays: every lag
    ],
)
def test_tdoa_frames_equals_the_gcc_phat_loop(rng, fs, frame_s, max_delay, compact):
    L = round(frame_s * fs)
    Dm = int(np.ceil(max_delay * fs))
    n = frames.sfft.next_fast_len(L + Dm + 2, real=True)
    assert (2 * (Dm + 1 + frames.SUPPORT) + 1 < n) == compact
    delays = np.array([0.0, 3.3, -7.61, 0.5, 11.25])
    x = _delayed(rng, 5, 12 * L, delays)
    x += 0.05 * rng.normal(size=x.shape)  # noise: the peaks are not exactly at the delays
    fr = D.tdoa_frames(x, fs, frame_s=frame_s, hop_s=frame_s, max_delay=max_delay, peaks=2)
    assert fr.delays.shape == (12, 10, 2)
    taper = np.hanning(L + 2)[1:-1]
    for f in range(fr.n_frames):
        w = x[:, f * L : (f + 1) * L] * taper
        for p, (a, b) in enumerate(fr.pairs):
            d, pk = D.gcc_phat(w[a], w[b], fs, max_delay=max_delay)
            assert fr.delays[f, p, 0] * fs == pytest.approx(d * fs, abs=0.01)
            # peak heights: the FFT lengths differ (gcc_phat pads less), so do the PHAT
            # correlation's normalisations, by about a percent
            assert fr.confidences[f, p, 0] == pytest.approx(pk, rel=0.03)
            assert d * fs == pytest.approx(delays[b] - delays[a], abs=0.1)
    assert np.all(fr.confidences[:, :, 1] < fr.confidences[:, :, 0])


def test_tdoa_frames_reference_pairs_are_the_all_pairs_numbers(rng):
    """``reference=`` correlates fewer pairs: the same numbers as those pairs of all."""
    x = _delayed(rng, 4, 16000, np.array([1.0, 0.0, 4.5, -2.25]))
    full = D.tdoa_frames(x, 16000, max_delay=0.001)
    ref = D.tdoa_frames(x, 16000, max_delay=0.001, reference=1)
    assert ref.pairs.tolist() == [[1, 0], [1, 2], [1, 3]]
    # pair (1, 0) is (0, 1) reversed
    np.testing.assert_allclose(ref.delays[:, 0], -full.delays[:, 0], atol=1e-9)
    np.testing.assert_allclose(ref.delays[:, 1:], full.delays[:, 3:5], atol=1e-9)
    np.testing.assert_allclose(ref.confidences[:, 1:], full.confidences[:, 3:5], atol=1e-6)


def test_local_peaks_match_a_plain_search_with_negative_and_missing_maxima(rng):
    """The K strongest local maxima, strongest first, as a per-row loop finds them: rows
    whose maxima are all negative, with fewer than K maxima, with ties and plateaus."""
    K, w = 3, 41
    rl = rng.normal(size=(60, w)).astype(np.float32)
    rl[:10] -= 10.0  # every maximum negative
    rl[10:15] = np.linspace(-1, 1, w)  # no interior maximum
    rl[15:20] = -np.abs(np.linspace(-1, 1, w))  # one maximum, 0 at the centre
    rl[20:25, 5:9] = 2.0  # a plateau: its first point counts
    rl[25:30, ::4] = 1.5  # ties: the first ones count
    rl[30:35] = np.where(np.arange(w) % 3 == 1, 0.5, -1.0)  # many equal positive maxima
    rl[35:40] = np.abs(rl[35:40])  # all positive
    idx, ok = frames._local_peaks(rl, K)
    for i, row in enumerate(rl.astype(float)):
        mid = row[1:-1]
        cand = [j for j in range(w - 2) if mid[j] > row[j] and mid[j] >= row[j + 2]]
        best = sorted(cand, key=lambda j: (-mid[j], j))[:K]  # strongest, then first
        assert ok[i].sum() == len(best)
        assert idx[i, : len(best)].tolist() == best


@pytest.mark.parametrize(("frame_s", "hop_s"), [(0.01, 0.006), (0.006, 0.01)])
def test_blocks_from_one_reused_buffer_give_the_array_numbers(rng, frame_s, hop_s):
    """A reader that decodes every block into the same memory (``read(out)``), blocks of
    uneven lengths, and a hop longer than the frame (samples between frames) must give
    the frames of the whole array."""
    fs = 16000
    x = _delayed(rng, 3, 6000, np.array([0.0, 2.5, -4.25]))
    x += 0.05 * rng.normal(size=x.shape)
    kw = dict(frame_s=frame_s, hop_s=hop_s, max_delay=0.001, peaks=1, block_frames=4)
    whole = D.tdoa_frames(x, fs, **kw)

    def reused():
        buf = np.empty((3, 700))
        i = 0
        for n in [130, 700, 77, 500, 333, 700, 41] * 20:
            if i >= x.shape[1]:
                return
            n = min(n, x.shape[1] - i)
            buf[:, :n] = x[:, i : i + n]
            i += n
            yield buf[:, :n]
            buf[:] = np.nan  # the reader's next decode overwrites the memory

    blocks = D.tdoa_frames(reused(), fs, **kw)
    assert blocks.n_frames == whole.n_frames > 10
    np.testing.assert_allclose(blocks.times, whole.times)
    np.testing.assert_allclose(blocks.delays, whole.delays, atol=1e-9, equal_nan=True)
