"""``soundgeom process [FOLDER] [--out OUT]``: a recording folder in, geometry out."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from . import add_receiver_dim_option, add_seed_option, out_path
from .solve import add_json_option, add_receiver_delays_option, receiver_delays_arg


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "process",
        help="process a recording folder end to end (the bundled demo without FOLDER)",
        description=(
            "Detect arrivals, solve for microphone and source positions, refine, compare "
            "with reference.csv if present, and write tables, figures and report.html."
        ),
    )
    p.add_argument("folder", nargs="?", type=Path, help="recording folder (default: demo)")
    p.add_argument("--out", type=out_path, default=Path("soundgeom-out"), help="output folder")
    add_receiver_dim_option(p, "the session's hint, else chosen from the data")
    p.add_argument("--speed-of-sound", type=float, default=None, metavar="M_PER_S")
    p.add_argument(
        "--max-delay",
        type=float,
        default=None,
        metavar="S",
        help="largest inter-microphone delay for event association (seconds)",
    )
    add_receiver_delays_option(p, "receiver_delays of session.toml, else auto")
    add_seed_option(p)
    p.add_argument("--no-plots", action="store_true", help="skip figures and report.html")
    add_json_option(p)
    p.set_defaults(func=run)


def _command_line(args: argparse.Namespace) -> str:
    """The command as it took effect (for the report's provenance)."""
    parts = ["soundgeom", "process"]
    if args.folder is not None:
        parts.append(str(args.folder))
    parts += ["--out", str(args.out)]
    for opt, v in (("--receiver-dim", args.receiver_dim), ("--speed-of-sound", args.speed_of_sound),
                   ("--max-delay", args.max_delay),
                   ("--receiver-delays", args.receiver_delays)):  # fmt: skip
        if v is not None:
            parts += [opt, str(v)]
    if args.seed:
        parts += ["--seed", str(args.seed)]
    if args.no_plots:
        parts.append("--no-plots")
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    from ..process import DEMO, format_summary, process

    folder = args.folder if args.folder is not None else DEMO
    res = process(
        folder,
        args.out,
        receiver_dim=args.receiver_dim,
        speed_of_sound=args.speed_of_sound,
        max_delay=args.max_delay,
        plots=not args.no_plots,
        command=_command_line(args),
        seed=args.seed,
        receiver_delays=receiver_delays_arg(args.receiver_delays, default=None),
    )
    if args.json:
        from ..process import summary_json

        print(summary_json(res))
        return 0
    shown = "bundled demo recording (fixtures/demo)" if args.folder is None else folder
    print(f"soundgeom process {shown}")
    print(format_summary(res))
    print(
        f"  {'written to':<34} {args.out}/ (report.html, view3d.html, positions.csv, geometry.json)"
    )
    return 0
