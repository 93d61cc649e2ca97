"""``soundgeom solve toa D.csv ...``: measurement matrix in, positions out.

The matrix CSV has one row per receiver (microphone) and one column per sender, values in
metres, an empty cell for a missing entry (see :mod:`pipeline.tables`); ``-`` reads it from
standard input. Results go to ``OUT/positions.csv`` (name,kind,x,y,z) and
``OUT/geometry.json``, written atomically; ``--json`` prints the summary as JSON.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np

from soundgeom.solvers import Geometry
from soundgeom.solvers._input import check_matrix
from soundgeom.solvers.toa import diagnose_lower_dim, solve_lower_dim

from .. import __version__
from ..atomic import staged_dir, write_text
from ..errors import CLIError
from ..recording import json_text
from ..tables import geometry_json, read_matrix, write_positions
from . import out_path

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
    toa.add_argument("matrix", type=Path, help="CSV distance matrix, rows = receivers (- = stdin)")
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
    toa.add_argument("--out", type=out_path, default=Path("soundgeom-out"), help="output folder")
    add_json_option(toa)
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
    tdoa.add_argument("matrix", type=Path, help="CSV TDOA matrix, rows = receivers (- = stdin)")
    tdoa.add_argument("--dim", type=int, default=3, choices=(2, 3), help="space dimension")
    tdoa.add_argument(
        "--receiver-dim",
        type=int,
        default=None,
        metavar="P",
        help="2: the receivers lie in a plane (microphones on a table), senders in 3-D",
    )
    tdoa.add_argument("--sigma", type=float, default=None, help="noise std (m), optional")
    tdoa.add_argument(
        "--speed-of-sound",
        type=float,
        default=343.0,
        metavar="M_PER_S",
        help="the speed of sound the matrix was made with (detection.json; default 343): "
        "emission times in seconds = offsets / c",
    )
    tdoa.add_argument("--out", type=out_path, default=Path("soundgeom-out"), help="output folder")
    add_json_option(tdoa)
    tdoa.set_defaults(func=run_tdoa, parser=tdoa)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def add_json_option(p: argparse.ArgumentParser) -> None:
    """``--json``: the summary as JSON on stdout (progress and warnings stay on stderr)."""
    p.add_argument(
        "--json",
        action="store_true",
        help="print the summary as JSON on stdout (nothing else; warnings go to stderr)",
    )


def print_summary(summary: dict, as_json: bool, text: list[str] | None = None) -> None:
    """The summary on stdout: JSON (``--json``), else the ``text`` lines."""
    if as_json:
        print(json_text(summary))
    elif text:
        print("\n".join(text))


def _rms_max_mm(res: np.ndarray) -> tuple[float, float]:
    r = res[np.isfinite(res)]
    if not r.size:
        return math.nan, math.nan
    return 1000 * float(np.sqrt(np.mean(r**2))), 1000 * float(np.max(np.abs(r)))


def _summary(g: Geometry, D: np.ndarray, solver: str, out: Path) -> dict:
    rms, mx = _rms_max_mm(D - g.distances())
    return {
        "solver": solver,
        "receivers": g.m,
        "senders": g.n,
        "entries": int(np.isfinite(D).sum()),
        "entries total": int(D.size),
        "residual RMS (mm)": rms,
        "residual max (mm)": mx,
        "written": [str(out / "positions.csv"), str(out / "geometry.json")],
    }


def _input_name(path: Path) -> str:
    return "<stdin>" if str(path) == "-" else str(path)


def run_toa(args: argparse.Namespace) -> int:
    D, row_names, col_names = read_matrix(args.matrix)
    if args.transpose:
        D, row_names, col_names = D.T, col_names, row_names
    check_matrix(D, "soundgeom solve toa", name="D", missing=True, nonnegative=True)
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
            "input": _input_name(args.matrix),
            "model": "toa",
            "receiver_dim": p,
            "soundgeom": __version__,
            "note": "each sender is determined up to its mirror image in the receiver subspace",
        }
    )
    with staged_dir(args.out) as tmp:
        write_positions(tmp / "positions.csv", g, receiver_kind="mic", sender_kind="speaker")
        write_text(tmp / "geometry.json", geometry_json(g))
    s = _summary(g, D, solver, args.out)
    text = [
        f"solver        {solver}",
        f"receivers     {g.m}",
        f"senders       {g.n}",
        f"entries       {s['entries']} of {s['entries total']}",
        f"residual RMS  {s['residual RMS (mm)']:.3f} mm (max {s['residual max (mm)']:.3f} mm)",
        f"written       {', '.join(s['written'])}",
    ]
    print_summary(s, args.json, text)
    return 0


def run_tdoa(args: argparse.Namespace) -> int:
    from soundgeom.solvers.tdoa import calibrate

    Z, row_names, col_names = read_matrix(args.matrix)
    check_matrix(Z, "soundgeom solve tdoa", missing=True)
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
    c = args.speed_of_sound
    if not (math.isfinite(c) and c > 0):
        raise CLIError(f"--speed-of-sound must be a positive number of m/s, got {c}")
    g.metadata.update(
        {"input": _input_name(args.matrix), "model": "tdoa", "soundgeom": __version__}
    )
    emission = g.offsets / c
    with staged_dir(args.out) as tmp:
        write_positions(tmp / "positions.csv", g, receiver_kind="mic", sender_kind="clap",
                        emission_s=emission)  # fmt: skip
        write_text(
            tmp / "geometry.json",
            geometry_json(
                g,
                speed_of_sound=c,
                emission_s=dict(zip(_names(g.sender_names, "event", g.n), emission.tolist())),
            ),
        )
    rms, mx = _rms_max_mm(np.where(g.inliers, g.residuals, np.nan))
    summary = {
        "solver": f"tdoa.calibrate ({g.metadata['minimal_problem']} RANSAC + Huber bundle "
        "adjustment)",
        "receivers": g.m,
        "senders": g.n,
        "undetermined": int(np.isnan(g.offsets).sum()),
        "inliers": int(g.inliers.sum()),
        "entries": int(np.isfinite(Z).sum()),
        "residual RMS (mm)": rms,
        "residual max (mm)": mx,
        "speed of sound (m/s)": c,
        "emission_s": dict(zip(_names(g.sender_names, "event", g.n), emission.tolist())),
        "written": [str(args.out / "positions.csv"), str(args.out / "geometry.json")],
    }
    text = [
        f"solver        {summary['solver']}",
        f"receivers     {g.m}",
        f"senders       {g.n} ({summary['undetermined']} undetermined)",
        f"inliers       {summary['inliers']} of {summary['entries']} entries",
        f"residual RMS  {rms:.3f} mm (inliers)",
        f"written       {', '.join(summary['written'])}",
    ]
    print_summary(summary, args.json, text)
    return 0


def _names(names: list[str] | None, prefix: str, k: int) -> list[str]:
    return list(names) if names else [f"{prefix}{j + 1}" for j in range(k)]
