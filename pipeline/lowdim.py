"""Microphones on a line and scenes in a plane: what ``process`` reports and compares.

A collinear array in 3-D determines each source only up to a rotation about the array's
axis: the solver (:func:`soundgeom.solvers.calibrate`, model ``toa-receivers-collinear``)
returns the microphones on the x axis and every source at its distance from the axis in the
x-y plane (y >= 0). The reference is compared in the same terms — microphones by their
position along their own best-fit line (and their small distance from it), sources by
their position along that line and their distance from it — with :func:`axial_frame`.

A planar scene (every node in one plane: session key ``dim = 2``, or model
``*-planar-scene`` chosen by the information criterion) is solved in 2-D; results have
z = 0 and are compared with the reference in 3-D (a rigid alignment of the plane).
"""

from __future__ import annotations

import numpy as np

__all__ = ["axial_frame", "scene_dim"]


def scene_dim(g) -> int:
    """2 when every node of the fit lies in one plane (a 2-D scene), else 3."""
    return int(g.metadata.get("scene_dim", 3))


def axial_frame(receivers: np.ndarray, senders: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference positions in the coordinates a collinear array determines.

    Parameters
    ----------
    receivers : ndarray, shape (m, 3)
        Reference microphone positions, metres (NaN rows: unknown).
    senders : ndarray, shape (n, 3)
        Reference source positions, metres (NaN rows: unknown).

    Returns
    -------
    receivers, senders : ndarray, shapes (m, 3) and (n, 3)
        ``[t, rho, 0]``: position along the microphones' best-fit line (origin at their
        centroid) and distance from it, metres. Microphones exactly on the line have
        ``rho = 0``. Fewer than two known microphones: the inputs unchanged.
    """
    R = np.asarray(receivers, dtype=float)
    S = np.asarray(senders, dtype=float)
    ok = np.isfinite(R).all(axis=1)
    if ok.sum() < 2:
        return R.copy(), S.copy()
    c = R[ok].mean(axis=0)
    u = np.linalg.svd(R[ok] - c)[2][0]

    def ax(P: np.ndarray) -> np.ndarray:
        t = (P - c) @ u
        rho = np.linalg.norm((P - c) - t[:, None] * u, axis=1)
        return np.column_stack([t, rho, np.zeros(len(P))])

    return ax(R), ax(S)
