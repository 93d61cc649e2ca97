"""Shared helpers for the benchmark scripts: timing, peak memory, and docs/benchmarks.md.

Every benchmark prints a Markdown table and replaces its own section of
``docs/benchmarks.md`` (between ``<!-- bench:NAME -->`` markers), so scripts can run in
any order without clobbering each other.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
HEADER = (
    "# Benchmarks\n\n"
    "Written by the scripts under `scripts/`; each section is replaced when its script runs.\n"
    "Machines here are shared and noisy: every table compares against a baseline measured in\n"
    "the same run.\n"
)


def best_time(
    fn: Callable[[], object],
    *,
    repeat: int = 5,
    number: int = 1,
    clock: Callable[[], float] = time.perf_counter,
) -> float:
    """Best-of-``repeat`` time of ``number`` calls of ``fn``, seconds per call: wall time,
    or this process's CPU time with ``clock=time.process_time``."""
    best = float("inf")
    for _ in range(repeat):
        t0 = clock()
        for _ in range(number):
            fn()
        best = min(best, (clock() - t0) / number)
    return best


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table (the one formatter of :mod:`pipeline.tables`)."""
    from soundgeom.pipeline.tables import markdown_table

    return markdown_table(list(headers), [list(r) for r in rows])


def machine() -> str:
    """One line describing where the numbers were measured."""
    return (
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}"
    )


def write_section(name: str, body: str) -> None:
    """Replace (or append) the ``name`` section of docs/benchmarks.md, atomically."""
    DOC.parent.mkdir(parents=True, exist_ok=True)
    text = DOC.read_text() if DOC.exists() else HEADER
    start, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    block = f"{start}\n{body.strip()}\n{end}"
    if start in text and end in text:
        pre, rest = text.split(start, 1)
        _, post = rest.split(end, 1)
        text = pre + block + post
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    fd, tmp = tempfile.mkstemp(dir=DOC.parent, prefix=".benchmarks-")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, DOC)
