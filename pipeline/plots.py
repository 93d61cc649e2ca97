"""Figures a person would rather look at: geometry against a reference, detection timelines.

Every function builds a :class:`matplotlib.figure.Figure` directly (no pyplot, no backend
switch: the caller's matplotlib state is left alone), returns it, and writes it to ``path``
when one is given. ``ax=`` draws into an existing axes instead of a new figure.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from soundgeom.solvers import Geometry

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "MIC_COLOR",
    "REF_COLOR",
    "SOURCE_COLOR",
    "new_figure",
    "plot_geometry",
    "plot_timeline",
    "quiet_glyphs",
]

#: Marker colours shared by the figures, the report and the interactive 3-D view.
MIC_COLOR = "#d62728"
SOURCE_COLOR = "#1f77b4"
REF_COLOR = "#222222"
#: Thickness (smallest / largest principal spread) below which points count as planar.
PLANAR_TOL = 0.02


@contextlib.contextmanager
def quiet_glyphs() -> Iterator[None]:
    """Silence matplotlib's "Glyph ... missing from font(s)" while laying out or drawing.

    A label with a name in a script the default font lacks (a CJK folder name) is drawn
    with boxes for those characters; that is no reason for a warning on the terminal.
    Also a decorator.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"Glyph \d+ .*missing from font", UserWarning)
        yield


