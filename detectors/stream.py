"""Sound events in multichannel audio: onsets -> association -> windowed GCC-PHAT.

:class:`StreamingDetector` is the one implementation; :func:`detect_events` feeds it a
whole array at once and :func:`detect_events_stream` feeds it blocks, so both give the
same numbers. Memory is bounded by the block size plus a few windows (about
``2 * max_delay + max_window_s`` seconds of samples) and, in the streaming functions, the
copies of complete events waiting to be refined as a batch (at most :data:`DEFER_BYTES`),
not by the recording length.

Per event the arrival times are refined by GCC-PHAT between all pairs of channels, each on
a short window that starts just before that channel's own onset (so that every window
holds the direct sound and as little reverberation as possible). The pairwise delays are
checked over microphone triplets (``tau_ab + tau_bc = tau_ac`` within ``tol`` samples),
pairs that fail are dropped, and the per-channel times are the weighted least-squares
solution of the remaining pairs; a channel whose pairs are all rejected is NaN.
Band-limited events (chirps: low PHAT peaks, cycle-slip side peaks in a 5 ms window) get a
relative peak threshold and a longer window (up to ``max_window_s``).
The common offset of an event (its unknown emission time cancels in TDOA) is set from the
channels' onset edges.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from ._validate import (
    DetectorError,
    SilentChannelError,
    check_finite,
    check_fs,
    update_identical,
    warn_clipping,
    warn_duplicates,
    warn_polarity,
)
from .associate import Associator
from .gcc import (
    INTERP,
    _pairs,
    _pairwise_windows,
    solve_pairwise,
    triplet_consistency,
)
from .onset import FrontEnd, OnsetParams, refine_onset

__all__ = [
    "Events",
    "StreamingDetector",
    "detect_events",
    "detect_events_read",
    "detect_events_stream",
]

DEFAULT_MAX_DELAY = 0.01
_CHUNK = 1 << 17
#: Most events whose GCC-PHAT runs as one batch (:meth:`StreamingDetector._solve_many`);
#: 1 refines event by event (the same numbers up to rounding) ...
_BATCH = 32
#: ... and most channel pairs in one batch (its arrays stay in cache).
_BATCH_PAIRS = 1024


def _batch_size(k: int) -> int:
    """Events of k channels that :meth:`StreamingDetector._refine_many` solves at once."""
    return max(1, min(_BATCH, _BATCH_PAIRS * 2 // max(k * (k - 1), 2)))


#: Most bytes of complete events' samples copied out of the buffer to wait for a batch
#: (:attr:`StreamingDetector.defer`, as set by the streaming functions): 8 MB, e.g. 8
#: events of 16 channels at 48 kHz with the default windows (0.7 MB each).
DEFER_BYTES = 1 << 23


def _stream_detector(fs: float, m: int, max_delay: float | None, kwargs) -> StreamingDetector:
    """The detector of the streaming functions: complete events of several blocks copied
    out of the buffer and refined as one batch (:func:`_defer_count`)."""
    det = StreamingDetector(fs, m, max_delay=max_delay, **kwargs)
    det.defer = _defer_count(det)
    return det


def _defer_count(det: StreamingDetector) -> int:
    """``defer`` for ``det``: a GCC batch (:func:`_batch_size`) of events whose copies fit
    in :data:`DEFER_BYTES`; 0 (refined as they complete) when fewer than 2 would."""
    span = det.Lmax + 2 * (math.ceil(det.D) + det.pad) + 1  # samples of one event's copy
    n = min(_batch_size(det.m), DEFER_BYTES // (8 * det.m * span))
    return n if n >= 2 else 0


@dataclass(frozen=True)
class Events:
    """Detected sound events; unpacks as ``times, confidence = events``.

    Attributes
    ----------
    times : ndarray, shape (m, n)
        Arrival time of event j at channel i, seconds from the first sample; NaN where
        missing or rejected. Columns are in chronological order.
    confidence : ndarray, shape (m, n)
        In [0, 1]: mean GCC-PHAT peak of the channel's accepted pairs times the fraction of
        its pairs accepted (0 where ``times`` is NaN).
    onsets : ndarray, shape (m, n)
        The onset-detector times (seconds) before GCC refinement, NaN where no onset.
    ids : ndarray of int, shape (n,)
        Sequence number of each event among all candidate events (rejected candidates
        leave gaps).
    rejected : int
        Candidate events dropped (too few consistent channels).
    inverted : ndarray of bool, shape (m, n), optional
        True where the channel's sound came with inverted polarity relative to the
        majority of channels (a miswired microphone); the delays are measured after
        correcting it. ``None`` when unknown.
    """

    times: np.ndarray
    confidence: np.ndarray
    onsets: np.ndarray
    ids: np.ndarray
    rejected: int = 0
    inverted: np.ndarray | None = None

    def __iter__(self):
        return iter((self.times, self.confidence))

    def __len__(self) -> int:
        return 2

    @property
    def n(self) -> int:
        """Number of events."""
        return self.times.shape[1]

    @staticmethod
    def concatenate(m: int, parts: list[Events]) -> Events:
        """Join event lists in time order (``rejected`` is summed)."""
        if not parts:
            e = np.zeros((m, 0))
            return Events(e, e.copy(), e.copy(), np.zeros(0, dtype=int), 0, e.astype(bool))
        return Events(
            np.concatenate([p.times for p in parts], axis=1),
            np.concatenate([p.confidence for p in parts], axis=1),
            np.concatenate([p.onsets for p in parts], axis=1),
            np.concatenate([p.ids for p in parts]),
            sum(p.rejected for p in parts),
            np.concatenate(
                [
                    p.inverted if p.inverted is not None else np.zeros(p.times.shape, bool)
                    for p in parts
                ],
                axis=1,
            ),
        )


@dataclass
class _Pending:
    ch: int
    frame: int
    strength: float
    lo: int
    hi: int


@dataclass
class _Event:
    onsets: dict[int, tuple[float, float]]
    lo: int = 0
    hi: int = 0
    starts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    #: a deferred event's own copy of samples [lo, hi) of every channel (zero outside the
    #: buffer): all its refinement reads (None: it reads the detector's buffer)
    samples: np.ndarray | None = None


class StreamingDetector:
    """Detect sound events in audio fed block by block.

    Parameters
    ----------
    fs : float
        Sample rate in Hz.
    channels : int
        Number of channels m (>= 2).
    max_delay : float, optional
        Largest inter-microphone delay in seconds (array aperture / speed of sound);
        default 0.01 s (3.4 m). Events closer in time than this cannot be separated.
    method : {"energy", "flux"}
        Onset front end (see :mod:`detectors.onset`).
    interp : {"bandlimited", "parabolic", "none"}
        Sub-sample GCC-PHAT refinement.
    window_s : float
        GCC window per channel (seconds), starting ``pre_s`` before the channel's onset.
    pre_s : float
        Part of the window before the onset (covers onset-picking errors).
    tol : float
        Triplet-loop and least-squares residual tolerance, samples.
    min_channels : int, optional
        Fewest consistent channels an event needs (default ``max(2, ceil(m / 2))``).
    min_peak : float
        Pairs whose PHAT peak is below this are not used -- unless the event is
        band-limited: the threshold is then ``min(min_peak, peak_rel * median)`` of the
        event's pair peaks (a clean delay of a signal occupying a fraction f of the band
        peaks at about f, so a chirp's peaks are ~0.05 however clean it is). The triplet
        check is the guard against wrong peaks.
    peak_rel : float
        See ``min_peak``.
    max_window_s : float
        Longest GCC window (seconds). When the event's median pair peak is below
        ``min_peak`` (a band-limited sound: a 5 ms slice of a chirp is nearly a sinusoid,
        whose correlation has cycle-slip side peaks one period away), the window is
        doubled up to this length and the length with the highest median pair peak (the
        most occupied band) is used. Broadband claps keep ``window_s``.
    rel_peak : float
        Channels whose mean PHAT peak is below this fraction of the event's median pair
        peak are rejected (their window most likely misses the direct sound).
    recover : bool
        Look again for channels that have no onset in an event, or whose onset was
        rejected: their direct sound must lie within ``max_delay`` of every consistent
        channel, so the first-arrival edge is searched there and all channels are solved
        once more (kept only if more channels end up consistent).
    onset : OnsetParams, optional
        Onset detector settings (``method`` overrides ``onset.method``).

    Examples
    --------
    One clap reaching 4 microphones 7 samples apart, fed in blocks of 8192 samples (from a
    file: ``sf.blocks(path, blocksize=8192, always_2d=True)``, each block transposed to
    (channels, samples)):

    >>> fs, rng = 48000, np.random.default_rng(0)
    >>> clap = rng.normal(size=2400) * np.exp(-np.arange(2400) / 144)
    >>> x = 1e-3 * rng.normal(size=(4, fs))
    >>> for i in range(4):
    ...     x[i, 12000 + 7 * i : 14400 + 7 * i] += clap
    >>> det = StreamingDetector(fs, 4, max_delay=0.005)
    >>> found = [det.feed(x[:, k : k + 8192]) for k in range(0, fs, 8192)] + [det.finish()]
    >>> [e.n for e in found]  # the event is complete once the block after it is seen
    [0, 1, 0, 0, 0, 0, 0]
    >>> ev = found[1]
    >>> np.round((ev.times[:, 0] - ev.times[0, 0]) * fs, 2)  # arrival delays, samples
    array([ 0.,  7., 14., 21.])
    """

    def __init__(
        self,
        fs: float,
        channels: int,
        *,
        max_delay: float | None = None,
        method: str = "energy",
        interp: str = "bandlimited",
        window_s: float = 0.005,
        pre_s: float = 0.0005,
        tol: float = 0.5,
        min_channels: int | None = None,
        min_peak: float = 0.2,
        peak_rel: float = 0.3,
        rel_peak: float = 0.5,
        max_window_s: float = 0.08,
        recover: bool = True,
        onset: OnsetParams | None = None,
    ):
        self.fs = check_fs(fs)
        if not isinstance(channels, (int, np.integer)) or channels < 2:
            raise DetectorError(f"need at least 2 channels, got {channels!r}")
        self.m = m = int(channels)
        md = DEFAULT_MAX_DELAY if max_delay is None else max_delay
        if not (isinstance(md, (int, float, np.floating)) and math.isfinite(md) and md > 0):
            raise DetectorError(f"max_delay must be a positive number of seconds, got {md!r}")
        if interp not in INTERP:
            raise DetectorError(f"interp must be one of {INTERP}, got {interp!r}")
        if not (0 < pre_s < window_s):
            raise DetectorError(f"need 0 < pre_s < window_s, got {pre_s}, {window_s}")
        params = onset or OnsetParams()
        if params.method != method:
            params = OnsetParams(**{**params.__dict__, "method": method})
        self.front = FrontEnd(params, self.fs, m)
        self.D = md * self.fs  # samples
        self.interp = interp
        self.L = max(16, round(window_s * self.fs))
        if not (max_window_s > 0 and math.isfinite(max_window_s)):
            raise DetectorError(f"max_window_s must be a positive number, got {max_window_s!r}")
        self.Lmax = max(self.L, round(max_window_s * self.fs))
        self.peak_rel = float(peak_rel)
        self.pre = max(2, round(pre_s * self.fs))
        self.tol = float(tol)
        self.min_peak = float(min_peak)
        self.recover = bool(recover)
        self.rel_peak = float(rel_peak)
        # recovery looks up to D around an event: its samples are kept that much longer
        self.pad = math.ceil(self.D) + self.pre + 1 if self.recover else 0
        mc = max(2, -(-m // 2)) if min_channels is None else int(min_channels)
        if not 2 <= mc <= m:
            raise DetectorError(f"min_channels must be in 2..{m}, got {mc}")
        self.min_channels = mc
        self.assoc = Associator(m, self.D, mc)
        self._tapers: dict[int, np.ndarray] = {}
        self.buf = np.zeros((m, 0))
        self.buf_start = 0
        self.pending: list[_Pending] = []
        self.ready: list[_Event] = []
        self.nonzero = np.zeros(m, dtype=bool)
        self.checked = 0  # samples before this were validated (energy front end)
        self.same = ~np.eye(m, dtype=bool)  # pairs identical so far, sample for sample
        self.clipped: set[int] = set()
        self.n_candidates = 0
        self.rejected = 0
        self.finished = False
        self.peak_buffer = 0  # largest buffer length seen (samples), for memory checks
        # complete events wait until this many are complete, to be GCC-refined as one
        # batch (0 or 1: each call's events at once); the final call refines whatever
        # waits. While they wait, their samples either stay buffered (``hold``: the buffer
        # is a view of the caller's array, detect_events) or are copied out of the buffer
        # (samples [lo, hi), so the buffer moves on; memory: fewer than ``defer`` copies of
        # m * (Lmax + 2 * (D + pad)) samples each, float64)
        self.defer = 0
        self.hold = False
        self.deferred: list[_Event] = []
        # feed_from(): the buffer is a view of this storage, up to column _store_end
        self._store: np.ndarray | None = None
        self._store_end = 0

    # -- public -------------------------------------------------------------------------
    @property
    def samples_seen(self) -> int:
        return self.buf_start + self.buf.shape[1]

    def feed(self, block: np.ndarray) -> Events:
        """Process one block of shape (channels, samples); return events completed so far.

        Raises
        ------
        DetectorError
            Wrong dtype, shape or channel count, or non-finite samples.
        """
        if self.finished:
            raise DetectorError("feed() after finish()")
        prev = self.buf
        self._check_block(block)
        # one pass: append (and convert to float64) into a fresh contiguous buffer
        self.buf = np.concatenate((self.buf, block), axis=1, dtype=np.float64)
        return self._ingest(prev)

    def feed_from(self, read: Callable[[np.ndarray], int], n: int) -> tuple[Events, int]:
        """:meth:`feed` of up to ``n`` samples that ``read(out)`` writes into ``out``
        (channels, n), float64, returning how many it wrote (0: the end of the audio).

        ``out`` is a view of the detector's own storage, right after the samples it still
        holds, so the samples are decoded in place: no block is allocated or copied (a
        :meth:`Recording.reader <soundgeom.pipeline.recording.Recording.reader>` writes
        there directly). Returns the events completed so far and the number of samples read.
        """
        if self.finished:
            raise DetectorError("feed_from() after finish()")
        held = self.buf.shape[1]
        store, end = self._store, self._store_end
        if store is not None and held and self.buf.base is not store:  # fed otherwise
            store = None
        if store is None or end + n > store.shape[1]:  # move what is held to the front
            if store is None or held + n > store.shape[1]:
                store = np.empty((self.m, 2 * (held + n)))
            store[:, :held] = self.buf
            self._store, end = store, held
            self.buf = store[:, :held]
        k = int(read(store[:, end : end + n]))
        if k:
            prev = self.buf
            self.buf = store[:, end - held : end + k]
            self._store_end = end + k
            try:
                return self._ingest(prev), k
            except DetectorError:
                self._store_end = end
                raise
        return Events.concatenate(self.m, []), 0

    def _feed_view(self, audio: np.ndarray, end: int) -> Events:
        """:meth:`feed` of ``audio[:, samples_seen:end]`` for a whole float64 array in memory.

        The buffer becomes a view of ``audio`` (no copy of the samples); the processing is
        the same as feeding that block, so the results are the same.
        """
        prev = self.buf
        self.buf = audio[:, self.buf_start : end]
        return self._ingest(prev)

    def _ingest(self, prev: np.ndarray) -> Events:
        """Check and process the samples of the buffer after those of ``prev`` (the buffer
        before them, restored when the new samples are rejected)."""
        n_old = prev.shape[1]
        power = None
        try:
            if self.front.p.method == "energy":
                # the frames' sums of squares screen the samples (NaN, silence, duplicates,
                # extremes); samples not in a frame yet are only checked for NaN/inf now
                power = self.front.frame_power(self.buf, self.buf_start)
                lo = self.checked - self.buf_start
                hi = lo + power.shape[1] * self.front.hop
                if hi > lo:
                    self._check_frames(self.buf[:, lo:hi], power, self.checked)
                t0 = max(n_old, hi)
                if t0 < self.buf.shape[1]:
                    where = f" (block starting at sample {self.buf_start + t0})"
                    check_finite(self.buf[:, t0:], "audio", where)
                self.checked += hi - lo
            else:
                self._check_new(self.buf[:, n_old:])
        except DetectorError:
            self.buf = prev
            raise
        self.peak_buffer = max(self.peak_buffer, self.buf.shape[1])
        trig = self.front.process(self.buf, self.buf_start, power)
        for c, k, st in trig:
            lo, hi = self.front.edge_segment(k)
            self.pending.append(_Pending(c, k, st, max(lo, 0), hi))
        return self._advance(final=False)

    def finish(self) -> Events:
        """Flush: process what remains and return the last events.

        Raises
        ------
        DetectorError
            When nothing was fed, or some channel was silent (all zeros) throughout.
        """
        if self.finished:
            raise DetectorError("finish() called twice")
        self.finished = True
        if self.samples_seen == 0:
            raise DetectorError("audio is empty (no samples were fed)")
        if self.checked < self.samples_seen and self.front.p.method == "energy":
            self._check_new(self.buf[:, self.checked - self.buf_start :])  # the last samples
        silent = np.flatnonzero(~self.nonzero)
        if silent.size == self.m:
            raise DetectorError("audio is silent (all samples are zero)")
        if silent.size:
            raise SilentChannelError(silent.tolist())
        warn_duplicates(self.same)
        return self._advance(final=True)

    # -- internals ----------------------------------------------------------------------
    def _check_block(self, block: object) -> None:
        if not isinstance(block, np.ndarray):
            raise DetectorError(
                f"audio block must be a numpy array (channels, samples), got {type(block).__name__}"
            )
        if not np.issubdtype(block.dtype, np.floating):
            raise DetectorError(
                f"audio must be a floating-point array, got dtype {block.dtype}; "
                "convert integer PCM to float first"
            )
        if block.ndim != 2 or block.shape[0] != self.m:
            raise DetectorError(
                f"audio block must have shape ({self.m}, samples), got {block.shape} "
                "(soundfile yields (samples, channels): pass block.T)"
            )

    def _check_new(self, b: np.ndarray) -> None:
        """Validate the new samples ``b`` (m, k): the last ``k`` samples seen."""
        if not b.shape[1]:
            return
        start = self.samples_seen - b.shape[1]
        # row by row: on a 2-D view (the whole-array path) np.argmax(axis=1) copies
        imax = np.array([row.argmax() for row in b])
        imin = np.array([row.argmin() for row in b])
        rows = np.arange(self.m)
        hi, lo = b[rows, imax], b[rows, imin]
        if not (np.isfinite(hi).all() and np.isfinite(lo).all()):  # NaN/inf reach max/min
            check_finite(b, "audio", f" (block starting at sample {start})")
        if not self.nonzero.all():
            self.nonzero |= (hi != 0) | (lo != 0)
        update_identical(self.same, b, hi, lo)
        self._check_clipping(b, imax, imin, start)

    def _check_frames(self, b: np.ndarray, power: np.ndarray, start: int) -> None:
        """:meth:`_check_new` of the whole frames ``b`` (m, nf * hop) from their powers.

        ``power`` (m, nf) are the frames' sums of squares (the energy front end's), which
        settle most checks without another pass over the samples: NaN/inf make a sum
        non-finite; a channel with a positive sum is not silent; identical channels have
        equal sums; and a frame holding a sample ``v`` has a power of at least ``v**2``,
        so each channel's extremes are searched only in its loudest frames (exactly).
        """
        m, nf = power.shape
        S = power.sum(axis=1)
        if not np.isfinite(S).all():  # NaN/inf (or overflow: then nothing is raised)
            check_finite(b, "audio", f" (block starting at sample {start})")
        if not self.nonzero.all():
            nz = S > 0
            for c in np.flatnonzero(~nz & ~self.nonzero):  # all tiny (squares underflow)?
                nz[c] = bool(np.any(b[c] != 0))
            self.nonzero |= nz
        if self.same.any():
            with np.errstate(invalid="ignore"):
                self.same &= np.abs(S[:, None] - S[None, :]) <= 1e-9 * np.maximum(
                    S[:, None], S[None, :]
                )
            update_identical(self.same, b)  # exact, for the pairs that remain (rare)
        frames = b.reshape(m, nf, -1)
        with np.errstate(invalid="ignore"):
            # a channel's largest |sample| lies in a frame of power >= max power / hop
            thr = power.max(axis=1) / frames.shape[2]
            for _ in range(2):
                rows, cols = np.nonzero(power >= thr[:, None])
                seg = frames[rows, cols]
                jmax, jmin = seg.argmax(axis=1), seg.argmin(axis=1)
                r = np.arange(rows.size)
                vmax, vmin = seg[r, jmax], seg[r, jmin]
                hi = np.full(m, -np.inf)
                lo = np.full(m, np.inf)
                np.maximum.at(hi, rows, vmax)
                np.minimum.at(lo, rows, vmin)
                # a sample above hi (below lo) would lie in a frame of power >= hi**2
                bound = np.minimum(np.where(hi > 0, hi * hi, 0.0), np.where(lo < 0, lo * lo, 0.0))
                if not (bound < thr).any():
                    break
                thr = np.minimum(thr, bound)
        # first occurrence of each channel's extreme (frames in time order per channel)
        imax = np.zeros(m, dtype=np.int64)
        imin = np.zeros(m, dtype=np.int64)
        for out, v, j, ext in ((imax, vmax, jmax, hi), (imin, vmin, jmin, lo)):
            hit = np.flatnonzero(v == ext[rows])
            ch, first = np.unique(rows[hit], return_index=True)
            k = hit[first]
            out[ch] = cols[k] * frames.shape[2] + j[k]
        self._check_clipping(b, imax, imin, start)

    def _check_clipping(self, b: np.ndarray, imax: np.ndarray, imin: np.ndarray, start: int):
        """Clipping: cheap screen (is the first extreme sample part of a flat top?), then
        the full run-length check only for suspicious channels not yet reported."""
        n = b.shape[1]
        sus = []
        for c in range(self.m):
            if c in self.clipped:
                continue
            for i in (int(imax[c]), int(imin[c])):
                v = b[c, i]
                if (i + 1 < n and b[c, i + 1] == v) or (i > 0 and b[c, i - 1] == v):
                    sus.append(c)
                    break
        if sus:
            with np.errstate(all="ignore"):
                hit = warn_clipping(b[sus], name="audio", offset=start, channels=sus)
            self.clipped.update(hit)

    def _taper(self, L: int) -> np.ndarray:
        if L in self._tapers:
            return self._tapers[L]
        pre = self.pre
        w = np.ones(L)
        w[:pre] = 0.5 - 0.5 * np.cos(np.pi * (np.arange(pre) + 0.5) / pre)
        q = L // 4
        w[L - q :] = 0.5 + 0.5 * np.cos(np.pi * (np.arange(q) + 0.5) / q)
        self._tapers[L] = w
        return w

    def _get(
        self, ch: int | np.ndarray | slice, lo: int, hi: int, e: _Event | None = None
    ) -> np.ndarray:
        """Samples [lo, hi) of channel(s) ``ch`` (a slice: all), zero outside what is
        buffered -- or, for an event ``e`` with its own copy, outside that copy. A copy,
        except a view of the buffer for one channel ``ch`` (not to be written to)."""
        buf, start = self._source(e)
        if isinstance(ch, (int, np.integer)) and lo >= start and hi <= start + buf.shape[1]:
            return buf[ch, lo - start : hi - start]  # a view (the callers only read it)
        n = hi - lo
        chs = ch if isinstance(ch, slice) else np.atleast_1d(ch)
        out = np.zeros((buf[chs, :0].shape[0], n))
        a, b = max(lo, start), min(hi, start + buf.shape[1])
        if b > a:
            out[:, a - lo : b - lo] = buf[chs, a - start : b - start]
        return out if isinstance(ch, slice) or np.ndim(ch) else out[0]

    def _source(self, e: _Event | None) -> tuple[np.ndarray, int]:
        """The samples event ``e`` reads (its own copy, else the buffer) and the index of
        their first sample."""
        if e is not None and e.samples is not None:
            return e.samples, e.lo
        return self.buf, self.buf_start

    def _advance(self, final: bool) -> Events:
        end = self.samples_seen
        # 1. refine triggers whose edge segment is complete
        keep = []
        for p in self.pending:
            if p.hi <= end or final:
                hi = min(p.hi, end)
                if hi - p.lo >= 8:
                    o = p.lo + refine_onset(self._get(p.ch, p.lo, hi), self.front.p.refine)
                    self.assoc.add(o, p.ch, p.strength)
            else:
                keep.append(p)
        self.pending = keep
        # 2. associate onsets that can no longer change
        if final:
            horizon = np.inf
        else:
            horizon = self.front.decided * self.front.hop + self.front.earliest_edge_offset
            if self.pending:
                horizon = min(horizon, min(p.lo for p in self.pending))
        for ev in self.assoc.pop_ready(horizon):
            e = _Event(ev)
            o = np.array([t for t, _ in ev.values()])
            e.starts = np.floor(o).astype(np.int64) - self.pre
            e.lo = int(e.starts.min()) - self.pad
            e.hi = int(e.starts.max()) + self.Lmax + self.pad
            self.ready.append(e)
        # 3. GCC-refine events whose windows are complete
        done, waiting = [], []
        for e in self.ready:
            (done if e.hi <= end or final else waiting).append(e)
        if final or len(self.deferred) + len(done) >= max(self.defer, 1):
            done, self.deferred = self.deferred + done, []  # in order: the waiting first
            self.ready = waiting
        elif self.hold:  # they wait in ``ready``, their samples buffered
            done = []
        else:  # they wait for a batch: copied out of the buffer, which moves on
            for e in done:
                e.samples = self._get(slice(None), e.lo, e.hi)
            self.deferred += done
            self.ready = waiting
            done = []
        out = self._refine_many(done)
        # 4. drop samples nobody needs any more
        # (an event needs pre + pad samples before its earliest onset)
        back = self.pre + 1 + self.pad
        need = [
            self.front.need_from,
            self.front.decided * self.front.hop + self.front.earliest_edge_offset - back,
        ]
        need += [p.lo - back for p in self.pending]
        need += [e.lo for e in self.ready]
        if self.assoc.pool:
            need.append(math.floor(self.assoc.earliest) - back)
        cut = min(need) - self.buf_start
        if cut > 0:
            self.buf = self.buf[:, cut:]
            self.buf_start += cut
        parts = [p for p in out if p is not None]
        ev = Events.concatenate(self.m, parts)
        return ev

    def _solve_adaptive(self, chs: np.ndarray, onsets: np.ndarray, first=None, e=None):
        """:meth:`_solve` with the window grown for band-limited events.

        ``first``: the result of ``_solve(chs, onsets, self.L)`` when the caller has it.
        Returns (t, keep, peak, polarity, L) with L the window length used (samples).
        """
        L = self.L
        best = (*(self._solve(chs, onsets, L, e) if first is None else first), L)
        med = _median_pair_peak(best[2])
        if med >= self.min_peak:
            return best
        while 2 * L <= self.Lmax:
            L *= 2
            cand = (*self._solve(chs, onsets, L, e), L)
            m2 = _median_pair_peak(cand[2])
            if m2 > med:
                best, med = cand, m2
        return best

    def _solve(self, chs: np.ndarray, onsets: np.ndarray, L: int, e: _Event | None = None):
        """GCC-PHAT over all pairs of onset-aligned windows, triplet check, least squares
        (on the samples of event ``e``, :meth:`_source`).

        Returns (t, keep, peak, polarity): per-channel times in samples (mean 0, NaN if
        rejected), kept pairs, PHAT peaks and each channel's polarity (+1 / -1).
        """
        return self._solve_many(chs[None], onsets[None], L, None if e is None else [e])[0]

    def _windows(self, chs: np.ndarray, starts: np.ndarray, L: int, events) -> np.ndarray:
        """Samples ``[starts, starts + L)`` of channels ``chs`` (E, k) of each event's
        :meth:`_source` (``events``: E events, or None for the buffer): (E, k, L)."""
        E, k = chs.shape
        srcs = [self._source(None)] if events is None else [self._source(e) for e in events]
        if len(srcs) == 1 or all(b is srcs[0][0] for b, _ in srcs):
            buf, b0 = srcs[0]
            inb = (starts.min(axis=1) >= b0) & (starts.max(axis=1) + L <= b0 + buf.shape[1])
            if inb.all():
                return buf[chs[:, :, None], (starts - b0)[:, :, None] + np.arange(L)]
        win = np.empty((E, k, L))
        for j in range(E):
            buf, b0 = srcs[0 if len(srcs) == 1 else j]
            if starts[j].min() >= b0 and starts[j].max() + L <= b0 + buf.shape[1]:
                win[j] = buf[chs[j, :, None], (starts[j] - b0)[:, None] + np.arange(L)]
            else:
                e = None if events is None else events[j]
                win[j] = [self._get(int(c), int(s), int(s) + L, e)
                          for c, s in zip(chs[j], starts[j], strict=True)]  # fmt: skip
        return win

    def _solve_many(
        self, chs: np.ndarray, onsets: np.ndarray, L: int, events: list[_Event] | None = None
    ) -> list[tuple]:
        """:meth:`_solve` of E events with the same number of channels k at once.

        ``chs`` (E, k) channels and ``onsets`` (E, k) their onsets (samples), ``events``
        the E events whose samples they are (default: those of the buffer). The FFTs,
        peak searches, refinements, triplet checks and least-squares solves run over all
        events together; returns the E results of :meth:`_solve`.
        """
        E, k = chs.shape
        starts = np.floor(onsets).astype(np.int64) - self.pre
        win = self._windows(chs, starts, L, events)
        win *= self._taper(L)
        ds = starts[:, None, :] - starts[:, :, None]  # start offset of b relative to a
        Dm = math.ceil(self.D) + 2
        lo = np.maximum(-(L // 2), -Dm - ds)
        hi = np.minimum(L // 2, Dm - ds)
        ia, ib, lag, val, pol = _pairwise_windows(win, lo, hi, self.interp)
        tau = np.zeros((E, k, k))
        peak = np.zeros((E, k, k))
        tau[:, ia, ib] = ds[:, ia, ib] + lag
        tau[:, ib, ia] = -tau[:, ia, ib]
        peak[:, ia, ib] = peak[:, ib, ia] = val
        # band-limited sounds peak low however clean they are: relative threshold
        floor = np.minimum(self.min_peak, self.peak_rel * _median_rows(val))
        valid = (peak >= floor[:, None, None]) & (lo <= hi)
        valid &= np.swapaxes(valid, 1, 2)
        valid[:, np.arange(k), np.arange(k)] = False
        keep = triplet_consistency(tau, valid, self.tol)
        # a channel held by a single pair cannot be cross-checked: needs two (m >= 3)
        mp = 2 if k >= 3 else 1
        t, keep = solve_pairwise(tau, np.where(keep, peak, 0.0), keep, self.tol, min_pairs=mp)
        if self.rel_peak > 0:
            # A window without the direct sound (onset captured by a precursor) gives
            # weak but mutually consistent peaks -- triplets cannot see a per-channel
            # error. Channels far below the event's typical peak are dropped (and left
            # to the recovery pass).
            n = keep.sum(axis=2)
            chan_peak = (peak * keep).sum(axis=2) / np.maximum(n, 1)
            kept = np.where(keep, peak, np.nan).reshape(E, -1)
            weak = (n > 0) & (chan_peak < self.rel_peak * _median_rows(kept)[:, None])
            for j in np.flatnonzero(weak.any(axis=1)):
                kj = keep[j]
                kj[weak[j], :] = False
                kj[:, weak[j]] = False
                t[j], keep[j] = solve_pairwise(
                    tau[j], np.where(kj, peak[j], 0.0), kj, self.tol, min_pairs=mp
                )
        return [(t[j], keep[j], peak[j], pol[j]) for j in range(E)]

    def _recover(self, c: int, t_good: np.ndarray, e: _Event | None = None) -> float | None:
        """Onset of channel ``c`` searched where the consistent channels allow it.

        Every arrival lies within ``D`` of every other, so channel ``c``'s direct sound is
        in ``[max(t_good) - D, min(t_good) + D]``; its first-arrival edge there is
        returned (global samples), or None if the segment is too short.
        """
        lo = math.floor(np.max(t_good) - self.D) - self.pre
        hi = math.ceil(np.min(t_good) + self.D) + self.pre
        if hi - lo < 16:
            return None
        return lo + refine_onset(self._get(c, lo, hi, e), "edge")

    def _refine_many(self, events: list[_Event]) -> list[Events | None]:
        """:meth:`_refine` of each event, the first GCC-PHAT solve of events with the same
        number of channels batched (:meth:`_solve_many`, at most :data:`_BATCH` at once)."""
        first: list = [None] * len(events)
        if _BATCH > 1 and len(events) > 1:
            groups: dict[int, list[int]] = {}
            for i, e in enumerate(events):
                groups.setdefault(len(e.onsets), []).append(i)
            for k, idx in groups.items():
                size = _batch_size(k)
                for j in range(0, len(idx), size):
                    sub = idx[j : j + size]
                    chs = np.array([sorted(events[i].onsets) for i in sub])
                    ons = np.array(
                        [[events[i].onsets[c][0] for c in row] for i, row in zip(sub, chs)]
                    )
                    evs = [events[i] for i in sub]
                    for i, res in zip(sub, self._solve_many(chs, ons, self.L, evs), strict=True):
                        first[i] = res
        return [self._refine(e, f) for e, f in zip(events, first, strict=True)]

    def _refine(self, e: _Event, first: tuple | None = None) -> Events | None:
        """GCC-refine one event (``first``: its :meth:`_solve` at the default window)."""
        m, fs = self.m, self.fs
        self.n_candidates += 1
        cid = self.n_candidates - 1
        chs = np.array(sorted(e.onsets))
        onsets = np.array([e.onsets[c][0] for c in chs])
        raw = np.full(m, np.nan)
        raw[chs] = onsets
        t, keep, peak, pol, L = self._solve_adaptive(chs, onsets, first, e)
        ok = np.isfinite(t)
        if ok.sum() < self.min_channels:
            self.rejected += 1
            return None
        if self.recover and ok.sum() < m:
            # channels with no onset or a rejected one: look again where the consistent
            # channels say the direct sound must be, then solve once more with all
            offset = statistics.median((onsets[ok] - t[ok]).tolist())
            t_good = t[ok] + offset
            new = raw.copy()
            new[chs[~ok]] = np.nan
            for c in range(m):
                if np.isnan(new[c]):
                    o = self._recover(c, t_good, e)
                    if o is not None:
                        new[c] = o
            chs2 = np.flatnonzero(np.isfinite(new))
            t2, keep2, peak2, pol2 = self._solve(chs2, new[chs2], L, e)
            if np.isfinite(t2).sum() > ok.sum():
                chs, onsets, t, keep, peak, pol = chs2, new[chs2], t2, keep2, peak2, pol2
                ok = np.isfinite(t)
        offset = statistics.median((onsets[ok] - t[ok]).tolist())
        times = np.full((m, 1), np.nan)
        conf = np.zeros((m, 1))
        times[chs[ok], 0] = (t[ok] + offset) / fs
        k = chs.size
        npairs = keep.sum(axis=1)
        mean_peak = np.where(npairs > 0, (peak * keep).sum(axis=1) / np.maximum(npairs, 1), 0.0)
        conf[chs, 0] = np.clip(mean_peak * npairs / max(k - 1, 1), 0.0, 1.0) * ok
        inv = np.zeros((m, 1), dtype=bool)
        inv[chs[ok], 0] = pol[ok] < 0
        return Events(times, conf, raw[:, None] / fs, np.array([cid]), 0, inv)


def _median_pair_peak(peak: np.ndarray) -> float:
    """Median of the upper-triangle PHAT peaks of a (k, k) matrix (0 when k < 2)."""
    k = peak.shape[0]
    if k < 2:
        return 0.0
    return _median(peak[_pairs(k)])


def _median_rows(a: np.ndarray) -> np.ndarray:
    """:func:`_median` of each row of ``a`` (E, p), NaN entries left out (NaN for a row of
    NaN only)."""
    v = np.sort(a, axis=1)  # NaN last
    c = (~np.isnan(v)).sum(axis=1)
    h = c // 2
    rows = np.arange(v.shape[0])
    hi = v[rows, np.minimum(h, v.shape[1] - 1)]
    lo = v[rows, np.maximum(h - 1, 0)]
    return np.where(c % 2 == 1, hi, (lo + hi) / 2)


def _median(a: np.ndarray) -> float:
    """``np.median`` of a small 1-D array without NaN (the same value, a tenth of the cost)."""
    v = np.sort(a)
    h = v.size // 2
    return float(v[h]) if v.size % 2 else float((v[h - 1] + v[h]) / 2)


def _finish(det: StreamingDetector, parts: list[Events]) -> Events:
    parts.append(det.finish())
    ev = Events.concatenate(det.m, parts)
    warn_polarity(ev.inverted, np.isfinite(ev.times))
    return dataclasses.replace(ev, rejected=det.rejected)


def detect_events(
    audio: np.ndarray, fs: float, *, max_delay: float | None = None, **kwargs
) -> Events:
    """Arrival times of sound events (claps) in multichannel audio.

    Parameters
    ----------
    audio : ndarray, shape (m, samples)
        Floating-point audio, m >= 2 channels.
    fs : float
        Sample rate in Hz.
    max_delay : float, optional
        Largest inter-microphone delay in seconds (aperture / speed of sound); default
        0.01 s.
    **kwargs
        Settings of :class:`StreamingDetector` (``method``, ``interp``, ``window_s``,
        ``tol``, ``min_channels``, ...).

    Returns
    -------
    Events
        Unpacks as ``times, confidence``: (m, n) arrival times in seconds (NaN where
        missing) and per-entry confidence; events in chronological order.

    Raises
    ------
    DetectorError
        Wrong type/dtype/shape, fewer than 2 channels, empty, NaN samples, silent channels.

    Warns
    -----
    ClippingWarning
        A channel looks clipped.
    """
    from ._validate import check_audio

    fs = check_fs(fs)
    a = check_audio(audio, finite=False)  # the detector checks every sample it is fed
    det = StreamingDetector(fs, a.shape[0], max_delay=max_delay, **kwargs)
    det.defer, det.hold = _BATCH, True  # a batch at a time: the samples are in memory anyway
    n = a.shape[1]
    # Feeding chunks gives the same result as one block (the detector is block-size
    # invariant) and keeps the working set in cache; the buffer is a view of ``a``.
    parts = [det._feed_view(a, min(i + _CHUNK, n)) for i in range(0, n, _CHUNK)]
    return _finish(det, parts)


def detect_events_stream(
    blocks: Iterable[np.ndarray],
    fs: float,
    *,
    channels: int | None = None,
    max_delay: float | None = None,
    **kwargs,
) -> Events:
    """:func:`detect_events` on audio given as an iterable of (channels, samples) blocks.

    Memory is bounded by the block size (plus about ``2 * max_delay + max_window_s`` seconds,
    and :data:`DEFER_BYTES` of complete events waiting for a batch),
    not by the total length. With ``soundfile``:
    ``detect_events_stream((b.T for b in sf.blocks(path, blocksize=65536)), fs)``.

    Parameters
    ----------
    blocks : iterable of ndarray, each shape (m, samples)
    fs : float
        Sample rate in Hz.
    channels : int, optional
        Number of channels (default: from the first block).
    max_delay, **kwargs
        As for :func:`detect_events`.

    Returns
    -------
    Events
    """
    fs = check_fs(fs)
    det: StreamingDetector | None = None
    parts: list[Events] = []
    for b in blocks:
        if det is None:
            if channels is None:
                if not isinstance(b, np.ndarray) or b.ndim != 2:
                    raise DetectorError(
                        f"audio blocks must be arrays of shape (channels, samples), got "
                        f"{getattr(b, 'shape', type(b).__name__)}"
                    )
                channels = b.shape[0]
            det = _stream_detector(fs, channels, max_delay, kwargs)
        ev = det.feed(b)
        if ev.n:
            parts.append(ev)
    if det is None:
        raise DetectorError("audio is empty (no blocks)")
    return _finish(det, parts)


def detect_events_read(
    read: Callable[[np.ndarray], int],
    fs: float,
    channels: int,
    *,
    block: int = 1 << 16,
    max_delay: float | None = None,
    **kwargs,
) -> Events:
    """:func:`detect_events_stream` on audio that ``read(out)`` decodes block by block into
    the detector's buffer (:meth:`StreamingDetector.feed_from`; e.g. the ``read`` of
    :meth:`Recording.reader <soundgeom.pipeline.recording.Recording.reader>`): the same
    events, without allocating and copying every block. Complete events are copied out of
    the buffer and GCC-refined a batch at a time (``StreamingDetector.defer``: a few
    events, across blocks), as :func:`detect_events_stream` does.

    Parameters
    ----------
    read : callable(out) -> int
        Writes the next samples into ``out`` (channels, k) float64 and returns how many
        (0 at the end).
    fs : float
        Sample rate in Hz.
    channels : int
        Number of channels.
    block : int
        Samples per ``read`` call.
    max_delay, **kwargs
        As for :func:`detect_events`.

    Returns
    -------
    Events
    """
    fs = check_fs(fs)
    det = _stream_detector(fs, channels, max_delay, kwargs)
    parts: list[Events] = []
    while True:
        ev, k = det.feed_from(read, int(block))
        if ev.n:
            parts.append(ev)
        if not k:
            break
    if det.samples_seen == 0:
        raise DetectorError("audio is empty (no samples were read)")
    return _finish(det, parts)
