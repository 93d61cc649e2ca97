"""``soundgeom reproduce NAME``: re-run a paper experiment, print its table, save figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..experiments import load_all
from . import out_path


def register(sub: argparse._SubParsersAction) -> None:
    exps = load_all()
    lines = "\n".join(f"  {e.name:<22} {e.help}" for e in exps.values())
    p = sub.add_parser(
        "reproduce",
        help="reproduce a paper experiment (tables and figures)",
        description="Reproduce an experiment of the papers.\n\nexperiments:\n" + lines,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("name", choices=sorted(exps), metavar="NAME", help="experiment name")
    p.add_argument("--out", type=out_path, default=Path("soundgeom-out"), help="output folder")
    p.add_argument("--quick", action="store_true", help="reduced run (fewer trials)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    exp = load_all()[args.name]
    exp.run(args.out, quick=args.quick, seed=args.seed)
    return 0
