"""``soundgeom batch FOLDER... --out OUT``: many recordings, each a task on Dask distributed.

Each recording folder (or every recording found below a FOLDER that is not one) is
processed as by ``soundgeom process`` into OUT/NAME/, on a local cluster of worker
processes or a running Dask scheduler; OUT/index.csv lists every folder with its status,
results and error. Folders whose outputs are complete and newer than their inputs are
skipped (--force redoes them). Exit code 0 when every folder succeeded, 1 when some failed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from soundgeom.errors import InputError

from . import add_seed_option


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "batch",
        help="process many recording folders on a Dask cluster, with an index of the results",
        description=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument("folders", nargs="+", type=Path, metavar="FOLDER",
                   help="recording folders, or folders to search for recordings")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="output folder")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, default=None, metavar="N",
        help="worker processes of the local cluster (default: one per core)",
    )  # fmt: skip
    where.add_argument(
        "--scheduler", default=None, metavar="ADDRESS",
        help="a running Dask scheduler, e.g. tcp://host:8786",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="also redo up-to-date folders")
    p.add_argument("--no-plots", action="store_true", help="skip figures and report.html")
    add_seed_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..batch import process_many
    from ..engine import cluster

    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    kw = {"force": args.force, "plots": not args.no_plots, "seed": args.seed}
    if args.scheduler is not None:
        with cluster(scheduler=args.scheduler) as client:
            rows = process_many(args.folders, args.out, client=client, **kw)
    else:
        rows = process_many(args.folders, args.out, workers=args.workers, **kw)
    count = {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped", "failed")}
    print(
        f"soundgeom batch: {len(rows)} recordings, {count['ok']} processed, "
        f"{count['skipped']} up to date, {count['failed']} failed"
    )
    for r in rows:
        if r["status"] == "failed":
            print(f"  failed: {r['folder']}: {r['error']}", file=sys.stderr)
    print(f"  index: {args.out / 'index.csv'}")
    return 1 if count["failed"] else 0
