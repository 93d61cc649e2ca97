"""The ambient path of ``soundgeom process``: continuous sound (talk, music) instead of onsets.

A TDOA recording whose sources are not claps or other short sounds — someone talking
while walking around, music played from a carried loudspeaker — gives the onset
detector little to work with. This path runs :func:`soundgeom.detectors.ambient_tdoa`
instead: windowed GCC-PHAT delays, tracked across frames and checked around channel
triplets, then a selection of frames spread over the source's path. Each selected frame
is a sender whose delays are relative to a reference microphone, so ``c * Z`` goes to
:func:`soundgeom.solvers.calibrate` (``model="tdoa"``) as any TDOA matrix does: each
frame's unknown offset absorbs the reference channel's range.

It is chosen by ``sources = "ambient"`` in ``session.toml``, or automatically
(``sources = "auto"``, the default) when the onset detector finds fewer than
:data:`MIN_ONSET_EVENTS` events heard on at least six microphones.

:func:`plot_path` draws the recovered source path beside the microphones and
:func:`plot_tracks` the delay tracks over time per microphone pair (``path.png`` and
``tracks.png`` in the output folder, embedded in ``report.html``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from soundgeom import detectors

from .plots import MIC_COLOR, REF_COLOR, new_figure, quiet_glyphs, save

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from soundgeom.solvers import Geometry

    from .recording import Recording

__all__ = [
    "AMBIENT_FRAMES",
    "DEFAULT_MAX_DELAY",
    "MIN_ONSET_EVENTS",
    "detect_ambient",
    "is_ambient",
    "path_errors",
    "plot_path",
    "plot_tracks",
    "too_few_onsets",
]

#: Fewest onset events (each heard on at least :data:`ONSET_MICS` microphones) for the
#: onset path to be kept when ``sources = "auto"``.
MIN_ONSET_EVENTS = 10
ONSET_MICS = 6
#: Frames selected for the solver (spread over the path by ``ambient_tdoa``).
AMBIENT_FRAMES = 300
#: Fewest microphones a frame needs (a TDOA sender has 4 unknowns: 6 leave 2 to spare).
MIN_CHANNELS = 6
#: Whether ``ambient_tdoa`` follows the pair delays across frames (its stage 2). Off: on
#: ``synth talker`` (8 microphones, 60 s, RT60 0.4 s, 20 dB; scripts/ambient_targets.py)
#: tracking now keeps 178 frames (pairs without a track keep their per-frame delays;
#: dropping them, as before, kept 48) at microphone RMS 0.27 cm, path median 0.67 cm,
#: against 197 frames, 0.26 cm, 0.58 cm without: the synthetic source moves in static
#: segments (0.12 s), so its delays step by up to ~4 samples, which the smooth tracks
#: average over. On continuous motion (scripts/bench_ambient.py) the tracks help.
TRACK = False
#: Consistency tolerance (samples) and lowest peak used, stricter than the detector's
#: defaults (1, 0.02): fewer frames, better ones. Measured (seed 0 unless said): talker
#: 60 s (8 mics, RT60 0.4 s, 20 dB) 0.29 cm microphone RMS against 0.43 cm; talker 10 s
#: 0.78 cm against no solution; talker 10 s seed 1 (RT60 0.25 s) 0.55 against 2.7 cm;
#: music 60 s (12 mics, RT60 0.5 s) 0.02 against 0.04 cm.
TOL = 0.5
MIN_PEAK = 0.05
#: Largest inter-microphone delay searched without a reference, seconds (6.9 m).
DEFAULT_MAX_DELAY = 0.02
#: Analysis frame and hop, seconds (``ambient_tdoa`` defaults).
FRAME_S = 0.04
HOP_S = 0.02
#: Pairs drawn in ``tracks.png``: every pair up to this many, else those with the reference.
MAX_PAIRS_DRAWN = 28


def too_few_onsets(arrivals: np.ndarray) -> bool:
    """Whether onset events are too few for the onset path (``sources = "auto"``).

    Parameters
    ----------
    arrivals : ndarray, shape (m, n)
        The onset detector's arrival times, seconds (NaN where missing).
    """
    a = np.asarray(arrivals, dtype=float)
    heard = np.isfinite(a).sum(axis=0) >= min(ONSET_MICS, a.shape[0])
    return int(heard.sum()) < MIN_ONSET_EVENTS


def is_ambient(settings: dict[str, Any]) -> bool:
    """Whether detector ``settings`` (``Detection.settings``) come from the ambient path."""
    return str(settings.get("method", "")).startswith("ambient")


def detect_ambient(
    rec: Recording,
    mics: list[int],
    max_delay: float | None,
    *,
    block: int = 1 << 16,
    stream: bool = False,
    onsets: int | None = None,
    audio: Iterable[np.ndarray] | None = None,
    fs: float | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Delays of the recording's continuous sound: (m, frames) seconds, confidence, settings.

    Parameters
    ----------
    rec : Recording
    mics : list of int
        Microphone channels; the first is the reference (its row is 0).
    max_delay : float or None
        Largest inter-microphone delay, seconds (:data:`DEFAULT_MAX_DELAY` when None).
    block : int
        Samples per block when ``stream`` (the recording is read block by block).
    stream : bool
        Read the recording in blocks instead of whole.
    onsets : int, optional
        How many onset events the onset detector found (recorded when the ambient path
        was chosen automatically).
    audio : iterable of ndarray (len(mics), samples), optional
        The microphones' audio in blocks at ``fs`` instead of the recording's (the
        devices on a common clock, :mod:`pipeline.devices_ambient`).
    fs : float, optional
        Sample rate of ``audio``, Hz (default ``rec.fs``): on devices the rate of the
        channels used (the first device used), which is not ``rec.fs`` when the first
        device's channels are left out and the devices' rates differ.

    Returns
    -------
    arrivals : ndarray, shape (m, n)
        Delay of each microphone relative to the first, seconds, per selected frame.
    confidence : ndarray, shape (m, n)
    settings : dict
        ``method``, ``frames`` (selected), ``frames_solved``, ``frames_total``, ``tracks``
        (tracked stretches of sound), ``frame_times_s`` (selected frames' centres),
        ``frame_s``, ``hop_s``, ``max_delay_s``, ``reason``, ``fs`` (the rate the frames
        were read at, Hz: their delays in samples are ``fs`` times the seconds); and
        ``_ambient`` (the full
        :class:`detectors.AmbientTDOA`, for the figures; not written to JSON).
    """
    md = DEFAULT_MAX_DELAY if max_delay is None else float(max_delay)
    if audio is None:
        audio = rec.blocks(mics, block) if stream else rec.audio[mics]
    rate = float(rec.fs if fs is None else fs)
    res = detectors.ambient_tdoa(
        audio, rate, max_delay=md, frame_s=FRAME_S, hop_s=HOP_S, n_frames=AMBIENT_FRAMES,
        min_channels=min(len(mics), MIN_CHANNELS), track=TRACK, tol=TOL, min_peak=MIN_PEAK,
    )  # fmt: skip
    reason = (
        "session.toml: sources = 'ambient'"
        if onsets is None
        else f"only {onsets} onset events (fewer than {MIN_ONSET_EVENTS}): continuous sound"
    )
    settings: dict[str, Any] = {
        "method": "ambient: windowed GCC-PHAT + delay tracks + triplet consistency",
        "reason": reason,
        "max_delay_s": md,
        "fs": rate,
        "frame_s": FRAME_S,
        "hop_s": HOP_S,
        "frames": res.n,
        "frames_solved": res.n_solved,
        "frames_total": int(res.frame_times.size),
        "tracks": res.n_tracks,
        "reference_channel": int(mics[res.reference]),
        "frame_times_s": [float(t) for t in res.times],
        "_ambient": res,
    }
    return res.Z, res.confidence, settings


