"""``soundgeom detect FOLDER --out OUT``: only the measurement matrices.

Writes ``arrivals.csv`` (seconds), ``toa.csv`` or ``tdoa.csv`` (metres), ``confidence.csv``
and ``detection.json``; fix entries by hand (an empty cell is missing) and run
``soundgeom solve toa|tdoa`` on the matrix.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import out_path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "detect",
        help="detect arrival times in a recording folder and write the matrices",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("folder", nargs="?", type=Path, help="recording folder (default: demo)")
    p.add_argument("--out", type=out_path, default=Path("soundgeom-out"), help="output folder")
    p.add_argument("--speed-of-sound", type=float, default=None, metavar="M_PER_S")
    p.add_argument("--max-delay", type=float, default=None, metavar="S",
                   help="largest inter-microphone delay (seconds)")  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..process import detect

    det = detect(
        args.folder, args.out, speed_of_sound=args.speed_of_sound, max_delay=args.max_delay
    )
    m, n = det.arrivals.shape
    miss = int(np.isnan(det.arrivals).sum())
    what = "speakers" if det.mode == "toa" else "events"
    print(f"{det.mode.upper()}: {m} microphones x {n} {what}, {miss} missing entries")
    print(f"written to {args.out}/ ({det.mode}.csv, arrivals.csv, confidence.csv)")
    return 0
