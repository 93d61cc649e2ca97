"""Benchmark the TDOA solvers: per-call offset solvers, TOA factorization, calibrate on data1.

Usage: ``python scripts/bench_tdoa.py [--quick]`` (also run by ``scripts/bench_solvers.py``).
BLAS threads pinned to 1; prints a Markdown table and writes it to ``docs/benchmarks.md``
(section ``tdoa``). Baselines measured in the same run: the Pollefeys–Nistér linear scheme
(10r/5s) and the homotopy-continuation solvers for the offset solvers; for ``calibrate``
its result refined again by :func:`solvers.refine.bundle_adjust` with the Schur LM and with
scipy's ``least_squares`` (times of that extra refinement alone).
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
from _bench import best_time, machine, table, write_section  # noqa: E402

from soundgeom.pipeline.experiments.tdoa_paper import DATA1  # noqa: E402  (bundled data1.npz)
from soundgeom.solvers import Geometry  # noqa: E402
from soundgeom.solvers.align import procrustes, rmse  # noqa: E402
from soundgeom.solvers.tdoa import calibrate, solve_offsets_linear, solve_offsets_pollefeys  # noqa: E402
from soundgeom.solvers.tdoa.offsets_poly import solve_offsets_poly, solve_offsets_poly_batch  # noqa: E402
from soundgeom.solvers.toa import solve_factorization  # noqa: E402


def tdoa(m: int, n: int, K: int, rng: np.random.Generator) -> np.ndarray:
    g = Geometry(rng.normal(size=(m, K)), rng.normal(size=(n, K)), 10 * rng.normal(size=n))
    return g.tdoa()


def homotopy(Z: np.ndarray, K: int) -> list[np.ndarray]:
    """The homotopy-continuation polynomial solver (baseline of the hidden-variable ones)."""
    return solve_offsets_poly(Z, K, method="homotopy")


def refine_again(Z: np.ndarray, g: Geometry, method: str, polish: bool) -> Geometry:
    """Refine calibrate's result once more with :func:`solvers.refine.bundle_adjust` (Huber)."""
    from soundgeom.solvers.refine import bundle_adjust
    from soundgeom.solvers.refine.bundle import ROBUST_C

    sigma = g.metadata["huber_scale_m"] / ROBUST_C["huber"]  # calibrate's own Huber scale
    return bundle_adjust(
        Z, g, model="tdoa", loss="huber", sigma=sigma, method=method, polish=polish
    ).geometry


def run(quick: bool = False) -> str:
    """Measure, print and write the ``tdoa`` section; returns its Markdown body."""
    rng = np.random.default_rng(0)
    rep = 3 if quick else 7
    rows = []
    cases = [
        ("Pollefeys–Nistér 10r/5s (baseline)", solve_offsets_pollefeys, (10, 5, 3), 200),
        ("linear 9r/5s", solve_offsets_linear, (9, 5, 3), 200),
        ("linear 7r/4s (2-D)", solve_offsets_linear, (7, 4, 2), 200),
        ("linear 20r/20s (LS)", solve_offsets_linear, (20, 20, 3), 100),
        ("poly 7r/6s (hidden variable, default)", solve_offsets_poly, (7, 6, 3), 200),
        ("poly 7r/6s (homotopy, 5 paths; baseline)", homotopy, (7, 6, 3), 3),
        ("poly 6r/8s (hidden variable, default)", solve_offsets_poly, (6, 8, 3), 200),
        ("poly 6r/8s (homotopy, 14 paths; baseline)", homotopy, (6, 8, 3), 3),
        ("poly 5r/6s (2-D, hidden variable, default)", solve_offsets_poly, (5, 6, 2), 200),
        ("poly 5r/6s (2-D, homotopy, 5 paths; baseline)", homotopy, (5, 6, 2), 3),
    ]
    for name, fn, (m, n, K), number in cases:
        Z = tdoa(m, n, K, rng)
        t = best_time(lambda fn=fn, Z=Z, K=K: fn(Z, K), repeat=rep, number=number)
        rows.append([name, f"{t * 1e6:,.0f}"])
    for (m, n, K), N in (((7, 6, 3), 1000), ((6, 8, 3), 1000), ((5, 6, 2), 1000)):
        Zs = np.stack([tdoa(m, n, K, rng) for _ in range(N)])
        t = best_time(lambda Zs=Zs, K=K: solve_offsets_poly_batch(Zs, K), repeat=3) / N
        rows.append([f"poly {m}r/{n}s batched ({N} instances, per instance)", f"{t * 1e6:,.0f}"])
    for name, (m, n) in (("TOA 10r/4s (linear)", (10, 4)), ("TOA 9r/5s (companion)", (9, 5))):
        g = Geometry(rng.normal(size=(m, 3)), rng.normal(size=(n, 3)))
        D = g.distances()
        t = best_time(lambda D=D: solve_factorization(D, 3), repeat=rep, number=200)
        rows.append([name, f"{t * 1e6:,.0f}"])
    body = table([f"solver (single call, best of {rep})", "time (µs)"], rows)
    # calibrate on data1
    with np.load(DATA1) as d:
        Z, rgt = d["z"], d["rgt"].T
    calibrate(Z[:, :20], dim=3)  # warm-up
    t0 = time.perf_counter()
    g0 = calibrate(Z, dim=3)
    t_cal = time.perf_counter() - t0
    crow = []

    def row(name, g, t):
        T = procrustes(g.receivers, rgt, reflection=True)
        crow.append([name, f"{t:.2f}", f"{100 * rmse(T.apply(g.receivers), rgt):.2f}"])

    row("soundgeom.solvers.tdoa.calibrate (its BAs: Schur LM of solvers.refine)", g0, t_cal)
    for method, polish, what in (
        ("schur", False, "Schur LM, robust estimate"),
        ("trf", False, "least_squares trf, robust estimate (baseline optimizer)"),
        ("trf", True, "least_squares trf + least-squares polish of the inliers"),
    ):
        t0 = time.perf_counter()
        g = refine_again(Z, g0, method, polish)
        row(f"... then bundle_adjust Huber, {what}", g, time.perf_counter() - t0)
    body += "\n\n" + table(["calibrate, data1 (12 x 89)", "time (s)", "mic RMS (cm)"], crow)
    body = (
        f"## TDOA solvers\n\n{machine()}; one core (BLAS threads = 1).\n"
        "Targets (issue 3): linear offset solvers <= 50 µs, polynomial <= 1 ms per call, "
        "`calibrate` on data1 <= 1 s. Baselines in the same run: Pollefeys–Nistér (linear), "
        "homotopy continuation (polynomial), `least_squares` (the extra refinement).\n\n"
        f"{body}\n"
    )
    print(body)
    if not quick:  # quick numbers (fewer repetitions) do not replace the published ones
        write_section("tdoa", body)
    return body


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    run(ap.parse_args().quick)


if __name__ == "__main__":
    main()
