"""``soundgeom detect FOLDER --out OUT``: only the measurement matrices.

Writes ``arrivals.csv`` (seconds), ``toa.csv`` or ``tdoa.csv`` (metres), ``confidence.csv``
and ``detection.json``, each matrix with the microphone names as its first column and the
speaker or event names as its header; fix entries by hand (an empty cell is missing) and
run ``soundgeom solve toa|tdoa`` on the matrix.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import out_path
from .solve import add_json_option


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
    add_json_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..process import detect
    from .solve import print_summary

    det = detect(
        args.folder, args.out, speed_of_sound=args.speed_of_sound, max_delay=args.max_delay
    )
    m, n = det.arrivals.shape
    miss = int(np.isnan(det.arrivals).sum())
    what = "speakers" if det.mode == "toa" else "events"
    written = [f"{det.mode}.csv", "arrivals.csv", "confidence.csv", "detection.json"]
    if args.json:
        summary = {
            "mode": det.mode,
            "microphones": det.receiver_names,
            what: det.sender_names,
            "missing entries": miss,
            "speed of sound (m/s)": det.c,
            "speed of sound from": det.settings.get("speed_of_sound_source"),
            "written": [str(args.out / f) for f in written],
        }
        print_summary(summary, True)
        return 0
    print(f"{det.mode.upper()}: {m} microphones x {n} {what}, {miss} missing entries")
    print(f"written to {args.out}/ ({', '.join(written[:3])})")
    return 0
