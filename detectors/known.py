"""Times of flight for known emitted signals (speakers on the recording sound card).

For each emission (start time known in the recording's clock) and channel, the segment
after the start is deconvolved by the emitted signal (``H = conj(S) X / (|S|^2 + lam)``,
``lam`` the Wiener value for the white sensor noise measured in the :data:`PRE_S` seconds
before the emission, at least ``reg max|S|^2``), which gives a band-limited estimate of the
impulse response from the speaker to the microphone. The **first** lobe of its envelope
within ``first_ratio`` of the strongest and :data:`FLOOR_DB` above the noise floor is the
direct path (reflections come later and can be stronger; noise before it does not stand
out); it is timed at the response's first peak within :data:`LOBE_RATIO` of the lobe's
largest and of the same sign (on a band-limited response the half-cycles of the other sign
are as tall), refined to sub-sample resolution on the continuous band-limited response.
That is the peak of the direct path, as hand annotations mark it: on the measured
responses of ``fixtures/dechorate`` the peak is within 0.02 ms RMS of the annotations, the
onset (the lobe's leading half-height) 0.08 ms early and scattered 0.03 ms
(``scripts/bench_rir_detect.py``).

With a loopback channel (the sound card output wired back to an input), each emission's
electrical arrival on that channel is measured the same way and the times of flight are
taken relative to it, which removes the unknown output/input latency.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.fft as sfft

from ._validate import (
    DetectorError,
    SilentChannelError,
    check_audio,
    check_fs,
    silent_channels,
    update_identical,
    warn_clipping,
    warn_duplicates,
)
from .gcc import INTERP, refine_peak

__all__ = ["FLOOR_DB", "LOBE_RATIO", "PRE_S", "Known", "detect_known"]

FLOOR_DB = 13.0
"""The direct path must stand this far above the noise floor, dB (Gaussian noise alone
reaches about 12 dB over its rms once in a few thousand samples)."""

LOBE_RATIO = 0.8
"""Within the direct path's envelope lobe, the first peak of the response at least this
fraction of the lobe's largest one is the arrival."""

PRE_S = 0.01
"""Seconds of recording before each emission that give the noise floor."""


class Known(NamedTuple):
    """Detailed result of :func:`detect_known` (``full_output=True``).

    Attributes
    ----------
    tof : ndarray, shape (m, n)
        Times of flight in seconds (NaN where no arrival was found).
    peak : ndarray, shape (m, n)
        Height of the picked peak relative to the strongest peak in the search range
        (1 when the direct path is the strongest arrival).
    snr_db : ndarray, shape (m, n)
        Picked peak over the noise floor, dB: the envelope's rms over the
        :data:`PRE_S` seconds before the emission, or (lower, or when the recording starts
        too soon) its median over the search range taken as noise.
    channels : ndarray of int, shape (m,)
        Input channel of each row (the loopback channel is not a row).
    """

    tof: np.ndarray
    peak: np.ndarray
    snr_db: np.ndarray
    channels: np.ndarray


