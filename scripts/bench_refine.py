"""Scale benchmark of :func:`solvers.refine.bundle_adjust` (issue 4).

TDOA, 32 receivers in a 6 x 5 x 3 m room, N = 1,000 / 3,000 / 10,000 senders, 10 % of the
entries missing, sigma = 1 mm, started from the ground truth perturbed by 5 cm (positions
and offsets). Every size runs in a fresh subprocess on one BLAS thread, so the reported
peak memory (``ru_maxrss``) belongs to that size alone. The baseline, measured in the same
run at the smallest size, is the same problem with a dense Jacobian (``least_squares``
with ``tr_solver="exact"``, i.e. what scipy does without ``jac_sparsity``).

Usage::

    python scripts/bench_refine.py            # full table, written to docs/benchmarks.md
    python scripts/bench_refine.py --quick    # 1,000 / 3,000 senders only, no doc update
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

M_RECEIVERS = 32
SIGMA = 1e-3
MISSING = 0.10
PERTURB = 0.05


def _problem(n: int, seed: int = 0):
    import numpy as np

    from soundgeom.solvers import Geometry

    rng = np.random.default_rng(seed)
    room = np.array([6.0, 5.0, 3.0])
    r = rng.uniform(0, 1, (M_RECEIVERS, 3)) * room
    s = rng.uniform(0.1, 0.9, (n, 3)) * room
    o = rng.uniform(-1, 1, n)
    truth = Geometry(r, s, offsets=o)
    Z = truth.tdoa() + SIGMA * rng.normal(size=(M_RECEIVERS, n))
    Z[rng.random(Z.shape) < MISSING] = np.nan
    start = Geometry(
        r + PERTURB * rng.normal(size=r.shape),
        s + PERTURB * rng.normal(size=s.shape),
        offsets=o + PERTURB * rng.normal(size=n),
    )
    return truth, Z, start


def _one(n: int, dense: bool) -> dict:
    """Run one size in this process and report time, memory and accuracy."""
    import resource

    import numpy as np

    import soundgeom.solvers.refine.bundle as bundle
    from soundgeom.solvers.align import compare
    from soundgeom.solvers.refine import bundle_adjust

    truth, Z, start = _problem(n)
    if dense:
        bundle.DENSE_PARAMS = 10**9
        bundle.DENSE_ENTRIES = 10**12
    t0 = time.perf_counter()
    ref = bundle_adjust(Z, start, model="tdoa", sigma=SIGMA)
    dt = time.perf_counter() - t0
    c0 = compare(start, truth)
    c = compare(ref.geometry, truth)
    return {
        "n": n,
        "dense": dense,
        "time": dt,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "status": ref.status,
        "message": ref.message,
        "iterations": ref.iterations,
        "rmse_start": c0.rmse,
        "rmse": c.rmse,
        "receiver_rmse": c.receiver_rmse,
        "residual_rms": float(np.sqrt(np.nanmean(ref.residuals**2))),
    }


def _spawn(n: int, dense: bool) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(n)]
    if dense:
        cmd.append("--dense")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1,000 and 3,000 senders only")
    ap.add_argument("--no-dense", action="store_true", help="skip the dense baseline")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--dense", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(_one(args.one, args.dense)))
        return 0
    from _bench import machine, table, write_section

    sizes = [1000, 3000] if args.quick else [1000, 3000, 10000]
    runs = [_spawn(n, False) for n in sizes]
    base = None if args.no_dense else _spawn(sizes[0], True)
    rows = []
    for r in runs:
        rows.append(
            [
                f"{r['n']:,}",
                "sparse (lsmr)",
                f"{r['time']:.2f}",
                f"{r['time'] / r['n'] * 1e3:.2f}",
                f"{r['peak_mb']:.0f}",
                r["iterations"],
                "yes" if r["status"] > 0 else f"no ({r['status']})",
                f"{r['rmse_start'] * 100:.2f}",
                f"{r['rmse'] * 1000:.2f}",
                f"{r['residual_rms'] * 1000:.3f}",
            ]
        )
    if base is not None:
        rows.append(
            [
                f"{base['n']:,}",
                "dense (exact), baseline",
                f"{base['time']:.2f}",
                f"{base['time'] / base['n'] * 1e3:.2f}",
                f"{base['peak_mb']:.0f}",
                base["iterations"],
                "yes" if base["status"] > 0 else f"no ({base['status']})",
                f"{base['rmse_start'] * 100:.2f}",
                f"{base['rmse'] * 1000:.2f}",
                f"{base['residual_rms'] * 1000:.3f}",
            ]
        )
    headers = [
        "senders",
        "Jacobian",
        "time (s)",
        "ms / sender",
        "peak RSS (MB)",
        "iterations",
        "converged",
        "start RMSE (cm)",
        "RMSE (mm)",
        "residual RMS (mm)",
    ]
    body = (
        "## refine — bundle adjustment at scale\n\n"
        f"`scripts/bench_refine.py`: TDOA, {M_RECEIVERS} receivers, {MISSING:.0%} missing, "
        f"sigma = {SIGMA * 1e3:g} mm, start = truth + {PERTURB * 100:g} cm; one BLAS thread, "
        "one process per row (peak RSS of that process). RMSE after rigid alignment over "
        "all points.\n\n" + table(headers, rows) + f"\n\n{machine()}\n"
    )
    print(body)
    if not args.quick:
        write_section("refine", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