def public(settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` without the in-memory entries (those starting with ``_``), for JSON."""
    return {k: v for k, v in settings.items() if not k.startswith("_")}


def path_errors(geometry: Geometry, times: np.ndarray, truth: dict[str, Any],
                reference: int = 0) -> np.ndarray:  # fmt: skip
    """Distance of each solved frame to the true source position at its time, metres.

    For synthetic recordings (``truth.json`` with a ``path``, :mod:`pipeline.synth.ambient`):
    a frame centred at ``t`` on the recording clock hears the segment emitted at about
    ``t - |s - r_ref| / c``; the truth is the segment whose centre time is nearest.

    Parameters
    ----------
    geometry : Geometry
        Solved senders (n, 3), metres, in the truth's frame (aligned to the reference).
    times : ndarray, shape (n,)
        The frames' centre times, seconds.
    truth : dict
        The parsed ``truth.json``.
    reference : int
        The reference microphone's row in ``truth["microphones"]``.

    Returns
    -------
    ndarray, shape (k,)
        One distance per frame with a position (NaN senders are left out).
    """
    c = float(truth["speed_of_sound"])
    P = np.asarray(truth["path"]["positions"], float)
    T = np.asarray(truth["path"]["times_s"], float)
    r0 = np.asarray(truth["microphones"][reference]["position"], float)
    t = np.asarray(times, float)
    k = np.argmin(np.abs(T[None] - t[:, None]), axis=1)
    for _ in range(2):
        emit = t - np.linalg.norm(P[k] - r0, axis=1) / c
        k = np.argmin(np.abs(T[None] - emit[:, None]), axis=1)
    S = np.asarray(geometry.senders, float)
    ok = np.isfinite(S).all(axis=1)
    return np.linalg.norm(S[ok] - P[k][ok], axis=1)


# ------------------------------------------------------------------------- figures
@quiet_glyphs()
def plot_path(
    g: Geometry,
    times: np.ndarray,
    path: str | Path | None = None,
    *,
    reference_path: np.ndarray | None = None,
    reference_receivers: np.ndarray | None = None,
    title: str | None = None,
) -> Figure:
    """The recovered source path (frames coloured by time) beside the microphones.

    Top view (x, y) and side view (x, z) of the solved frames (senders) and microphones
    (receivers), with the reference path and microphones (hollow, grey) when known.

    Parameters
    ----------
    g : Geometry
        Receivers (m, 3) and senders (n, 3), metres; NaN senders are skipped.
    times : ndarray, shape (n,)
        Each sender's frame time, seconds (the colour).
    path : str or Path, optional
        Image to write.
    reference_path : ndarray, shape (k, 3), optional
        Reference source positions (metres), drawn as a grey line in time order.
    reference_receivers : ndarray, shape (m, 3), optional
    title : str, optional

    Returns
    -------
    Figure
    """
    R, S = np.asarray(g.receivers, float), np.asarray(g.senders, float)
    t = np.asarray(times, float)
    ok = np.isfinite(S).all(axis=1)
    fig = new_figure(figsize=(11, 5))
    axes = fig.subplots(1, 2)
    for ax, (a, b, la, lb) in zip(axes, ((0, 1, "x", "y"), (0, 2, "x", "z")), strict=True):
        if reference_path is not None:
            P = np.asarray(reference_path, float)
            ax.plot(P[:, a], P[:, b], color=REF_COLOR, lw=0.6, alpha=0.5, label="reference path")
        if reference_receivers is not None:
            Q = np.asarray(reference_receivers, float)
            ax.scatter(Q[:, a], Q[:, b], s=60, facecolors="none", edgecolors=REF_COLOR,
                       label="reference mics")  # fmt: skip
        sc = ax.scatter(S[ok, a], S[ok, b], c=t[ok], s=9, cmap="viridis", label="frames")
        ax.scatter(R[:, a], R[:, b], s=40, color=MIC_COLOR, marker="^", label="microphones")
        for i, name in enumerate(g.receiver_names or []):
            if np.isfinite(R[i]).all():
                ax.annotate(name, (R[i, a], R[i, b]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")  # fmt: skip
        ax.set_xlabel(f"{la} (m)")
        ax.set_ylabel(f"{lb} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].set_title("top view")
    axes[1].set_title("side view")
    axes[0].legend(fontsize=7, loc="best")
    fig.colorbar(sc, ax=list(axes), label="frame time (s)", shrink=0.8)
    if title:
        fig.suptitle(title)
    save(fig, path)
    return fig


@quiet_glyphs()
def plot_tracks(
    res: detectors.AmbientTDOA,
    fs: float,
    path: str | Path | None = None,
    *,
    channel_names: list[str] | None = None,
    max_pairs: int = MAX_PAIRS_DRAWN,
) -> Figure:
    """Delay tracks over time per microphone pair (small multiples).

    Per pair: every frame's consistent delay (grey dots), the fitted smooth track (line)
    and the frames selected for the solver (red), in samples. Every pair is drawn when
    there are at most ``max_pairs``, else the pairs with the reference channel.

    Parameters
    ----------
    res : detectors.AmbientTDOA
    fs : float
        Sample rate, Hz (delays are drawn in samples).
    path : str or Path, optional
    channel_names : list of str, optional
        Names of the microphones in ``res``'s channel order.
    max_pairs : int

    Returns
    -------
    Figure
    """
    pairs = np.asarray(res.pairs, int)
    idx = np.arange(len(pairs))
    if len(pairs) > max_pairs:
        idx = np.flatnonzero((pairs == res.reference).any(axis=1))
    names = channel_names or [f"mic{i + 1}" for i in range(res.delays.shape[0])]
    cols = 4 if len(idx) > 6 else max(1, len(idx))
    rows = int(np.ceil(len(idx) / cols))
    fig = new_figure(figsize=(3.2 * cols, 1.7 * rows + 0.8))
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True, squeeze=False)).ravel()
    u = res.delays  # (m, F) relative to the reference
    sel = np.asarray(res.frames, int)
    for ax, p in zip(axes, idx, strict=False):
        a, b = pairs[p]
        d = (u[b] - u[a]) * fs
        ax.plot(res.frame_times, d, ".", color="0.6", ms=1.5)
        ax.plot(res.frame_times, res.tracks[:, p] * fs, color="C0", lw=1.0)
        ax.plot(res.frame_times[sel], d[sel], ".", color=MIC_COLOR, ms=2.5)
        ax.set_title(f"{names[b]} - {names[a]}", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(idx) :]:
        ax.set_visible(False)
    for ax in axes[(rows - 1) * cols :]:
        ax.set_xlabel("time (s)", fontsize=8)
    fig.suptitle(
        f"delay per pair (samples): {res.n_solved} consistent frames (grey), tracks (blue), "
        f"{res.n} selected (red)",
        fontsize=9,
    )
    fig.tight_layout()
    save(fig, path, dpi=100)
    return fig
