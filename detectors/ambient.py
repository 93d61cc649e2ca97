"""TDOA of continuous, unknown sound (speech, music) from a moving source: frames -> tracks.

:func:`ambient_tdoa` turns the windowed GCC-PHAT peaks of :func:`tdoa_frames` into a TDOA
matrix ``Z`` (microphones x selected frames, seconds, NaN where missing) relative to a
reference channel: each frame is a sender whose unknown offset absorbs the reference
channel's range, the model ``solvers.calibrate(c * Z, model="tdoa")`` solves.

Three stages, all in samples internally:

1. **Per frame** (no tracking): the strongest peak of every pair, the triplet check
   (``tau_ab + tau_bc = tau_ac`` within ``tol``, :func:`detectors.gcc.triplet_consistency`)
   and the weighted least-squares channel delays (:func:`detectors.gcc.solve_pairwise`);
   then every pair takes, among its K peaks, the one nearest the solution (a reflection or
   cross-talk peak that was strongest is replaced by the direct one) and the frame is
   solved again.
2. **Tracks**: the consistent pair delays are followed across frames by robust local
   quadratic fits: every ``track_step`` frames a RANSAC over the frames within
   ``±track_s / 2`` (three frames fix a quadratic, inliers within ``tol``, scored by
   their peak heights) and a weighted least-squares refit on its inliers. The fit is the
   pair's track around that time; where too few frames support it there is none.
3. **Re-solve**: per frame and pair the peak nearest the track (within ``tol``), the
   triplet check and least squares again; a frame keeps the channels whose delays agree
   with the tracks. A pair without a track at that frame (too few consistent frames
   nearby: speech with pauses leaves about one frame in ten consistent) keeps its stage-1
   delay, so tracking never loses a frame for want of neighbours: on ``synth talker``
   (8 microphones, 60 s, RT60 0.4 s, 20 dB, 20 ms hop) dropping such pairs kept 48 of
   the 197 frames the per-frame stage selects, keeping them 178.

**Frame selection** (``n_frames``): among frames with at least ``min_channels`` channels,
greedy farthest-point sampling in delay space (each frame's vector of channel delays is a
proxy for the source position), weighted by the frame's confidence, so the chosen frames
spread over the source's path instead of bunching where it lingered.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ._validate import DetectorError
from .frames import TDOAFrames, tdoa_frames
from .gcc import solve_pairwise, triplet_consistency

__all__ = ["AmbientTDOA", "ambient_tdoa", "select_frames", "solve_frames", "track_pairs"]


#: Fewest inlier frames a piece of track needs. Measured with 4 and 5, pieces of 1 and
#: 2 s (``track_s``): the same on the bench's continuous-motion scenes
#: (``scripts/bench_ambient.py``, 8 s) except 2 s pieces, which lose 1-10 points of
#: frames fully within 0.25 samples; on ``synth talker`` 4 kept fewer frames (171 of 178).
MIN_SUPPORT = 5


@dataclass(frozen=True)
class AmbientTDOA:
    """Result of :func:`ambient_tdoa`; unpacks as ``Z, confidence = result``.

    Attributes
    ----------
    Z : ndarray, shape (m, n)
        Delay of each channel relative to the reference channel in each selected frame,
        seconds (row ``reference`` is 0), NaN where missing. ``c * Z`` is a TDOA matrix
        for ``solvers.calibrate(..., model="tdoa")``.
    confidence : ndarray, shape (m, n)
        In [0, 1]: mean peak height of the channel's accepted pairs times the fraction of
        its pairs accepted (0 where ``Z`` is NaN).
    times : ndarray, shape (n,)
        Centre of each selected frame, seconds from the first sample (ascending).
    frames : ndarray of int, shape (n,)
        Indices of the selected frames among all frames.
    reference : int
        The reference channel.
    frame_times : ndarray, shape (F,)
        Centre of every frame, seconds.
    delays : ndarray, shape (m, F)
        Every frame's channel delays relative to the reference, seconds (NaN where not
        solved): the selection is drawn from these.
    pairs : ndarray of int, shape (P, 2)
        The channel pairs of ``tracks`` (all ``a < b``).
    tracks : ndarray, shape (F, P)
        Per pair and frame the fitted smooth track, seconds (delay of ``b`` relative to
        ``a``); NaN where no track (for plotting; all NaN with ``track=False``).
    segments : ndarray of int, shape (s, 2)
        Runs of frames ``[start, stop)`` with a solved frame at least every
        ``track_s / 2`` seconds: the stretches of sound that were tracked.
    n_solved : int
        Frames with at least ``min_channels`` channels (the pool selected from).
    """

    Z: np.ndarray
    confidence: np.ndarray
    times: np.ndarray
    frames: np.ndarray
    reference: int
    frame_times: np.ndarray
    delays: np.ndarray
    pairs: np.ndarray
    tracks: np.ndarray
    segments: np.ndarray
    n_solved: int

    def __iter__(self):
        return iter((self.Z, self.confidence))

    def __len__(self) -> int:
        return 2

    @property
    def n(self) -> int:
        """Number of selected frames."""
        return int(self.Z.shape[1])

    @property
    def n_tracks(self) -> int:
        """Number of tracked stretches of sound (rows of ``segments``)."""
        return int(self.segments.shape[0])


# -- stage 1 and 3: per-frame consistency -------------------------------------------------
def _solve_one(
    m: int,
    pairs: np.ndarray,
    cand: np.ndarray,
    conf: np.ndarray,
    choice: np.ndarray,
    tol: float,
    min_peak: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triplet check and least squares of one frame's chosen peaks.

    ``cand``/``conf`` (P, K) in samples; ``choice`` (P,) the peak index per pair (-1:
    none). Returns channel times t (m,) (mean 0, NaN unsolved), the kept pair delays
    (P,) (NaN where not kept) and the channel confidences (m,).
    """
    ia, ib = pairs[:, 0], pairs[:, 1]
    P = ia.size
    have = choice >= 0
    rows = np.arange(P)
    val = np.where(have, cand[rows, np.maximum(choice, 0)], np.nan)
    pk = np.where(have, conf[rows, np.maximum(choice, 0)], 0.0)
    have &= np.isfinite(val) & (pk >= min_peak)
    tau = np.zeros((m, m))
    peak = np.zeros((m, m))
    valid = np.zeros((m, m), dtype=bool)
    tau[ia[have], ib[have]] = val[have]
    tau[ib[have], ia[have]] = -val[have]
    peak[ia[have], ib[have]] = peak[ib[have], ia[have]] = pk[have]
    valid[ia[have], ib[have]] = valid[ib[have], ia[have]] = True
    keep = triplet_consistency(tau, valid, tol)
    mp = 2 if m >= 3 else 1
    t, keep = solve_pairwise(tau, np.where(keep, peak, 0.0), keep, tol, min_pairs=mp)
    kept = np.where(keep[ia, ib], val, np.nan)
    n = keep.sum(axis=1)
    mean_peak = np.where(n > 0, (peak * keep).sum(axis=1) / np.maximum(n, 1), 0.0)
    cconf = np.clip(mean_peak * n / max(m - 1, 1), 0.0, 1.0) * np.isfinite(t)
    return t, kept, cconf


