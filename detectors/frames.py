"""Windowed GCC-PHAT: the K strongest delays per frame and channel pair (continuous sound).

:func:`tdoa_frames` cuts the recording into frames of ``frame_s`` seconds every ``hop_s``
seconds, Hann-tapers them and correlates every channel pair (or every channel against a
reference) with the regularized PHAT weighting of :mod:`detectors.gcc`. Per frame and pair
the ``peaks`` strongest local maxima of the correlation within ``±max_delay`` are kept and
refined to sub-sample lags by :func:`detectors.gcc.refine_peak` (band-limited by default,
the same interpolation as :func:`gcc_phat`).

Everything is vectorised over the frames of a block and over the pairs: the cross spectra
are weighted and transformed a few pairs at a time (they stay in the core's cache), and
only the correlation lags that the peak search and the local refinement read (the
``±max_delay`` range plus :data:`SUPPORT` lags) are kept. The audio is read block by
block (an array is framed in place, without a copy; an iterator of blocks is buffered),
so memory is bounded by ``block_frames`` frames plus one input block, not by the
recording length; the results themselves take ``2 * 8 * frames * pairs * peaks`` bytes
(10 minutes at a 40 ms hop, 28 pairs, 3 peaks: 20 MB).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from ._validate import DetectorError, SilentChannelError, check_finite, check_fs
from .gcc import _check_interp, _phat, refine_peak

__all__ = ["TDOAFrames", "tdoa_frames"]

#: Frames processed together: their spectra are made at once, then the pairs are
#: correlated :data:`CHUNK_ROWS` rows at a time and the peaks of the whole block are
#: searched and refined together (16 was the fastest of 8-64 with the float32
#: refinement; 32 and more lose the cache).
BLOCK_FRAMES = 16


#: Correlation rows (pairs x frames) whose spectra are weighted and transformed together
#: within a block: about ``CHUNK_ROWS * nfft * 12`` bytes, small enough to stay in the
#: core's cache between the steps.
CHUNK_ROWS = 64


#: Correlation lags each side of a peak used by the band-limited refinement
#: (:func:`detectors.gcc.refine_peak`'s ``support``): within ~1e-3 samples of the
#: all-lag evaluation at a small fraction of its cost.
SUPPORT = 32


@dataclass(frozen=True)
class TDOAFrames:
    """Result of :func:`tdoa_frames`.

    Attributes
    ----------
    times : ndarray, shape (F,)
        Centre of each frame, seconds from the first sample.
    pairs : ndarray of int, shape (P, 2)
        Channel pairs ``(a, b)``; all ``a < b`` pairs, or ``(reference, b)`` for every other
        channel ``b`` when a reference was given.
    delays : ndarray, shape (F, P, K)
        Delay of channel ``b`` relative to channel ``a`` (positive when ``b`` hears the sound
        later), seconds; the K strongest correlation peaks, strongest first. NaN where the
        correlation has fewer than K local maxima within ``±max_delay`` (or the frame is
        silent).
    confidences : ndarray, shape (F, P, K)
        Height of each peak of the regularized PHAT correlation (near 1 for a clean delay
        of a broadband sound, lower for band-limited sound, noise, reverberation, several
        sources); 0 where ``delays`` is NaN.
    fs : float
        Sample rate, Hz.
    frame_s, hop_s, max_delay : float
        The settings used (seconds).
    """

    times: np.ndarray
    pairs: np.ndarray
    delays: np.ndarray
    confidences: np.ndarray
    fs: float
    frame_s: float
    hop_s: float
    max_delay: float

    @property
    def n_frames(self) -> int:
        return int(self.times.size)

    @property
    def n_channels(self) -> int:
        return int(self.pairs.max()) + 1 if self.pairs.size else 0


def _blocks_of(audio: np.ndarray | Iterable[np.ndarray]) -> tuple[int | None, Iterator]:
    """(channels or None, iterator of (channels, samples) blocks)."""
    if isinstance(audio, np.ndarray):
        if audio.ndim != 2:
            raise DetectorError(
                f"audio must have shape (channels, samples), got shape {audio.shape}"
            )
        return audio.shape[0], iter((audio,))  # one block: framed in place, no copy
    if isinstance(audio, (list, tuple)) and audio and np.ndim(audio[0]) == 1:
        return _blocks_of(np.asarray(audio))
    try:
        return None, iter(audio)
    except TypeError:
        raise DetectorError(
            "audio must be a numpy array (channels, samples) or an iterable of such blocks, "
            f"got {type(audio).__name__}"
        ) from None


class _Framer:
    """Cut a stream of (m, samples) blocks into tapered frames, ``B`` frames at a time,
    each zero-padded to the FFT length ``n``."""

    def __init__(self, L: int, H: int, B: int, n: int):
        self.L, self.H, self.B, self.n = L, H, B, n
        self.m: int | None = None
        self.buf = np.zeros((0, 0), dtype=np.float32)
        self.next_frame = 0  # index of the first frame not yet emitted
        self.buf_start = 0  # global sample index of buf[:, 0]
        self.skip = 0  # samples of the coming blocks before the next frame (hop > frame)
        self.borrowed = False  # buf is (a view of) the caller's block
        self.nonzero: np.ndarray | None = None
        self.seen = 0
        self.taper = np.hanning(L + 2)[1:-1].astype(np.float32)
        self.win: np.ndarray | None = None  # (m, B, n), the zero tail written once

    def _check(self, b: object) -> np.ndarray:
        if not isinstance(b, np.ndarray):
            raise DetectorError(
                f"audio blocks must be numpy arrays (channels, samples), got {type(b).__name__}"
            )
        if not np.issubdtype(b.dtype, np.floating):
            raise DetectorError(
                f"audio must be a floating-point array, got dtype {b.dtype}; "
                "convert integer PCM to float first"
            )
        if b.ndim != 2 or (self.m is not None and b.shape[0] != self.m):
            want = "(channels, samples)" if self.m is None else f"({self.m}, samples)"
            raise DetectorError(
                f"audio block must have shape {want}, got {b.shape} "
                "(soundfile yields (samples, channels): pass block.T)"
            )
        if self.m is None:
            if b.shape[0] < 2:
                raise DetectorError(f"audio has {b.shape[0]} channel(s), need at least 2")
            self.m = b.shape[0]
            self.buf = np.zeros((self.m, 0), dtype=np.float32)
            self.nonzero = np.zeros(self.m, dtype=bool)
        check_finite(b, "audio", f" (block starting at sample {self.seen})" if self.seen else "")
        step = 1 << 16  # (a slice at a time: no temporary the size of a long array)
        for i in range(0, b.shape[1], step):
            if self.nonzero.all():  # once every channel had sound, no more passes
                break
            self.nonzero |= np.any(b[:, i : i + step] != 0, axis=1)
        self.seen += b.shape[1]
        return b

    def feed(self, b: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        b = self._check(b)
        if self.skip:  # the next frame starts beyond the samples seen so far
            drop = min(self.skip, b.shape[1])
            b = b[:, drop:]
            self.buf_start += drop
            self.skip -= drop
        if self.buf.shape[1]:
            self.buf = np.concatenate((self.buf, b), axis=1, dtype=np.float32)
        else:  # nothing left over: frame the block itself (tapering casts to float32)
            self.buf, self.borrowed = b, True
        yield from self._emit(final=False)
        if self.borrowed:  # keep no view of the caller's block: it may reuse its memory
            self.buf, self.borrowed = self.buf.copy(), False

    def finish(self) -> Iterator[tuple[int, np.ndarray]]:
        yield from self._emit(final=True)

    def _emit(self, final: bool) -> Iterator[tuple[int, np.ndarray]]:
        L, H = self.L, self.H
        while True:
            end = self.buf_start + self.buf.shape[1]
            avail = (end - L) // H + 1 - self.next_frame if end >= L else 0
            if avail <= 0 or (avail < self.B and not final):
                break
            b = min(avail, self.B)
            s0 = self.next_frame * H - self.buf_start
            seg = self.buf[:, s0 : s0 + (b - 1) * H + L]
            view = np.lib.stride_tricks.sliding_window_view(seg, L, axis=1)[:, ::H]
            # tapered into the zero-padded buffer (reused: the consumer is done with it
            # before the next block is emitted)
            if self.win is None:
                self.win = np.zeros((self.m, self.B, self.n), dtype=np.float32)
            win = self.win[:, :b]
            np.multiply(view, self.taper, out=win[:, :, :L], dtype=np.float32)
            f0 = self.next_frame
            self.next_frame += b
            cut = self.next_frame * H - self.buf_start
            if cut > 0:
                keep = min(cut, self.buf.shape[1])
                self.buf = self.buf[:, keep:]
                self.buf_start += keep
                self.skip = cut - keep
            yield f0, win


def _pairs(m: int, reference: int | None) -> np.ndarray:
    """All ``a < b`` pairs of ``m`` channels, or ``(reference, b)`` for every other ``b``."""
    if reference is None:
        return np.stack(np.triu_indices(m, 1), axis=1)
    if not isinstance(reference, (int, np.integer)) or not 0 <= reference < m:
        raise DetectorError(f"reference must be a channel in 0..{m - 1}, got {reference!r}")
    others = np.array([c for c in range(m) if c != reference])
    return np.stack([np.full(m - 1, int(reference)), others], axis=1)


def _chunks(pairs: np.ndarray, size: int) -> list[tuple[int, int, list]]:
    """Consecutive runs of about ``size`` pairs: ``(p0, p1, runs)``, each run
    ``(a, lo, hi, second)`` the pairs ``p0 + lo .. p0 + hi`` sharing the first channel
    ``a``, ``second`` their second channels (a slice when consecutive: no copy)."""
    out = []
    for p0 in range(0, len(pairs), size):
        p1 = min(len(pairs), p0 + size)
        pc = pairs[p0:p1]
        cut = np.r_[0, np.flatnonzero(np.diff(pc[:, 0])) + 1, len(pc)]
        runs = []
        for lo, hi in itertools.pairwise(cut):
            bs = pc[lo:hi, 1]
            if np.all(np.diff(bs) == 1):
                second: slice | np.ndarray = slice(int(bs[0]), int(bs[-1]) + 1)
            else:
                second = bs
            runs.append((int(pc[lo, 0]), int(lo), int(hi), second))
        out.append((p0, p1, runs))
    return out


def _local_peaks(rl: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into the interior of the last axis) and values of the K largest local maxima.

    ``rl`` (..., 2D + 3) holds the correlation at lags -D-1 .. D+1; a local maximum is
    an interior point strictly above its left and not below its right neighbour. Returns
    (idx, ok) of shape (..., K), idx the lag index in 0 .. 2D (lag = idx - D), strongest
    first; ``ok`` False where there are fewer than K maxima.
    """
    mid = rl[..., 1:-1]
    is_max = mid > rl[..., :-2]
    is_max &= mid >= rl[..., 2:]
    # the maxima's heights, 0 elsewhere (a product: several times faster than np.where
    # into -inf); exact wherever the K strongest maxima are positive, the usual case
    idx, ok = _top(np.multiply(mid, is_max, dtype=mid.dtype), K, 0.0)
    low = np.flatnonzero(~ok[:, -1])
    if low.size:  # fewer than K positive maxima: the negative ones count too
        idx[low], ok[low] = _top(np.where(is_max[low], mid[low], -np.inf), K, -np.inf)
    return idx, ok


