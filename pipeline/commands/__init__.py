"""The ``soundgeom`` subcommands; shared argument types."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..atomic import OutputError, output_path


def out_path(text: str) -> Path:
    """``--out`` argument type: an empty path (an unset variable) is refused."""
    try:
        return output_path(text)
    except OutputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_receiver_dim_option(
    p: argparse.ArgumentParser, default: str = "chosen from the data"
) -> None:
    """``--receiver-dim {1,2,3}``: the one vocabulary of ``process`` and ``solve``."""
    p.add_argument(
        "--receiver-dim",
        type=int,
        choices=(1, 2, 3),
        default=None,
        metavar="P",
        help=f"1: microphones (receivers) on a line, 2: in a plane, 3: neither (default: "
        f"{default}); TDOA has no solver for 1",
    )


def add_seed_option(p: argparse.ArgumentParser) -> None:
    """``--seed``: the random seed of the robust estimator (RANSAC sampling)."""
    p.add_argument(
        "--seed", type=int, default=0, help="random seed of the robust estimator (default 0)"
    )
