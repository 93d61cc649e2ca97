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


class Steps:
    """A bar over the named stages of a long command (terminal only, not with ``--quiet``).

    >>> s = Steps(["detect", "solve"], desc="process")
    >>> s.done("detect"); s.done("solve"); s.close()
    """

    def __init__(self, names: list[str], *, desc: str = "") -> None:
        self._bar = None
        if not QUIET and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=len(names), desc=desc, leave=False, dynamic_ncols=True)
            self._bar.set_postfix_str(names[0])
        self._names = names

    def done(self, name: str) -> None:
        """Mark stage ``name`` finished and show the next one."""
        if self._bar is not None:
            self._bar.update(1)
            i = self._names.index(name) + 1
            if i < len(self._names):
                self._bar.set_postfix_str(self._names[i])

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