def _top(v: np.ndarray, K: int, empty: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the K largest entries of each row of ``v`` (overwritten) above
    ``empty``, largest first, and whether each exists."""
    rows = np.arange(v.shape[0])
    idx = np.empty((v.shape[0], K), dtype=np.int64)
    ok = np.empty((v.shape[0], K), dtype=bool)
    for k in range(K):  # K is small: repeated argmax beats a partition
        i = np.argmax(v, axis=-1)
        idx[:, k] = i
        ok[:, k] = v[rows, i] > empty
        v[rows, i] = empty
    return idx, ok


def tdoa_frames(
    audio: np.ndarray | Iterable[np.ndarray],
    fs: float,
    *,
    frame_s: float = 0.04,
    hop_s: float = 0.04,
    max_delay: float,
    peaks: int = 3,
    reference: int | None = None,
    interp: str = "bandlimited",
    block_frames: int = BLOCK_FRAMES,
) -> TDOAFrames:
    """The ``peaks`` strongest GCC-PHAT delays per frame and channel pair.

    Parameters
    ----------
    audio : ndarray, shape (m, samples), or iterable of ndarray, each shape (m, samples)
        Floating-point audio, m >= 2 channels; a long recording may be given as blocks
        (e.g. ``(b.T for b in sf.blocks(path, blocksize=65536))``): memory is bounded by
        ``block_frames`` frames plus one block.
    fs : float
        Sample rate, Hz.
    frame_s : float
        Frame length, seconds (Hann taper). A moving source changes a delay by up to
        ``2 v / c`` seconds per second: keep frames short enough that the change within a
        frame is small (0.04 s at 1 m/s: 0.11 ms).
    hop_s : float
        Frame step, seconds.
    max_delay : float
        Largest absolute delay searched, seconds (array aperture / speed of sound).
    peaks : int
        K, the number of correlation peaks kept per frame and pair.
    reference : int, optional
        Correlate every other channel against this one only (m - 1 pairs); default all
        ``m (m - 1) / 2`` pairs.
    interp : {"bandlimited", "parabolic", "none"}
        Sub-sample refinement of each peak (:func:`detectors.gcc.refine_peak`).
    block_frames : int
        Frames processed together (memory / speed trade-off).

    Returns
    -------
    TDOAFrames
        ``times`` (F,), ``pairs`` (P, 2), ``delays`` and ``confidences`` (F, P, K); delays
        in seconds, positive when the pair's second channel hears the sound later.

    Raises
    ------
    DetectorError
        Bad settings; audio that is not floating point, not (m, samples), has fewer than
        2 channels, NaN/inf samples, or is shorter than one frame.
    SilentChannelError
        A channel is silent (all zeros) throughout.

    Examples
    --------
    Noise reaching channel 1 three and a half samples after channel 0:

    >>> rng = np.random.default_rng(0)
    >>> s = rng.normal(size=4800)
    >>> S = np.fft.rfft(s)
    >>> f = np.fft.rfftfreq(s.size)
    >>> late = np.fft.irfft(S * np.exp(-2j * np.pi * f * 3.5), s.size)
    >>> fr = tdoa_frames(np.stack([s, late]), 48000, frame_s=0.02, hop_s=0.02,
    ...                  max_delay=0.001, peaks=1)
    >>> fr.delays.shape
    (5, 1, 1)
    >>> np.round(fr.delays[:, 0, 0] * 48000, 2)
    array([3.5, 3.5, 3.5, 3.5, 3.5])
    """
    fs = check_fs(fs)
    interp = _check_interp(interp)
    for name, v in (("frame_s", frame_s), ("hop_s", hop_s)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
            raise DetectorError(f"{name} must be a positive number of seconds, got {v!r}")
    if not (
        isinstance(max_delay, (int, float, np.floating))
        and math.isfinite(max_delay)
        and max_delay > 0
    ):
        raise DetectorError(f"max_delay must be a positive number of seconds, got {max_delay!r}")
    if not isinstance(peaks, (int, np.integer)) or peaks < 1:
        raise DetectorError(f"peaks must be a positive integer, got {peaks!r}")
    if not isinstance(block_frames, (int, np.integer)) or block_frames < 1:
        raise DetectorError(f"block_frames must be a positive integer, got {block_frames!r}")
    L = round(frame_s * fs)
    H = max(1, round(hop_s * fs))
    D = math.ceil(max_delay * fs)
    if L < 16:
        raise DetectorError(f"frame_s={frame_s} s is under 16 samples at {fs:g} Hz")
    if D + 1 >= L:
        raise DetectorError(
            f"max_delay ({max_delay} s = {D} samples) must be shorter than the frame ({L} samples)"
        )
    K = int(peaks)
    m0, blocks = _blocks_of(audio)
    n = sfft.next_fast_len(L + D + 2, real=True)
    while n % 2:  # even: the inverse transform needs no length argument (no padding copy)
        n = sfft.next_fast_len(n + 1, real=True)
    # Peaks are searched at lags -D-1..D+1; their refinement reads the SUPPORT lags each
    # side (refine_peak's local evaluation), so only lags -E..E are kept, the rest is not
    # needed: compact rows, indexed lag + E (passed to refine_peak shifted by E, which
    # then never wraps around).
    E = D + 1 + SUPPORT
    compact = 2 * E + 1 < n
    width, shift = (2 * E + 1, E) if compact else (n, 0)
    window = np.arange(-D - 1, D + 2) % n  # not compact: the searched lags, circularly
    framer = _Framer(L, H, int(block_frames), n)
    chunk_rows = CHUNK_ROWS
    pairs: np.ndarray | None = None
    out_d: list[np.ndarray] = []
    out_c: list[np.ndarray] = []
    chunks: list[tuple[int, int, list]] = []

    def process(win: np.ndarray) -> None:
        nonlocal pairs
        m, b = win.shape[0], win.shape[1]
        if pairs is None:
            pairs = _pairs(m, reference)
            size = max(1, chunk_rows // b) if compact else len(pairs)
            chunks.extend(_chunks(pairs, size))
        X = sfft.rfft(win, axis=-1)  # (m, b, n//2+1) complex64
        A = np.abs(X)
        Xc = np.conj(X)
        P = pairs.shape[0]
        # the correlation at lags -E..E of every pair and frame (all lags if not compact)
        R = np.empty((P, b, width), dtype=np.float32)
        Gs = None if compact else np.empty((P, b, X.shape[-1]), dtype=X.dtype)
        for p0, p1, runs in chunks:  # a few pairs at a time: the spectra stay in cache
            G = np.empty((p1 - p0, b, X.shape[-1]), dtype=X.dtype) if compact else Gs
            mag = np.empty(G.shape, dtype=A.dtype)
            for a, lo, hi, second in runs:  # pairs sharing the first channel: broadcasting
                np.multiply(X[second], Xc[a], out=G[lo:hi])
                np.multiply(A[second], A[a], out=mag[lo:hi])
            G = _phat(G, mag, overwrite=True)
            r = sfft.irfft(G, axis=-1)  # (pairs, b, n)
            if compact:  # lags -E..-1 (the end of the circular correlation), then 0..E
                R[p0:p1, :, :E] = r[..., n - E :]
                R[p0:p1, :, E:] = r[..., : E + 1]
            else:
                R[p0:p1] = r
        R = R.reshape(P * b, -1)
        idx, ok = _local_peaks(R[:, shift - D - 1 : shift + D + 2] if compact else R[:, window], K)
        dl = np.full((P * b, K), np.nan)
        cf = np.zeros((P * b, K))
        row, kk = np.nonzero(ok)  # every peak found, all K at once
        if row.size:
            Gr = None if compact else Gs.reshape(P * b, -1)
            k0 = idx[row, kk] - D + shift  # index into R's rows
            lag, val = refine_peak(Gr, R, k0, n, interp, support=SUPPORT, rows=row)
            dl[row, kk] = np.clip(lag - shift, -max_delay * fs, max_delay * fs) / fs
            cf[row, kk] = np.maximum(val, 0.0)
        out_d.append(dl.reshape(P, b, K).transpose(1, 0, 2))
        out_c.append(cf.reshape(P, b, K).transpose(1, 0, 2))

    for blk in blocks:
        for _, win in framer.feed(blk):
            process(win)
    if framer.m is None:
        raise DetectorError("audio is empty (no samples)")
    if m0 is not None and framer.m != m0:  # pragma: no cover - slices keep the shape
        raise DetectorError("inconsistent channel count")
    for _, win in framer.finish():
        process(win)
    if not out_d:
        raise DetectorError(
            f"audio has {framer.seen} samples, shorter than one frame ({L} samples)"
        )
    silent = np.flatnonzero(~framer.nonzero)
    if silent.size:
        raise SilentChannelError(silent.tolist())
    F = framer.next_frame
    times = (np.arange(F) * H + (L - 1) / 2) / fs
    return TDOAFrames(
        times=times,
        pairs=pairs,
        delays=np.concatenate(out_d),
        confidences=np.concatenate(out_c),
        fs=fs,
        frame_s=L / fs,
        hop_s=H / fs,
        max_delay=float(max_delay),
    )
