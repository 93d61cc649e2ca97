"""Benchmark the fast 6r/8s TDOA offset solver against the homotopy solver (same run).

Usage: ``python scripts/bench_tdoa_6r8s.py [--quick]``. BLAS threads pinned to 1. Instances
follow the paper's §4.1 setup (Gaussian positions N(0, 1), offsets N(0, 10^2), noise-free).
Reports the per-call time of :func:`solvers.tdoa.offsets_6r8s.solve_offsets_6r8s` (single
call and batched) and of the baseline :func:`solvers.tdoa.offsets_poly.solve_offsets_poly`
(parameter homotopy), the recovery rate of the true offsets, and whether both return the same
real solutions. Prints a Markdown table and writes it to ``docs/benchmarks.md`` (section
``tdoa-6r8s``).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine, table, write_section  # noqa: E402

from soundgeom.solvers.tdoa.offsets_6r8s import solve_offsets_6r8s, solve_offsets_6r8s_batch  # noqa: E402
from soundgeom.solvers.tdoa.offsets_poly import solve_offsets_poly, solve_offsets_poly_batch  # noqa: E402


def scenes(N: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """True offsets (N, 8) and TDOA matrices (N, 6, 8), metres."""
    r, s = rng.normal(size=(N, 6, 3)), rng.normal(size=(N, 8, 3))
    o = 10 * rng.normal(size=(N, 8))
    return o, np.linalg.norm(r[:, :, None] - s[:, None], axis=3) + o[:, None, :]


def per_call(fn, Z: np.ndarray, repeat: int) -> float:
    """Best-of-``repeat`` mean time of ``fn(Z[k])`` over all k, seconds per call."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for z in Z:
            fn(z)
        best = min(best, (time.perf_counter() - t0) / len(Z))
    return best


def recovery(sols: list[list[np.ndarray]], o: np.ndarray) -> tuple[float, float]:
    """Fraction of instances whose true offsets are returned (max error < 1e-8 m), median error."""
    err = np.array(
        [min((np.abs(x - t).max() for x in xs), default=np.inf) for xs, t in zip(sols, o)]
    )
    return float(np.mean(err < 1e-8)), float(np.median(err))


def same_real_solutions(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    if len(a) != len(b):
        return False
    return all(min(np.abs(x - u).max() for x in a) < 1e-6 * (1 + np.abs(u).max()) for u in b)


def run(quick: bool = False) -> str:
    """Measure, print and write the ``tdoa-6r8s`` section; returns its Markdown body."""
    rng = np.random.default_rng(2024)
    n_fast, n_hom, rep = (300, 10, 3) if quick else (1000, 40, 5)
    o, Z = scenes(n_fast, rng)
    t_fast = per_call(solve_offsets_6r8s, Z, rep)
    t_batch = np.inf
    for _ in range(rep):
        t0 = time.perf_counter()
        sols = solve_offsets_6r8s_batch(Z)
        t_batch = min(t_batch, (time.perf_counter() - t0) / n_fast)
    rate, med = recovery(sols, o)
    t_hom = per_call(lambda z: solve_offsets_poly(z, 3), Z[:n_hom], 1)
    t0 = time.perf_counter()
    hsols = solve_offsets_poly_batch(Z[:n_hom], 3)
    t_hom_batch = (time.perf_counter() - t0) / n_hom
    hrate, hmed = recovery(hsols, o[:n_hom])
    agree = sum(same_real_solutions(a, b) for a, b in zip(sols[:n_hom], hsols))
    counts = np.bincount([len(x) for x in sols], minlength=15)
    rows = [
        [
            "eigenvalue 20 x 20 (`solve_offsets_6r8s`)",
            f"{t_fast * 1e3:.3f}",
            f"{t_batch * 1e3:.3f}",
            f"{rate * 100:.1f} % of {n_fast}",
            f"{med:.1e}",
        ],
        [
            "homotopy, 14 paths (`solve_offsets_poly`, baseline)",
            f"{t_hom * 1e3:.1f}",
            f"{t_hom_batch * 1e3:.1f}",
            f"{hrate * 100:.1f} % of {n_hom}",
            f"{hmed:.1e}",
        ],
    ]
    body = table(
        [
            "6r/8s offset solver",
            "single call (ms)",
            "batched (ms/instance)",
            "true found",
            "median err (m)",
        ],
        rows,
    )
    body += (
        f"\n\nSame real solution set as the homotopy on {agree} of {n_hom} instances; "
        f"speed-up per single call {t_hom / t_fast:.0f}x. Real solutions per instance "
        f"(0..14): {' '.join(str(int(c)) for c in counts)}."
    )
    body = f"## TDOA 6r/8s offset solver\n\n{machine()}, 1 BLAS thread\n\n{body}\n"
    print(body)
    write_section("tdoa-6r8s", body)
    return body


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer instances and repetitions")
    run(ap.parse_args().quick)
