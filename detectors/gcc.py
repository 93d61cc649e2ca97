"""GCC-PHAT time-delay estimation with sub-sample refinement and triplet consistency.

Conventions: a delay ``tau`` of ``y`` relative to ``x`` is positive when ``y`` arrives later
(``y(t) = x(t - tau)``). Internally lags are in samples; the public functions return
seconds.

Sub-sample refinement
---------------------
``"parabolic"``
    Fit a parabola through the correlation peak and its two neighbours (classic; biased
    toward the nearest integer lag for sharp, band-limited peaks).
``"bandlimited"``
    The generalized cross-correlation is band-limited: it is exactly the trigonometric
    polynomial ``r(tau) = (1/n) sum_k w_k Re(G_k exp(2j pi k tau / n))`` of the cross spectrum
    ``G``. Its maximum near the integer peak is found by Newton's method on ``r'(tau) = 0``
    started from the parabolic estimate (no upsampling grid, no bias from the interpolator).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import scipy.fft as sfft

from ._validate import DetectorError, check_fs

__all__ = [
    "INTERP",
    "PairwiseTDOA",
    "gcc_phat",
    "pairwise_tdoa",
    "refine_peak",
    "solve_pairwise",
    "triplet_consistency",
]

INTERP = ("bandlimited", "parabolic", "none")


def _check_interp(interp: str) -> str:
    if interp not in INTERP:
        raise DetectorError(f"interp must be one of {INTERP}, got {interp!r}")
    return interp


def _spectrum_weights(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Angular frequencies (rad/sample) and real-signal weights of the rfft bins of length n."""
    k = np.arange(n // 2 + 1)
    w = np.full(k.size, 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    return 2.0 * np.pi * k / n, w / n


def _phasors(tau: np.ndarray, n: int, K: int) -> np.ndarray:
    """``exp(2j pi k tau / n)`` for k = 0..K-1 (rows: tau), by a cumulative product
    (4x faster than ``exp`` on the full grid; relative error ~K * 1e-16)."""
    Z = np.empty((tau.size, K), dtype=complex)
    Z[:, 0] = 1.0
    Z[:, 1:] = np.exp(2j * np.pi * tau / n)[:, None]
    return np.cumprod(Z, axis=1, out=Z)


def refine_peak(
    G: np.ndarray | None,
    r: np.ndarray,
    k0: np.ndarray,
    n: int,
    interp: str = "bandlimited",
    *,
    support: int | None = None,
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample position and value of correlation maxima.

    Parameters
    ----------
    G : ndarray, shape (p, n // 2 + 1)
        One-sided cross spectra (``r = irfft(G, n)``).
    r : ndarray, shape (p, n)
        The correlations (circular lags, negative lags at the end).
    k0 : ndarray of int, shape (p,)
        Integer lags (samples, may be negative) of the maxima.
    n : int
        FFT length.
    interp : {"bandlimited", "parabolic", "none"}
    support : int, optional
        Band-limited refinement only: evaluate ``r(tau)`` from the ``2 * support + 1``
        correlation samples nearest the peak, ``r(tau) = sum_l r[l] D(tau - l)`` with the
        interpolation kernel ``D`` of the trigonometric polynomial (the periodic sinc),
        Taylor-expanded in the sub-sample offset (:func:`_taylor_table`). The sum over all
        ``n`` lags is the same function as the spectral evaluation; truncated, it costs
        O(support) per peak instead of O(n) per peak and Newton step and differs from the
        exact maximum by the far lags' share (< 5e-3 samples for ``support = 32`` on noisy
        spectra, see ``tests/test_ambient.py``). ``G`` is not used (may be None).
    rows : ndarray of int, shape (p,), optional
        Row of ``r`` (and ``G``) that each peak is in (several peaks per correlation);
        default peak ``i`` in row ``i``.

    Returns
    -------
    lag : ndarray, shape (p,)
        Refined lags in samples.
    value : ndarray, shape (p,)
        Correlation value at the refined lag.
    """
    k0 = np.asarray(k0, dtype=np.int64)
    if rows is not None and not (support is not None and 2 * support + 1 < n):
        rows = np.asarray(rows)
        if interp == "bandlimited":
            G = G[rows]
        r = r[rows]
        rows = None
    rows = np.arange(k0.size) if rows is None else np.asarray(rows)
    r0 = r[rows, k0 % n]
    if interp == "none":
        return k0.astype(float), r0
    rm, rp = r[rows, (k0 - 1) % n], r[rows, (k0 + 1) % n]
    den = rm - 2.0 * r0 + rp
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(den < 0, 0.5 * (rm - rp) / den, 0.0)
    d = np.clip(d, -0.5, 0.5)
    lag = k0 + d
    val = r0 - 0.25 * (rm - rp) * d
    if interp == "parabolic":
        return lag, val
    if support is not None and 2 * support + 1 < n:
        return _refine_local(r, rows, k0, lag, n, int(support))
    om, w = _spectrum_weights(n)
    Gw = G * w
    om2 = om * om
    tau = lag.copy()
    val = lag * np.nan
    for _ in range(6):
        e = Gw * _phasors(tau, n, om.size)
        val = e.real.sum(axis=1)  # r(tau) before this step; the step is tiny at the end
        f1 = -(e.imag @ om)
        f2 = -(e.real @ om2)
        ok = f2 < 0
        step = np.where(ok, -f1 / np.where(ok, f2, -1.0), 0.0)
        step = np.clip(step, -0.5, 0.5)
        tau = tau + step
        if np.max(np.abs(step)) < 1e-4:  # Newton is quadratic: the error is now ~1e-8
            break
    # Stay within one sample of the integer peak (otherwise keep the parabolic estimate).
    bad = np.abs(tau - k0) > 1.0
    if bad.any():
        tau = np.where(bad, lag, tau)
        val = (Gw * _phasors(tau, n, om.size)).real.sum(axis=1)
    return tau, val


#: Order of the Taylor expansion of the interpolation kernel in the local refinement:
#: the terms fall as ``(pi |delta|)^p / p!``: under 1e-9 from p = 21 for ``|delta| <= 1``
#: (Newton keeps the offset within one sample of the integer peak).
_TAYLOR = 22


@functools.lru_cache(maxsize=32)
def _taylor_table(n: int, W: int) -> np.ndarray:
    """``T[p, j] = D^(p)(-j') / p!`` for ``j' = j - W`` in ``-W..W``, p = 0.._TAYLOR.

    ``D(x) = sum_k w_k cos(om_k x)`` is the interpolation kernel of length-``n``
    correlations (``r(tau) = sum_l r[l] D(tau - l)``), so
    ``r(k0 + delta) = sum_p delta^p sum_j r[k0 + j'] T[p, j]``.
    """
    om, w = _spectrum_weights(n)
    off = np.arange(-W, W + 1)
    E = np.exp(-1j * np.outer(off, om))  # e^{-i om l}
    T = np.empty((_TAYLOR + 1, off.size))
    wp = w.copy()
    fact = 1.0
    for p in range(_TAYLOR + 1):
        # d^p/dx^p cos(om x) at x = -l: Re(i^p om^p e^{-i om l})
        T[p] = ((1j**p) * (E @ wp)).real / fact
        wp = wp * om
        fact *= p + 1
    T.setflags(write=False)
    return T


def _refine_local(
    r: np.ndarray, rows: np.ndarray, k0: np.ndarray, lag: np.ndarray, n: int, W: int
) -> tuple[np.ndarray, np.ndarray]:
    """The band-limited Newton of :func:`refine_peak` on ``2 W + 1`` lags around ``k0``.

    The band-limited correlation near ``k0`` is a power series in the offset (coefficients
    from :func:`_taylor_table`, one small matrix product per peak), so each Newton step
    costs O(_TAYLOR) per peak instead of O(n).
    """
    lo, hi = int(k0.min()) - W, int(k0.max()) + W
    if hi - lo + 1 < n:  # the lags around all peaks, then a window per peak (no wrap-around)
        span = r[:, np.arange(lo, hi + 1) % n]
        win = np.lib.stride_tricks.sliding_window_view(span, 2 * W + 1, axis=1)
        near = win[rows, k0 - W - lo].astype(np.float64)  # (p, 2W + 1)
    else:
        off = np.arange(-W, W + 1)
        near = r[rows[:, None], (k0[:, None] + off) % n].astype(np.float64)
    C = near @ _taylor_table(n, W).T  # (p, _TAYLOR + 1): r(k0 + d) = sum_q C_q d^q
    q = np.arange(_TAYLOR + 1, dtype=float)
    C1 = C[:, 1:] * q[1:]  # r'
    C2 = C1[:, 1:] * q[1:-1]  # r''
    base = k0.astype(float)
    tau = np.array(lag - base, dtype=float)  # offset from k0, within +-0.5

    def powers(d: np.ndarray, k: int) -> np.ndarray:
        V = np.empty((d.size, k))
        V[:, 0] = 1.0
        V[:, 1:] = d[:, None]
        return np.cumprod(V, axis=1, out=V)

    act = np.arange(k0.size)  # rows still moving
    for _ in range(6):
        V = powers(tau[act], _TAYLOR)
        f1 = np.einsum("ij,ij->i", C1[act], V)
        f2 = np.einsum("ij,ij->i", C2[act], V[:, :-1])
        ok = f2 < 0
        step = np.where(ok, -f1 / np.where(ok, f2, -1.0), 0.0)
        step = np.clip(step, -0.5, 0.5)
        tau[act] += step
        act = act[np.abs(step) >= 1e-4]  # Newton is quadratic: the error is now ~1e-8
        if not act.size:
            break
    bad = np.abs(tau) > 1.0
    if bad.any():
        tau = np.where(bad, lag - base, tau)
    val = np.einsum("ij,ij->i", C, powers(tau, _TAYLOR + 1))
    return base + tau, val


def _check_1d(v: object, name: str) -> np.ndarray:
    a = np.asarray(v)
    if not np.issubdtype(a.dtype, np.floating):
        raise DetectorError(f"{name} must be a floating-point array, got dtype {a.dtype}")
    if a.ndim != 1:
        raise DetectorError(f"{name} must be one-dimensional (samples,), got shape {a.shape}")
    if a.size < 2:
        raise DetectorError(f"{name} needs at least 2 samples, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise DetectorError(f"{name} has NaN or infinite samples")
    if not np.any(a != 0):
        raise DetectorError(f"{name} is silent (all zeros)")
    return a.astype(np.float64, copy=False)


#: Regularization of the PHAT weighting, relative to the largest cross-spectrum magnitude:
#: bins weaker than this (noise-only bins outside the signal band) are not amplified to
#: unit weight. Measured on a 200 Hz-16 kHz sweep at 30 dB SNR: RMS error 0.042 samples
#: with plain PHAT, 0.004 with REG = 1e-2 (clap bursts: 0.001 either way).
REG = 1e-2


def _phat(G: np.ndarray, mag: np.ndarray | None = None, *, overwrite: bool = False) -> np.ndarray:
    """PHAT weighting of cross spectra ``G`` (..., bins), regularized by :data:`REG`.

    ``mag`` is ``|G|`` when the caller has it cheaper (``|X_a| |X_b|`` from per-channel
    magnitudes); computed otherwise. ``overwrite``: ``G`` and ``mag`` may be overwritten
    (``G`` is weighted in place and returned).
    """
    if mag is None:
        mag = np.abs(G)
    floor = REG * np.max(mag, axis=-1, keepdims=True) + np.finfo(mag.dtype).tiny
    den = np.add(mag, floor, out=mag if overwrite else None)
    np.reciprocal(den, out=den)
    if overwrite:
        G *= den
        return G
    return G * den


def gcc_phat(
    x: np.ndarray,
    y: np.ndarray,
    fs: float,
    *,
    max_delay: float | None = None,
    interp: str = "bandlimited",
) -> tuple[float, float]:
    """Delay of ``y`` relative to ``x`` by GCC-PHAT.

    Parameters
    ----------
    x, y : ndarray, shape (samples,)
        Floating-point signals (lengths may differ; sample 0 of both is the same instant).
    fs : float
        Sample rate in Hz.
    max_delay : float, optional
        Largest absolute delay searched, in seconds (default: every lag with overlap).
    interp : {"bandlimited", "parabolic", "none"}
        Sub-sample refinement (see the module docstring).

    Returns
    -------
    delay : float
        Delay in seconds, positive when ``y`` arrives later than ``x``.
    peak : float
        Height of the (regularized) PHAT-weighted correlation peak, in [0, 1]: near 1 for
        a clean pure delay of a broadband signal, lower for band-limited signals, noise,
        reverberation or no common signal.

    Raises
    ------
    DetectorError
        Non-float, non-1-D, too short, non-finite or silent input; bad ``fs``,
        ``max_delay`` or ``interp``.
    """
    fs = check_fs(fs)
    interp = _check_interp(interp)
    x = _check_1d(x, "x")
    y = _check_1d(y, "y")
    lo, hi = -(x.size - 1), y.size - 1
    if max_delay is not None:
        if not np.isfinite(max_delay) or max_delay < 0:
            raise DetectorError(
                f"max_delay must be a non-negative number of seconds, got {max_delay}"
            )
        md = int(np.ceil(max_delay * fs))
        lo, hi = max(lo, -md), min(hi, md)
    n = sfft.next_fast_len(x.size + y.size, real=True)
    G = _phat(np.conj(sfft.rfft(x, n)) * sfft.rfft(y, n))[None, :]
    r = sfft.irfft(G, n)
    lags = np.arange(lo, hi + 1)
    k0 = lags[np.argmax(r[0, lags % n])]
    tau, val = refine_peak(G, r, np.array([k0]), n, interp)
    if max_delay is not None:
        tau = np.clip(tau, -max_delay * fs, max_delay * fs)
    return float(tau[0] / fs), float(val[0])


class PairwiseTDOA(NamedTuple):
    """Result of :func:`pairwise_tdoa`.

    Attributes
    ----------
    delays : ndarray, shape (m,)
        Per-channel arrival time in seconds relative to the mean of the accepted channels
        (NaN for channels rejected by the consistency check).
    tau : ndarray, shape (m, m)
        Raw pairwise delays in seconds, ``tau[a, b]`` = delay of channel b relative to a.
    peak : ndarray, shape (m, m)
        PHAT peak heights.
    accepted : ndarray of bool, shape (m, m)
        Pairs kept by the triplet check and the least-squares residual test.
    """

    delays: np.ndarray
    tau: np.ndarray
    peak: np.ndarray
    accepted: np.ndarray


def _pairwise_windows(
    win: np.ndarray,
    lag_lo: np.ndarray,
    lag_hi: np.ndarray,
    interp: str,
    nfft: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """GCC-PHAT between all channel pairs of ``win`` (m, L); lags in samples.

    ``lag_lo``/``lag_hi`` (m, m) bound the integer lag searched for each pair.
    Returns (ia, ib, lag, peak, polarity) for the pairs a < b; ``polarity`` (m,) is +1 or
    -1 per channel (see :func:`channel_polarity`) and the pairs are correlated after it.
    """
    m, L = win.shape
    n = nfft or sfft.next_fast_len(2 * L, real=True)
    X = sfft.rfft(win, n, axis=1)
    ia, ib = np.triu_indices(m, 1)
    G = _phat(np.conj(X[ia]) * X[ib])
    r = sfft.irfft(G, n, axis=1)
    lags = np.arange(-(L - 1), L)
    rl = r[:, lags % n]
    lo, hi = lag_lo[ia, ib][:, None], lag_hi[ia, ib][:, None]
    inside = (lags >= lo) & (lags <= hi)
    pos = np.where(inside, rl, -np.inf).max(axis=1, initial=-np.inf)
    neg = np.where(inside, -rl, -np.inf).max(axis=1, initial=-np.inf)
    pol = channel_polarity(m, ia, ib, np.where(neg > pos, -1.0, 1.0), np.maximum(pos, neg))
    sign = pol[ia] * pol[ib]
    if (sign < 0).any():
        G, r, rl = G * sign[:, None], r * sign[:, None], rl * sign[:, None]
    k0 = lags[np.argmax(np.where(inside, rl, -np.inf), axis=1)]
    lag, val = refine_peak(G, r, k0, n, interp)
    return ia, ib, lag, val, pol


def channel_polarity(
    m: int, ia: np.ndarray, ib: np.ndarray, vote: np.ndarray, weight: np.ndarray
) -> np.ndarray:
    """Per-channel polarity (+1 or -1) that best explains the signs of pairwise peaks.

    A pair whose strongest correlation peak is negative (``vote`` -1) says that exactly
    one of its two channels is inverted (a swapped microphone cable: the commonest wiring
    fault). The polarities ``p`` maximise ``sum w_ab * vote_ab * p_a * p_b`` by a few
    rounds of weighted majority, starting from all +1; the majority is then taken as
    normal (+1), so only a minority of channels can be called inverted.

    Parameters
    ----------
    m : int
        Number of channels.
    ia, ib : ndarray of int, shape (q,)
        Channel pairs.
    vote : ndarray, shape (q,)
        +1 where the pair's largest |correlation| is positive, -1 where negative.
    weight : ndarray, shape (q,)
        Confidence of each vote (the peak's magnitude), >= 0.

    Returns
    -------
    ndarray, shape (m,)
        +1 or -1 per channel.
    """
    p = np.ones(m)
    if not (vote < 0).any():
        return p
    W = np.zeros((m, m))
    W[ia, ib] = W[ib, ia] = np.where(np.isfinite(weight), weight, 0.0) * vote
    for _ in range(4):
        new = np.where(W @ p < 0, -1.0, 1.0)
        if np.array_equal(new, p):
            break
        p = new
    if (p < 0).sum() * 2 > m:  # only the relative polarity is observable
        p = -p
    return p


def triplet_consistency(tau: np.ndarray, valid: np.ndarray, tol: float) -> np.ndarray:
    """Pairs that close consistently over microphone triplets.

    For every pair (a, b) and third channel c with both (a, c) and (c, b) valid, the loop
    residual is ``tau[a, b] - (tau[a, c] + tau[c, b])``. A pair is kept when at least half
    of its loops close within ``tol`` (same unit as ``tau``); with no third channel the
    pair is kept as is.

    Parameters
    ----------
    tau : ndarray, shape (m, m)
        Antisymmetric pairwise delays (``tau[b, a] = -tau[a, b]``).
    valid : ndarray of bool, shape (m, m)
        Symmetric mask of measured pairs.
    tol : float

    Returns
    -------
    ndarray of bool, shape (m, m), symmetric: pairs kept.
    """
    t = np.where(valid, tau, 0.0)
    # res[a, b, c] = tau[a, b] - tau[a, c] - tau[c, b]
    res = t[:, :, None] - t[:, None, :] - t.T[None, :, :]
    have = valid[:, None, :] & valid.T[None, :, :]
    good = have & (np.abs(res) <= tol)
    nh, ng = have.sum(axis=2), good.sum(axis=2)
    keep = valid & ((nh == 0) | (2 * ng >= nh))
    return keep & keep.T


def solve_pairwise(
    tau: np.ndarray, weight: np.ndarray, keep: np.ndarray, tol: float, *, min_pairs: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel times from pairwise delays by weighted least squares with outlier removal.

    Solves ``t[b] - t[a] ~ tau[a, b]`` over the kept pairs (gauge: mean of the solved
    channels is 0), drops pairs whose residual exceeds ``tol`` and repeats. Channels outside
    the largest connected group of kept pairs, or with fewer than ``min_pairs`` kept pairs,
    are NaN.

    Returns
    -------
    t : ndarray, shape (m,)
    keep : ndarray of bool, shape (m, m)
    """
    m = tau.shape[0]
    keep = keep.copy()
    t = np.full(m, np.nan)
    for _ in range(m + 2):
        deg = keep.sum(axis=1)
        alive = deg >= min_pairs
        keep &= alive[:, None] & alive[None, :]
        comp = _largest_component(keep)
        if comp.sum() < 2:
            return np.full(m, np.nan), np.zeros_like(keep)
        ia, ib = np.nonzero(np.triu(keep & comp[:, None] & comp[None, :], 1))
        idx = np.flatnonzero(comp)
        pos = -np.ones(m, dtype=int)
        pos[idx] = np.arange(idx.size)
        A = np.zeros((ia.size + 1, idx.size))
        sw = np.sqrt(np.maximum(weight[ia, ib], 1e-6))
        A[np.arange(ia.size), pos[ib]] = sw
        A[np.arange(ia.size), pos[ia]] = -sw
        A[-1, :] = 1.0
        rhs = np.concatenate((tau[ia, ib] * sw, [0.0]))
        sol = np.linalg.lstsq(A, rhs, rcond=None)[0]
        t = np.full(m, np.nan)
        t[idx] = sol
        res = np.abs(sol[pos[ib]] - sol[pos[ia]] - tau[ia, ib])
        worst = np.argmax(res) if res.size else 0
        if res.size == 0 or res[worst] <= tol:
            keep &= comp[:, None] & comp[None, :]
            deg = keep.sum(axis=1)
            t[deg < min_pairs] = np.nan
            return t, keep
        keep[ia[worst], ib[worst]] = keep[ib[worst], ia[worst]] = False
    return np.full(m, np.nan), np.zeros_like(keep)


def _largest_component(adj: np.ndarray) -> np.ndarray:
    m = adj.shape[0]
    label = -np.ones(m, dtype=int)
    best, best_size = None, 0
    for s in range(m):
        if label[s] >= 0 or not adj[s].any():
            continue
        stack, members = [s], []
        label[s] = s
        while stack:
            u = stack.pop()
            members.append(u)
            for v in np.flatnonzero(adj[u]):
                if label[v] < 0:
                    label[v] = s
                    stack.append(v)
        if len(members) > best_size:
            best, best_size = s, len(members)
    return label == best if best is not None else np.zeros(m, dtype=bool)


def pairwise_tdoa(
    audio: np.ndarray,
    fs: float,
    *,
    max_delay: float | None = None,
    interp: str = "bandlimited",
    tol: float = 0.5,
    min_peak: float = 0.05,
) -> PairwiseTDOA:
    """GCC-PHAT over all channel pairs, triplet check, least-squares per-channel delays.

    Parameters
    ----------
    audio : ndarray, shape (m, samples)
        One sound event recorded on ``m >= 2`` channels (the same window on every channel).
    fs : float
        Sample rate in Hz.
    max_delay : float, optional
        Largest inter-channel delay in seconds (default: half the window).
    interp : {"bandlimited", "parabolic", "none"}
    tol : float
        Triplet-loop and residual tolerance in samples.
    min_peak : float
        Pairs with a PHAT peak below this are not used.

    Returns
    -------
    PairwiseTDOA
    """
    from ._validate import check_audio

    fs = check_fs(fs)
    interp = _check_interp(interp)
    a = check_audio(audio)
    m, L = a.shape
    md = L // 2 if max_delay is None else int(np.ceil(max_delay * fs))
    lo = np.full((m, m), -md)
    ia, ib, lag, val, _ = _pairwise_windows(a, lo, -lo, interp)
    tau, peak, valid = _fill(m, ia, ib, lag, val, min_peak)
    keep = triplet_consistency(tau, valid, tol)
    t, keep = solve_pairwise(tau, np.where(keep, peak, 0.0), keep, tol)
    return PairwiseTDOA(t / fs, tau / fs, peak, keep)


def _fill(m, ia, ib, lag, val, min_peak):
    tau = np.zeros((m, m))
    peak = np.zeros((m, m))
    tau[ia, ib], tau[ib, ia] = lag, -lag
    peak[ia, ib] = peak[ib, ia] = val
    valid = peak >= min_peak
    np.fill_diagonal(valid, False)
    return tau, peak, valid
