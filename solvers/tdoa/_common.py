"""Helpers shared by the TDOA solvers (input checks and the column shift live in
:mod:`soundgeom.solvers._input`, shared with the TOA solvers; ``check_dim`` is re-exported
for the robust calibration)."""

from __future__ import annotations

from .._input import check_dim

__all__ = ["check_dim", "plane_word"]


def plane_word(k: int) -> str:
    """'coplanar' for a 3-D problem, 'collinear' for 2-D, ..."""
    return {1: "coincident", 2: "collinear", 3: "coplanar"}.get(k, f"in a {k - 1}-D subspace")
