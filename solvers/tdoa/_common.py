"""Input checks shared by the TDOA solvers."""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def check_dim(dim: int) -> int:
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
        raise InputError(f"dim must be an integer >= 1, got {dim!r}")
    return int(dim)


def check_complete(Z: np.ndarray, name: str = "Z") -> np.ndarray:
    """A complete, finite (m, n) matrix in metres."""
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 2:
        raise InputError(f"{name} must have shape (m, n), got an array of shape {Z.shape}")
    if np.isnan(Z).any():
        raise InputError(
            f"{name} has missing entries (NaN): this solver needs a complete matrix; "
            "use solvers.tdoa.calibrate for missing data"
        )
    if not np.isfinite(Z).all():
        raise InputError(f"{name} has infinite entries")
    return Z


def plane_word(k: int) -> str:
    """'coplanar' for a 3-D problem, 'collinear' for 2-D, ..."""
    return {1: "coincident", 2: "collinear", 3: "coplanar"}.get(k, f"in a {k - 1}-D subspace")
