"""soundgeom solvers: TOA / TDOA matrices in metres -> geometry.

The solvers know nothing of audio: they take distance (TOA) or range-difference (TDOA)
matrices in metres, NaN where missing, and return :class:`Geometry`.
:func:`calibrate` is the one entry: it chooses the sub-model (3-D, coplanar or collinear
receivers, coplanar senders) by evidence and calls :mod:`.toa` or :mod:`.tdoa`.
"""

from . import align, synthetic
from .calibrate import calibrate
from .errors import DegenerateError, InputError, SolveError
from .geometry import Geometry

__all__ = [
    "DegenerateError",
    "Geometry",
    "InputError",
    "SolveError",
    "align",
    "calibrate",
    "synthetic",
]
