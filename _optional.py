"""Optional components: import them, or say in one line what to install.

>>> from soundgeom._optional import require
>>> require("json", extra="synth").__name__
'json'
>>> require("no_such_module_xyz", extra="synth")  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
soundgeom.errors.MissingDependencyError: ... pip install 'soundgeom[synth]'
"""

from __future__ import annotations

import importlib
from types import ModuleType

from soundgeom.errors import MissingDependencyError

__all__ = ["require"]


def require(module: str, *, extra: str, purpose: str | None = None) -> ModuleType:
    """Import the optional ``module``, or raise :class:`MissingDependencyError` with a hint.

    Parameters
    ----------
    module : str
        Importable name, e.g. ``"pyroomacoustics"``.
    extra : str
        The ``soundgeom`` extra that installs it, e.g. ``"synth"``.
    purpose : str, optional
        What needs it, for the message (default: ``soundgeom[extra]``).

    Returns
    -------
    ModuleType
        The imported module.

    Raises
    ------
    MissingDependencyError
        When ``module`` itself (or its top-level package) cannot be imported; the message is
        one line ending in the pip command. An ImportError raised *inside* an installed
        module for another missing name is re-raised unchanged (a broken installation).
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        if exc.name not in (module, top):
            raise
        what = purpose or f"this part of soundgeom ({extra})"
        raise MissingDependencyError(
            f"{what} needs the optional package {top}, which is not installed: "
            f"pip install 'soundgeom[{extra}]'"
        ) from exc
