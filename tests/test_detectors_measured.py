"""detect_known on measured room responses (the 12 dEchorate RIRs) against their annotations.

The recordings are made by ``pipeline.synth.measured`` (the responses convolved with the
known signal, sensor noise added); the first-peak baselines are those of
``scripts/bench_rir_detect.py`` (the table in docs/benchmarks.md), loaded from there.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from soundgeom.detectors import detect_known
from soundgeom.pipeline.synth.measured import (
    DECHORATE,
    load_rirs,
    measured_signal,
    synthesize_measured,
)

TOL = 5e-5  # s: the 0.05 ms


def _bench():
    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_rir_detect.py"
    spec = importlib.util.spec_from_file_location("bench_rir_detect", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BENCH = _bench()


@pytest.fixture(scope="module")
def rirs():
    return load_rirs(DECHORATE)


def _errors(rirs, signal, snr_db, seed):
    cases = BENCH.run_case(rirs, signal, snr_db, seed)
    ann = rirs.direct_s[:, 0]
    return {k: v - ann for k, v in cases.items()}


@pytest.mark.parametrize("signal", ["sweep", "mls"])
def test_direct_paths_within_0_05_ms_of_the_annotations(rirs, signal):
    e = np.concatenate([_errors(rirs, signal, 30.0, seed)["detect_known"] for seed in (0, 1)])
    assert np.all(np.isfinite(e))
    assert np.mean(np.abs(e) <= TOL) >= 0.9
    assert np.sqrt(np.mean(e**2)) < 0.025e-3  # the annotations' own scatter is ~0.02 ms


def test_band_limited_signal_beats_first_peak_picking(rirs):
    """A 2-10 kHz chirp: the first peak above half the maximum slips a carrier cycle on
    every entry; the envelope's first lobe, timed at a peak of the lobe's polarity, keeps
    all but the two double-peaked direct paths on the annotated peak (a peak of either
    sign loses two more to the opposite half-cycle in front of it)."""
    e = _errors(rirs, "chirp", 30.0, 0)
    within = {k: np.mean(np.abs(np.nan_to_num(v, nan=1.0)) <= TOL) for k, v in e.items()}
    assert within["first peak (recording)"] <= 0.1
    assert within["detect_known"] >= 0.8


@pytest.mark.parametrize(
    ("signal", "snr_db"), [("sweep", -10.0), ("mls", -10.0), ("mls", 0.0), ("chirp", 0.0)]
)
def test_detect_known_is_never_worse_than_first_peak_picking(rirs, signal, snr_db):
    """Where the rows of the benchmark differ most (low SNR, band-limited signal): at
    least as many entries within 0.05 ms as the first-peak baseline, no more wrong ones
    (detected but farther), and at most one entry missing."""
    e = _errors(rirs, signal, snr_db, 0)
    within = {k: int(np.sum(np.abs(np.nan_to_num(v, nan=1.0)) <= TOL)) for k, v in e.items()}
    wrong = {k: int(np.sum(np.isfinite(v))) - within[k] for k, v in e.items()}
    det, base = "detect_known", "first peak (recording)"
    assert within[det] >= within[base]
    assert wrong[det] <= wrong[base]
    assert np.sum(np.isnan(e[det])) <= 1


def test_low_snr_gives_missing_entries_not_wrong_ones(rirs):
    """At -10 dB over the direct sound (MLS) the direct path barely stands out: the
    detector finds it or says so (NaN), where the baseline picks noise milliseconds early."""
    e = _errors(rirs, "mls", -10.0, 0)
    det, base = e["detect_known"], e["first peak (recording)"]
    assert np.all(np.isnan(det) | (np.abs(det) <= 2 * TOL))
    assert np.any(np.abs(base) > 1e-3)


def test_detector_noise_floor_comes_from_before_the_emission(rirs):
    """With 0 dB SNR the sweep's Wiener deconvolution keeps every direct path (a fixed
    regularization loses half of them to the noise it amplifies)."""
    syn = synthesize_measured(rirs, signal="sweep", snr_db=0.0, seed=3)
    start = syn.session.speakers[0].start_s
    k = detect_known(syn.audio, syn.fs, measured_signal("sweep", syn.fs), [start], full_output=True)
    e = k.tof[:, 0] - rirs.direct_s[:, 0]
    assert np.all(np.isfinite(e)) and np.mean(np.abs(e) <= TOL) >= 0.9
    assert np.all(k.snr_db[:, 0] > 20)


def test_first_peak_baseline_reproduces_the_annotations_on_clean_responses(rirs):
    """The annotations are hand-picked peaks: the rule on the clean responses is within
    0.05 ms everywhere (and no better than ~0.02 ms RMS: the annotator's scatter)."""
    t = np.array([BENCH.first_peak(h) for h in rirs.rirs[:, 0]]) / rirs.fs
    e = t - rirs.direct_s[:, 0]
    assert np.all(np.abs(e) <= TOL)
    assert 0.01e-3 < np.sqrt(np.mean(e**2)) < 0.03e-3
