"""``soundgeom solve toa D.csv ...``: measurement matrix in, positions out.

The matrix CSV has one row per receiver (microphone) and one column per sender, values in
metres, an empty cell for a missing entry (see :mod:`pipeline.tables`). Results go to
``OUT/positions.csv`` (name,kind,x,y,z) and ``OUT/geometry.json``, written atomically.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from soundgeom import __version__
from soundgeom.solvers import Geometry
from soundgeom.solvers.toa import diagnose_lower_dim, solve_lower_dim

from ..atomic import staged_dir, write_text
from ..errors import CLIError
from ..tables import read_matrix, write_positions

log = logging.getLogger("soundgeom")
#: Inlier fraction below which ``solve tdoa`` warns that the model may not fit the data.
LOW_INLIERS = 0.7


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "solve",
        help="solve a TOA or TDOA matrix (CSV, metres) for positions",
        description="Turn a measurement matrix into receiver and sender positions.",
    )
    kinds = p.add_subparsers(dest="model", metavar="MODEL")
    toa = kinds.add_parser(
        "toa",
        help="distance matrix (known emission times)",
        description=(
            "TOA: D[i, j] = ||r_i - s_j|| in metres, rows = receivers (microphones), "
            "columns = senders (speakers); empty cell = missing."
        ),
    )
    toa.add_argument("matrix", type=Path, help="CSV distance matrix, rows = receivers")
    toa.add_argument(
        "--receiver-dim",
        type=int,
        default=None,
        metavar="P",
        help="receivers lie in a P-dimensional affine subspace (2: on a table, 1: on a line); "
        "senders are then solved in P+1 dimensions",
    )
    toa.add_argument(
        "--transpose", action="store_true", help="the CSV has one row per sender instead"
    )
    toa.add_argument("--out", type=Path, default=Path("soundgeom-out"), help="output folder")
    toa.set_defaults(func=run_toa, parser=toa)
    tdoa = kinds.add_parser(
        "tdoa",
        help="TDOA matrix (unknown emission times: claps, chirps)",
        description=(
            "TDOA: Z[i, j] = ||r_i - s_j|| + o_j in metres (arrival time x speed of sound), "
            "rows = receivers, columns = sound events; empty cell = missing. Robust "
            "calibration (RANSAC, bundle adjustment); positions.csv gets an offset column."
        ),
    )
    tdoa.add_argument("matrix", type=Path, help="CSV TDOA matrix, rows = receivers")
    tdoa.add_argument("--dim", type=int, default=3, choices=(2, 3), help="space dimension")
    tdoa.add_argument(
        "--receiver-dim",
        type=int,
        default=None,
        metavar="P",
        help="2: the receivers lie in a plane (microphones on a table), senders in 3-D",
    )
    tdoa.add_argument("--sigma", type=float, default=None, help="noise std (m), optional")
    tdoa.add_argument("--out", type=Path, default=Path("soundgeom-out"), help="output folder")
    tdoa.set_defaults(func=run_tdoa, parser=tdoa)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _summary(g: Geometry, D: np.ndarray, solver: str, out: Path) -> str:
    res = D - g.distances()
    ok = np.isfinite(res)
    rms = float(np.sqrt(np.mean(res[ok] ** 2))) if ok.any() else float("nan")
    mx = float(np.max(np.abs(res[ok]))) if ok.any() else float("nan")
    lines = [
        f"solver        {solver}",
        f"receivers     {g.m}",
        f"senders       {g.n}",
        f"entries       {int(ok.sum())} of {D.size}",
        f"residual RMS  {1000 * rms:.3f} mm (max {1000 * mx:.3f} mm)",
        f"written       {out / 'positions.csv'}, {out / 'geometry.json'}",
    ]
    return "\n".join(lines)


def run_toa(args: argparse.Namespace) -> int:
    D, row_names, col_names = read_matrix(args.matrix)
    if args.transpose:
        D, row_names, col_names = D.T, col_names, row_names
    p = args.receiver_dim
    if p is not None and p not in (1, 2):
        raise CLIError(f"--receiver-dim must be 1 or 2 for positions in 3-D space, got {p}")
    if p is None or np.isnan(D).any():
        # missing entries, or receivers and senders in the same space: robust solver
        from soundgeom.solvers.toa import calibrate

        if p == 1:
            raise CLIError("--receiver-dim 1 needs a complete matrix (no empty cells)")
        g = calibrate(D, dim=3, receiver_dim=p)
        solver = f"toa.calibrate (RANSAC + bundle adjustment{', p=2' if p else ''})"
    else:
        sols = solve_lower_dim(D, p)
        hint = diagnose_lower_dim(D, p)
        if not sols:
            raise CLIError(
                hint
                or "no real solution: the data are too noisy or inconsistent for the linear "
                "solver (C not positive definite or a negative squared sender height)",
                code=1,
            )
        if hint:
            log.warning("warning: %s", hint)
        g = sols[0]
        solver = f"toa.lower_dim (p={p})"
    g = g.padded(3)
    if row_names and len(row_names) == g.m:
        g.receiver_names = row_names
    if col_names and len(col_names) == g.n:
        g.sender_names = col_names
    g.metadata.update(
        {
            "input": str(args.matrix),
            "model": "toa",
            "receiver_dim": p,
            "soundgeom": __version__,
            "note": "each sender is determined up to its mirror image in the receiver subspace",
        }
    )
    with staged_dir(args.out) as tmp:
        write_positions(tmp / "positions.csv", g, receiver_kind="mic", sender_kind="speaker")
        write_text(tmp / "geometry.json", json.dumps(g.to_dict(), indent=2) + "\n")
    print(_summary(g, D, solver, args.out))
    return 0


def run_tdoa(args: argparse.Namespace) -> int:
    from soundgeom.solvers.tdoa import calibrate

    Z, row_names, col_names = read_matrix(args.matrix)
    p = args.receiver_dim
    if p is not None and (args.dim != 3 or p != 2):
        raise CLIError(f"--receiver-dim must be 2 (with --dim 3) for TDOA, got {p}")
    g = calibrate(Z, args.dim, args.sigma, receiver_dim=p).padded(3)
    frac = g.metadata.get("inlier_fraction", 1.0)
    if frac < LOW_INLIERS:
        log.warning(
            "warning: only %.0f %% of the entries fit the model: the data may span more "
            "dimensions than --dim %d, be very noisy, or hold many outliers",
            100 * frac,
            args.dim,
        )
    if row_names and len(row_names) == g.m:
        g.receiver_names = row_names
    if col_names and len(col_names) == g.n:
        g.sender_names = col_names
    g.metadata.update({"input": str(args.matrix), "model": "tdoa", "soundgeom": __version__})
    with staged_dir(args.out) as tmp:
        write_positions(tmp / "positions.csv", g, receiver_kind="mic", sender_kind="clap")
        write_text(tmp / "geometry.json", json.dumps(g.to_dict(), indent=2) + "\n")
    res = g.residuals[g.inliers]
    print(
        "\n".join(
            [
                f"solver        tdoa.calibrate ({g.metadata['minimal_problem']} RANSAC + "
                "Huber bundle adjustment)",
                f"receivers     {g.m}",
                f"senders       {g.n} ({int(np.isnan(g.offsets).sum())} undetermined)",
                f"inliers       {int(g.inliers.sum())} of {int(np.isfinite(Z).sum())} entries",
                f"residual RMS  {1000 * float(np.sqrt(np.mean(res**2))):.3f} mm (inliers)",
                f"written       {args.out / 'positions.csv'}, {args.out / 'geometry.json'}",
            ]
        )
    )
    return 0
