"""Atomic output: write into a temporary sibling, then rename into place."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a reader sees the old or the new file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def staged_dir(out: Path, *, owned: tuple[str, ...] = ()) -> Iterator[Path]:
    """Yield a temporary folder next to ``out``; on success its files move into ``out``.

    Nothing is left in ``out`` when the body raises: a run either writes all its outputs or
    none. Existing files in ``out`` with other names are kept, except the names in
    ``owned`` (the outputs a command may write), which are removed first so that no stale
    result of an earlier run stays beside the new one.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output folder {out} exists and is not a folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        yield tmp
        out.mkdir(parents=True, exist_ok=True)
        for name in owned:
            stale = out / name
            if stale.is_file() and not (tmp / name).exists():
                stale.unlink()
        for item in sorted(tmp.rglob("*")):
            rel = item.relative_to(tmp)
            dest = out / rel
            if item.is_dir():
                dest.mkdir(parents=True, exist_ok=True)
            else:
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(item, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
