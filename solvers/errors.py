"""Exception types raised by the solvers: the package-wide hierarchy of :mod:`soundgeom.errors`."""

from __future__ import annotations

from soundgeom.errors import DegenerateError, InputError, SolveError, SoundgeomError

__all__ = ["DegenerateError", "InputError", "SolveError", "SoundgeomError"]
