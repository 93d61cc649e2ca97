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
