"""detect_events in reverberant shoebox rooms simulated with pyroomacoustics.

Acceptance (issue 5): RT60 0.3-0.6 s, 8 microphones, 30 claps over 20 s: >= 95 % of
(microphone, clap) entries within 0.25 samples of the truth, no wrongly associated event
kept, gross errors NaN. CI runs a reduced room (8 claps over 6 s, reflections up to order
12); ``SOUNDGEOM_FULL=1`` runs the full one (30 claps over 20 s, the Sabine max_order).

Ground truth: pyroomacoustics places the direct path of each image at
``distance / c`` plus a fractional-delay filter offset of
``constants.get("frac_delay_length") // 2`` samples. Its optional RIR high-pass filter is
zero-phase (``sosfiltfilt``), i.e. non-causal: it smears energy up to ~15 ms *before*
the direct sound, which no physical microphone produces. It is switched off for the
accuracy test and kept on for a robustness test (precursors must give NaN, not errors).

Times are compared after removing each clap's common offset (the median error over the
microphones): a clap's emission time is unknown, only the differences carry geometry.
The common offset itself (set from the onset edges) is checked to within a few samples.
"""

from __future__ import annotations

import numpy as np
import pyroomacoustics as pra
import pytest
from conftest import FULL

import soundgeom.detectors as D

FS = 48000


@pytest.fixture
def hpf():
    old = pra.constants.get("rir_hpf_enable")
    yield lambda on: pra.constants.set("rir_hpf_enable", on)
    pra.constants.set("rir_hpf_enable", old)


def room_claps(rt60: float, n_claps: int, dur_s: float, max_order: int | None, seed: int):
    """8 microphones and ``n_claps`` claps in a 6 x 5 x 3 m shoebox; 30 dB sensor noise."""
    rng = np.random.default_rng(seed)
    dim = np.array([6.0, 5.0, 3.0])
    e_abs, order = pra.inverse_sabine(rt60, dim)
    if max_order is not None:
        order = min(order, max_order)
    room = pra.ShoeBox(dim, fs=FS, materials=pra.Material(e_abs), max_order=order)
    mics = np.c_[rng.uniform(1.5, 4.5, 8), rng.uniform(1.2, 3.8, 8), rng.uniform(0.8, 2.0, 8)]
    room.add_microphone_array(mics.T)
    gaps = rng.uniform(0.35, 1.0, n_claps)
    t = np.cumsum(gaps) - gaps[0]
    t = 0.2 + t * min(1.0, (dur_s - 0.9) / t[-1])
    t = np.round(t * FS) / FS  # pyroomacoustics delays sources by whole samples
    srcs = np.c_[
        rng.uniform(0.5, 5.5, n_claps),
        rng.uniform(0.5, 4.5, n_claps),
        rng.uniform(0.5, 2.5, n_claps),
    ]
    n = int(0.02 * FS)
    for j in range(n_claps):
        s = rng.standard_normal(n) * np.exp(-np.arange(n) / (0.002 * FS))
        room.add_source(srcs[j], signal=s, delay=t[j])
    room.simulate()
    x = room.mic_array.signals[:, : int(dur_s * FS)]
    offset = pra.constants.get("frac_delay_length") // 2
    dist = np.linalg.norm(mics[:, None, :] - srcs[None], axis=2)
    truth = t[None, :] + dist / room.c + offset / FS
    x = x + np.sqrt(np.mean(x**2) / 1000) * rng.standard_normal(x.shape)  # 30 dB
    max_delay = 1.05 * np.max(np.linalg.norm(mics[:, None] - mics[None], axis=2)) / room.c
    return x, truth, max_delay


def match(times: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Detected events placed in the columns of the true claps (one-to-one, asserted)."""
    out = np.full(truth.shape, np.nan)
    tm = np.median(truth, axis=0)
    used = set()
    for j in range(times.shape[1]):
        k = int(np.argmin(np.abs(tm - np.nanmedian(times[:, j]))))
        assert k not in used, "two detected events matched to one clap"
        assert abs(tm[k] - np.nanmedian(times[:, j])) < 0.02, "detected event matches no clap"
        used.add(k)
        out[:, k] = times[:, j]
    return out


SIZE = (
    dict(n_claps=30, dur_s=20.0, max_order=None)
    if FULL
    else dict(n_claps=8, dur_s=6.0, max_order=12)
)


@pytest.mark.slow
@pytest.mark.parametrize("rt60, seed", [(0.3, 1), (0.6, 2)])
def test_reverberant_room_accuracy(hpf, rt60, seed):
    hpf(False)
    x, truth, md = room_claps(rt60, seed=seed, **SIZE)
    ev = D.detect_events(x, FS, max_delay=md)
    assert ev.times.shape[0] == 8
    assert ev.n == truth.shape[1]  # every clap found, no spurious event
    t = match(ev.times, truth)
    err = (t - truth) * FS
    common = np.nanmedian(err, axis=0)
    e = err - common
    assert np.all(np.abs(common) <= 6)  # absolute arrival (onset edge) within 6 samples
    assert np.mean(np.abs(e) <= 0.25) >= 0.95, np.mean(np.abs(e) <= 0.25)
    assert np.nanmax(np.abs(e)) <= 1.0  # gross errors are NaN, never kept
    assert np.all(ev.confidence[np.isnan(ev.times)] == 0)


@pytest.mark.slow
def test_reverberant_room_zero_phase_precursors_are_rejected(hpf):
    """With pyroomacoustics' zero-phase high-pass on, weak precursors can capture onsets;
    the entries they corrupt must be NaN (low GCC peaks), not wrong numbers."""
    hpf(True)
    x, truth, md = room_claps(0.6, seed=2, **SIZE)
    ev = D.detect_events(x, FS, max_delay=md)
    t = match(ev.times, truth)
    e = (t - truth) * FS
    found = np.isfinite(e).any(axis=0)  # a clap whose channels were mostly captured is lost
    e[:, found] -= np.nanmedian(e[:, found], axis=0)
    assert np.nanmax(np.abs(e)) <= 1.0
    assert np.mean(np.abs(e) <= 0.25) >= 0.9
