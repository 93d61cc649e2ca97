"""Benchmark the calibration of asynchronous devices against the plain TDOA calibration.

For 12 x 65 and 32 x 1000 (microphones x sounds) a random scene of the issue-13 kind
(devices with offsets up to 5 s and drift up to 50 ppm, sounds over the recording,
1 mm noise) is calibrated with ``calibrate(Z, model="tdoa", devices=d, drift=...)`` and,
in the same run, the synchronous version of the same scene (device offsets and drift 0)
with the plain per-source-offset ``calibrate(Z, model="tdoa")``: the baseline. Columns:
wall time (best of ``--repeat``) and microphone RMS error after rigid alignment.

Usage: ``python scripts/bench_async.py [--quick]`` (BLAS threads pinned to 1); prints a
Markdown table and writes it to ``docs/benchmarks.md`` (section ``async``; not with
``--quick``).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import best_time, machine, table, write_section  # noqa: E402

from soundgeom import solvers  # noqa: E402
from soundgeom.pipeline.experiments.async_devices import measure, scene  # noqa: E402
from soundgeom.solvers import Geometry  # noqa: E402
from soundgeom.solvers.align import compare  # noqa: E402

#: (microphones per device, devices, sounds, drift) of the two sizes.
CASES = ((1, 12, 65, False), (3, 4, 65, True), (4, 8, 1000, True))
SIGMA = 1e-3


def run(quick: bool = False, repeat: int = 3) -> str:
    """Measure, print and (unless ``quick``) write the ``async`` section."""
    rows = []
    cases = CASES[:2] if quick else CASES
    for per, K, n, drift in cases:
        rng = np.random.default_rng(K * n)
        truth = scene(K, rng, per=per, n=n)
        if not drift:
            truth.device_drift = np.zeros(K)
        noise = SIGMA * rng.normal(size=(truth.m, n))
        Z = measure(truth) + noise
        sync = Geometry(truth.receivers, truth.senders, truth.offsets)
        Zs = sync.tdoa() + noise
        dev = truth.receiver_devices
        out = {}

        def cal_async(Z=Z, dev=dev, drift=drift, out=out):
            out["a"] = solvers.calibrate(Z, model="tdoa", devices=dev, drift=drift)

        def cal_plain(Zs=Zs, out=out):
            out["p"] = solvers.calibrate(Zs, model="tdoa")

        reps = 1 if n >= 1000 else repeat
        tp = best_time(cal_plain, repeat=reps)
        ta = best_time(cal_async, repeat=reps)
        ep = compare(out["p"], sync).receiver_rmse
        ea = compare(out["a"], truth).receiver_rmse
        size = f"{truth.m}x{n}"
        what = f"{K} devices x {per}" + (", drift" if drift else ", no drift")
        rows.append([size, "plain tdoa (baseline)", "–", f"{tp:.2f}", f"{ep * 1e3:.2f}", "1.00"])
        rows.append([size, "tdoa, devices", what, f"{ta:.2f}", f"{ea * 1e3:.2f}", f"{ta / tp:.2f}"])
    body = table(
        ["size", "calibrate", "devices", "time (s)", "mic RMS (mm)", "time / baseline"], rows
    )
    body = (
        f"## Asynchronous devices\n\n{machine()}; one core (BLAS threads = 1); "
        f"`python scripts/bench_async.py`. Random scenes (offsets up to 5 s, drift up to "
        f"50 ppm, {SIGMA * 1e3:g} mm noise); the baseline is the plain per-source-offset "
        '`calibrate(Z, model="tdoa")` of the same scene without device clocks, in the '
        f"same run; best of {repeat} (1 for 1000 sounds).\n\n{body}\n"
    )
    print(body)
    if not quick:
        write_section("async", body)
    return body


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the small sizes only, not written")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    run(args.quick, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
