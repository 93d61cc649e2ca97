"""Windowed GCC-PHAT (detectors.tdoa_frames) and ambient-sound delay tracks (ambient_tdoa).

Scenes are rendered in the test: a source moving continuously around the array, each
microphone's signal evaluated exactly by windowed-sinc interpolation (scripts/bench_ambient.py
``render_moving``), optionally with first-order wall reflections.
"""

from __future__ import annotations

import importlib.util
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from soundgeom import detectors as D
from soundgeom.detectors.ambient import select_frames, track_pairs
from soundgeom.detectors.gcc import refine_peak


def _load_bench():
    """``scripts/bench_ambient.py``: its scene builder is the one the benchmark uses."""
    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_ambient.py"
    spec = importlib.util.spec_from_file_location("bench_ambient", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_ambient"] = mod
    spec.loader.exec_module(mod)
    return mod


BA = _load_bench()
FS = 16000


def fractional(s: np.ndarray, d: float) -> np.ndarray:
    """``s`` circularly delayed by ``d`` samples (exact band-limited delay)."""
    f = np.fft.rfftfreq(s.size)
    return np.fft.irfft(np.fft.rfft(s) * np.exp(-2j * np.pi * f * d), s.size)


@pytest.fixture(scope="module")
def free_field():
    return BA.scene(m=5, fs=FS, duration=2.5, signal="noise", snr_db=30, seed=1)


@pytest.fixture(scope="module")
def reverberant():
    return BA.scene(
        m=5, fs=FS, duration=3.0, signal="speech", snr_db=25, reflection=0.8, table=0.6, seed=2
    )


# -- refine_peak's local band-limited evaluation -------------------------------------------
@pytest.mark.parametrize("n", [512, 513])
def test_local_bandlimited_refinement_matches_the_spectral_one(rng, n):
    k = np.arange(n // 2 + 1)
    for d in (0.0, 0.25, -3.37, 12.5, 40.123):
        G = (np.exp(-2j * np.pi * k * d / n) * (1 + 0.3 * rng.normal(size=k.size)))[None, :]
        r = np.fft.irfft(G, n)
        i = int(np.argmax(r[0]))
        k0 = np.array([i if i < n // 2 else i - n])
        exact, v = refine_peak(G, r, k0, n)
        # with (nearly) every lag the two evaluations are the same function
        full, _ = refine_peak(None, r, k0, n, support=(n - 1) // 2 - 1)
        assert abs(full[0] - exact[0]) < 2e-3
        local, vl = refine_peak(None, r, k0, n, support=32)
        assert abs(local[0] - exact[0]) < 5e-3
        assert vl[0] == pytest.approx(v[0], abs=1e-2)
    # a pure delay is recovered exactly from its 65 nearest lags
    G = np.exp(-2j * np.pi * k * 7.3 / n)[None, :]
    lag, val = refine_peak(None, np.fft.irfft(G, n), np.array([7]), n, support=32)
    assert abs(lag[0] - 7.3) < 5e-3 and val[0] == pytest.approx(1.0, abs=1e-2)


# -- tdoa_frames ---------------------------------------------------------------------------
def test_tdoa_frames_exact_delays(rng):
    s = rng.normal(size=FS)
    d = np.array([0.0, 3.5, -7.25, 12.1, 0.3])
    x = np.stack([fractional(s, di) for di in d])
    fr = D.tdoa_frames(x, FS, frame_s=0.04, hop_s=0.02, max_delay=0.002, peaks=2)
    F = (FS - 640) // 320 + 1
    assert fr.delays.shape == (F, 10, 2) and fr.confidences.shape == (F, 10, 2)
    assert fr.times[0] == pytest.approx(319.5 / FS) and np.allclose(np.diff(fr.times), 0.02)
    truth = d[fr.pairs[:, 1]] - d[fr.pairs[:, 0]]
    err = fr.delays[:, :, 0] * FS - truth
    assert np.abs(err).max() < 0.03
    # strongest first; the second peak is far weaker for a clean delay
    assert np.all(fr.confidences[:, :, 0] >= fr.confidences[:, :, 1])
    assert np.all(fr.confidences[:, :, 0] > 0.5) and np.all(fr.confidences[:, :, 1] < 0.3)
    # against a reference channel: the same numbers for its pairs
    ref = D.tdoa_frames(x, FS, frame_s=0.04, hop_s=0.02, max_delay=0.002, peaks=2, reference=2)
    assert ref.pairs.tolist() == [[2, 0], [2, 1], [2, 3], [2, 4]]
    assert np.allclose(ref.delays[:, :, 0] * FS, (d[[0, 1, 3, 4]] - d[2])[None], atol=0.03)


def test_tdoa_frames_error_grows_with_noise(rng):
    s = rng.normal(size=FS)
    x0 = np.stack([s, fractional(s, 4.4)])
    errs = []
    for snr in (30, 10, 0):
        x = x0 + 10 ** (-snr / 20) * rng.normal(size=x0.shape)
        fr = D.tdoa_frames(x, FS, max_delay=0.001, peaks=1)
        errs.append(np.sqrt(np.mean((fr.delays[:, 0, 0] * FS - 4.4) ** 2)))
    assert errs[0] < errs[1] < errs[2]
    assert errs[0] < 0.05


def test_tdoa_frames_blocks_give_the_same_numbers(free_field):
    x = free_field.audio
    whole = D.tdoa_frames(x, FS, max_delay=free_field.max_delay, peaks=3)
    cuts = np.cumsum([0, 1000, 7, 5000, 333, 12000])
    blocks = [x[:, a:b] for a, b in zip(cuts, [*cuts[1:], x.shape[1]], strict=True)]
    part = D.tdoa_frames(iter(blocks), FS, max_delay=free_field.max_delay, peaks=3)
    assert np.array_equal(whole.times, part.times)
    np.testing.assert_allclose(part.delays, whole.delays, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(part.confidences, whole.confidences, atol=1e-12)


def test_tdoa_frames_memory_is_bounded_for_long_input():
    """Two minutes fed in blocks: the working set stays far below the audio's size."""
    m, seconds, block = 4, 120, 8192
    rng = np.random.default_rng(3)
    d = [0, 2, 5, 9]

    def blocks():
        for _ in range(seconds * FS // block):
            s = rng.normal(size=block + 16)
            yield np.stack([s[16 - k : 16 - k + block] for k in d])

    tracemalloc.start()
    fr = D.tdoa_frames(blocks(), FS, max_delay=0.001, peaks=2)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    audio_bytes = m * seconds * FS * 8
    assert fr.n_frames == (seconds * FS // block * block - 640) // 640 + 1
    assert peak < 0.15 * audio_bytes, (peak, audio_bytes)
    # integer delays across block boundaries: exact
    truth = np.array(d)[fr.pairs[:, 1]] - np.array(d)[fr.pairs[:, 0]]
    assert np.abs(fr.delays[:, :, 0] * FS - truth).max() < 0.05


@pytest.mark.parametrize(
    ("audio", "kw", "msg"),
    [
        (np.zeros((2, 100), dtype=np.int16), {}, "floating-point"),
        (np.ones((1, 4000)), {}, "at least 2"),
        (np.ones(4000), {}, "shape"),
        (np.ones((2, 100)), {}, "shorter than one frame"),
        (np.ones((2, 4000)), {"frame_s": 0}, "frame_s"),
        (np.ones((2, 4000)), {"max_delay": 0.05}, "shorter than the frame"),
        (np.ones((2, 4000)), {"peaks": 0}, "peaks"),
        (np.ones((2, 4000)), {"reference": 5}, "reference"),
        ("audio.wav", {}, "numpy array"),
    ],
)
def test_tdoa_frames_bad_input(audio, kw, msg):
    kw = {"max_delay": 0.001, **kw}
    with pytest.raises(D.DetectorError, match=msg):
        D.tdoa_frames(audio, FS, **kw)


def test_tdoa_frames_nan_and_silent_channels(rng):
    x = rng.normal(size=(3, 4000))
    x[1, 2000] = np.nan
    with pytest.raises(D.DetectorError, match=r"channel\(s\) \[1\]"):
        D.tdoa_frames(x, FS, max_delay=0.001)
    x = rng.normal(size=(3, 4000))
    x[2] = 0
    with pytest.raises(D.SilentChannelError):
        D.tdoa_frames(x, FS, max_delay=0.001)


# -- ambient_tdoa --------------------------------------------------------------------------
def _errors(sc, res):
    """(m, F) errors in samples of every frame's delays; NaN where not reported."""
    return (res.delays - sc.truth(res.frame_times)) * FS


def test_ambient_moving_source_free_field_exact(free_field):
    sc = free_field
    res = D.ambient_tdoa(sc.audio, FS, max_delay=sc.max_delay)
    e = _errors(sc, res)
    assert res.n_solved == res.frame_times.size  # noise never pauses: every frame
    assert np.isfinite(e).all()
    assert np.sqrt(np.mean(e**2)) < 0.05
    assert res.Z.shape == (5, res.n_solved) and np.all(res.Z[0] == 0)
    _, conf = res
    assert np.all((conf > 0.3) & (conf <= 1))
    # the tracks follow the truth of every pair
    tr = sc.truth(res.frame_times)
    want = (tr[res.pairs[:, 1]] - tr[res.pairs[:, 0]]).T
    ok = np.isfinite(res.tracks)
    assert ok.mean() > 0.9
    assert np.abs(res.tracks[ok] - want[ok]).max() * FS < 0.25


def test_ambient_rejects_reflections(reverberant):
    """Walls reflecting 80 %, a table 60 %: the strongest peak is often a reflection or a
    cross term."""
    sc = reverberant
    fr = D.tdoa_frames(sc.audio, FS, max_delay=sc.max_delay, peaks=3, hop_s=0.02)
    act = sc.active(fr.times)
    tr = sc.truth(fr.times)
    plain = fr.delays[:, : sc.mics.shape[0] - 1, 0].T * FS - tr[1:] * FS  # pairs (0, b)
    plain_good = np.all(np.abs(plain) < 0.25, axis=0)[act].mean()
    out = {}
    for track in (False, True):
        res = D.ambient_tdoa(fr, max_delay=sc.max_delay, track=track)
        e = _errors(sc, res)
        rep = np.isfinite(e)
        good = np.all(np.where(rep, np.abs(e), np.inf) < 0.25, axis=0)
        out[track] = (good[act].mean(), np.mean(np.abs(e[rep]) < 0.25), np.abs(e[rep]).max())
    per_frame, tracked = out[False], out[True]
    assert per_frame[2] > 2.0  # a frame's consistent solution can be a wrong one ...
    assert tracked[2] < 1.0  # ... the tracks reject it
    assert tracked[1] > 0.95 and tracked[1] > per_frame[1]  # what is reported is right
    assert tracked[0] > plain_good + 0.08  # more frames fully right than the baseline


def test_frame_selection_spreads_over_the_path(free_field):
    sc = free_field
    res = D.ambient_tdoa(sc.audio, FS, max_delay=sc.max_delay, n_frames=8)
    assert res.n == 8 and np.all(np.diff(res.frames) > 0)
    # the source walks 1.25 m: the chosen frames cover the walk, not one stretch of it
    p = sc.positions(res.times)
    span = np.linalg.norm(p[:, None] - p[None], axis=2).max()
    assert span > 0.8
    assert np.max(np.diff(res.times)) < 0.6 * (res.frame_times[-1] - res.frame_times[0])
    # farthest-point sampling: a source that stands still gives one cluster, one frame
    u = np.zeros((3, 50))
    u[1, 25:] = 5.0
    q = np.ones(50)
    q[10] = 2.0
    chosen = select_frames(u, q, 2)
    assert chosen[0] == 10 and chosen[1] >= 25


def test_track_pairs_ignores_outliers(rng):
    t = np.arange(200) * 0.02
    truth = 3.0 * np.sin(t)
    v = truth + 0.05 * rng.normal(size=t.size)
    bad = rng.choice(t.size, 40, replace=False)
    v[bad] += rng.choice([-1, 1], 40) * rng.uniform(2, 20, 40)
    v[5:15] = np.nan
    tr = track_pairs(t, v[:, None], np.ones((t.size, 1)), span=25, step=12, tol=0.5, min_support=10)
    ok = np.isfinite(tr[:, 0])
    assert ok.mean() > 0.9
    assert np.abs(tr[ok, 0] - truth[ok]).max() < 0.15


def test_ambient_bad_settings(free_field):
    sc = free_field
    fr = D.tdoa_frames(sc.audio[:, :8000], FS, max_delay=sc.max_delay)
    with pytest.raises(D.DetectorError, match="reference"):
        D.ambient_tdoa(fr, reference=9)
    with pytest.raises(D.DetectorError, match="n_frames"):
        D.ambient_tdoa(fr, n_frames=0)
    with pytest.raises(D.DetectorError, match="min_channels"):
        D.ambient_tdoa(fr, min_channels=7)
    with pytest.raises(D.DetectorError, match="fs and max_delay"):
        D.ambient_tdoa(sc.audio, FS)
    ref = D.tdoa_frames(sc.audio[:, :8000], FS, max_delay=sc.max_delay, reference=0)
    with pytest.raises(D.DetectorError, match="all pairs"):
        D.ambient_tdoa(ref)


def test_ambient_tdoa_feeds_the_tdoa_solver():
    """``343 * Z`` is the TDOA model ``calibrate`` solves: microphones and source path."""
    from soundgeom.solvers import calibrate
    from soundgeom.solvers.align import procrustes, rmse

    sc = BA.scene(m=8, fs=FS, duration=4.0, signal="noise", snr_db=30, seed=1)
    res = D.ambient_tdoa(sc.audio, FS, max_delay=sc.max_delay, n_frames=60)
    assert res.Z.shape == (8, 60)
    g = calibrate(BA.C * res.Z, model="tdoa")
    T = procrustes(g.receivers, sc.mics, reflection=True)
    assert rmse(T.apply(g.receivers), sc.mics) < 0.01
    assert rmse(T.apply(g.senders), sc.positions(res.times)) < 0.03


def test_ambient_tracking_keeps_isolated_frames(rng):
    """Short bursts far apart (speech with pauses: one sounding frame in ten): too few
    frames nearby for any track, so each keeps its per-frame consistent delays instead
    of being dropped; the tracks still decide where they exist (a reflection-free case:
    the same numbers)."""
    fs, L = 16000, 640
    delays = np.array([0.0, 2.5, -4.25, 6.0, 1.75])
    x = 1e-3 * rng.normal(size=(5, 80 * L))
    for f in range(0, 80, 10):  # one 40 ms burst every 0.4 s
        s = rng.normal(size=4 * L)
        burst = np.stack([fractional(s, d) for d in delays])[:, L : 2 * L]
        x[:, f * L : (f + 1) * L] += burst * np.hanning(L)
    fr = D.tdoa_frames(x, fs, max_delay=0.001, peaks=3)
    per_frame = D.ambient_tdoa(fr, track=False)
    tracked = D.ambient_tdoa(fr)
    assert per_frame.n_solved == 8
    assert tracked.n_solved == per_frame.n_solved
    assert not np.isfinite(tracked.tracks).any()  # no track anywhere: 1 frame per 0.4 s
    np.testing.assert_allclose(tracked.Z * fs, per_frame.Z * fs, atol=1e-9)
    assert np.abs(tracked.Z * fs - (delays - delays[0])[:, None]).max() < 0.1
