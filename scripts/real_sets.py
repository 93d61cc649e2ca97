"""Every real set through the robust calibration with default settings: one table.

Sets: tdoa-chirps data1 (12 x 89 TDOA), dechorate direct path (30 x 4 TOA), pyramic
(48 x 180 TDOA, every 3rd turntable angle), the two table experiments (7 x 4 TOA, receivers
in a plane). Columns: nodes placed, microphone RMS after rigid and after similarity
alignment (reflection allowed; the table experiments: all 11 points, similarity only, as
published), seconds, the flags raised. Data are read from ``fixtures/`` when present, else
from ``../shared/data`` (development only).

Usage::

    python scripts/real_sets.py [--write docs/real-sets.md]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: ../shared/data of the checkout (the first ancestor that has one), development only.
SHARED = next(
    (a / "shared" / "data" for a in ROOT.parents if (a / "shared" / "data").is_dir()),
    ROOT.parent / "shared" / "data",
)

#: Speed of sound of the dechorate set (m/s, from the dataset).
C_DECHORATE = 345.844


def _find(*names: str) -> Path | None:
    for base in (ROOT / "fixtures", SHARED):
        p = base.joinpath(*names)
        if p.exists():
            return p
    return None


def align(X: np.ndarray, Y: np.ndarray, scale: bool) -> np.ndarray:
    """Y aligned onto X (rows are points): rotation / reflection, translation (and scale)."""
    mx, my = X.mean(0), Y.mean(0)
    U, S, Vt = np.linalg.svd((Y - my).T @ (X - mx))
    b = S.sum() / ((Y - my) ** 2).sum() if scale else 1.0
    return b * (Y - my) @ (U @ Vt) + mx


def rms(X: np.ndarray, Y: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((X - Y) ** 2, axis=1))))


def load_sets() -> list[dict]:
    """The real sets found: name, matrix, model, keyword arguments, reference, options."""
    sets = []
    p = _find("tdoa-chirps", "data1.npz")
    if p is not None:
        with np.load(p) as d:
            sets.append(
                dict(name="tdoa-chirps data1", M=d["z"], model="tdoa", kw={}, ref=d["rgt"].T)
            )
    p = _find("dechorate", "echo_pickpeaking.csv")
    q = _find("dechorate", "mic_positions_30.csv")
    if p is not None and q is not None:
        D = np.full((30, 4), np.nan)
        with open(p) as f:
            for r in csv.DictReader(f):
                D[int(float(r["mic"])), int(float(r["src"]))] = float(r["direct"]) * C_DECHORATE
        with open(q) as f:
            mics = np.array(
                [[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in csv.DictReader(f)]
            )
        sets.append(dict(name="dechorate direct 30×4", M=D, model="toa", kw={}, ref=mics))
    p = _find("pyramic", "pyramic_tdoa.json")
    q = _find("pyramic", "calibrated_locations.json")
    if p is not None and q is not None:
        with open(p) as f:
            d = json.load(f)
        delays = np.asarray(d["delays"], float)[:, ::3, :]
        Z = np.vstack(
            [np.zeros((1, delays[0].size)), float(d["sound_speed_mps"]) * delays.reshape(47, -1)]
        )
        with open(q) as f:
            cal = np.asarray(json.load(f)["microphones"], float)
        sets.append(
            dict(name="pyramic 48×180 (every 3rd angle)", M=Z, model="tdoa", kw={}, ref=cal)
        )
    for k in (1, 2):
        p = ROOT / "fixtures" / "table-experiment" / f"experiment{k}.npz"
        if p.exists():
            with np.load(p) as d:
                sets.append(
                    dict(
                        name=f"table exp. {k} (all 11 points)",
                        M=d["D"],
                        model="toa",
                        kw={"receiver_dim": 2},
                        ref=d["reference"],
                        all_points=True,
                    )
                )
    return sets


def calibrate(M: np.ndarray, model: str, **kw):
    """``soundgeom.solvers.calibrate`` when it exists, else the model's own calibrate."""
    from soundgeom import solvers

    if hasattr(solvers, "calibrate"):
        return solvers.calibrate(M, model=model, **kw)
    from soundgeom.solvers import tdoa, toa

    return (toa if model == "toa" else tdoa).calibrate(M, **kw)


def row(s: dict) -> tuple[str, object]:
    M = s["M"]
    t0 = time.perf_counter()
    try:
        g = calibrate(M, s["model"], **s["kw"])
    except Exception as e:
        return (
            f"| {s['name']} | {M.shape[0]}×{M.shape[1]} | error: {type(e).__name__}: {e} | | | | |",
            None,
        )
    dt = time.perf_counter() - t0
    P = np.asarray(g.receivers, float)
    if s.get("all_points"):
        P = np.vstack([P, np.asarray(g.senders, float)])
    ok = np.isfinite(P).all(axis=1)
    X, Y = s["ref"][ok], P[ok]
    if s.get("all_points"):  # reference up to scale: aligned onto the solution, as published
        rig, sim = "–", rms(Y, align(Y, X, True)) * 100
    else:
        rig, sim = f"{rms(X, align(X, Y, False)) * 100:.2f}", rms(X, align(X, Y, True)) * 100
    flags = [f for f in (g.receiver_flags or []) + (g.sender_flags or []) if f]
    kinds: dict[str, int] = {}
    for f in flags:
        key = f.split(":")[0].split(";")[0]
        kinds[key] = kinds.get(key, 0) + 1
    fl = ", ".join(f"{v} {k}" for k, v in kinds.items()) or "–"
    line = (
        f"| {s['name']} | {M.shape[0]}×{M.shape[1]} | {ok.sum()}/{len(P)} | {rig} | {sim:.2f} "
        f"| {dt:.1f} | {fl} |"
    )
    return line, g


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", type=Path, help="also write the table to this Markdown file")
    args = ap.parse_args(argv)
    lines = [
        "| real set | matrix | placed | rigid RMS (cm) | similarity RMS (cm) | s | flags |",
        "|---|---|---|---|---|---|---|",
    ]
    from soundgeom.solvers.tdoa import calibrate as warm

    try:
        warm(np.random.default_rng(0).uniform(0, 3, (10, 8)))
    except Exception:
        pass  # imports and caches out of the timings
    for s in load_sets():
        line, _ = row(s)
        lines.append(line)
        print(line if len(lines) > 3 else "\n".join(lines), flush=True)
    if args.write:
        text = args.write.read_text() if args.write.exists() else ""
        head = text.split("<!-- table -->")[0] if "<!-- table -->" in text else text
        args.write.write_text(head.rstrip() + "\n\n<!-- table -->\n" + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
