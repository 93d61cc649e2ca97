"""Issue 17's ambient targets, measured: ``synth talker`` and ``synth music`` end to end.

    python scripts/ambient_targets.py FOLDER [FOLDER ...]

Each FOLDER is a recording written by ``soundgeom synth talker`` / ``music`` (for the
targets: ``talker --mics 8 --duration 60 --rt60 0.4 --snr-db 20`` and ``music --mics 12
--duration 60 --rt60 0.5``). Prints, per folder, the frames and tracks used, the
microphone RMS error after alignment and the median distance of the recovered source
path to the true one (:func:`soundgeom.pipeline.ambient.path_errors`), and the time.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from soundgeom.pipeline import ambient
from soundgeom.pipeline.process import process
from soundgeom.pipeline.recording import read_folder


def measure(folder: str) -> dict:
    t0 = time.process_time()
    res = process(folder, plots=False)
    cpu = time.process_time() - t0
    rec = read_folder(folder)
    err = ambient.path_errors(res.geometry, res.ambient.times, rec.truth, res.ambient.reference)
    return {
        "folder": folder,
        "scenario": rec.truth["scenario"],
        "mics": res.geometry.m,
        "duration_s": rec.duration,
        "frames": res.summary.frames,
        "tracks": res.summary.tracks,
        "mic_rmse_cm": 100 * res.summary.rmse_mics_m,
        "path_median_cm": 100 * float(np.median(err)),
        "path_p90_cm": 100 * float(np.percentile(err, 90)),
        "cpu_s": cpu,
    }


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    for f in argv:
        r = measure(f)
        print(
            f"{r['scenario']:<7} {r['mics']:>2} mics {r['duration_s']:.0f} s: "
            f"{r['frames']} frames, {r['tracks']} tracks; mic RMS {r['mic_rmse_cm']:.2f} cm; "
            f"path median {r['path_median_cm']:.2f} cm (90 % {r['path_p90_cm']:.2f} cm); "
            f"{r['cpu_s']:.1f} s CPU"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