def _envelope(G: np.ndarray, n: int) -> np.ndarray:
    """Magnitude of the analytic signal of ``irfft(G, n)`` (its Hilbert envelope)."""
    A = np.zeros(n, dtype=complex)
    A[: G.size] = G
    A[1 : (n + 1) // 2] *= 2.0
    if n % 2 == 0:
        A[n // 2] = G[-1]
    return np.abs(sfft.ifft(A))


class _Template(NamedTuple):
    """The emitted signal's spectrum and what every deconvolution uses of it (computed
    once per call of :func:`detect_known`, not per emission and channel)."""

    conj: np.ndarray  # conj(S), (n // 2 + 1,)
    power: np.ndarray  # |S|^2
    power_max: float
    energy: float  # sum of s^2, from the one-sided spectrum (Parseval)

    @classmethod
    def of(cls, S: np.ndarray) -> _Template:
        P = np.abs(S) ** 2
        return cls(np.conj(S), P, float(P.max()), float(np.sum(P)) / (P.size - 1))


def _wiener(seg: np.ndarray, lag_lo: int, energy: float) -> float:
    """Wiener regularization ``noise / response`` power per bin for a white sensor noise.

    The noise variance is that of the ``lag_lo`` samples before the emission; the
    response's power spectrum is taken flat, its level what the segment's energy leaves
    after the noise (Parseval: ``sum |X|^2 / n = sum x^2``); ``energy`` is the template's
    ``sum s^2``. 0 without a noise estimate.
    """
    if lag_lo < 32:
        return 0.0
    var = float(np.mean(seg[:lag_lo] ** 2))
    if var == 0:
        return 0.0
    noise = seg.size * var
    signal = float(np.sum(seg**2)) - noise
    return noise * energy / max(signal, 1e-3 * noise)


def _local_max(x: np.ndarray) -> np.ndarray:
    return np.r_[False, (x[1:-1] >= x[:-2]) & (x[1:-1] >= x[2:]), False]


def _arrival(
    seg: np.ndarray,
    S: _Template,
    n: int,
    lag_lo: int,
    lag_hi: int,
    reg: float,
    first_ratio: float,
    min_snr_db: float,
    interp: str,
    floor_db: float = FLOOR_DB,
    lobe_ratio: float = LOBE_RATIO,
) -> tuple[float, float, float]:
    """First arrival (samples from seg[0]) of the template ``S`` in ``seg``.

    Lags ``0 .. lag_lo - 1`` come before the emission (sensor noise only): their envelope
    gives the noise floor.
    """
    X = sfft.rfft(seg, n)
    G = S.conj * X / (S.power + max(reg * S.power_max, _wiener(seg, lag_lo, S.energy)))
    h = sfft.irfft(G, n)
    envelope = _envelope(G, n)
    lags = np.arange(lag_lo, lag_hi + 1)
    env = envelope[lags % n]
    top = env.max()
    # noise floor (envelope rms): the lags before the emission, or the search range's
    # median as if it were noise (Rayleigh: median = sqrt(ln 2) rms), whichever is lower;
    # in a reverberant room the median is the reverberation's, well above the noise
    floor = np.median(env) / np.sqrt(np.log(2.0)) + 1e-300
    if lag_lo >= 32:
        floor = min(floor, float(np.sqrt(np.mean(envelope[:lag_lo] ** 2))) + 1e-300)
    if top <= 0 or 20 * np.log10(top / floor) < min_snr_db:
        return np.nan, 0.0, 20 * np.log10(max(top, 1e-300) / floor)
    ok = _local_max(env) & (env >= first_ratio * top) & (env >= floor * 10 ** (floor_db / 20))
    if not ok.any():
        return np.nan, 0.0, 20 * np.log10(top / floor)
    i = int(np.flatnonzero(ok)[0])
    # the direct path's lobe of the envelope; its first |h| peak near the lobe's maximum
    half = 0.5 * env[i]
    lo, hi = i, i
    while lo > 0 and env[lo - 1] >= half:
        lo -= 1
    while hi < env.size - 1 and env[hi + 1] >= half:
        hi += 1
    hl = h[lags[lo : hi + 1] % n]
    ah = np.abs(hl)
    pk = _local_max(np.r_[0.0, ah, 0.0])[1:-1] & (ah >= lobe_ratio * ah.max())
    # of the lobe's polarity: on a band-limited response (a chirp) the carrier's
    # half-cycles of the other sign are as tall, and half a carrier period off
    pk &= np.sign(hl) == np.sign(hl[np.argmax(ah)])
    k0 = lags[lo + int(np.flatnonzero(pk)[0])]
    sign = 1.0 if h[k0 % n] >= 0 else -1.0
    lag, _ = refine_peak(sign * G[None, :], sign * h[None, :], np.array([k0]), n, interp)
    return float(lag[0]), float(env[i] / top), float(20 * np.log10(env[i] / floor))


def detect_known(
    audio: np.ndarray,
    fs: float,
    signal: np.ndarray,
    starts_s: np.ndarray,
    *,
    max_tof: float = 0.05,
    loopback: int | None = None,
    first_ratio: float = 0.4,
    min_snr_db: float = FLOOR_DB,
    reg: float = 1e-3,
    interp: str = "bandlimited",
    full_output: bool = False,
) -> np.ndarray | Known:
    """Times of flight of a known signal emitted at known times.

    Parameters
    ----------
    audio : ndarray, shape (m, samples)
        Recorded channels (float).
    fs : float
        Sample rate in Hz.
    signal : ndarray, shape (L,)
        The emitted signal (sweep, MLS, noise burst), as sent to the speakers.
    starts_s : array_like, shape (n,)
        Emission start of each sound, seconds in the recording's clock.
    max_tof : float
        Largest time of flight searched, seconds (default 0.05 s = 17 m).
    loopback : int, optional
        Index of a loopback channel; times of flight are then relative to each emission's
        arrival on it, and that channel is left out of the rows.
    first_ratio : float
        The direct path is the first envelope peak at least this fraction of the strongest.
    min_snr_db : float
        Entries whose strongest peak is less than this above the noise floor (see
        :attr:`Known.snr_db`) are NaN. The default, :data:`FLOOR_DB`, is what the direct
        path must reach anyway; the envelope of noise alone peaks about 9 dB over its rms
        in the 50 ms searched (11 dB in one case of a hundred).
    reg : float
        Regularization of the deconvolution relative to the template's peak power.
    interp : {"bandlimited", "parabolic", "none"}
    full_output : bool
        Return a :class:`Known` with peak heights and SNR instead of the bare matrix.

    Returns
    -------
    ndarray, shape (m, n) (or (m - 1, n) with a loopback)
        Times of flight in seconds; NaN where no arrival stands out of the noise.

    Raises
    ------
    DetectorError
        Invalid audio, signal, start times (non-finite, outside the recording), loopback
        index or settings.
    """
    fs = check_fs(fs)
    a = check_audio(audio, min_channels=1)
    m, N = a.shape
    sil = silent_channels(a)
    if sil.size:
        raise SilentChannelError(sil.tolist())
    warn_clipping(a)
    same = ~np.eye(m, dtype=bool)
    update_identical(same, a)
    warn_duplicates(same)
    s = np.asarray(signal)
    if not np.issubdtype(s.dtype, np.floating) or s.ndim != 1 or s.size < 8:
        raise DetectorError(
            f"signal must be a 1-D float array of at least 8 samples, got dtype {s.dtype} "
            f"shape {s.shape}"
        )
    if not np.all(np.isfinite(s)) or not np.any(s != 0):
        raise DetectorError("signal must be finite and not all zeros")
    st = np.atleast_1d(np.asarray(starts_s, dtype=float))
    if st.ndim != 1 or st.size == 0 or not np.all(np.isfinite(st)):
        raise DetectorError("starts_s must be a non-empty 1-D array of finite times (seconds)")
    if np.any(st < 0) or np.any(st * fs >= N):
        raise DetectorError(
            f"starts_s must lie within the recording (0 .. {N / fs:.6g} s), got "
            f"{st.min():.6g} .. {st.max():.6g} s"
        )
    if not (np.isfinite(max_tof) and max_tof > 0):
        raise DetectorError(f"max_tof must be a positive number of seconds, got {max_tof}")
    if not 0 < first_ratio <= 1:
        raise DetectorError(f"first_ratio must be in (0, 1], got {first_ratio}")
    if interp not in INTERP:
        raise DetectorError(f"interp must be one of {INTERP}, got {interp!r}")
    rows = np.arange(m)
    if loopback is not None:
        if not isinstance(loopback, (int, np.integer)) or not 0 <= loopback < m:
            raise DetectorError(f"loopback must be a channel index in 0..{m - 1}, got {loopback}")
        if m < 2:
            raise DetectorError("a loopback channel needs at least one other channel")
        rows = rows[rows != loopback]
    s = s.astype(np.float64)
    guard = 8
    span = int(np.ceil(max_tof * fs)) + guard
    pre = round(PRE_S * fs)
    n = sfft.next_fast_len(pre + s.size + span + 2 * guard + s.size, real=True)
    S = _Template.of(sfft.rfft(s, n))
    tof = np.full((m, st.size), np.nan)
    pk = np.zeros((m, st.size))
    snr = np.zeros((m, st.size))
    for j, t0 in enumerate(st):
        first = int(np.floor(t0 * fs)) - guard
        before = int(np.clip(first, 0, pre))  # recorded samples before it: the noise floor
        p0 = first - before
        lo, hi = max(p0, 0), min(first + s.size + span + guard, N)
        for i in range(m):
            seg = np.zeros(before + s.size + span + guard)
            seg[lo - p0 : hi - p0] = a[i, lo:hi]
            lag, ratio, sn = _arrival(
                seg, S, n, before, before + span + guard, reg, first_ratio, min_snr_db, interp
            )
            tof[i, j] = (p0 + lag) / fs - t0
            pk[i, j], snr[i, j] = ratio, sn
    if loopback is not None:
        tof = tof[rows] - tof[loopback]
        pk, snr = pk[rows], snr[rows]
    if full_output:
        return Known(tof, pk, snr, rows)
    return tof
