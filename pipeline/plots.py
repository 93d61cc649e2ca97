"""Figures a person would rather look at: geometry against a reference, detection timelines.

All functions write a PNG and return nothing; matplotlib runs headless (Agg).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soundgeom.solvers import Geometry

__all__ = ["plot_geometry", "plot_timeline"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _pad3(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape[1] >= 3:
        return x[:, :3]
    return np.pad(x, ((0, 0), (0, 3 - x.shape[1])))


def plot_geometry(
    path: Path,
    g: Geometry,
    *,
    reference_receivers: np.ndarray | None = None,
    reference_senders: np.ndarray | None = None,
    title: str = "",
    sender_label: str = "sources",
) -> None:
    """3-D view and top view of a geometry, with the reference drawn where given.

    Parameters
    ----------
    path : Path
        PNG to write.
    g : Geometry
        Estimated positions (metres), in the reference frame when a reference is given.
    reference_receivers : ndarray, shape (m, 3), optional
        Reference microphone positions, same order as ``g.receivers`` (NaN rows skipped).
    reference_senders : ndarray, shape (n, 3), optional
        Reference source positions, same order as ``g.senders``.
    title : str
        Figure title.
    sender_label : str
        Legend name of the senders ("speakers", "claps", ...).
    """
    plt = _plt()
    R, S = _pad3(g.receivers), _pad3(g.senders)
    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    refs = [(reference_receivers, R), (reference_senders, S)]
    for ax, dims in ((ax3, 3), (ax2, 2)):
        ax.scatter(*R[:, :dims].T, marker="^", s=40, color="C3", label="microphones")
        ax.scatter(*S[:, :dims].T, marker="o", s=14, color="C0", label=sender_label)
        for k, (ref, est) in enumerate(refs):
            if ref is None:
                continue
            ref = _pad3(np.asarray(ref, dtype=float))
            ok = np.isfinite(ref).all(axis=1)
            ax.scatter(*ref[ok, :dims].T, marker="^" if k == 0 else "o", s=70 if k == 0 else 30,
                       facecolors="none", edgecolors="k", linewidths=0.8,
                       label="reference" if k == 0 else None)  # fmt: skip
            for a, b in zip(est[ok], ref[ok]):
                ax.plot(*np.stack([a, b])[:, :dims].T, color="gray", lw=0.6)
    for i, r in enumerate(g.receiver_names or [f"mic{i + 1}" for i in range(g.m)]):
        ax2.annotate(r, R[i, :2], fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.set_title("3-D view")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.grid(True, alpha=0.3)
    ax2.set_title("top view")
    ax2.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_timeline(
    path: Path,
    audio: np.ndarray,
    fs: float,
    arrivals: np.ndarray,
    *,
    channel_names: list[str] | None = None,
    emissions: np.ndarray | None = None,
    max_points: int = 4000,
) -> None:
    """Per-channel waveform envelope with the detected arrivals (flanks) marked.

    Parameters
    ----------
    path : Path
        PNG to write.
    audio : ndarray, shape (m, samples)
        The microphone channels.
    fs : float
        Sample rate, Hz.
    arrivals : ndarray, shape (m, n)
        Arrival times in seconds (NaN where missing).
    channel_names : list of str, optional
    emissions : ndarray, shape (n,), optional
        Emission times in seconds (drawn as dashed lines).
    max_points : int
        Envelope resolution (the envelope is the max of |x| over blocks).
    """
    plt = _plt()
    m, N = audio.shape
    hop = max(1, N // max_points)
    k = N // hop
    env = np.abs(audio[:, : k * hop]).reshape(m, k, hop).max(axis=2)
    t = (np.arange(k) + 0.5) * hop / fs
    fig, axes = plt.subplots(m, 1, figsize=(12, 0.9 * m + 1.2), sharex=True, squeeze=False)
    for i in range(m):
        ax = axes[i, 0]
        scale = env[i].max() or 1.0
        ax.fill_between(t, 0, env[i] / scale, color="0.6", lw=0)
        a = arrivals[i][np.isfinite(arrivals[i])]
        ax.vlines(a, 0, 1, color="C3", lw=0.8)
        if emissions is not None:
            ax.vlines(emissions[np.isfinite(emissions)], 0, 1, color="C0", lw=0.6, ls="--")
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
    fig.savefig(path, dpi=100)
    plt.close(fig)
