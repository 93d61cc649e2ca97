"""Progress bars on a terminal, silence otherwise."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

QUIET = False


def progress(it: Iterable[T], *, desc: str = "", total: int | None = None) -> Iterator[T]:
    """Wrap an iterable with a tqdm bar when stderr is a terminal and not ``--quiet``."""
    if QUIET or not sys.stderr.isatty():
        yield from it
        return
    from tqdm import tqdm

    yield from tqdm(it, desc=desc, total=total, leave=False, dynamic_ncols=True)
