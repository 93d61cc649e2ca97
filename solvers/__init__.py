"""soundgeom solvers: TOA / TDOA matrices in metres -> geometry.

The solvers know nothing of audio: they take distance (TOA) or range-difference (TDOA)
matrices in metres, NaN where missing, and return :class:`Geometry`.
"""

from . import align, synthetic
from .errors import DegenerateError, InputError, SolveError
from .geometry import Geometry

__all__ = ["DegenerateError", "Geometry", "InputError", "SolveError", "align", "synthetic"]
