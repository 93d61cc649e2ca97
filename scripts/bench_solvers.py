"""Benchmark the solvers: TOA single-call latency and batched throughput, then TDOA.

Usage: ``python scripts/bench_solvers.py [--quick] [--toa-only]``. Runs on one core (BLAS
threads pinned to 1), prints Markdown tables and writes them to ``docs/benchmarks.md``
(section ``solvers``; the TDOA offset solvers and ``calibrate`` on data1 go to section
``tdoa`` via ``scripts/bench_tdoa.py``). The baseline is a straightforward per-instance
loop of the same algorithm, measured in the same run.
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

from soundgeom.solvers.synthetic import lower_dim_scene  # noqa: E402
from soundgeom.solvers.toa import solve_lower_dim, solve_lower_dim_batch  # noqa: E402


def instances(N: int, m: int, n: int, p: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([lower_dim_scene(m, n, p, seed=rng).distances() for _ in range(N)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--toa-only", action="store_true", help="skip the TDOA section")
    args = ap.parse_args()
    rows = []
    N = 20_000 if not args.quick else 2_000
    for p, (m, n) in ((2, (6, 3)), (2, (20, 10)), (3, (10, 4))):
        D = instances(N, m, n, p)
        k = min(N, 2000)
        loop = best_time(lambda D=D, k=k, p=p: [solve_lower_dim(D[i], p) for i in range(k)],
                         repeat=3) / k  # fmt: skip
        batch = best_time(lambda D=D, p=p: solve_lower_dim_batch(D, p), repeat=3) / N
        rows.append(
            [
                f"p={p}, {m}r/{n}s" + (" (minimal)" if m == 1 + p + p * (p + 1) // 2 else ""),
                f"{loop * 1e6:.1f}",
                f"{1 / loop:,.0f}",
                f"{batch * 1e6:.2f}",
                f"{1 / batch:,.0f}",
                f"{loop / batch:.0f}x",
            ]
        )
    headers = [
        "problem",
        "single call (µs)",
        "loop of single calls (solves/s)",
        "batched (µs/solve)",
        "batched (solves/s)",
        "batch speed-up",
    ]
    body = (
        "## TOA lower-dimensional solver (`scripts/bench_solvers.py`)\n\n"
        f"{machine()}; one core (BLAS threads = 1), {N:,} random instances per row.\n"
        "Baseline: a Python loop of single `solve_lower_dim` calls (same algorithm, same run).\n"
        "Targets for the minimal p = 2 case: single call ≤ 100 µs, batched ≥ 100,000 solves/s\n"
        "(the paper reports 3.0 ms per solve in MATLAB).\n\n" + table(headers, rows)
    )
    print(body)
    write_section("solvers", body)
    if not args.toa_only:  # the TDOA offset solvers and calibrate on data1 (section tdoa)
        import bench_tdoa

        bench_tdoa.run(args.quick)


if __name__ == "__main__":
    main()
