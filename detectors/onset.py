"""Per-channel onset ("sound flank") detection with adaptive thresholds.

Two front ends turn samples into frame-level decisions, both causal with a bounded
look-ahead so that they give identical results on a whole array and on the same samples
fed block by block (see :mod:`detectors.stream`):

``"energy"`` (default, fast)
    Frame energy ``E[k]`` in dB over hops of ``hop`` samples. A flank is a frame whose
    energy exceeds (a) the tracked noise floor by ``snr_db`` and (b) the maximum of the
    preceding ``pre_s`` seconds by ``rise_db``. Condition (b) is what makes the detector
    robust to reverberation tails and early reflections: the decaying tail of an event, and
    reflections weaker than the direct sound, never rise above the recent maximum. The noise
    floor follows the minimum of ``E`` and rises by at most ``floor_rise_db_s`` dB per
    second (minimum statistics), so a constant or slowly varying noise floor is tracked and
    an event does not lift it.
``"flux"``
    Spectral flux of a log-mel spectrogram (librosa's ``onset_strength``: mean positive
    difference between consecutive frames, in dB). An onset is a local maximum of the flux
    exceeding the median of the preceding ``median_s`` seconds by ``flux_db`` dB.

Frame decisions are then refined to sub-sample resolution on the samples around the
triggering frame: by default the first-arrival edge (first threshold crossing of the
magnitude, relative to the local noise and peak), or an AIC change-point picker.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ._validate import DetectorError

__all__ = ["METHODS", "OnsetParams", "aic_pick", "detect_onsets", "edge_pick", "refine_onset"]

METHODS = ("energy", "flux")

_TINY = 1e-20  # power floor, -200 dB


@dataclass(frozen=True)
class OnsetParams:
    """Onset detector settings (times in seconds, levels in dB).

    Attributes
    ----------
    method : {"energy", "flux"}
    hop_s : float
        Frame hop (default 2 ms).
    snr_db : float
        Energy front end: required level above the tracked noise floor.
    rise_db : float
        Energy front end: required rise above the maximum of the preceding ``pre_s``.
    pre_s : float
        Length of the "low energy before" period.
    floor_rise_db_s : float
        Largest upward drift of the tracked noise floor, dB per second.
    flux_db : float
        Flux front end: required flux above its running median.
    median_s : float
        Flux front end: length of the running median.
    dead_s : float
        Refractory time after an onset on the same channel (reverberation tail).
    confirm_s : float
        The sample-level edge search extends this far past the triggering frame; the edge
        is the first crossing of a fraction of the peak in the searched segment, so a weak
        precursor (more than ~14 dB below the main flank) does not capture the onset.
    refine : {"edge", "aic"}
        Sample-level refinement: first-arrival threshold crossing or AIC change point.
    """

    method: str = "energy"
    hop_s: float = 0.002
    snr_db: float = 12.0
    rise_db: float = 9.0
    pre_s: float = 0.02
    floor_rise_db_s: float = 3.0
    flux_db: float = 6.0
    median_s: float = 0.1
    dead_s: float = 0.05
    confirm_s: float = 0.008
    refine: str = "edge"

    def check(self) -> None:
        if self.method not in METHODS:
            raise DetectorError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.refine not in ("edge", "aic"):
            raise DetectorError(f"refine must be 'edge' or 'aic', got {self.refine!r}")
        for name in ("hop_s", "pre_s", "median_s", "dead_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise DetectorError(f"{name} must be a positive number of seconds, got {v}")


def edge_pick(seg: np.ndarray, frac: float = 0.2, k_sigma: float = 6.0) -> float:
    """First-arrival edge (samples into ``seg``): first threshold crossing of ``|seg|``.

    The threshold is the larger of ``k_sigma`` noise standard deviations (estimated from
    the mean absolute value of the first quarter of ``seg``) and ``frac`` times the peak
    magnitude of ``seg``; the crossing is interpolated linearly between samples. This is
    insensitive to the low-level pre-ringing of band-limited (fractional-delay, anti-alias)
    filters, which pulls variance-based pickers early.

    Parameters
    ----------
    seg : ndarray, shape (N,)
        Samples around one onset, quiet part first.
    frac, k_sigma : float

    Returns
    -------
    float : edge position in samples from ``seg[0]`` (falls back to :func:`aic_pick` when
    the segment starts above the threshold).
    """
    N = seg.size
    a = np.abs(seg)
    nq = min(N, max(4, N // 4))
    # the ufuncs' reductions directly: the ndarray methods' Python wrappers cost as much
    # as the work on these few hundred samples (this runs once per onset)
    sigma = 1.2533 * float(np.add.reduce(a[:nq])) / nq  # from mean |x| of Gaussian noise
    thr = max(k_sigma * sigma, frac * float(np.maximum.reduce(a)))
    above = np.greater_equal(a, thr)
    i = int(above.argmax())
    if i == 0 or not above[i]:
        return aic_pick(seg)
    return i - 1 + float((thr - a[i - 1]) / (a[i] - a[i - 1]))


def refine_onset(seg: np.ndarray, how: str = "edge") -> float:
    """Sub-sample onset position in ``seg`` by ``"edge"`` (default) or ``"aic"``."""
    return edge_pick(seg) if how == "edge" else aic_pick(seg)


def aic_pick(seg: np.ndarray) -> float:
    """Change point (samples into ``seg``) between a quiet and a loud part, by AIC.

    ``AIC(k) = k log var(seg[:k]) + (N - k) log var(seg[k:])``; the minimum is the onset.
    The returned position is refined to sub-sample resolution by a parabola through the
    AIC minimum and its neighbours.

    Parameters
    ----------
    seg : ndarray, shape (N,)
        Samples around one onset, N >= 8.

    Returns
    -------
    float : onset position in samples from ``seg[0]``.
    """
    N = seg.size
    x = seg - np.mean(seg[: max(2, N // 8)])
    c1 = np.cumsum(x)
    c2 = np.cumsum(x * x)
    k = np.arange(2, N - 1)
    v1 = c2[k - 1] / k - (c1[k - 1] / k) ** 2
    n2 = N - k
    s1, s2 = c1[-1] - c1[k - 1], c2[-1] - c2[k - 1]
    v2 = s2 / n2 - (s1 / n2) ** 2
    eps = 1e-12 * max(float(c2[-1]) / N, 1e-300)
    aic = k * np.log(np.maximum(v1, 0) + eps) + n2 * np.log(np.maximum(v2, 0) + eps)
    i = int(np.argmin(aic))
    pos = float(k[i])
    if 0 < i < aic.size - 1:
        a, b, c = aic[i - 1], aic[i], aic[i + 1]
        den = a - 2 * b + c
        if den > 0:
            pos += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
    return pos


def running_max(x: np.ndarray, w: int) -> np.ndarray:
    """Maxima of ``w`` consecutive columns: ``out[:, j] = x[:, j : j + w].max(axis=1)``.

    By doubling (max over 1, 2, 4, ... columns), ``log2(w)`` whole-array operations:
    ~10x faster than reducing a sliding window view for a window of 10.

    Parameters
    ----------
    x : ndarray, shape (m, k), k >= w
    w : int, >= 1

    Returns
    -------
    ndarray, shape (m, k - w + 1)
    """
    cur, span = x, 1
    while 2 * span <= w:
        cur = np.maximum(cur[:, :-span], cur[:, span:])
        span *= 2
    if span < w:  # cover the rest with an overlapping second window of length span
        cur = np.maximum(cur[:, : cur.shape[1] - (w - span)], cur[:, w - span :])
    return cur


class FrontEnd:
    """Frame-level onset decisions for all channels, fed with growing sample buffers.

    State is carried between calls so that feeding the samples in any block sizes gives
    the same decisions. Frame ``k`` covers global samples ``[k * hop, k * hop + span)``.
    """

    def __init__(self, params: OnsetParams, fs: float, m: int):
        params.check()
        self.p = params
        self.fs = fs
        self.m = m
        self.hop = max(8, round(params.hop_s * fs))
        self.dead = max(1, round(params.dead_s / (self.hop / fs)))
        # the edge search extends this far past the trigger frame, so that a weak
        # precursor (e.g. pre-ringing of a zero-phase filter) does not hide the main flank
        self.confirm = round(params.confirm_s * fs)
        self.next_frame = 0  # first frame whose feature is not computed yet
        self.last = np.full(m, -(10**12), dtype=np.int64)  # last trigger frame per channel
        if params.method == "energy":
            self.span = self.hop
            self.P = max(1, round(params.pre_s * fs / self.hop))
            self.hist = np.full((m, self.P), np.inf)  # E of the last P frames
            self.rate = params.floor_rise_db_s * self.hop / fs  # dB per frame
            self.cmin = np.full(m, np.inf)  # min_j (E_j - rate * j)
            self.lookahead = 0
        else:
            self.n_fft = 4 * self.hop
            self.span = self.n_fft
            self.W = max(3, round(params.median_s * fs / self.hop))
            self.fhist = np.full((m, self.W + 1), np.nan)  # flux of frames k-W-1 .. k-1
            self.S_prev: np.ndarray | None = None
            self.lookahead = 1

    # -- geometry of frames -------------------------------------------------------------
    @property
    def need_from(self) -> int:
        """First global sample the front end still needs."""
        return self.next_frame * self.hop

    @property
    def decided(self) -> int:
        """All frames below this index are decided."""
        return max(0, self.next_frame - self.lookahead)

    def edge_segment(self, k: int) -> tuple[int, int]:
        """Global sample range searched for the edge of a trigger in frame ``k``."""
        h = self.hop
        if self.p.method == "energy":
            return (k - 4) * h, (k + 1) * h + self.confirm
        return k * h - h, k * h + self.n_fft + 2 * h

    @property
    def earliest_edge_offset(self) -> int:
        """Lower bound of (edge sample - first sample of the trigger frame)."""
        return -4 * self.hop if self.p.method == "energy" else -self.hop

    # -- processing ---------------------------------------------------------------------
    def new_frames(self, buf: np.ndarray, buf_start: int) -> int:
        """Number of frames :meth:`process` would compute from ``buf``."""
        return max(0, (buf_start + buf.shape[1] - self.span) // self.hop + 1 - self.next_frame)

    def frame_power(self, buf: np.ndarray, buf_start: int) -> np.ndarray:
        """Energy front end: sums of squares (m, nf) of the frames :meth:`process` computes
        next (no state changes)."""
        h, nf = self.hop, self.new_frames(buf, buf_start)
        a = self.next_frame * h - buf_start
        seg = buf[:, a : a + nf * h].reshape(self.m, nf, h)
        return np.einsum("ijk,ijk->ij", seg, seg)

    def process(
        self, buf: np.ndarray, buf_start: int, power: np.ndarray | None = None
    ) -> list[tuple[int, int, float]]:
        """Compute new frames from ``buf`` (m, K) starting at global ``buf_start``.

        ``power``: the result of :meth:`frame_power` on the same buffer, when the caller
        has it. Returns the newly decided triggers as (channel, frame, strength_db), sorted
        by frame.
        """
        h = self.hop
        nf = self.new_frames(buf, buf_start)
        if nf <= 0:
            return []
        k0 = self.next_frame
        a = k0 * h - buf_start
        if self.p.method == "energy":
            if power is None:
                power = self.frame_power(buf, buf_start)
            rows, cols, strength = self._energy(power, k0)
            first = k0
        else:
            ok, st, first = self._flux(buf[:, a : a + (nf - 1) * h + self.n_fft], k0)
            rows, cols = np.nonzero(ok)
            strength = st[rows, cols]
        self.next_frame += nf
        return self._refractory(rows, cols, strength, first)

    def _energy(self, power: np.ndarray, k0: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Energy triggers among the frames ``k0 ..`` from their sums of squares (m, nf):
        (channels, frame offsets, strengths) of the frames that pass both thresholds.

        The rise over the preceding ``pre_s`` is tested on every frame first (one buffer
        holds the previous ``P`` frames' levels and the new ones, the running maximum runs
        over it); the tracked floor is needed only at the few frames that rise, and is
        the minimum of ``E_j - rate j`` before them: minima of the segments between them
        (one ``reduceat``) instead of a running minimum over every frame.
        """
        m, nf = power.shape
        P, rate = self.P, self.rate
        full = np.empty((m, P + nf))
        full[:, :P] = self.hist
        E = full[:, P:]
        np.add(power, _TINY, out=E)
        np.log10(E, out=E)
        E *= 10.0
        prevmax = running_max(full, P)[:, :nf]
        self.hist = full[:, -P:].copy()
        F = E - rate * np.arange(k0, k0 + nf)  # floor candidates E_j - rate j
        flat = np.flatnonzero(E >= prevmax + self.p.rise_db)
        rows, cols = np.divmod(flat, nf)
        cmin = self.cmin
        self.cmin = np.minimum(cmin, F.min(axis=1))
        if not flat.size:
            return rows, cols, np.zeros(0)
        # segment of each rising frame: from the previous one on its channel (or the
        # channel's first frame) to just before it; interleaved with the gaps between
        starts = rows * nf
        same = np.zeros(flat.size, dtype=bool)
        same[1:] = rows[1:] == rows[:-1]
        starts[same] = flat[:-1][same[1:]]
        idx = np.empty(2 * flat.size, dtype=np.intp)
        idx[0::2], idx[1::2] = starts, flat
        seg = np.minimum.reduceat(F.reshape(-1), idx)[0::2]
        seg[starts == flat] = np.inf  # an empty segment (reduceat gives its first element)
        before = np.empty(flat.size)
        for i in np.unique(rows):  # running minimum over the channel's segments
            r = rows == i
            before[r] = np.minimum(np.minimum.accumulate(seg[r]), cmin[i])
        floor_prev = before + rate * (k0 + cols - 1)  # floor from frames < k
        e = E[rows, cols]
        ok = e >= floor_prev + self.p.snr_db
        return rows[ok], cols[ok], (e - floor_prev)[ok]

    def _flux(self, samples: np.ndarray, k0: int) -> tuple[np.ndarray, np.ndarray, int]:
        import librosa

        S = librosa.feature.melspectrogram(
            y=samples,
            sr=self.fs,
            n_fft=self.n_fft,
            hop_length=self.hop,
            center=False,
            n_mels=32,
            power=2.0,
        )
        L = librosa.power_to_db(S + _TINY, top_db=None)
        nf = L.shape[-1]
        prev = L[..., :1] if self.S_prev is None else self.S_prev
        f = librosa.onset.onset_strength(
            S=np.concatenate((prev, L), axis=-1), lag=1, max_size=1, center=False, detrend=False
        )[:, 1:]
        self.S_prev = L[..., -1:]
        # full: frames k0-W-1 .. k0+nf-1; decide frames k0-1 .. k0+nf-2 (they need k+1)
        W = self.W
        full = np.concatenate((self.fhist, f), axis=1)
        cur = full[:, W : W + nf]
        before = full[:, W - 1 : W - 1 + nf]
        after = full[:, W + 1 : W + 1 + nf]
        med = np.median(sliding_window_view(full, W, axis=1)[:, :nf], axis=2)
        with np.errstate(invalid="ignore"):
            ok = (cur >= before) & (cur > after) & (cur >= med + self.p.flux_db)
        self.fhist = full[:, -(W + 1) :]
        return ok, cur - med, k0 - 1

    def _refractory(
        self, rows: np.ndarray, cols: np.ndarray, strength: np.ndarray, k0: int
    ) -> list[tuple[int, int, float]]:
        """The triggers (channel ``rows``, frame ``k0 + cols``, in channel-major order)
        that are not within ``dead_s`` of the channel's previous one, sorted by frame."""
        out: list[tuple[int, int, float]] = []
        if not rows.size:
            return out
        last, dead = self.last.tolist(), self.dead
        for i, c, s in zip(rows.tolist(), cols.tolist(), strength.tolist(), strict=True):
            k = k0 + c
            if k - last[i] >= dead:
                last[i] = k
                out.append((i, k, s))
        self.last[:] = last
        out.sort(key=lambda t: (t[1], t[0]))
        return out


def detect_onsets(
    audio: np.ndarray, fs: float, params: OnsetParams | None = None
) -> list[np.ndarray]:
    """Onset times per channel (batch convenience over the streaming front end).

    Parameters
    ----------
    audio : ndarray, shape (m, samples)
    fs : float
        Sample rate in Hz.
    params : OnsetParams, optional

    Returns
    -------
    list of m ndarrays: onset times in seconds, ascending, for each channel.
    """
    from ._validate import check_audio, check_fs

    fs = check_fs(fs)
    a = check_audio(audio, min_channels=1)
    fe = FrontEnd(params or OnsetParams(), fs, a.shape[0])
    trig = fe.process(a, 0)
    out: list[list[float]] = [[] for _ in range(a.shape[0])]
    for i, k, _ in trig:
        lo, hi = fe.edge_segment(k)
        lo, hi = max(lo, 0), min(hi, a.shape[1])
        if hi - lo >= 8:
            out[i].append((lo + refine_onset(a[i, lo:hi], fe.p.refine)) / fs)
    return [np.array(sorted(o)) for o in out]