def new_figure(**kw: Any) -> Figure:
    """A figure not registered with pyplot (nothing global changes; garbage-collected)."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def save(fig: Figure, path: str | Path | None, dpi: int = 110) -> None:
    """Write ``fig`` to ``path`` (format from the suffix) when ``path`` is given."""
    if path is not None:
        with quiet_glyphs():
            fig.savefig(path, dpi=dpi)


def _pad3(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape[1] >= 3:
        return x[:, :3]
    return np.pad(x, ((0, 0), (0, 3 - x.shape[1])))


def is_planar(points: np.ndarray, tol: float = PLANAR_TOL) -> bool:
    """Whether the finite rows of ``points`` (k, d) lie close to a plane."""
    P = np.asarray(points, dtype=float)
    P = P[np.isfinite(P).all(axis=1)]
    if len(P) < 4:
        return True
    sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    return bool(sv[0] == 0 or sv[-1] < tol * sv[0])


def equal_aspect_3d(ax: Axes, points: np.ndarray) -> None:
    """Limits and box aspect of a 3-D axes so that one metre is as long on every axis.

    A flat scene stays flat (3.5 x 3 x 1.1 m is drawn as a slab, not a cube); an axis with
    no extent gets 5 % of the largest so the box does not collapse.
    """
    P = np.asarray(points, dtype=float)
    P = P[np.isfinite(P).all(axis=1)]
    if not len(P):
        return
    lo, hi = P.min(axis=0), P.max(axis=0)
    span = hi - lo
    big = float(span.max()) or 1.0
    span = np.maximum(span, 0.05 * big)
    pad = 0.05 * big
    mid = 0.5 * (lo + hi)
    lims = [(mid[k] - span[k] / 2 - pad, mid[k] + span[k] / 2 + pad) for k in range(3)]
    ax.set_xlim(*lims[0])
    ax.set_ylim(*lims[1])
    ax.set_zlim(*lims[2])
    ax.set_box_aspect([b - a for a, b in lims])


def _names(names: list[str] | None, k: int, prefix: str) -> list[str]:
    return list(names) if names else [f"{prefix}{i + 1}" for i in range(k)]


def _draw(
    ax: Axes,
    dims: int,
    R: np.ndarray,
    S: np.ndarray,
    refs: list[tuple[np.ndarray | None, np.ndarray]],
    rnames: list[str],
    snames: list[str],
    sender_label: str,
) -> None:
    """Markers, reference, error lines and labels of one view (dims 3 or 2)."""
    ok_r, ok_s = np.isfinite(R).all(axis=1), np.isfinite(S).all(axis=1)
    ax.scatter(*R[ok_r, :dims].T, marker="^", s=44, color=MIC_COLOR, label="microphones")
    ax.scatter(*S[ok_s, :dims].T, marker="o", s=22, color=SOURCE_COLOR, label=sender_label)
    for k, (ref, est) in enumerate(refs):
        if ref is None:
            continue
        ref = _pad3(np.asarray(ref, dtype=float))
        ok = np.isfinite(ref).all(axis=1)
        ax.scatter(*ref[ok, :dims].T, marker="^" if k == 0 else "o", s=80 if k == 0 else 40,
                   facecolors="none", edgecolors=REF_COLOR, linewidths=0.8,
                   label="reference" if k == 0 else None)  # fmt: skip
        ok &= np.isfinite(est).all(axis=1)
        for a, b in zip(est[ok], ref[ok]):
            ax.plot(*np.stack([a, b])[:, :dims].T, color="gray", lw=0.7)
    small = 6 if len(snames) > 12 else 7
    for pts, names, ok, fs, color in (
        (R, rnames, ok_r, 7, MIC_COLOR),
        (S, snames, ok_s, small, SOURCE_COLOR),
    ):
        for i in np.flatnonzero(ok):
            if dims == 3:
                ax.text(*pts[i, :3], " " + names[i], fontsize=fs, color=color)
            else:
                ax.annotate(names[i], pts[i, :2], fontsize=fs, color=color, xytext=(3, 3),
                            textcoords="offset points")  # fmt: skip


@quiet_glyphs()
def plot_geometry(
    g: Geometry,
    path: str | Path | None = None,
    *,
    reference_receivers: np.ndarray | None = None,
    reference_senders: np.ndarray | None = None,
    title: str = "",
    sender_label: str = "sources",
    top_view: bool | None = None,
    view: str | None = None,
    ax: Axes | None = None,
) -> Figure:
    """3-D view (equal aspect, nodes labelled) and, for a planar array, a top view.

    Parameters
    ----------
    g : Geometry
        Estimated positions (metres), in the reference frame when a reference is given.
        NaN (undetermined) nodes are left out.
    path : str or Path, optional
        Image to write (PNG, SVG, PDF, ... from the suffix).
    reference_receivers : ndarray, shape (m, 3), optional
        Reference microphone positions, same order as ``g.receivers`` (NaN rows skipped);
        drawn hollow, with a grey line from each estimate to its reference.
    reference_senders : ndarray, shape (n, 3), optional
        Reference source positions, same order as ``g.senders``.
    title : str
        Figure title.
    sender_label : str
        Legend name of the senders ("speakers", "claps", ...).
    top_view : bool, optional
        Add the x-y view beside the 3-D one. Default: when the microphones are coplanar
        (the view a planar array is read in).
    view : {"top", "axial"}, optional
        One 2-D view only: ``"top"`` for a planar scene (every node at z = 0),
        ``"axial"`` for microphones on a line with sources known up to a rotation about
        it (x: position along the axis, y: distance from it; ``g`` and the references in
        that frame, see :func:`soundgeom.pipeline.lowdim.axial_frame`).
    ax : Axes, optional
        Draw only one view into this axes: the 3-D view when it is a 3-D axes
        (``projection="3d"``), else the top view.

    Returns
    -------
    Figure
        ``ax.figure`` when ``ax`` is given.
    """
    R, S = _pad3(g.receivers), _pad3(g.senders)
    refs = [(reference_receivers, R), (reference_senders, S)]
    rnames = _names(g.receiver_names, g.m, "mic")
    snames = _names(g.sender_names, g.n, "src")
    pts = [R, S] + [_pad3(np.asarray(r, dtype=float)) for r, _ in refs if r is not None]
    allp = np.vstack(pts)
    if ax is not None:
        fig = ax.figure
        axes = [(ax, 3 if getattr(ax, "name", "") == "3d" else 2)]
    elif view in ("top", "axial"):
        fig = new_figure(figsize=(8, 6))
        axes = [(fig.add_subplot(1, 1, 1), 2)]
    else:
        if top_view is None:
            top_view = is_planar(R)
        fig = new_figure(figsize=(12, 5.5) if top_view else (8, 6.5))
        import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3-D projection)

        axes = [(fig.add_subplot(1, 2 if top_view else 1, 1, projection="3d"), 3)]
        if top_view:
            axes.append((fig.add_subplot(1, 2, 2), 2))
    for a, dims in axes:
        _draw(a, dims, R, S, refs, rnames, snames, sender_label)
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
        if dims == 3:
            a.set_zlabel("z (m)")
            equal_aspect_3d(a, allp)
            a.set_title("3-D view (equal scale on every axis)")
        else:
            a.set_aspect("equal", adjustable="datalim")
            a.grid(True, alpha=0.3)
            a.set_title("top view")
            if view == "axial":
                a.set_xlabel("position along the microphone axis (m)")
                a.set_ylabel("distance from the axis (m)")
                a.set_title("along and from the axis (the rotation about it is undetermined)")
        a.legend(fontsize=8, loc="best")
    if ax is None:
        if title:
            fig.suptitle(title)
        fig.tight_layout()
    save(fig, path)
    return fig


@quiet_glyphs()
def plot_timeline(
    audio: np.ndarray,
    fs: float,
    arrivals: np.ndarray,
    path: str | Path | None = None,
    *,
    channel_names: list[str] | None = None,
    emissions: np.ndarray | None = None,
    max_points: int = 4000,
) -> Figure:
    """Per-channel waveform envelope with the detected arrivals (flanks) marked.

    Parameters
    ----------
    audio : ndarray, shape (m, samples)
        The microphone channels (or an envelope of them).
    fs : float
        Sample rate of ``audio``, Hz.
    arrivals : ndarray, shape (m, n)
        Arrival times in seconds (NaN where missing).
    path : str or Path, optional
        Image to write.
    channel_names : list of str, optional
    emissions : ndarray, shape (n,), optional
        Emission times in seconds (drawn as dashed lines).
    max_points : int
        Envelope resolution (the envelope is the max of |x| over blocks).

    Returns
    -------
    Figure
    """
    m, N = audio.shape
    hop = max(1, N // max_points)
    k = N // hop
    env = np.abs(audio[:, : k * hop]).reshape(m, k, hop).max(axis=2)
    t = (np.arange(k) + 0.5) * hop / fs
    fig = new_figure(figsize=(12, 0.9 * m + 1.2))
    axes = fig.subplots(m, 1, sharex=True, squeeze=False)
    for i in range(m):
        ax = axes[i, 0]
        scale = env[i].max() or 1.0
        ax.fill_between(t, 0, env[i] / scale, color="0.6", lw=0)
        a = arrivals[i][np.isfinite(arrivals[i])]
        ax.vlines(a, 0, 1, color=MIC_COLOR, lw=0.8)
        if emissions is not None:
            ax.vlines(emissions[np.isfinite(emissions)], 0, 1, color=SOURCE_COLOR, lw=0.6,
                      ls="--")  # fmt: skip
        ax.set_ylim(0, 1.05)
        ax.set_yticks([])
        name = channel_names[i] if channel_names else f"mic{i + 1}"
        ax.set_ylabel(name, rotation=0, ha="right", va="center", fontsize=8)
        miss = int(np.isnan(arrivals[i]).sum())
        ax.text(1.0, 0.5, f" {len(a)} det." + (f", {miss} missing" if miss else ""),
                transform=ax.transAxes, fontsize=7, va="center")  # fmt: skip
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].set_title("envelope per channel, detected arrivals in red")
    fig.tight_layout()
    save(fig, path, dpi=100)
    return fig
