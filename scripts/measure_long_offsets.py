"""Offset solvers on long recordings (issue 11): exact random 9 x 5 TDOA instances.

Receivers and senders uniform in a 6 x 5 x 3 m room, emission times uniform over a span of
T seconds, offsets ``343 t`` m. A case misses when no returned offset vector is within
1e-6 m of the truth (``solve_offsets``), or when the best ``solve_tdoa`` geometry is off by
more than 1e-6 m (offsets or receiver distances). Run against any tree with
``PYTHONPATH=<dir containing soundgeom> python scripts/measure_long_offsets.py``.
"""

from __future__ import annotations

import numpy as np

from soundgeom.errors import SoundgeomError
from soundgeom.solvers.tdoa import solve_offsets, solve_tdoa

C = 343.0
N = 200
TOL = 1e-6


def _offsets_ok(Z, o, r):
    return min(np.abs(x - o).max() for x in solve_offsets(Z, 3)) < TOL


def _tdoa_ok(Z, o, r):
    gs = solve_tdoa(Z, 3)
    if not gs:
        return False
    g = gs[0]
    D = np.linalg.norm(g.receivers[:, None] - g.receivers[None], axis=2)
    Dt = np.linalg.norm(r[:, None] - r[None], axis=2)
    return np.abs(g.offsets - o).max() < TOL and np.abs(D - Dt).max() < TOL


def run(span_s: float, check, seed: int = 0) -> tuple[int, int]:
    rng = np.random.default_rng(seed)
    miss = raised = 0
    for _ in range(N):
        r = rng.uniform([0, 0, 0], [6, 5, 3], (9, 3))
        s = rng.uniform([0, 0, 0], [6, 5, 3], (5, 3))
        o = C * np.sort(rng.uniform(0, span_s, 5))
        Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
        try:
            ok = check(Z, o, r)
        except SoundgeomError:
            raised += 1
            ok = False
        miss += not ok
    return miss, raised


def main() -> None:
    for span in (10, 60, 600, 3600):
        for name, check in (("solve_offsets", _offsets_ok), ("solve_tdoa", _tdoa_ok)):
            miss, raised = run(span, check)
            print(f"span {span:5d} s  {name:14s} miss {miss:3d}/{N} (raised {raised})")


if __name__ == "__main__":
    main()
