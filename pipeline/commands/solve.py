"""``soundgeom solve toa D.csv ...``: measurement matrix in, positions out.

The matrix CSV has one row per receiver (microphone) and one column per sender, values in
metres, an empty cell for a missing entry (see :mod:`pipeline.tables`); ``-`` reads it from
standard input. Results go to ``OUT/positions.csv`` (name,kind,x,y,z) and
``OUT/geometry.json``, written atomically; ``--json`` prints the summary as JSON.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..recording import json_text
from ..solving import solve
from . import add_receiver_dim_option, add_seed_option, out_path


def add_json_option(p: argparse.ArgumentParser) -> None:
    """``--json``: the summary as JSON on stdout (progress and warnings stay on stderr)."""
    p.add_argument(
        "--json",
        action="store_true",
        help="print the summary as JSON on stdout (nothing else; warnings go to stderr)",
    )


#: ``--receiver-delays`` values and what :func:`soundgeom.solvers.calibrate` takes.
RECEIVER_DELAYS = {"auto": "auto", "on": True, "off": False}


def add_receiver_delays_option(p: argparse.ArgumentParser, default: str = "auto") -> None:
    """``--receiver-delays auto|on|off``: a constant delay per receiver (``process``, ``solve``)."""
    p.add_argument(
        "--receiver-delays",
        choices=tuple(RECEIVER_DELAYS),
        default=None,
        help="a constant delay per receiver (a channel's latency), metres: auto = fitted and "
        "kept when the information criterion says they pay and the data determine them, "
        f"on = always, off = never (default {default})",
    )


def receiver_delays_arg(
    value: str | None, default: bool | str | None = "auto"
) -> bool | str | None:
    """The ``--receiver-delays`` value as ``calibrate`` takes it (``default``: not given)."""
    return default if value is None else RECEIVER_DELAYS[value]


def print_summary(summary: dict, as_json: bool, text: list[str] | None = None) -> None:
    """The summary on stdout: JSON (``--json``), else the ``text`` lines."""
    if as_json:
        print(json_text(summary))
    elif text:
        print("\n".join(text))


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
    add_receiver_dim_option(toa)
    toa.add_argument(
        "--transpose", action="store_true", help="the CSV has one row per sender instead"
    )
    toa.add_argument(
        "--latency",
        action="store_true",
        help="estimate one delay common to every entry (a sound card's latency), metres",
    )
    add_receiver_delays_option(toa)
    add_seed_option(toa)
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
    add_receiver_dim_option(tdoa)
    tdoa.add_argument("--sigma", type=float, default=None, help="noise std (m), optional")
    tdoa.add_argument(
        "--speed-of-sound",
        type=float,
        default=343.0,
        metavar="M_PER_S",
        help="the speed of sound the matrix was made with (detection.json; default 343): "
        "emission times in seconds = offsets / c",
    )
    tdoa.add_argument(
        "--transpose", action="store_true", help="the CSV has one row per sender instead"
    )
    add_receiver_delays_option(tdoa)
    add_seed_option(tdoa)
    tdoa.add_argument("--out", type=out_path, default=Path("soundgeom-out"), help="output folder")
    add_json_option(tdoa)
    tdoa.set_defaults(func=run_tdoa, parser=tdoa)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def run_toa(args: argparse.Namespace) -> int:
    res = solve(args.matrix, "toa", receiver_dim=args.receiver_dim, transpose=args.transpose,
                out=args.out, seed=args.seed, latency=args.latency,
                receiver_delays=receiver_delays_arg(args.receiver_delays))  # fmt: skip
    print_summary(res.summary_dict(), args.json, res.summary().splitlines())
    return 0


def run_tdoa(args: argparse.Namespace) -> int:
    res = solve(
        args.matrix,
        "tdoa",
        dim=args.dim,
        receiver_dim=args.receiver_dim,
        sigma=args.sigma,
        transpose=args.transpose,
        speed_of_sound=args.speed_of_sound,
        out=args.out,
        seed=args.seed,
        receiver_delays=receiver_delays_arg(args.receiver_delays),
    )
    print_summary(res.summary_dict(), args.json, res.summary().splitlines())
    return 0
