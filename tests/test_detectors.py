"""Detectors on synthetic signals: GCC-PHAT, onsets, association, events, streaming, known.

Signals are made here: clap-like bursts (exponentially decaying white noise) and
exponential sweeps at 48 kHz; fractional delays are applied exactly in the frequency
domain; sensor noise is white at a given SNR relative to the mean power of the burst.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import soundfile as sf

import soundgeom.detectors as D
from soundgeom.detectors.gcc import refine_peak

FS = 48000
C = 343.0


# -- signal synthesis ------------------------------------------------------------------
def clap(rng: np.random.Generator, n: int = 2400, tau_s: float = 0.003) -> np.ndarray:
    """Clap-like burst: white noise with a sharp attack and exponential decay."""
    return rng.standard_normal(n) * np.exp(-np.arange(n) / (tau_s * FS))


def sweep(n: int = 4800, f0: float = 200.0, f1: float = 16000.0) -> np.ndarray:
    """Exponential sine sweep with a Hann envelope."""
    t = np.arange(n) / FS
    T = n / FS
    k = np.log(f1 / f0)
    return np.sin(2 * np.pi * f0 * T / k * (np.exp(t / T * k) - 1)) * np.hanning(n)


def delayed(s: np.ndarray, d: float, N: int) -> np.ndarray:
    """``s`` placed at sample 0 of a length-N buffer and delayed by ``d`` samples (exact,
    band-limited, in the frequency domain)."""
    b = np.zeros(N)
    b[: s.size] = s
    f = np.fft.rfftfreq(N)
    return np.fft.irfft(np.fft.rfft(b) * np.exp(-2j * np.pi * f * d), N)


def noise_sigma(s: np.ndarray, snr_db: float) -> float:
    return float(np.sqrt(np.mean(s**2) / 10 ** (snr_db / 10)))


def clap_scene(
    rng: np.random.Generator,
    *,
    m: int = 8,
    n_claps: int = 6,
    snr_db: float = 30.0,
    spacing_s: float = 0.6,
    dur_s: float | None = None,
):
    """Anechoic claps from random positions at m random microphones (3 m cube)."""
    mics = rng.uniform(0, 3, (m, 3))
    srcs = rng.uniform(0, 3, (n_claps, 3))
    t0 = 0.2 + spacing_s * np.arange(n_claps) + rng.uniform(0, 0.1, n_claps)
    N = int((dur_s or t0[-1] + 0.4) * FS)
    f = np.fft.rfftfreq(N)
    X = np.zeros((m, f.size), complex)
    truth = np.zeros((m, n_claps))
    powers = []
    for j in range(n_claps):
        s = clap(rng)
        powers.append(np.mean(s**2))
        b = np.zeros(N)
        b[: s.size] = s
        d = t0[j] * FS + np.linalg.norm(mics - srcs[j], axis=1) / C * FS
        truth[:, j] = d / FS
        X += np.fft.rfft(b) * np.exp(-2j * np.pi * f * d[:, None])  # exact fractional delays
    x = np.fft.irfft(X, N)
    x += np.sqrt(np.mean(powers) / 10 ** (snr_db / 10)) * rng.standard_normal(x.shape)
    max_delay = np.max(np.linalg.norm(mics[:, None] - mics[None], axis=2)) / C
    return x, truth, 1.05 * max_delay


def tdoa_errors(times: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Errors in samples after removing each event's common offset (emission time)."""
    e = (times - truth) * FS
    return e - np.nanmean(e, axis=0)


