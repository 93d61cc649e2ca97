"""TDOA self-calibration: offsets -> TOA -> Euclidean (Kuang and Åström, stratified).

- :func:`solve_offsets` — all real offset solutions of a complete TDOA matrix (linear
  9r/5s / 7r/4s, polynomial 7r/6s, 6r/8s / 5r/6s), chosen from (m, n, dim).
- :func:`solve_offsets_linear`, :func:`solve_offsets_pollefeys` (baseline 10r/5s),
  :func:`solve_offsets_poly`.
- :func:`solve_tdoa` — the full non-iterative pipeline for a complete matrix.
- :func:`solve_tdoa_planar` — receivers in a plane (microphones on a table).
- :func:`calibrate` — robust system for any m x n with missing entries and outliers.
"""

from .baseline_pollefeys import solve_offsets_pollefeys
from .calibrate import TdoaModel, calibrate
from .offsets import solve_offsets
from .offsets_linear import solve_offsets_linear
from .offsets_poly import solve_offsets_poly, solve_offsets_poly_batch
from .planar import solve_tdoa_planar
from .upgrade import positions_from_offsets, solve_tdoa

__all__ = [
    "TdoaModel",
    "calibrate",
    "positions_from_offsets",
    "solve_offsets",
    "solve_offsets_linear",
    "solve_offsets_pollefeys",
    "solve_offsets_poly",
    "solve_offsets_poly_batch",
    "solve_tdoa",
    "solve_tdoa_planar",
]
