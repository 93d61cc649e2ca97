"""``soundgeom reproduce NAME``: re-run a paper experiment, print its table, save figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from soundgeom.errors import InputError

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
    mc = ", ".join(sorted(n for n, e in exps.items() if e.trials))
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, default=None, metavar="N",
        help=f"run the Monte-Carlo trials on a local cluster of N processes ({mc})",
    )  # fmt: skip
    where.add_argument(
        "--scheduler", default=None, metavar="ADDRESS",
        help="run the Monte-Carlo trials on a running Dask scheduler (tcp://host:8786)",
    )  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..engine import cluster

    exps = load_all()
    exp = exps[args.name]
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    if not exp.trials:
        if args.workers is not None or args.scheduler is not None:
            mc = ", ".join(sorted(n for n, e in exps.items() if e.trials))
            raise InputError(
                f"{args.name} has no Monte-Carlo trials to spread over workers "
                f"(--workers/--scheduler apply to {mc})"
            )
        exp.run(args.out, quick=args.quick, seed=args.seed)
        return 0
    warm = (exp.run.__module__,)  # the trials' module: the workers import it first
    with cluster(workers=args.workers, scheduler=args.scheduler, warm=warm) as client:
        exp.run(args.out, quick=args.quick, seed=args.seed, client=client)
    return 0
