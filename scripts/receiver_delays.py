"""Receiver delays before / after: every real set and 8 random 55-chirp subsets of data1.

Each set is calibrated with ``soundgeom.solvers.calibrate`` twice: ``receiver_delays=False``
(the plain model) and the default ``"auto"`` (a constant delay per microphone, kept when
the data determine it and the criterion pays for it; ``docs/real-sets.md``, section
"Receiver delays"). Printed per set: microphone RMS rigid / similarity before and after,
whether the delays were chosen, their variance inflation, the delays (mm), CPU seconds.

Usage::

    python scripts/receiver_delays.py [--sets data1,pyramic,subsets]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_sets as rs

from soundgeom.solvers import calibrate

#: data1 subsets: this many of its 89 chirps, seeds 0..SUBSETS-1.
SUBSET_SIZE, SUBSETS = 55, 8


def errors(g, ref: np.ndarray, all_points: bool) -> tuple[float, float]:
    """Microphone RMS (m) after rigid and similarity alignment (table sets: all points,
    similarity only, NaN rigid)."""
    P = g.receivers if not all_points else np.vstack([g.receivers, g.senders])
    ok = np.isfinite(P).all(axis=1)
    X, Y = ref[ok], P[ok]
    if all_points:
        return float("nan"), rs.rms(Y, rs.align(Y, X, True))
    return rs.rms(X, rs.align(X, Y, False)), rs.rms(X, rs.align(X, Y, True))


def run(name: str, M: np.ndarray, model: str, kw: dict, ref: np.ndarray, allp: bool) -> str:
    out = []
    for mode in (False, "auto"):
        t = time.process_time()
        g = calibrate(M, model, receiver_delays=mode, **kw)
        out.append((errors(g, ref, allp), time.process_time() - t, g))
    (b, tb, _), (a, ta, g) = out
    ch = g.metadata["model_choice"].get("receiver_delays", {})
    what = "chosen" if ch.get("estimated") else ch.get("reason") or ch.get("error") or "not chosen"
    infl = ch.get("inflation")
    dl = (
        ""
        if g.receiver_delays_m is None
        else " ".join(f"{1e3 * v:.1f}" for v in g.receiver_delays_m)
    )
    return (
        f"| {name} | {100 * b[0]:.2f} / {100 * b[1]:.2f} | {100 * a[0]:.2f} / {100 * a[1]:.2f} "
        f"| {what[:60]} | {'–' if infl is None else f'{infl:.3g}'} | {tb:.1f} / {ta:.1f} | {dl} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="", help="comma-separated name parts (default: all)")
    args = ap.parse_args(argv)
    keys = [k for k in args.sets.split(",") if k]
    print("| set | before rigid / sim (cm) | after rigid / sim (cm) | delays | inflation "
          "| CPU s before / after | delays (mm) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    sets = rs.load_sets()
    for s in sets:
        if not keys or any(k in s["name"] for k in keys):
            print(
                run(s["name"], s["M"], s["model"], s["kw"], s["ref"], s.get("all_points", False)),
                flush=True,
            )
    d1 = next((s for s in sets if "data1" in s["name"]), None)
    if d1 is not None and (not keys or "subsets" in keys):
        for k in range(SUBSETS):
            cols = np.sort(np.random.default_rng(k).permutation(d1["M"].shape[1])[:SUBSET_SIZE])
            print(
                run(f"data1 subset {k}", d1["M"][:, cols], "tdoa", {}, d1["ref"], False), flush=True
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
