"""Benchmark ``soundgeom process`` end to end (after start-up).

Usage: ``python scripts/bench_pipeline.py [--quick]``. Renders the recordings first (not
timed), then times :func:`pipeline.process.process` without figures, with a breakdown
into reading, detection and the rest (solving, refinement, alignment, output). The
baseline in the same run is reading the audio alone. Target: a 20 s, 8-channel, 48 kHz
recording (the ``claps`` scenario) in <= 3 s. Writes the ``pipeline`` section of
``docs/benchmarks.md``.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine, table, write_section  # noqa: E402

from soundgeom.pipeline.process import DEMO, detect, process  # noqa: E402
from soundgeom.pipeline.recording import read_folder  # noqa: E402


def _read_all(folder):
    """Read a recording folder and all its samples (the folder reader itself is lazy)."""
    rec = read_folder(folder)
    rec.audio  # noqa: B018  (decodes every sample)
    return rec


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="only the bundled demo")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [("demo (table, TOA, 7 ch, 16 kHz, 6.8 s)", DEMO)]
        if not args.quick:
            from soundgeom.pipeline.synth import make_scenario

            f = make_scenario("claps", Path(tmp) / "claps", seed=0, fs=48000)
            cases.append(("claps (TDOA, 8 ch, 48 kHz)", f))
        for name, folder in cases:
            process(folder, plots=False)  # warm-up (imports, caches)
            rec, t_read = timed(lambda folder=folder: _read_all(folder))
            _, t_detect = timed(lambda folder=folder: detect(folder))
            res, t_all = timed(lambda folder=folder: process(folder, plots=False))
            rows.append(
                [
                    name,
                    f"{rec.duration:.1f}",
                    f"{t_read:.2f}",
                    f"{t_detect:.2f}",
                    f"{t_all:.2f}",
                    f"{rec.duration / t_all:.0f}x",
                    res.geometry.n,
                ]
            )
    headers = [
        "recording",
        "audio (s)",
        "read only: baseline (s)",
        "read + detect (s)",
        "process, no plots (s)",
        "real-time factor",
        "sources",
    ]
    body = (
        "## Pipeline end to end (`scripts/bench_pipeline.py`)\n\n"
        f"{machine()}; one core (BLAS threads = 1); after start-up and a warm-up run.\n"
        "Target: a 20 s, 8-channel, 48 kHz recording in <= 3 s.\n\n" + table(headers, rows)
    )
    print(body)
    write_section("pipeline", body)


if __name__ == "__main__":
    main()
