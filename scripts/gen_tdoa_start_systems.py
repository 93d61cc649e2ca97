"""Generate the start systems of the polynomial TDOA offset solvers by monodromy.

For each minimal case (7r/6s and 6r/8s in 3D, 5r/6s in 2D; the linear cases 9r/5s and
7r/4s as a check of the formulation) a generic complex instance ``Z0`` is built from a
random complex geometry, so that one solution is known. Monodromy loops
``Z0 -> Za -> Zb -> Z0`` through random complex instances permute the solutions; tracking
every known solution around such loops finds the others, until the set stops growing.
The result is written to ``solvers/tdoa/_start_systems.py`` and formatted with ``ruff
format`` when ruff is installed (seeded: rerunning this script reproduces the committed file
bit for bit on the same numpy version).

Usage: ``python scripts/gen_tdoa_start_systems.py``
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soundgeom.solvers.tdoa.homotopy import abc, residual, track  # noqa: E402

CASES = {  # (m, n, K): expected number of solutions (paper, Fig. 1)
    (7, 6, 3): 5,
    (6, 8, 3): 14,
    (5, 6, 2): 5,
    (9, 5, 3): 1,
    (7, 4, 2): 1,
}
OUT = ROOT / "solvers" / "tdoa" / "_start_systems.py"
N_START = 2  # independent start systems per case (the second is a fallback)


def crandn(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return (rng.normal(size=shape) + 1j * rng.normal(size=shape)) / np.sqrt(2)


def start_instance(rng, m, n, K):
    r, s, o = crandn(rng, m, K), crandn(rng, n, K), crandn(rng, n)
    Z = np.sqrt(((r[:, None] - s[None]) ** 2).sum(axis=2)) + o[None]
    A, B, c = abc(Z)
    F = A + B * o[None, 1:] + c[:, None] * o[0]
    U = F[K:] @ np.linalg.pinv(F[:K])
    x = np.concatenate([o, U.ravel()])
    assert np.abs(residual(x[None], Z[None], K)).max() < 1e-9
    return Z, x


def monodromy(m, n, K, expected, seed, loops=60, stable=6):
    rng = np.random.default_rng(seed)
    Z0, x0 = start_instance(rng, m, n, K)
    sols = [x0]
    calm = 0
    for _ in range(loops):
        Za, Zb = crandn(rng, m, n), crandn(rng, m, n)
        X = np.array(sols)
        P = len(X)
        ok = np.ones(P, bool)
        for Zs, Zt in ((Z0, Za), (Za, Zb), (Zb, Z0)):
            X, okk = track(X, np.repeat(Zs[None], P, 0), np.repeat(Zt[None], P, 0), K)
            ok &= okk
        grew = False
        for x in X[ok]:
            if min(np.abs(x - y).max() for y in sols) > 1e-6 * (1 + np.abs(x).max()):
                sols.append(x)
                grew = True
        calm = 0 if grew else calm + 1
        if len(sols) >= expected and calm >= stable:
            break
    return Z0, np.array(sols)


def fmt(a: np.ndarray) -> str:
    rows = []
    for v in np.atleast_2d(a):
        rows.append("[" + ", ".join(f"complex({z.real!r}, {z.imag!r})" for z in v) + "]")
    return "[\n        " + ",\n        ".join(rows) + ",\n    ]"


def main() -> None:
    parts = [
        '"""Start systems of the polynomial TDOA offset solvers (generated, do not edit).',
        "",
        "Written by ``scripts/gen_tdoa_start_systems.py`` (monodromy from a seeded random",
        "complex instance). ``START[(m, n, K)]`` is a list of independent start systems",
        "``(Z0, X0)``: a complex instance (m, n) and all its solutions, each",
        "``[o (n), U (m-1-K, K) row-major]``. The solvers fall back to the next one when a",
        "path fails.",
        '"""',
        "",
        "import numpy as np",
        "",
        "START = {}",
    ]
    for (m, n, K), expected in CASES.items():
        parts.append(f"START[({m}, {n}, {K})] = []")
        for version in range(N_START):
            seed = 1000 * m + 10 * n + K + 7919 * version
            Z0, X0 = monodromy(m, n, K, expected, seed=seed)
            print(f"{m}r/{n}s K={K} start {version}: {len(X0)} solutions (paper: {expected})")
            if len(X0) != expected:
                raise SystemExit(f"monodromy found {len(X0)} solutions, expected {expected}")
            parts.append(f"START[({m}, {n}, {K})].append(\n    (\n    np.array({fmt(Z0)}),")
            parts.append(f"    np.array({fmt(X0)}),\n    )\n)")
    OUT.write_text("\n".join(parts) + "\n")
    try:  # the committed file is ruff-formatted
        subprocess.run(["ruff", "format", "-q", str(OUT)], check=False)
    except FileNotFoundError:
        print("ruff not found: the file is not formatted (same numbers)")
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
