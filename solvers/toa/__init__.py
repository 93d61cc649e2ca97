"""TOA calibration: distance matrices (metres, rows = receivers) -> Geometry.

- :func:`solve_lower_dim` / :func:`solve_lower_dim_batch` — receivers in a p-D affine
  subspace, senders in p+1 dimensions (Burgess, Kuang, Åström 2013), minimal and
  overdetermined.
- :func:`solve_factorization` — receivers and senders in the same dimension (linear
  10r/4s, companion-matrix 9r/5s in 3D; either role).
- :func:`calibrate` — robust TOA calibration (RANSAC over those solvers, extension,
  robust bundle adjustment) for any matrix with missing entries and outliers.
"""

from .calibrate import ToaModel, calibrate
from .factorization import solve_factorization
from .lower_dim import (
    LowerDimBatch,
    diagnose_lower_dim,
    min_receivers,
    solve_lower_dim,
    solve_lower_dim_batch,
)

__all__ = [
    "LowerDimBatch",
    "ToaModel",
    "calibrate",
    "diagnose_lower_dim",
    "min_receivers",
    "solve_factorization",
    "solve_lower_dim",
    "solve_lower_dim_batch",
]
