"""Plots of a bundle adjustment: residuals and uncertainty ellipses.

Figures are built without pyplot (see :mod:`soundgeom.pipeline.plots`): each function
returns its :class:`matplotlib.figure.Figure` and writes it when given a path.

- :func:`plot_residuals` — residual histogram (inliers / outliers) and the per-entry
  residual map (rows = receivers, columns = senders).
- :func:`plot_uncertainty` — top view (x, y) of receivers and senders with their 1-sigma
  ellipses (the x-y marginal of each node's covariance), optionally magnified.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from soundgeom.solvers import Geometry, InputError
from soundgeom.solvers.refine import ellipsoids

from .plots import MIC_COLOR, SOURCE_COLOR, new_figure, quiet_glyphs, save

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_residuals", "plot_uncertainty"]


@quiet_glyphs()
def plot_residuals(
    geometry: Geometry, path: str | Path | None = None, *, title: str = ""
) -> Figure:
    """Residual histogram and per-entry residual map of a refined geometry.

    Parameters
    ----------
    geometry : Geometry
        With ``residuals`` (m, n) in metres (NaN = missing) and optionally ``inliers``.
    path : str or Path, optional
        Output image (PNG), written as is (callers stage it atomically).
    title : str
        Figure title.

    Returns
    -------
    Figure
    """
    if geometry.residuals is None:
        raise InputError("the geometry has no residuals: refine it first")
    res = np.asarray(geometry.residuals, dtype=float) * 1e3  # mm
    obs = np.isfinite(res)
    inl = geometry.inliers if geometry.inliers is not None else obs
    inl = np.asarray(inl, dtype=bool) & obs
    out = obs & ~inl
    import matplotlib

    fig = new_figure(figsize=(11, 4.2))
    ax1, ax2 = fig.subplots(1, 2)
    vals = res[inl]
    if vals.size:
        ax1.hist(vals, bins=max(10, min(60, vals.size // 3)), color="tab:blue", label="inliers")
    if out.any():
        ax1.hist(
            np.clip(res[out], vals.min() if vals.size else None, vals.max() if vals.size else None),
            bins=20,
            color="tab:red",
            alpha=0.7,
            label=f"outliers ({int(out.sum())}, clipped)",
        )
    rms = float(np.sqrt(np.mean(vals**2))) if vals.size else float("nan")
    ax1.set_xlabel("residual (mm)")
    ax1.set_ylabel("entries")
    ax1.set_title(f"{int(inl.sum())} inliers, RMS {rms:.3g} mm")
    ax1.legend(fontsize=8)
    lim = float(np.nanmax(np.abs(vals))) if vals.size else 1.0
    shown = np.ma.masked_invalid(np.where(out, np.nan, res))
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.45")
    im = ax2.imshow(shown, cmap=cmap, vmin=-lim, vmax=lim, aspect="auto", interpolation="nearest")
    oi, oj = np.nonzero(out)
    if oi.size:
        ax2.scatter(oj, oi, marker="x", color="k", s=18, label="outlier")
        ax2.legend(fontsize=8, loc="upper right")
    from matplotlib.ticker import MaxNLocator

    ax2.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax2.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax2.set_xlabel("sender")
    ax2.set_ylabel("receiver")
    ax2.set_title("residual per entry (grey: missing)")
    fig.colorbar(im, ax=ax2, label="mm")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save(fig, path)
    return fig


def _ellipse_xy(cov: np.ndarray, k: float, n: int = 60) -> np.ndarray:
    """Points of the k-sigma ellipse of the x-y marginal of a (d, d) covariance."""
    radii, axes = ellipsoids(cov[None, :2, :2])
    t = np.linspace(0, 2 * np.pi, n)
    circ = np.stack([np.cos(t), np.sin(t)])  # (2, n)
    return (axes[0] @ (k * radii[0][:, None] * circ)).T


@quiet_glyphs()
def plot_uncertainty(
    geometry: Geometry,
    path: str | Path | None = None,
    *,
    reference: Geometry | None = None,
    magnify: float | None = None,
    title: str = "",
    ax: Axes | None = None,
) -> Figure:
    """Top view of the geometry with 1-sigma uncertainty ellipses.

    Parameters
    ----------
    geometry : Geometry
        With ``receiver_cov`` / ``sender_cov`` (m^2); positions in metres.
    path : str or Path, optional
        Output image (PNG).
    reference : Geometry, optional
        Reference positions (same frame) drawn for comparison.
    magnify : float, optional
        Ellipse magnification; default: so that the largest ellipse is ~5 % of the scene.
    title : str
        Figure title.
    ax : Axes, optional
        Draw into this (2-D) axes instead of a new figure.

    Returns
    -------
    Figure
        ``ax.figure`` when ``ax`` is given.
    """
    if geometry.receiver_cov is None or geometry.sender_cov is None:
        raise InputError("the geometry has no covariances: refine it first")
    if geometry.dim < 2:
        raise InputError("a top view needs at least 2-D coordinates")
    covs = np.concatenate([geometry.receiver_cov, geometry.sender_cov])
    covs = covs[np.isfinite(covs).all(axis=(1, 2))]
    big = float(np.sqrt(np.max(np.linalg.eigvalsh(covs[:, :2, :2])))) if len(covs) else 0.0
    pts = geometry.points[np.isfinite(geometry.points).all(axis=1)]
    extent = float(np.ptp(pts[:, :2], axis=0).max()) if len(pts) else 1.0
    extent = extent or 1.0
    if magnify is None:
        magnify = 0.05 * extent / big if big > 0 else 1.0
    if ax is None:
        fig = new_figure(figsize=(7, 6))
        ax = fig.add_subplot(1, 1, 1)
        own = True
    else:
        fig, own = ax.figure, False
    if reference is not None:
        ax.scatter(*reference.receivers[:, :2].T, marker="+", color="0.5", s=50, label="reference")
        ax.scatter(*reference.senders[:, :2].T, marker="+", color="0.5", s=50)
    for pts, cov, color, lab in (
        (geometry.receivers, geometry.receiver_cov, MIC_COLOR, "receivers"),
        (geometry.senders, geometry.sender_cov, SOURCE_COLOR, "senders"),
    ):
        ok = np.isfinite(pts).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
        ax.scatter(*pts[ok, :2].T, s=12, color=color, label=lab)
        for p, c in zip(pts[ok], cov[ok]):
            e = _ellipse_xy(c, magnify) + p[:2]
            ax.plot(*e.T, color=color, lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "top view")
    ax.text(
        0.01,
        0.01,
        f"1-σ ellipses magnified ×{magnify:.3g} (largest 1-σ axis {big * 1e3:.3g} mm)",
        transform=ax.transAxes,
        fontsize=8,
    )
    ax.legend(fontsize=8, loc="upper right")
    if own:
        fig.tight_layout()
    save(fig, path)
    return fig
