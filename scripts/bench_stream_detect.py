"""CPU of the streamed event detection on a recording folder, split into the decoder and the rest.

Usage::

    python scripts/bench_stream_detect.py FOLDER OUT.npz [--reps 3] [--block N]
    python scripts/bench_stream_detect.py --compare A.npz B.npz

The first form runs :func:`detectors.stream.detect_events_read` on ``FOLDER`` as
``soundgeom process`` does (its read block and aperture delay, one BLAS thread advised:
``OPENBLAS_NUM_THREADS=1``), prints the best-of-``reps`` CPU time, the part spent inside
libsndfile's ``sf_readf_*`` (the decoder: FLAC decoding, or PCM conversion for WAV) and
the rest (the detector's own work plus the reader's), and saves the events. The second
compares two saved event sets (say of two worktrees, each run with its own
``PYTHONPATH``): the same events (ids, NaN pattern, polarity) and the largest
differences of arrival times (samples), confidences and onsets.
"""

from __future__ import annotations

import argparse
import resource
import time
import warnings

import numpy as np


def _run(folder: str, out: str, reps: int, block: int | None) -> None:
    import soundfile as sf

    from soundgeom.detectors.stream import detect_events_read
    from soundgeom.pipeline import process as P
    from soundgeom.pipeline.recording import read_folder

    decoder = [0.0]

    class _Timed:  # soundfile's library handle, timing the decoding calls
        def __init__(self, lib):
            self._lib = lib

        def __getattr__(self, name):
            f = getattr(self._lib, name)
            if not name.startswith("sf_readf_"):
                return f

            def timed(*a):
                t = time.process_time()
                try:
                    return f(*a)
                finally:
                    decoder[0] += time.process_time() - t

            return timed

    sf._snd = _Timed(sf._snd)
    warnings.simplefilter("ignore")
    rec = read_folder(folder, load_signals=False)
    mics = rec.mic_channels
    md = P._aperture_delay(rec, rec.session.c())
    if block is None:
        block = P.stream_read_block(rec, len(mics))
    runs = []
    for _ in range(reps):
        decoder[0] = 0.0
        t0 = time.process_time()
        with rec.reader(mics) as read:
            ev = detect_events_read(read, rec.fs, len(mics), block=block, max_delay=md)
        total = time.process_time() - t0
        runs.append((total - decoder[0], total, decoder[0]))
    own, total, dec = min(runs)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"{folder}: block {block}, best of {reps}: not decoder {own:.3f} s CPU "
        f"(total {total:.3f}, decoder {dec:.3f}); {ev.n} events, peak RSS {rss:.0f} MB"
    )
    inv = ev.inverted if ev.inverted is not None else np.zeros(ev.times.shape, bool)
    np.savez(
        out, times=ev.times, conf=ev.confidence, onsets=ev.onsets, ids=ev.ids, inv=inv, fs=rec.fs
    )


def _compare(a_path: str, b_path: str) -> None:
    a, b = np.load(a_path), np.load(b_path)
    fs = float(a["fs"])
    ta, tb = a["times"], b["times"]
    same = ta.shape == tb.shape and np.array_equal(a["ids"], b["ids"])
    nan = same and np.array_equal(np.isnan(ta), np.isnan(tb))
    print(f"events {ta.shape[1]} vs {tb.shape[1]}; ids equal {same}; NaN pattern equal {nan}")
    if nan:
        dt = np.nanmax(np.abs(ta - tb), initial=0.0) * fs
        dc = np.max(np.abs(a["conf"] - b["conf"]), initial=0.0)
        do = np.nanmax(np.abs(a["onsets"] - b["onsets"]), initial=0.0) * fs
        print(
            f"max |d time| {dt:.3g} samples, max |d confidence| {dc:.3g}, "
            f"max |d onset| {do:.3g} samples, polarity equal {np.array_equal(a['inv'], b['inv'])}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs=2, help="FOLDER OUT.npz, or A.npz B.npz with --compare")
    ap.add_argument("--compare", action="store_true")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--block", type=int, default=None, help="samples per read call")
    args = ap.parse_args()
    if args.compare:
        _compare(*args.paths)
    else:
        _run(*args.paths, args.reps, args.block)


if __name__ == "__main__":
    main()
