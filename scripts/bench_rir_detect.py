"""Direct-path detection on measured room impulse responses (dEchorate) against annotations.

The 12 measured responses of ``fixtures/dechorate/rirs.npz`` (one loudspeaker, 12
microphones, hand-annotated direct paths) play a known signal into a recording folder
(:func:`pipeline.synth.measured.synthesize_measured`: convolution, white sensor noise at
an SNR); :func:`detectors.detect_known` finds each direct path from the recording. Two
first-peak baselines are measured on the same entries: the first peak above half the
maximum of each **clean** impulse response (the annotator's own material, no noise), and
the same rule on the impulse response estimated from the **recording** (a plain matched
filter). Errors are against the annotations; the annotations themselves disagree with the
geometry (``distance / c``) by about 2.4 cm, so the geometry columns remove one common
delay (the loudspeaker's latency, which the TOA model absorbs) before the RMS.

An entry is *within* when its error is at most 0.05 ms, *wrong* when it was detected but is
farther, *missing* when the method gave no arrival. The column "common delay removed"
takes each run's median error (12 entries, one loudspeaker) out first, for every method
alike: what a latency parameter of the TOA model absorbs. The overall table pools every
row, once on the responses as measured and once with run ``k`` of each row delayed by
``k / 5`` of a sample (band-limited): the integer-sample baseline's errors depend on where
the annotations fall between samples, the sub-sample detector's do not.

    python scripts/bench_rir_detect.py            # prints the tables, writes the docs section
    python scripts/bench_rir_detect.py --no-write
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import scipy.fft as sfft
from scipy.signal import hilbert

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine, table, write_section

from soundgeom.detectors import detect_known
from soundgeom.pipeline.synth.measured import (
    DECHORATE,
    load_rirs,
    measured_signal,
    synthesize_measured,
)

TOL_S = 5e-5  # 0.05 ms, the target
SIGNALS = ("sweep", "mls", "chirp")
SNRS = (30.0, 10.0, 0.0, -10.0)
SEEDS = range(5)


def first_peak(h: np.ndarray) -> float:
    """Sample index of the first local maximum of ``|h|`` at least half of ``max |h|``."""
    e = np.abs(np.asarray(h, dtype=float))
    top = e.max()
    ismax = np.r_[False, (e[1:-1] >= e[:-2]) & (e[1:-1] >= e[2:]), False]
    return float(np.flatnonzero(ismax & (e >= 0.5 * top))[0])


def onset(h: np.ndarray, up: int = 16) -> float:
    """Sample position of the leading half-height of the first lobe of ``h``'s envelope.

    The envelope (of ``h`` interpolated ``up`` times, band-limited) is taken at its first
    local maximum at least half its largest; the onset is where it last rose through half
    of that maximum. The issue's "onset of the compressed pulse" in place of its peak.
    """
    h = np.asarray(h, dtype=float)
    n = h.size
    spec = np.zeros(n * up // 2 + 1, dtype=complex)
    spec[: n // 2 + 1] = sfft.rfft(h) * up
    env = np.abs(hilbert(sfft.irfft(spec, n * up)))
    k = int(first_peak(env))
    lo = k
    while lo > 0 and env[lo - 1] >= 0.5 * env[k]:
        lo -= 1
    return lo / up


def matched_filter_ir(x: np.ndarray, s: np.ndarray, start: int, length: int) -> np.ndarray:
    """Impulse-response estimate of ``x`` after ``start`` by correlation with ``s``."""
    seg = x[start : start + len(s) + length]
    n = sfft.next_fast_len(seg.size + s.size, real=True)
    S = sfft.rfft(s, n)
    h = sfft.irfft(sfft.rfft(seg, n) * np.conj(S) / np.sum(s * s), n)
    return h[:length]


def delayed(rirs, d: float):
    """``rirs`` with every response and annotation delayed by ``d`` samples (band-limited)."""
    h = rirs.rirs
    f = np.fft.rfftfreq(h.shape[-1])
    out = sfft.irfft(sfft.rfft(h, axis=-1) * np.exp(-2j * np.pi * f * d), h.shape[-1], axis=-1)
    return dataclasses.replace(rirs, rirs=out, direct_s=rirs.direct_s + d / rirs.fs)


def run_case(rirs, signal: str, snr_db: float, seed: int) -> dict[str, np.ndarray]:
    """Per-entry arrivals after emission, seconds (shape (12,)), of each method."""
    syn = synthesize_measured(rirs, signal=signal, snr_db=snr_db, seed=seed)
    fs = syn.fs
    start = syn.session.speakers[0].start_s
    s = measured_signal(signal, fs)
    det = detect_known(syn.audio, fs, s, [start])[:, 0]
    a = round(start * fs)
    length = round(0.05 * fs)
    base = np.array(
        [first_peak(matched_filter_ir(x, s, a, length)) / fs for x in syn.audio], dtype=float
    )
    return {"detect_known": det, "first peak (recording)": base}


def stats(err: np.ndarray) -> list[str]:
    """Table cells of errors ``err`` (seconds, shape (runs, entries), NaN = missing)."""
    ok = np.isfinite(err)
    e = np.where(ok, err, np.inf)
    within = np.abs(e) <= TOL_S
    med = np.array([np.median(r[np.isfinite(r)]) if np.isfinite(r).any() else 0.0 for r in err])
    centred = np.abs(e - med[:, None]) <= TOL_S
    rms = np.sqrt(np.mean(err[ok] ** 2)) * 1e3 if ok.any() else np.nan
    mx = np.max(np.abs(err[ok])) * 1e3 if ok.any() else np.nan
    return [
        f"{100 * np.mean(within):.0f} %",
        f"{100 * np.mean(centred):.0f} %",
        f"{rms:.3f}",
        f"{mx:.3f}",
        str(int((ok & ~within).sum())),
        str(int((~ok).sum())),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    rirs = load_rirs(DECHORATE)
    fs, c = rirs.fs, rirs.speed_of_sound
    ann = rirs.direct_s[:, 0]
    geo = np.linalg.norm(rirs.mics - rirs.sources[0], axis=1) / c
    clean = np.array([first_peak(h) for h in rirs.rirs[:, 0]]) / fs

    rise = np.array([onset(h) for h in rirs.rirs[:, 0]]) / fs
    rows = [
        ["(any)", "(none)", "first peak (clean response)", *stats((clean - ann)[None])],
        ["(any)", "(none)", "onset (clean response)", *stats((rise - ann)[None])],
    ]
    keep: dict[str, np.ndarray] = {}
    pooled: dict[tuple[str, str], list[np.ndarray]] = {}
    for alignment, shift in (
        ("as measured", 0.0),
        (f"delayed k / {len(SEEDS)} sample", 1.0 / len(SEEDS)),
    ):
        for signal in SIGNALS:
            for snr in SNRS:
                err: dict[str, list[np.ndarray]] = {}
                for k, seed in enumerate(SEEDS):
                    rk = delayed(rirs, k * shift) if shift else rirs
                    for method, t in run_case(rk, signal, snr, seed).items():
                        err.setdefault(method, []).append(t - rk.direct_s[:, 0])
                        if (signal, snr, k, shift) == ("sweep", 30.0, 0, 0.0):
                            keep.setdefault(method, t)
                for method, e in err.items():
                    pooled.setdefault((alignment, method), []).extend(e)
                    if not shift:
                        rows.append([signal, f"{snr:g} dB", method, *stats(np.array(e))])
    head = [
        "signal",
        "SNR",
        "method",
        "within 0.05 ms",
        "within, common delay removed",
        "RMS (ms)",
        "max (ms)",
        "wrong",
        "missing",
    ]
    summary = table(head, rows)
    overall = table(
        ["responses", "method", *head[3:]],
        [[a, m, *stats(np.array(e))] for (a, m), e in pooled.items()],
    )

    det = keep["detect_known"]

    def centred(t):
        e = t - geo
        return e - np.median(e)

    per = [
        [
            f"{k} (mic {int(mid)})",
            f"{ann[k] * 1e3:.4f}",
            f"{(det[k] - ann[k]) * 1e3:+.4f}",
            f"{(clean[k] - ann[k]) * 1e3:+.4f}",
            f"{(ann[k] - geo[k]) * 1e3:+.4f}",
            f"{centred(det)[k] * c * 1e3:+.1f}",
            f"{centred(ann)[k] * c * 1e3:+.1f}",
            f"{centred(clean)[k] * c * 1e3:+.1f}",
        ]
        for k, mid in enumerate(_mic_ids())
    ]

    def rms_mm(t):
        return f"{np.sqrt(np.mean(centred(t) ** 2)) * c * 1e3:.1f}"

    per.append(["RMS", "", "", "", "", rms_mm(det), rms_mm(ann), rms_mm(clean)])
    head2 = [
        "entry",
        "annotated (ms)",
        "detected − ann. (ms)",
        "first peak (clean) − ann. (ms)",
        "ann. − geometry (ms)",
        "detected vs geom. (mm)",
        "ann. vs geom. (mm)",
        "first peak (clean) vs geom. (mm)",
    ]
    entries = table(head2, per)
    body = (
        "## Direct paths on measured responses (`scripts/bench_rir_detect.py`)\n\n"
        f"{machine()}. The 12 dEchorate responses (`fixtures/dechorate/rirs.npz`) convolved "
        "with the known signal (sweep: 1 s log from 100 Hz; mls: 2^14 − 1; chirp: 50 ms "
        "2–10 kHz), white noise at the SNR over the direct sound, "
        f"{len(SEEDS)} noise seeds per row; errors against the hand annotations "
        "(`direct_s`). Baselines: the first peak above half the maximum of the clean "
        "response, and of the response estimated from the recording by a matched filter; "
        "the onset row times the clean response at the leading half-height of its "
        "envelope's first lobe instead (the annotations mark the peak). *Wrong*: detected "
        "but more than 0.05 ms off; *common delay removed*: each run's median error "
        "(12 entries) taken out first, what the TOA model's latency absorbs.\n\n"
        f"{summary}\n\n"
        f"All {len(SIGNALS) * len(SNRS)} signal/SNR rows pooled "
        f"({len(SIGNALS) * len(SNRS) * len(SEEDS) * ann.size} entries per line), on the "
        f"responses as measured and with run k of every row delayed by k / {len(SEEDS)} "
        "of a sample (band-limited, annotations alike): where the annotations fall between "
        "samples moves the integer-sample baseline's errors, not the detector's.\n\n"
        f"{overall}\n\n"
        "Per entry (sweep, 30 dB, seed 0). The geometry columns (× c, mm) remove one common "
        "delay (the median, what the TOA model's latency absorbs): the annotations' own "
        "disagreement with the geometry (pairs of neighbouring microphones alike: the "
        "positions) dominates every method's.\n\n"
        f"{entries}\n"
    )
    print(body)
    if not args.no_write:
        write_section("rir-detect", body)
    return 0


def _mic_ids() -> list[int]:
    with np.load(DECHORATE) as z:
        return [int(v) for v in z["mic_ids"]]


if __name__ == "__main__":
    raise SystemExit(main())
