"""The batched event refinement (several events' GCC-PHAT at once) equals the per-event one."""

from __future__ import annotations

import numpy as np
import pytest
from test_detectors import FS, clap, clap_scene, delayed

import soundgeom.detectors as D
import soundgeom.detectors.stream as S
from soundgeom.detectors.gcc import (
    _pairwise_windows,
    solve_pairwise,
    triplet_consistency,
)


@pytest.fixture
def rng():
    return np.random.default_rng(15)


def _windows(rng, E=5, m=5, L=240):
    """E events of m channels: a clap delayed by a few samples per channel, 30 dB."""
    win = np.empty((E, m, L))
    for e in range(E):
        s = clap(rng, 200)
        d = 30 + rng.uniform(-8, 8, m)
        win[e] = [delayed(s, di, L) for di in d]
    win += 0.03 * rng.standard_normal(win.shape)
    win[1, 2] *= -1.0  # a miswired channel in event 1
    return win


def test_pairwise_windows_of_a_batch_equal_one_by_one(rng):
    win = _windows(rng)
    E, m, L = win.shape
    lo = np.full((E, m, m), -(L // 2))
    hi = -lo.copy()
    lo[3], hi[3] = -12, 9  # a narrower search in event 3
    ia, ib, lag, val, pol = _pairwise_windows(win, lo, hi, "bandlimited")
    assert lag.shape == val.shape == (E, ia.size) and pol.shape == (E, m)
    assert pol[1, 2] == -1 and (np.delete(pol, 2, axis=1) == 1).all()
    for e in range(E):
        ja, jb, lag1, val1, pol1 = _pairwise_windows(win[e], lo[e], hi[e], "bandlimited")
        np.testing.assert_array_equal((ja, jb), (ia, ib))
        np.testing.assert_allclose(lag[e], lag1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(val[e], val1, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(pol[e], pol1)
    assert (lag[3] >= -12 - 1).all() and (lag[3] <= 9 + 1).all()


def _pair_problems(rng, m=6):
    """Stacked (tau, weight, keep) problems: clean, one gross outlier, a channel without
    pairs, a channel held by one pair, two components, nothing kept."""
    t = rng.normal(0, 5, (6, m))
    tau = t[:, None, :] - t[:, :, None] + 0.01 * rng.standard_normal((6, m, m))
    tau = (tau - np.swapaxes(tau, 1, 2)) / 2
    keep = np.broadcast_to(~np.eye(m, dtype=bool), (6, m, m)).copy()
    tau[1, 0, 3] += 4.0
    tau[1, 3, 0] -= 4.0
    keep[2, 4, :] = keep[2, :, 4] = False
    keep[3, 5, :] = keep[3, :, 5] = False
    keep[3, 5, 1] = keep[3, 1, 5] = True
    keep[4, :3, 3:] = keep[4, 3:, :3] = False
    keep[5] = False
    weight = np.where(keep, rng.uniform(0.3, 1.0, keep.shape), 0.0)
    weight = (weight + np.swapaxes(weight, 1, 2)) / 2
    return tau, weight, keep, t


def test_solve_pairwise_of_a_stack_equals_one_by_one(rng):
    tau, weight, keep, truth = _pair_problems(rng)
    for mp in (1, 2):
        t, kept = solve_pairwise(tau, weight, keep, 0.5, min_pairs=mp)
        for e in range(tau.shape[0]):
            t1, k1 = solve_pairwise(tau[e], weight[e], keep[e], 0.5, min_pairs=mp)
            np.testing.assert_allclose(t[e], t1, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(kept[e], k1)
        # clean and outlier problems: the times (mean 0) within the 0.01 noise
        for e in (0, 1):
            np.testing.assert_allclose(t[e], truth[e] - truth[e].mean(), atol=0.03)
        # a channel without pairs is NaN, the others solved relative to their mean
        assert np.isnan(t[2, 4]) and np.isfinite(np.delete(t[2], 4)).all()
        sol = np.delete(truth[2], 4)
        np.testing.assert_allclose(np.delete(t[2], 4), sol - sol.mean(), atol=0.03)
        # two components of 3: one of them is solved, the other NaN
        assert np.isfinite(t[4]).sum() == 3
        # a channel held by a single pair is solved only with min_pairs=1
        assert np.isnan(t[3, 5]) == (mp == 2)
    assert np.isnan(t[5]).all() and not kept[1, 0, 3]  # nothing kept; the outlier dropped
    assert not kept[5].any() and kept[1].sum() == keep[1].sum() - 2


def test_triplet_consistency_of_a_stack_equals_one_by_one(rng):
    tau, _, keep, _ = _pair_problems(rng)
    got = triplet_consistency(tau, keep, 0.5)
    for e in range(tau.shape[0]):
        np.testing.assert_array_equal(got[e], triplet_consistency(tau[e], keep[e], 0.5))
    assert not got[1, 0, 3] and got[0].sum() == keep[0].sum()


def test_detect_events_batched_equals_event_by_event(rng, monkeypatch):
    """Missing, inverted and recovered channels included: the same events, times within
    1e-9 samples."""
    x, truth, md = clap_scene(rng, m=6, n_claps=8, snr_db=30, spacing_s=0.25)
    x[4] *= -1.0  # inverted microphone
    j, ch = 2, 1
    lo = int((truth[ch, j] - 0.005) * FS)
    x[ch, lo : lo + int(0.05 * FS)] = 1e-4 * rng.standard_normal(int(0.05 * FS))
    with pytest.warns(D.DetectorWarning):
        batched = D.detect_events(x, FS, max_delay=md)
    monkeypatch.setattr(S, "_BATCH", 1)
    with pytest.warns(D.DetectorWarning):
        single = D.detect_events(x, FS, max_delay=md)
    assert batched.n == single.n == truth.shape[1]
    np.testing.assert_array_equal(np.isnan(batched.times), np.isnan(single.times))
    np.testing.assert_allclose(batched.times * FS, single.times * FS, rtol=0, atol=1e-9)
    np.testing.assert_allclose(batched.confidence, single.confidence, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(batched.inverted, single.inverted)
    assert batched.inverted[4].all()


def _fed(det: S.StreamingDetector, x: np.ndarray, bs: int) -> list[D.Events]:
    """Events returned by each feed of ``bs`` samples, then by finish()."""
    out = [det.feed(x[:, i : i + bs]) for i in range(0, x.shape[1], bs)]
    return [*out, det.finish()]


def _reads_outside_the_copies(det: S.StreamingDetector) -> list:
    """Spy on ``det._get``: the reads of deferred events that leave their copy."""
    outside, get = [], det._get

    def spy(ch, lo, hi, e=None):
        if e is not None and e.samples is not None and (lo < e.lo or hi > e.hi):
            outside.append((ch, lo, hi, e.lo, e.hi))
        return get(ch, lo, hi, e)

    det._get = spy
    return outside


def _copies(det: S.StreamingDetector) -> list:
    """Spy on ``det._get``: the events' copies made (all channels, out of the buffer)."""
    made, get = [], det._get

    def spy(ch, lo, hi, e=None):
        if isinstance(ch, slice):
            made.append((lo, hi))
        return get(ch, lo, hi, e)

    det._get = spy
    return made


def test_deferred_events_copied_only_while_they_wait_and_flushed_at_the_end(rng):
    """Events refined in the call they complete in are not copied (one block of the whole
    recording: no copy at all); the copies alive stay below ``defer``; what waits is
    refined, not lost, when ``defer`` is set to 0 meanwhile; the streaming functions'
    ``defer`` keeps the copies within ``DEFER_BYTES``."""
    x, truth, md = clap_scene(rng, m=6, n_claps=7, snr_db=40, spacing_s=0.3)
    whole = S.StreamingDetector(FS, 6, max_delay=md)
    whole.defer = 3
    made = _copies(whole)
    assert D.Events.concatenate(6, [whole.feed(x), whole.finish()]).n == truth.shape[1]
    assert made == []
    det = S.StreamingDetector(FS, 6, max_delay=md)
    det.defer = 100
    made, parts = _copies(det), []
    for i in range(0, x.shape[1], 1000):
        parts.append(det.feed(x[:, i : i + 1000]))
        assert len(det.deferred) < max(det.defer, 1)
        if len(det.deferred) >= 3:
            det.defer = 0  # the caller changes its mind: nothing may be lost
    parts.append(det.finish())
    assert len(made) >= 3 and not det.deferred
    assert D.Events.concatenate(6, parts).n == truth.shape[1]
    for m in (4, 16, 64):
        d = S.StreamingDetector(FS, m, max_delay=0.01)
        n = S._defer_count(d)
        span = d.Lmax + 2 * (int(np.ceil(d.D)) + d.pad) + 1
        assert n == 0 or (2 <= n <= S._batch_size(m) and n * 8 * m * span <= S.DEFER_BYTES)
    assert S._defer_count(S.StreamingDetector(FS, 64, max_delay=0.01)) == 0  # 1 per batch


def test_deferred_refinement_equals_immediate_across_blocks_and_at_the_end(rng):
    """Events copied out of the buffer and refined three at a time (``defer``) give the
    events refined as each completes: blocks shorter than an event's span (windows across
    block boundaries), an inverted and a recovered channel, and the last event refined by
    finish(). The buffer moves on meanwhile (no longer held than without deferring)."""
    x, truth, md = clap_scene(rng, m=6, n_claps=7, snr_db=40, spacing_s=0.3)
    x[4] *= -1.0  # inverted microphone
    lo = int((truth[1, 2] - 0.005) * FS)  # channel 1 misses event 2
    x[1, lo : lo + int(0.05 * FS)] = 1e-4 * rng.standard_normal(int(0.05 * FS))
    # a weak copy 40 ms early captures channel 3's onset detector in event 4: recovered
    x[3] += delayed(0.1 * clap(np.random.default_rng(9)), (truth[3, 4] - 0.04) * FS, x.shape[1])
    bs = 1000
    now = S.StreamingDetector(FS, 6, max_delay=md)
    later = S.StreamingDetector(FS, 6, max_delay=md)
    later.defer = 3
    outside = _reads_outside_the_copies(later)
    a, b = _fed(now, x, bs), _fed(later, x, bs)
    assert not outside  # every read of a deferred event lies within its copy
    assert [e.n for e in b if e.n] == [3, 3, 1]  # in threes, the last one at the end
    assert b[-1].n == 1 and not later.deferred
    assert later.peak_buffer == now.peak_buffer
    ea, eb = D.Events.concatenate(6, a), D.Events.concatenate(6, b)
    assert ea.n == eb.n == truth.shape[1]
    np.testing.assert_array_equal(ea.ids, eb.ids)
    np.testing.assert_array_equal(np.isnan(ea.times), np.isnan(eb.times))
    np.testing.assert_allclose(eb.times * FS, ea.times * FS, rtol=0, atol=1e-9)
    np.testing.assert_allclose(eb.confidence, ea.confidence, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(eb.onsets, ea.onsets)
    np.testing.assert_array_equal(eb.inverted, ea.inverted)
    assert ea.inverted[4].all() and np.isnan(ea.times[1, 2])
    assert np.isfinite(ea.times[3, 4]) and np.isnan(ea.onsets[3, 4])  # recovered


def test_length_cache_keeps_its_bytes_and_the_last_length(monkeypatch):
    """The per-FFT-length tables: least recently used dropped beyond ``_CACHE_BYTES``, the
    last length kept whatever its size, a kept length not built again."""
    from soundgeom.detectors import gcc

    built = []

    def build(n):
        built.append(n)
        return np.zeros(n, dtype=np.uint8), n

    monkeypatch.setattr(gcc, "_CACHE_BYTES", 100)
    cache = gcc._LengthCache(build)
    for n in (40, 50, 40, 30):  # 40 used again: 50 is the least recently used
        assert cache(n)[1] == n
    assert list(cache.kept) == [40, 30] and cache.nbytes == 70 and built == [40, 50, 30]
    cache(500)  # larger than the budget: kept alone
    assert list(cache.kept) == [500] and cache(500)[1] == 500 and built[-1] == 500
    assert len(built) == 4