# -- GCC-PHAT --------------------------------------------------------------------------
@pytest.mark.parametrize("d", [0.0, 0.25, -3.37, 12.5, 40.123456])
def test_bandlimited_refinement_is_exact_for_a_pure_delay(d):
    n = 512
    k = np.arange(n // 2 + 1)
    G = np.exp(-2j * np.pi * k * d / n)[None, :]
    r = np.fft.irfft(G, n)
    k0 = int(np.round(d))
    lag, val = refine_peak(G, r, np.array([k0]), n, "bandlimited")
    assert abs(lag[0] - d) < 1e-9
    assert val[0] == pytest.approx(1.0, abs=1e-9)
    lag_p, _ = refine_peak(G, r, np.array([k0]), n, "parabolic")
    assert abs(lag_p[0] - d) <= 0.5


def test_gcc_phat_sign_and_integer_delay(rng):
    s = clap(rng)
    x = np.r_[np.zeros(100), s, np.zeros(200)]
    y = np.r_[np.zeros(137), s, np.zeros(163)]
    tau, peak = D.gcc_phat(x, y, FS)
    assert tau * FS == pytest.approx(37.0, abs=1e-6)
    assert peak > 0.8
    tau2, _ = D.gcc_phat(y, x, FS)
    assert tau2 == pytest.approx(-tau, abs=1e-12)


def _gcc_errors(rng, gen, snr_db, interp, trials=30):
    errs = []
    for _ in range(trials):
        s = gen()
        N = 16384
        d = rng.uniform(-30, 30)
        x = delayed(s, 4000, N)
        y = delayed(s, 4000 + d, N)
        sig = noise_sigma(s, snr_db)
        x = x + sig * rng.standard_normal(N)
        y = y + sig * rng.standard_normal(N)
        tau, _ = D.gcc_phat(x[3000:9000], y[3000:9000], FS, max_delay=0.002, interp=interp)
        errs.append(tau * FS - d)
    return np.asarray(errs)


@pytest.mark.parametrize("kind", ["clap", "sweep"])
def test_gcc_phat_accuracy_30db(rng, kind):
    gen = (lambda: clap(rng)) if kind == "clap" else sweep
    e_bl = _gcc_errors(rng, gen, 30, "bandlimited")
    e_pa = _gcc_errors(rng, gen, 30, "parabolic")
    rms_bl, rms_pa = np.sqrt(np.mean(e_bl**2)), np.sqrt(np.mean(e_pa**2))
    assert rms_bl <= 0.05, rms_bl
    assert rms_bl < rms_pa, (rms_bl, rms_pa)


def test_gcc_phat_error_grows_with_noise(rng):
    gen = lambda: clap(rng, n=600)  # noqa: E731
    errs = [_gcc_errors(rng, gen, snr, "bandlimited", 20) for snr in (40, 10, 0)]
    rms = [np.sqrt(np.mean(e**2)) for e in errs]
    assert np.all(np.isfinite(rms))
    assert rms[0] < rms[1] < rms[2], rms
    # degrades, does not blow up: at 0 dB a rare wrong peak (anywhere in the searched
    # +-2 ms) dominates an RMS over 20 trials, so count them instead
    assert np.sum(np.abs(errs[2]) > 1.0) <= 2, errs[2]


def test_gcc_phat_max_delay_bounds_the_search(rng):
    s = clap(rng)
    x = delayed(s, 1000, 8192)
    y = delayed(s, 1100, 8192)
    tau, _ = D.gcc_phat(x, y, FS)
    assert tau * FS == pytest.approx(100, abs=1e-3)
    tau, peak = D.gcc_phat(x, y, FS, max_delay=50 / FS)
    assert abs(tau) * FS <= 50 + 1e-9
    assert peak < 0.5  # no true peak inside the bound


@pytest.mark.parametrize(
    "x, msg",
    [
        (np.zeros(100), "silent"),
        (np.arange(100), "floating"),
        (np.ones((2, 50)), "one-dimensional"),
        (np.array([1.0]), "at least 2"),
        (np.r_[np.ones(50), np.nan], "NaN"),
    ],
)
def test_gcc_phat_bad_input(x, msg):
    with pytest.raises(D.DetectorError, match=msg):
        D.gcc_phat(x, np.ones(100), FS)


def test_gcc_phat_bad_settings(rng):
    s = clap(rng)
    with pytest.raises(D.DetectorError, match="interp"):
        D.gcc_phat(s, s, FS, interp="cubic")
    with pytest.raises(D.DetectorError, match="fs"):
        D.gcc_phat(s, s, -1)
    with pytest.raises(D.DetectorError, match="max_delay"):
        D.gcc_phat(s, s, FS, max_delay=-0.1)


def test_triplet_check_rejects_a_wrong_pair_and_least_squares_recovers(rng):
    m = 6
    t = rng.uniform(-20, 20, m)
    tau = t[None, :] - t[:, None]
    tau[1, 4] += 7.0  # a wrong peak
    tau[4, 1] -= 7.0
    valid = ~np.eye(m, dtype=bool)
    keep = D.triplet_consistency(tau, valid, 0.5)
    assert not keep[1, 4] and not keep[4, 1]
    assert keep.sum() == m * (m - 1) - 2
    est, _ = D.solve_pairwise(tau, keep.astype(float), keep, 0.5)
    assert np.allclose(est - est.mean(), t - t.mean(), atol=1e-9)
    # the least-squares residual test also catches it without the triplet check
    est, keep3 = D.solve_pairwise(tau, valid.astype(float), valid, 0.5)
    assert not keep3[1, 4]
    assert np.allclose(est - est.mean(), t - t.mean(), atol=1e-9)


def test_pairwise_tdoa_on_one_event(rng):
    s = clap(rng)
    d = np.array([0.0, 3.3, -7.9, 15.2, 0.6])
    N = 4096
    x = np.stack([delayed(s, 500 + di, N) for di in d])
    x += noise_sigma(s, 30) * rng.standard_normal(x.shape)
    r = D.pairwise_tdoa(x[:, 300:2000], FS, max_delay=40 / FS)
    est = r.delays * FS
    assert np.sqrt(np.mean(((est - est.mean()) - (d - d.mean())) ** 2)) < 0.05
    assert r.accepted.sum() == 5 * 4


# -- onsets ----------------------------------------------------------------------------
def _reverberant_clap(rng, rt60=0.5, direct_n=2400):
    """A clap followed by a long exponentially decaying diffuse tail (RT60)."""
    n = int(rt60 * 1.2 * FS)
    tail = rng.standard_normal(n) * 10 ** (-3 * np.arange(n) / (rt60 * FS)) * 0.3
    tail[:200] = 0
    s = np.zeros(n)
    s[:direct_n] = clap(rng, direct_n)
    return s + tail


@pytest.mark.parametrize("method", ["energy", "flux"])
@pytest.mark.parametrize("snr_db", [30, 20])
def test_onsets_one_per_clap_in_reverberation_and_noise(rng, method, snr_db):
    t0 = np.array([0.15, 0.45, 0.62, 1.3])  # 0.17 s apart: inside the previous tail
    N = int(1.8 * FS)
    x = np.zeros(N)
    for t in t0:
        s = _reverberant_clap(rng)
        x[int(t * FS) : int(t * FS) + s.size] += s[: N - int(t * FS)]
    x += noise_sigma(clap(rng), snr_db) * rng.standard_normal(N)
    on = D.detect_onsets(x[None, :], FS, D.OnsetParams(method=method))[0]
    assert on.size == t0.size, on
    tol = 6 if method == "energy" else 30
    assert np.max(np.abs(on * FS - np.round(t0 * FS))) <= tol


def test_energy_triggers_follow_their_definition(rng):
    """The energy front end's frame decisions, fed in uneven blocks, against the plain
    definition: a frame triggers when its level exceeds the tracked floor (running
    minimum of ``E_j - rate j`` over the frames before it, plus ``rate (k - 1)``) by
    ``snr_db`` and the maximum of the ``P`` frames before it by ``rise_db``."""
    from soundgeom.detectors.onset import FrontEnd

    m, hop = 3, 96
    level = rng.normal(0.0, 4.0, (m, 3000))  # dB, noisy: many frames rise, some trigger
    level[:, 500::400] += 30.0
    level[:, 1400:] += 10.0  # the noise steps up: the floor before 1700 is older than 1600
    x = np.repeat(np.sqrt(10 ** (level / 10) / hop), hop, axis=1)
    params = D.OnsetParams(dead_s=1e-4)  # no refractory time: every trigger is reported
    fe = FrontEnd(params, FS, m)
    got = []
    for hi in (900, 901, 1600, 2500, 3000):  # bursts at 900 and 2500 open a block
        got += fe.process(x[:, : hi * hop], 0)
    E = 10 * np.log10(np.einsum("ijk,ijk->ij", *2 * (x.reshape(m, -1, hop),)) + 1e-20)
    k = np.arange(E.shape[1])
    cm = np.minimum.accumulate(E - fe.rate * k, axis=1)
    floor = np.full(E.shape, np.inf)
    floor[:, 1:] = cm[:, :-1] + fe.rate * (k[1:] - 1)
    pad = np.full((m, fe.P), np.inf)
    prev = np.lib.stride_tricks.sliding_window_view(np.hstack((pad, E)), fe.P, axis=1)
    prevmax = prev[:, : E.shape[1]].max(axis=2)
    ok = (E >= floor + params.snr_db) & (E >= prevmax + params.rise_db)
    want = sorted((int(c), int(f)) for c, f in zip(*np.nonzero(ok), strict=True))
    assert len(want) > 10
    assert sorted((c, f) for c, f, _ in got) == want
    strength = {(c, f): s for c, f, s in got}
    np.testing.assert_allclose([strength[w] for w in want], [E[w] - floor[w] for w in want])


def test_onsets_constant_noise_floor_only_gives_nothing(rng):
    x = 0.01 * rng.standard_normal((2, 2 * FS))
    assert all(o.size == 0 for o in D.detect_onsets(x, FS))


def test_edge_and_aic_pickers_on_a_step(rng):
    seg = np.r_[1e-3 * rng.standard_normal(200), rng.standard_normal(300)]
    assert abs(D.aic_pick(seg) - 200) <= 2
    from soundgeom.detectors.onset import edge_pick

    assert -1 <= edge_pick(seg) - 200 <= 3


def test_onset_params_are_checked():
    with pytest.raises(D.DetectorError, match="method"):
        D.OnsetParams(method="wavelet").check()
    with pytest.raises(D.DetectorError, match="hop_s"):
        D.OnsetParams(hop_s=0).check()


# -- association -----------------------------------------------------------------------
def test_associate_missing_spurious_and_order():
    D_ = 0.01
    onsets = [
        np.array([1.000, 2.003, 3.0]),
        np.array([1.004, 2.000, 2.5, 3.002]),  # 2.5: spurious
        np.array([1.008, 3.009]),  # misses event 2
        np.array([0.3, 1.002, 2.007, 3.004]),  # 0.3: spurious
    ]
    ev = D.associate(onsets, D_)
    expect = np.array(
        [
            [1.000, 2.003, 3.0],
            [1.004, 2.000, 3.002],
            [1.008, np.nan, 3.009],
            [1.002, 2.007, 3.004],
        ]
    )
    np.testing.assert_array_equal(np.isnan(ev), np.isnan(expect))
    np.testing.assert_allclose(ev, expect, atol=1e-12)


def test_associate_bad_input():
    with pytest.raises(D.DetectorError, match="max_delay"):
        D.associate([np.array([1.0])] * 2, 0.0)
    with pytest.raises(D.DetectorError, match="finite"):
        D.associate([np.array([np.nan]), np.array([1.0])], 0.01)


# -- detect_events ---------------------------------------------------------------------
def test_detect_events_anechoic_30db(rng):
    x, truth, md = clap_scene(rng, m=8, n_claps=6, snr_db=30)
    ev = D.detect_events(x, FS, max_delay=md)
    times, conf = ev  # unpacks as a pair
    assert times.shape == truth.shape == conf.shape
    assert np.all(np.isfinite(times))
    e = tdoa_errors(times, truth)
    assert np.sqrt(np.mean(e**2)) <= 0.05
    offset = np.mean((times - truth) * FS, axis=0)
    assert np.all(np.abs(offset) <= 6)  # per-event common offset from the onset edges
    assert np.all(conf > 0.5) and np.all(conf <= 1)
    assert np.all(np.diff(np.nanmedian(times, axis=0)) > 0)
    assert ev.ids.shape == (6,) and ev.rejected == 0
    assert np.all(np.abs(ev.onsets - truth) * FS < 8)


def test_detect_events_error_grows_with_noise(rng):
    rms = []
    for snr in (40, 15):
        x, truth, md = clap_scene(np.random.default_rng(7), m=5, n_claps=4, snr_db=snr)
        times, _ = D.detect_events(x, FS, max_delay=md)
        assert times.shape == truth.shape
        rms.append(np.sqrt(np.nanmean(tdoa_errors(times, truth) ** 2)))
    assert rms[0] < rms[1] < 0.5, rms


def test_detect_events_missed_channel_is_nan(rng):
    x, truth, md = clap_scene(rng, m=6, n_claps=3, snr_db=30, spacing_s=0.5)
    j, ch = 1, 2
    lo = int((truth[ch, j] - 0.005) * FS)
    x[ch, lo : lo + int(0.2 * FS)] = 1e-4 * rng.standard_normal(int(0.2 * FS))
    times, conf = D.detect_events(x, FS, max_delay=md)
    assert times.shape == truth.shape
    assert np.isnan(times[ch, j]) and conf[ch, j] == 0
    keep = np.isfinite(times)
    assert keep.sum() == times.size - 1
    assert np.sqrt(np.nanmean(tdoa_errors(times, truth)[keep] ** 2)) < 0.05


def test_detect_events_recovers_a_channel_whose_onset_was_captured(rng):
    """A weak earlier copy (40 ms before, -20 dB) captures channel 3's onset detector
    (the true onset falls in its refractory time, the copy alone is a spurious seed and is
    dropped by the association). Without recovery the entry is NaN;
    recovery searches where the other channels put the direct sound and finds it."""
    x, truth, md = clap_scene(rng, m=6, n_claps=3, snr_db=40, spacing_s=0.5)
    j, ch = 1, 3
    pre = 0.1 * clap(np.random.default_rng(9))
    x[ch] += delayed(pre, (truth[ch, j] - 0.04) * FS, x.shape[1])
    times, _ = D.detect_events(x, FS, max_delay=md, recover=False)
    assert np.isnan(times[ch, j]) and np.isfinite(np.delete(times, ch, 0)).all()
    ev = D.detect_events(x, FS, max_delay=md)
    assert np.all(np.isfinite(ev.times))
    assert np.isnan(ev.onsets[ch, j])  # the onset detector had nothing for it in the event
    assert np.sqrt(np.mean(tdoa_errors(ev.times, truth) ** 2)) <= 0.05
    for bs in (500, 3000, 20000):  # recovery gives the same numbers when streamed
        blocks = (x[:, i : i + bs] for i in range(0, x.shape[1], bs))
        _same(D.detect_events_stream(blocks, FS, max_delay=md), ev)


def test_detect_events_noise_only_gives_no_events(rng):
    times, conf = D.detect_events(0.01 * rng.standard_normal((4, FS)), FS)
    assert times.shape == (4, 0) == conf.shape


def test_detect_events_flux_method(rng):
    x, truth, md = clap_scene(rng, m=4, n_claps=4, snr_db=30)
    times, _ = D.detect_events(x, FS, max_delay=md, method="flux")
    assert times.shape == truth.shape
    assert np.sqrt(np.mean(tdoa_errors(times, truth) ** 2)) <= 0.05


# -- streaming -------------------------------------------------------------------------
def _same(a: D.Events, b: D.Events) -> None:
    assert a.times.shape == b.times.shape
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    np.testing.assert_array_equal(a.onsets, b.onsets)


@pytest.mark.parametrize("method", ["energy", "flux"])
def test_streaming_equals_batch_for_any_block_size(rng, method):
    x, truth, md = clap_scene(rng, m=4, n_claps=5, snr_db=30, spacing_s=0.3)
    ref = D.detect_events(x, FS, max_delay=md, method=method)
    assert ref.times.shape == truth.shape
    for bs in (777, 4096, 48000, x.shape[1]):
        blocks = (x[:, i : i + bs] for i in range(0, x.shape[1], bs))
        _same(D.detect_events_stream(blocks, FS, max_delay=md, method=method), ref)


def test_streaming_from_soundfile_blocks(rng, tmp_path):
    x, truth, md = clap_scene(rng, m=3, n_claps=4, snr_db=30)
    x /= 1.1 * np.max(np.abs(x))
    path = tmp_path / "claps.wav"
    sf.write(path, x.T, FS, subtype="DOUBLE")
    data, fs = sf.read(path, always_2d=True)
    ref = D.detect_events(np.ascontiguousarray(data.T), fs, max_delay=md)
    blocks = (b.T for b in sf.blocks(path, blocksize=10000, always_2d=True))
    _same(D.detect_events_stream(blocks, fs, max_delay=md), ref)
    assert ref.times.shape == truth.shape


class _ArrayReader:
    """``read(out)`` over an array, recording how often and into which storages."""

    def __init__(self, x):
        self.x, self.pos, self.calls, self.storages = x, 0, 0, set()

    def __call__(self, out):
        k = min(out.shape[1], self.x.shape[1] - self.pos)
        out[:, :k] = self.x[:, self.pos : self.pos + k]
        self.pos += k
        self.calls += 1
        self.storages.add(out.base.ctypes.data)
        return k


def test_detect_events_read_decodes_in_place_with_the_same_numbers(rng):
    """``read(out)`` writes into the detector's own storage (no block copied): any block
    size -- storage moved, grown, a last short read -- gives the events of the batch run."""
    from soundgeom.detectors.stream import detect_events_read

    x, truth, md = clap_scene(rng, m=4, n_claps=5, snr_db=30, spacing_s=0.3)
    ref = D.detect_events(x, FS, max_delay=md)
    assert ref.times.shape == truth.shape
    for bs in (777, 4096, x.shape[1] + 5):
        read = _ArrayReader(x)
        _same(detect_events_read(read, FS, 4, block=bs, max_delay=md), ref)
        assert read.calls == -(-x.shape[1] // bs) + 1
        assert len(read.storages) <= 3  # grown with the samples held, not one per block
    with pytest.raises(D.DetectorError, match="empty"):
        detect_events_read(lambda out: 0, FS, 4)


def test_streaming_memory_is_bounded_by_block_size(rng):
    m, bs = 4, 8192
    det = D.StreamingDetector(FS, m, max_delay=0.005)
    s = clap(rng)
    n_events = 0
    for k in range(300):  # 51 s of audio, one clap per 0.5 s
        b = 1e-3 * rng.standard_normal((m, bs))
        if k % 3 == 0:
            for i in range(m):
                b[i, 1000 + 7 * i : 1000 + 7 * i + s.size] += s
        n_events += det.feed(b).n
    n_events += det.finish().n
    assert n_events == 100
    # buffer: one block plus ~2 max_delay + window + frames, independent of the length
    assert det.peak_buffer <= bs + 2000, det.peak_buffer


def test_streaming_api_errors(rng):
    det = D.StreamingDetector(FS, 2)
    with pytest.raises(D.DetectorError, match=r"shape \(2, samples\)"):
        det.feed(np.zeros((100, 2)))
    with pytest.raises(D.DetectorError, match="floating"):
        det.feed(np.zeros((2, 100), dtype=np.int16))
    det.feed(rng.standard_normal((2, 1000)))
    with pytest.raises(D.DetectorError, match="NaN"):
        det.feed(np.full((2, 10), np.nan))
    det.finish()
    with pytest.raises(D.DetectorError, match="after finish"):
        det.feed(np.zeros((2, 10)))
    with pytest.raises(D.DetectorError, match="empty"):
        D.detect_events_stream(iter([]), FS)
    with pytest.raises(D.DetectorError, match="channels"):
        D.StreamingDetector(FS, 1)


# -- bad input at the boundary ---------------------------------------------------------
@pytest.mark.parametrize(
    "audio, msg",
    [
        (np.zeros((3, 0)), "empty"),
        (np.zeros((3, 1000)), "silent"),
        (np.ones((1, 1000)), "1 channel"),
        (np.ones(1000), "shape"),
        (np.ones((2, 3, 100)), "shape"),
        (np.ones((2, 100), dtype=np.int16), "floating"),
        ("audio.wav", "numpy array"),
    ],
)
def test_detect_events_bad_input(audio, msg):
    with pytest.raises(D.DetectorError, match=msg):
        D.detect_events(audio, FS)


def test_detect_events_nan_and_silent_channel_named(rng):
    x = rng.standard_normal((3, 1000))
    x[1, 10] = np.nan
    with pytest.raises(D.DetectorError, match=r"NaN.*\[1\]"):
        D.detect_events(x, FS)
    x[1] = 0.0
    with pytest.raises(D.DetectorError, match=r"channel\(s\) \[1\] are silent"):
        D.detect_events(x, FS)
    assert issubclass(D.DetectorError, ValueError)


def test_detect_events_bad_settings(rng):
    x = rng.standard_normal((2, 1000))
    with pytest.raises(D.DetectorError, match="max_delay"):
        D.detect_events(x, FS, max_delay=-1.0)
    with pytest.raises(D.DetectorError, match="fs"):
        D.detect_events(x, 0)
    with pytest.raises(D.DetectorError, match="method"):
        D.detect_events(x, FS, method="nope")


def test_clipping_warns_and_still_detects(rng):
    x, truth, md = clap_scene(rng, m=4, n_claps=3, snr_db=30)
    # a band-limited (oversampled) channel driven into clipping gets flat tops
    X = np.fft.rfft(x[2])
    X[np.fft.rfftfreq(x.shape[1], 1 / FS) > 4000] = 0
    smooth = np.fft.irfft(X, x.shape[1])
    x[2] = np.clip(smooth, -0.5 * np.abs(smooth).max(), 0.5 * np.abs(smooth).max())
    with pytest.warns(D.ClippingWarning, match=r"\[2\]"):
        times, _ = D.detect_events(x, FS, max_delay=md)
    assert times.shape == truth.shape
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x2, _, _ = clap_scene(np.random.default_rng(3), m=3, n_claps=2)
        D.detect_events(x2, FS, max_delay=md)  # unclipped: no warning
    assert issubclass(D.ClippingWarning, UserWarning)


# -- known signals ---------------------------------------------------------------------
def known_scene(rng, *, m=5, snr_db=30.0, reflection=1.6, latency=0.0, loopback=False):
    sig = sweep(4800, 100.0, 18000.0)
    starts = np.array([0.1, 0.4, 0.75])
    N = int(1.2 * FS)
    tof = rng.uniform(0.002, 0.02, (m, starts.size))
    x = np.zeros((m + loopback, N))
    for j, s0 in enumerate(starts):
        for i in range(m):
            x[i] += delayed(sig, (s0 + latency + tof[i, j]) * FS, N)
            if reflection:  # a stronger reflection 3 ms after the direct path
                x[i] += reflection * delayed(sig, (s0 + latency + tof[i, j] + 0.003) * FS, N)
        if loopback:
            x[m] += delayed(sig, (s0 + latency) * FS, N)
    if snr_db is not None:
        x += noise_sigma(sig, snr_db) * rng.standard_normal(x.shape)
    return x, sig, starts, tof


def test_detect_known_exact(rng):
    x, sig, starts, tof = known_scene(rng, snr_db=None, reflection=0)
    est = D.detect_known(x, FS, sig, starts)
    assert est.shape == tof.shape
    assert np.max(np.abs(est - tof)) * FS < 1e-3


@pytest.mark.parametrize("interp, tol", [("bandlimited", 0.02), ("parabolic", 0.05)])
def test_detect_known_picks_direct_path_at_30db(rng, interp, tol):
    x, sig, starts, tof = known_scene(rng)
    r = D.detect_known(x, FS, sig, starts, interp=interp, full_output=True)
    e = (r.tof - tof) * FS
    assert np.sqrt(np.mean(e**2)) <= tol
    assert np.all(r.peak < 1)  # the picked (direct) peak is weaker than the reflection
    assert np.all(r.snr_db > 20)


def test_detect_known_loopback_removes_latency(rng):
    x, sig, starts, tof = known_scene(rng, m=3, latency=0.0123, loopback=True)
    plain = D.detect_known(x, FS, sig, starts)
    assert np.allclose(plain[:3], tof + 0.0123, atol=0.05 / FS)
    est = D.detect_known(x, FS, sig, starts, loopback=3)
    assert est.shape == tof.shape
    assert np.sqrt(np.mean(((est - tof) * FS) ** 2)) <= 0.05


def test_detect_known_no_arrival_is_nan(rng):
    x, sig, starts, _ = known_scene(rng, m=3)
    x[1] = noise_sigma(sig, 30) * rng.standard_normal(x.shape[1])
    est = D.detect_known(x, FS, sig, starts)
    assert np.all(np.isnan(est[1])) and np.all(np.isfinite(est[[0, 2]]))


def test_detect_known_bad_input(rng):
    x, sig, starts, _ = known_scene(rng, m=2, snr_db=30)
    with pytest.raises(D.DetectorError, match="within the recording"):
        D.detect_known(x, FS, sig, [5.0])
    with pytest.raises(D.DetectorError, match="starts_s"):
        D.detect_known(x, FS, sig, [np.nan])
    with pytest.raises(D.DetectorError, match="signal"):
        D.detect_known(x, FS, np.zeros(100), starts)
    with pytest.raises(D.DetectorError, match="signal"):
        D.detect_known(x, FS, sig.astype(np.int32), starts)
    with pytest.raises(D.DetectorError, match="loopback"):
        D.detect_known(x, FS, sig, starts, loopback=7)
    with pytest.raises(D.DetectorError, match="max_tof"):
        D.detect_known(x, FS, sig, starts, max_tof=0)
    with pytest.raises(D.DetectorError, match="silent"):
        D.detect_known(np.zeros_like(x), FS, sig, starts)