def _nearest(cand: np.ndarray, target: np.ndarray, tol: float) -> np.ndarray:
    """Per row of ``cand`` (..., K) the index of the peak nearest ``target`` (...), or -1."""
    d = np.abs(cand - target[..., None])
    d = np.where(np.isfinite(d), d, np.inf)
    k = np.argmin(d, axis=-1)
    ok = np.take_along_axis(d, k[..., None], axis=-1)[..., 0] <= tol
    return np.where(ok, k, -1)


def solve_frames(
    fr: TDOAFrames,
    *,
    tol: float = 1.0,
    min_peak: float = 0.02,
    predicted: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame consistent channel delays from :func:`tdoa_frames` peaks (all pairs).

    Parameters
    ----------
    fr : TDOAFrames
        From :func:`tdoa_frames` with all pairs (``reference=None``).
    tol : float
        Triplet-loop, least-squares and peak-matching tolerance, samples.
    min_peak : float
        Peaks lower than this are not used.
    predicted : ndarray, shape (F, P), optional
        Expected pair delays in seconds (tracks; NaN: none). Given, each pair uses its peak
        nearest the prediction (within ``tol``) instead of its strongest one.

    Returns
    -------
    t : ndarray, shape (m, F)
        Channel delays in seconds, mean 0 over the solved channels of each frame (NaN:
        unsolved).
    kept : ndarray, shape (F, P)
        The accepted pair delays, seconds (NaN where rejected).
    conf : ndarray, shape (m, F)
        Channel confidences.
    """
    m = fr.n_channels
    F, P, _ = fr.delays.shape
    if P != m * (m - 1) // 2:
        raise DetectorError("solve_frames needs the peaks of all pairs (reference=None)")
    fs = fr.fs
    cand = fr.delays * fs
    conf = fr.confidences
    t = np.full((m, F), np.nan)
    kept = np.full((F, P), np.nan)
    cc = np.zeros((m, F))
    if predicted is not None:
        pick = _nearest(cand, predicted * fs, tol)
    else:
        pick = np.where(np.isfinite(cand[:, :, 0]), 0, -1)
    ia, ib = fr.pairs[:, 0], fr.pairs[:, 1]
    for f in range(F):
        if not (pick[f] >= 0).any():
            continue
        tf, kf, cf = _solve_one(m, fr.pairs, cand[f], conf[f], pick[f], tol, min_peak)
        if predicted is None and np.isfinite(tf).sum() >= 2:
            # re-pick every pair's peak nearest the solution (the strongest may be a
            # reflection or cross-talk) and solve again; keep whichever solves more
            ch = _nearest(cand[f], tf[ib] - tf[ia], tol)
            ch = np.where(np.isfinite(tf[ib] - tf[ia]), ch, pick[f])
            t2, k2, c2 = _solve_one(m, fr.pairs, cand[f], conf[f], ch, tol, min_peak)
            if np.isfinite(t2).sum() >= np.isfinite(tf).sum():
                tf, kf, cf = t2, k2, c2
        t[:, f], kept[f], cc[:, f] = tf / fs, kf / fs, cf
    return t, kept, cc


# -- stage 2: tracks ----------------------------------------------------------------------
def track_pairs(
    times: np.ndarray,
    values: np.ndarray,
    weights: np.ndarray,
    *,
    span: int,
    step: int,
    tol: float,
    min_support: int,
    min_fraction: float = 0.5,
    hypotheses: int = 64,
    seed: int = 0,
) -> np.ndarray:
    """Smooth delay tracks by RANSAC over local quadratic pieces, vectorised over pairs.

    Parameters
    ----------
    times : ndarray, shape (F,)
        Frame times (any unit; seconds).
    values : ndarray, shape (F, P)
        Per frame and pair a delay (any unit, same as ``tol``), NaN where missing.
    weights : ndarray, shape (F, P)
        Score of each value when it is an inlier (peak height), >= 0.
    span : int
        Frames each side of a piece's centre that the piece is fitted to.
    step : int
        Frames between piece centres; each frame takes the piece nearest it.
    tol : float
        Inlier tolerance.
    min_support : int
        Fewest inlier frames a piece needs (else no track there).
    min_fraction : float
        Fewest inliers as a fraction of the piece's frames that have a value.
    hypotheses : int
        Random frame triples tried per piece.
    seed : int
        Randomness of the triples (deterministic by default).

    Returns
    -------
    ndarray, shape (F, P)
        The track at each frame (NaN where none).
    """
    F, P = values.shape
    out = np.full((F, P), np.nan)
    if F == 0:
        return out
    rng = np.random.default_rng(seed)
    fin = np.isfinite(values)
    w = np.where(fin, weights, 0.0)
    step = max(1, int(step))
    cols = np.arange(P)
    H = int(hypotheses)
    for c in range(0, F, step):
        lo, hi = max(0, c - span), min(F, c + span + 1)
        ok = fin[lo:hi]  # (n, P)
        cnt = ok.sum(axis=0)
        live = cnt >= max(3, min_support)
        if not live.any():
            continue
        y = np.where(ok, values[lo:hi], 0.0)
        wt = w[lo:hi]
        x = times[lo:hi] - times[c]
        x = x / max(float(np.max(np.abs(x))), 1e-9)
        # per pair, triples among its own valid frames (duplicates are discarded below)
        order = np.argsort(~ok, axis=0, kind="stable")  # valid frames first
        j = (rng.random((H, 3, P)) * cnt).astype(np.int64)
        idx = order[np.minimum(j, hi - lo - 1), cols]  # (H, 3, P)
        xa = x[idx]  # (H, 3, P)
        ya = y[idx, cols]
        # the quadratic through the three points at every frame, Lagrange form
        d01, d02, d12 = xa[:, 0] - xa[:, 1], xa[:, 0] - xa[:, 2], xa[:, 1] - xa[:, 2]
        valid = (np.abs(d01) > 1e-12) & (np.abs(d02) > 1e-12) & (np.abs(d12) > 1e-12)
        with np.errstate(divide="ignore", invalid="ignore"):
            c0 = np.where(valid, ya[:, 0] / (d01 * d02), 0.0)
            c1 = np.where(valid, -ya[:, 1] / (d01 * d12), 0.0)
            c2 = np.where(valid, ya[:, 2] / (d02 * d12), 0.0)
        X = x[None, :, None]  # (1, n, 1)
        g0, g1, g2 = (X - xa[:, None, 0]), (X - xa[:, None, 1]), (X - xa[:, None, 2])
        pred = c0[:, None] * g1 * g2 + c1[:, None] * g0 * g2 + c2[:, None] * g0 * g1
        inl = ok[None] & (np.abs(pred - y[None]) <= tol)  # (H, n, P)
        score = np.where(valid & live, (inl * wt[None]).sum(axis=1), -1.0)  # (H, P)
        best = np.argmax(score, axis=0)
        sel = inl[best, :, cols]  # (P, n)
        V = np.stack([np.ones_like(x), x, x * x], axis=1)  # (n, 3)
        a, b = max(0, c - step // 2), min(F, c + step - step // 2)
        for _ in range(2):  # weighted least squares on the inliers, then re-select once
            sw = np.where(sel, np.maximum(wt.T, 1e-6), 0.0)  # (P, n)
            M = np.einsum("pn,ni,nj->pij", sw, V, V) + 1e-12 * np.eye(3)
            rhs = np.einsum("pn,ni,np->pi", sw, V, y)
            coef = np.linalg.solve(M, rhs[..., None])[..., 0]  # (P, 3)
            fitv = V @ coef.T  # (n, P)
            sel = (ok & (np.abs(fitv - y) <= tol)).T
        need = np.maximum(min_support, np.ceil(min_fraction * cnt))
        good = live & (sel.sum(axis=1) >= need) & (score[best, cols] > 0)
        out[a:b] = np.where(good[None], fitv[a - lo : b - lo], np.nan)
    return out


# -- frame selection ----------------------------------------------------------------------
def select_frames(u: np.ndarray, quality: np.ndarray, n: int) -> np.ndarray:
    """Greedy farthest-point sampling of frames in delay space, weighted by quality.

    Parameters
    ----------
    u : ndarray, shape (m, F)
        Channel delays per frame (any unit), NaN where missing.
    quality : ndarray, shape (F,)
        >= 0; frames with 0 are never chosen.
    n : int
        Frames wanted.

    Returns
    -------
    ndarray of int, ascending: the chosen frames (fewer than ``n`` if fewer qualify).
    """
    cand = np.flatnonzero(quality > 0)
    if cand.size <= n:
        return cand
    U = u[:, cand]
    q = quality[cand]
    first = int(np.argmax(q))
    chosen = [first]
    dmin = np.full(cand.size, np.inf)
    for _ in range(n - 1):
        d = U - U[:, chosen[-1]][:, None]
        d2 = np.nanmean(d * d, axis=0) if np.isfinite(d).any() else np.full(cand.size, np.nan)
        d2 = np.where(np.isfinite(d2), d2, 0.0)
        dmin = np.minimum(dmin, np.sqrt(d2))
        score = dmin * q
        score[chosen] = -1.0
        chosen.append(int(np.argmax(score)))
    return np.sort(cand[chosen])


def _segments(solved: np.ndarray, gap: int) -> np.ndarray:
    idx = np.flatnonzero(solved)
    if not idx.size:
        return np.zeros((0, 2), dtype=int)
    br = np.flatnonzero(np.diff(idx) > gap)
    starts = np.r_[idx[0], idx[br + 1]]
    stops = np.r_[idx[br], idx[-1]] + 1
    return np.stack([starts, stops], axis=1)


def ambient_tdoa(
    audio: np.ndarray | Iterable[np.ndarray] | TDOAFrames,
    fs: float | None = None,
    *,
    max_delay: float | None = None,
    frame_s: float = 0.04,
    hop_s: float = 0.04,
    n_frames: int | None = None,
    peaks: int = 3,
    reference: int = 0,
    tol: float = 1.0,
    min_peak: float = 0.02,
    min_channels: int | None = None,
    track: bool = True,
    track_s: float = 1.0,
    min_support: float = 0.5,
    smooth: bool = True,
) -> AmbientTDOA:
    """TDOA matrix of a moving source of continuous sound, frames selected along its path.

    Parameters
    ----------
    audio : ndarray (m, samples), iterable of (m, samples) blocks, or TDOAFrames
        The recording (as for :func:`tdoa_frames`), or its frames already computed (all
        pairs; ``fs``, ``max_delay``, ``frame_s``, ``hop_s``, ``peaks`` are then taken
        from them).
    fs : float
        Sample rate, Hz (not needed with TDOAFrames).
    max_delay : float
        Largest inter-microphone delay, seconds (aperture / speed of sound).
    frame_s, hop_s : float
        Frame length and step, seconds.
    n_frames : int, optional
        Frames to select (spread over the source path); default every solved frame.
    peaks : int
        Correlation peaks kept per frame and pair (alternatives to the strongest).
    reference : int
        Channel the delays are relative to.
    tol : float
        Consistency tolerance, samples (triplet loops, least squares, tracks).
    min_peak : float
        Peaks lower than this are not used.
    min_channels : int, optional
        Fewest solved channels (including the reference) a frame needs to be selected;
        default ``max(3, ceil(m / 2))`` (at most m).
    track : bool
        Follow the pair delays across frames (stages 2 and 3 of the module docstring);
        False gives the per-frame consistent delays only.
    track_s : float
        Length of the local quadratic pieces of the tracks, seconds.
    min_support : float
        Fraction of a piece's measured frames (those with a consistent delay for the pair)
        that must be inliers for it to be a track; at least :data:`MIN_SUPPORT` frames.
    smooth : bool
        With ``track``: report each channel's delay from its own robust local quadratic
        track (fitted to the re-solved delays) instead of the frame's measurement, and
        drop entries off that track. The pieces average ``track_s`` of frames, so the
        noise falls by about the square root of the frames per piece; the model is a
        smooth source path (the quadratic's error is the third derivative of the delay
        times ``(track_s / 2)^3 / 6``: ~0.04 samples at 48 kHz for a source 2 m away
        walking at 0.5 m/s).

    Returns
    -------
    AmbientTDOA
        ``Z`` (m, n) seconds and ``confidence`` (m, n), the selected frames' ``times``,
        every frame's ``delays`` and the per-pair ``tracks``.

    Raises
    ------
    DetectorError
        Bad settings or audio (see :func:`tdoa_frames`).
    """
    if isinstance(audio, TDOAFrames):
        fr = audio
    else:
        if fs is None or max_delay is None:
            raise DetectorError("ambient_tdoa needs fs and max_delay (seconds)")
        fr = tdoa_frames(audio, fs, frame_s=frame_s, hop_s=hop_s, max_delay=max_delay, peaks=peaks)
    m = fr.n_channels
    if not isinstance(reference, (int, np.integer)) or not 0 <= reference < m:
        raise DetectorError(f"reference must be a channel in 0..{m - 1}, got {reference!r}")
    mc = min(m, max(3, math.ceil(m / 2))) if min_channels is None else int(min_channels)
    if not 2 <= mc <= m:
        raise DetectorError(f"min_channels must be in 2..{m}, got {min_channels}")
    if not (math.isfinite(tol) and tol > 0):
        raise DetectorError(f"tol must be a positive number of samples, got {tol!r}")
    if not (math.isfinite(track_s) and track_s > 0):
        raise DetectorError(f"track_s must be positive seconds, got {track_s!r}")
    if not 0 < min_support <= 1:
        raise DetectorError(f"min_support must be in (0, 1], got {min_support!r}")
    F, P, _ = fr.delays.shape
    t, kept, cc = solve_frames(fr, tol=tol, min_peak=min_peak)
    tracks = np.full((F, P), np.nan)
    span = max(2, round(track_s / 2 / fr.hop_s))
    if track:
        wts = np.nan_to_num(fr.confidences[:, :, 0])
        tracks = track_pairs(
            fr.times,
            kept * fr.fs,
            wts,
            span=span,
            step=max(1, span // 2),
            tol=tol,
            min_support=MIN_SUPPORT,
            min_fraction=min_support,
        )
        tracks /= fr.fs
        # a track, where there is one, picks each pair's peak; where a pair has none (too
        # few consistent frames nearby: pauses, weak sound) its stage-1 delay stands
        pred = np.where(np.isfinite(tracks), tracks, kept)
        t, kept, cc = solve_frames(fr, tol=tol, min_peak=min_peak, predicted=pred)
    u = t - t[reference]  # (m, F) relative to the reference
    if track and smooth:
        # every channel's delay follows a smooth track too: its fit at the frame (the
        # pieces average ~track_s of frames) replaces the measurement; off-track entries
        # are dropped, entries where the channel has no track are kept as measured
        fit = track_pairs(
            fr.times,
            u.T * fr.fs,
            cc.T,
            span=span,
            step=max(1, span // 2),
            tol=tol,
            min_support=MIN_SUPPORT,
            min_fraction=min_support,
        ).T
        fit /= fr.fs
        on = np.abs(u - fit) <= tol / fr.fs
        u = np.where(np.isfinite(fit), np.where(on, fit, np.nan), u)
        u[reference] = np.where(np.isfinite(t[reference]), 0.0, np.nan)
        cc = np.where(np.isfinite(u), cc, 0.0)
    nsol = np.isfinite(u).sum(axis=0)
    solved = np.isfinite(u[reference]) & (nsol >= mc)
    quality = np.where(solved, cc.sum(axis=0) / m, 0.0)
    if n_frames is None:
        sel = np.flatnonzero(solved)
    else:
        if not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
            raise DetectorError(f"n_frames must be a positive integer, got {n_frames!r}")
        sel = select_frames(u, quality, int(n_frames))
    Z = u[:, sel]
    conf = np.where(np.isfinite(Z), cc[:, sel], 0.0)
    return AmbientTDOA(
        Z=Z,
        confidence=conf,
        times=fr.times[sel],
        frames=sel,
        reference=int(reference),
        frame_times=fr.times,
        delays=u,
        pairs=fr.pairs,
        tracks=tracks,
        segments=_segments(solved, span),
        n_solved=int(solved.sum()),
    )
