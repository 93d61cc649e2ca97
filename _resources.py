"""The bundled data (``fixtures/`` inside the package), read through :mod:`importlib.resources`.

Every module that reads bundled data goes through :func:`fixture`, so the same code works
from the repository, an editable install and an installed wheel.

>>> from soundgeom._resources import fixture
>>> fixture("demo", "session.toml").is_file()
True
>>> sorted(p.name for p in fixture("table-experiment").glob("*.npz"))
['experiment1.npz', 'experiment2.npz']
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from importlib.resources import as_file, files
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # importlib.resources.abc from Python 3.11 on
    from importlib.abc import Traversable

__all__ = ["fixture"]

_extracted: Path | None = None


def fixture(*parts: str) -> Path:
    """Path of the bundled file or folder ``fixtures/<parts...>``.

    Parameters
    ----------
    *parts : str
        Path components below ``fixtures/``, e.g. ``("tdoa-chirps", "data1.npz")``.

    Returns
    -------
    Path
        A file-system path (which may not exist: callers check and report). When the
        package is imported from an archive (zip) rather than a folder, the whole
        ``fixtures/`` tree is extracted once to a temporary folder, removed at exit.
    """
    root = files("soundgeom") / "fixtures"
    if isinstance(root, Path):
        return root.joinpath(*parts)
    return _extract(root).joinpath(*parts)


def _extract(root: Traversable) -> Path:
    """Copy the bundled tree to a temporary folder (package imported from an archive)."""
    global _extracted
    if _extracted is None:
        tmp = Path(tempfile.mkdtemp(prefix="soundgeom-fixtures-"))
        atexit.register(shutil.rmtree, tmp, ignore_errors=True)
        _copy(root, tmp)
        _extracted = tmp
    return _extracted


def _copy(src: Traversable, dst: Path) -> None:
    for child in src.iterdir():
        if child.is_dir():
            (dst / child.name).mkdir()
            _copy(child, dst / child.name)
        else:
            with as_file(child) as p:
                shutil.copyfile(p, dst / child.name)
