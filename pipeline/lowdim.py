"""Microphones on a line and scenes in a plane: what ``process`` reports and compares.

A collinear array in 3-D determines each source only up to a rotation about the array's
axis: the solver (:func:`soundgeom.solvers.calibrate`, model ``toa-receivers-collinear``)
returns the microphones on the x axis and every source at its distance from the axis in the
x-y plane (y >= 0). The reference is compared in the same terms — microphones by their
position along their own best-fit line (and their small distance from it), sources by
their position along that line and their distance from it — with :func:`axial_frame` —
and aligned only by what the data leave free (:func:`compare_axial`: a shift along the
axis and its reversal; a rigid alignment in 3-D would also tilt the line and move it off
the axis, trading microphone error for the speakers' error).

A planar scene (every node in one plane: session key ``dim = 2``, or model
``*-planar-scene`` chosen by the information criterion) is solved in 2-D; results have
z = 0 and are compared with the reference in 3-D (a rigid alignment of the plane).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["axial_frame", "compare_axial", "scene_dim"]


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


def compare_axial(estimate, ref_receivers: np.ndarray, ref_senders: np.ndarray, **kw):
    """Compare a collinear-array estimate with a reference in the axial frame.

    Both are expressed by :func:`axial_frame` (``[t, rho, 0]``) and aligned by the gauge of
    the collinear model only: ``t -> +-t + b``, ``rho`` unchanged. The restriction is
    obtained from :func:`soundgeom.solvers.align.compare` itself, on both point sets
    completed by every sender's mirror image ``[t, -rho, 0]``: sets symmetric under
    ``rho -> -rho`` have a symmetric best rigid alignment, which keeps the axis in place.

    Parameters
    ----------
    estimate : Geometry
        The fit (receivers on a line), shapes (m, 3) and (n, 3).
    ref_receivers, ref_senders : ndarray, shapes (m, 3) and (n, 3)
        Reference positions, metres (NaN rows: unknown), in any frame.
    **kw
        Passed on to :func:`soundgeom.solvers.align.compare` (``robust``, thresholds).

    Returns
    -------
    Comparison
        As from :func:`soundgeom.solvers.align.compare` for the m receivers and n senders,
        ``estimate`` and ``reference`` in the reference's axial frame.
    """
    from soundgeom.solvers import Geometry
    from soundgeom.solvers.align import compare

    n = estimate.n
    e_ax = estimate.copy()  # the fit's own axial frame: receivers on x, senders at rho >= 0
    e_ax.receivers, e_ax.senders = axial_frame(estimate.receivers, estimate.senders)
    rr, rs = axial_frame(ref_receivers, ref_senders)
    flip = np.array([1.0, -1.0, 1.0])
    est = Geometry(e_ax.receivers, np.vstack([e_ax.senders, e_ax.senders * flip]))
    ref = Geometry(rr, np.vstack([rs, rs * flip]))
    c = compare(est, ref, reflection=True, mirror_senders=False, **kw)

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.nanmean(e**2))) if np.isfinite(e).any() else float("nan")

    used_r = np.isfinite(c.receiver_errors)
    used_s = np.isfinite(c.sender_errors[:n])
    if c.receiver_outliers is not None:
        used_r &= ~c.receiver_outliers
    so = None
    if c.sender_outliers is not None:
        so = c.sender_outliers[:n] | c.sender_outliers[n:]
        used_s &= ~so
    e_r = np.where(used_r, c.receiver_errors, np.nan)
    e_s = np.where(used_s, c.sender_errors[:n], np.nan)
    g_ref = c.reference.copy()
    g_ref.senders = g_ref.senders[:n]
    return dataclasses.replace(
        c,
        rmse=rms(np.r_[e_r, e_s]),
        receiver_rmse=rms(e_r),
        sender_rmse=rms(e_s),
        sender_errors=c.sender_errors[:n],
        sender_signs=np.ones(n),
        estimate=c.transform.apply_geometry(e_ax),
        reference=g_ref,
        sender_outliers=so,
        swapped=tuple(w for w in c.swapped if w[0] == "receiver" or max(w[1:]) < n),
    )
