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
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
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


#: Terms of the polynomial that stands for the correlation within one sample of an integer
#: peak, ``r(k0 + x) = sum_q c_q x**q`` for ``|x| <= 1`` (degree ``_PEAK_TERMS - 1``,
#: interpolating every frequency's kernel at the Chebyshev points of [-1, 1]): off by at most
#: ``2 (pi / 2)**Q / Q!`` of the spectrum's magnitude (1.3e-10 for Q = 16), where a Taylor
#: series needs 22 terms for the same at one sample.
_PEAK_TERMS = 16
#: Largest phasor table (entries, 16 bytes each) kept per FFT length: the detector's
#: 5 ms windows (n = 480) use a table, long windows the roots of unity.
_PHASOR_TABLE = 1 << 18


def _spectrum_weights(n: int) -> np.ndarray:
    """Weights (n // 2 + 1,) of the one-sided spectrum of a real length-``n`` signal:
    ``x(t) = sum_k w_k Re(X_k exp(2j pi k t / n))`` with ``w_k = 2 / n``, and ``1 / n`` at
    DC and (even n) at the Nyquist bin."""
    w = np.full(n // 2 + 1, 2.0 / n)
    w[0] = 1.0 / n
    if n % 2 == 0:
        w[-1] = 1.0 / n
    return w


@functools.lru_cache(maxsize=1)
def _chebyshev_to_monomial(Q: int) -> np.ndarray:
    """(Q, Q) map from the values at the Chebyshev points ``cos(pi (i + 1/2) / Q)`` of
    [-1, 1] to the monomial coefficients of the interpolating polynomial of degree
    ``Q - 1`` (through Chebyshev coefficients: well conditioned, unlike a Vandermonde
    solve)."""
    C = np.polynomial.chebyshev
    nodes = np.cos(np.pi * (np.arange(Q) + 0.5) / Q)
    to_cheb = C.chebvander(nodes, Q - 1) * (2.0 / Q)  # (i, j): values -> Chebyshev coefficients
    to_cheb[:, 0] *= 0.5
    to_mono = np.zeros((Q, Q))  # row j: T_j in monomials
    for j in range(Q):
        to_mono[j, : j + 1] = C.cheb2poly(np.eye(Q)[j])[: j + 1]
    return to_cheb @ to_mono


#: Bytes of per-FFT-length tables each table cache keeps (:class:`_LengthCache`, least used
#: dropped first): the detector's growing windows (5 ms doubled up to 80 ms at 48 kHz)
#: use five lengths, about 10 MB in all; one 1 s window's tables are about 28 MB. The
#: last length used is kept whatever its size (10 s windows: 280 MB, 4 s to build).
_CACHE_BYTES = 64 << 20


class _LengthCache:
    """``build(n)`` per FFT length ``n``, kept while the tables of all kept lengths fit in
    :data:`_CACHE_BYTES` (least recently used dropped first, the last one used always
    kept); thread-safe."""

    def __init__(self, build: Callable[[int], tuple]) -> None:
        self.build, self.kept, self.nbytes = build, OrderedDict(), 0
        self.lock = threading.Lock()
        functools.update_wrapper(self, build)

    def __call__(self, n: int) -> tuple:
        with self.lock:
            hit = self.kept.get(n)
            if hit is not None:
                self.kept.move_to_end(n)
                return hit[0]
        value = self.build(n)  # outside the lock: a build may use another cache
        size = sum(a.nbytes for a in value if isinstance(a, np.ndarray))
        with self.lock:
            if n not in self.kept:
                self.kept[n] = (value, size)
                self.nbytes += size
                while self.nbytes > _CACHE_BYTES and len(self.kept) > 1:
                    _, (_, dropped) = self.kept.popitem(last=False)
                    self.nbytes -= dropped
        return value


@_LengthCache
def _kernel_polynomials(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one expansion of the correlation near a peak, per rfft bin of length ``n``
    (cached): ``om`` (K,) the bin frequencies ``2 pi k / n`` and ``C``, ``S`` (K, Q) the
    monomial coefficients in ``x`` (``|x| <= 1``) of ``w_k cos(om_k x)`` and
    ``w_k sin(om_k x)``, ``w_k`` the one-sided irfft weights, so that
    ``irfft(G, n)(k0 + x) = sum_k Re(H_k) C_k(x) - Im(H_k) S_k(x)`` with
    ``H_k = G_k exp(1j om_k k0)``."""
    K = n // 2 + 1
    om = 2.0 * np.pi * np.arange(K) / n
    w = _spectrum_weights(n)
    Q = _PEAK_TERMS
    M = _chebyshev_to_monomial(Q)
    arg = np.outer(om, np.cos(np.pi * (np.arange(Q) + 0.5) / Q))  # (K, Q) at the nodes
    C = (w[:, None] * np.cos(arg)) @ M
    S = (w[:, None] * np.sin(arg)) @ M
    for a in (om, C, S):
        a.setflags(write=False)
    return om, C, S


@_LengthCache
def _spectral_basis(n: int) -> tuple[np.ndarray, int, np.ndarray]:
    """For the rfft bins k of length ``n`` (cached per n): the roots of unity
    ``exp(2j pi j / n)`` (n + 1,) -- or, for short lengths, the table (n, K) of
    ``exp(2j pi j k / n)`` --, the split ``B`` of the bins ``k = B a + b`` (``b < B``)
    by which :func:`_spectral_coefficients` builds the phasors from the roots, and the
    real matrix P (2 K, Q) with ``c = H.view(float) @ P`` (rows Re H_k, Im H_k
    interleaved as in memory: one contiguous product), from :func:`_kernel_polynomials`."""
    _, C, S = _kernel_polynomials(n)
    K = C.shape[0]
    P = np.empty((2 * K, C.shape[1]))
    P[0::2], P[1::2] = C, -S
    roots = np.exp(2j * np.pi * np.arange(n + 1) / n)  # roots[n] = roots[0]
    if n * K <= _PHASOR_TABLE:  # short windows: every exp(1j omega_k j), j = 0..n-1
        j = np.arange(n)
        roots = roots[(j[:, None] * np.arange(K)[None, :]) % n]
    return roots, max(1, math.isqrt(K)), P


#: Bytes of phasors :func:`_spectral_coefficients` builds at once: a few hundred peaks'
#: worth of a short window (several peaks of a long one) stay in cache between building
#: them, weighting them by the spectra and the matrix product.
_PHASOR_CHUNK = 1 << 19


def _spectral_coefficients(G: np.ndarray, k0: np.ndarray, n: int) -> np.ndarray:
    """Coefficients ``c`` (p, Q) of ``r(k0 + x) = sum_q c_q x**q`` (``r = irfft(G, n)``,
    ``|x| <= 1``) from the spectra (p, K): ``H_k = G_k exp(1j om_k k0)`` (a root of unity
    for integer ``k0``: a table look-up), then a matrix product, :data:`_PHASOR_CHUNK`
    bytes of peaks at a time."""
    roots, B, P = _spectral_basis(n)
    K = n // 2 + 1
    p = k0.size
    j = k0 % n
    table = roots.ndim == 2  # the phasor table of a short window: one row per lag
    A = -(-K // B)
    if not table:
        # exp(1j om_{Ba+b} k0) = exp(1j om_{Ba} k0) exp(1j om_b k0): two small look-ups of
        # the roots per peak, one product per bin (within 2 ulp of the root itself)
        hi = roots[np.multiply.outer(j, np.arange(0, A * B, B)) % n]  # (p, A)
        lo = roots[np.multiply.outer(j, np.arange(B)) % n]  # (p, B)
    rows = max(1, _PHASOR_CHUNK // (16 * (K if table else A * B)))
    c = np.empty((p, P.shape[1]))
    for i in range(0, p, rows):
        s = slice(i, min(i + rows, p))
        if table:  # gathered into reused memory and weighted in place
            H = _scratch("phasors", (s.stop - i, K), complex)
            np.take(roots, j[s], axis=0, out=H, mode="clip")  # (in range: "raise" buffers)
        else:
            Z = _scratch("phasors", (s.stop - i, A, B), complex)
            np.multiply(hi[s, :, None], lo[s, None, :], out=Z)
            H = Z.reshape(s.stop - i, A * B)[:, :K]
        H *= G[s]
        np.matmul(H.view(np.float64), P, out=c[s])
    return c


@functools.lru_cache(maxsize=32)
def _local_table(n: int, W: int, dtype: type = np.float64) -> np.ndarray:
    """``T`` (2 W + 1, Q) with ``r(k0 + x) = sum_q x**q sum_j r[k0 + j - W] T[j, q]``
    for ``|x| <= 1``: the correlation is ``r(tau) = sum_l r[l] D(tau - l)`` with the
    interpolation kernel ``D(y) = sum_k w_k cos(om_k y)`` of length-``n`` correlations,
    and ``D(x - l) = sum_k w_k (cos(om_k x) cos(om_k l) + sin(om_k x) sin(om_k l))``
    (:func:`_kernel_polynomials`), in the ``dtype`` of the correlations it multiplies."""
    om, C, S = _kernel_polynomials(n)
    arg = np.outer(np.arange(-W, W + 1), om)
    T = (np.cos(arg) @ C + np.sin(arg) @ S).astype(dtype)
    T.setflags(write=False)
    return T


def _local_coefficients(
    r: np.ndarray, rows: np.ndarray, k0: np.ndarray, n: int, W: int
) -> np.ndarray:
    """Coefficients (p, Q) of ``r(k0 + x) = sum_q c_q x**q`` from the ``2 W + 1``
    correlation lags around each ``k0`` (:func:`_local_table`; ``refine_peak(support=W)``).
    The sum over all lags is the spectral expansion of :func:`_spectral_coefficients`;
    truncated it costs O(W) per peak instead of O(n)."""
    lo, hi = int(k0.min()) - W, int(k0.max()) + W
    if lo >= 0 and hi < r.shape[1]:  # no wrap-around: windows of the rows as they are
        win = np.lib.stride_tricks.sliding_window_view(r, 2 * W + 1, axis=1)
        near = win[rows, k0 - W]
    elif hi - lo + 1 < n:  # the lags around all peaks, then a window per peak
        span = r[:, np.arange(lo, hi + 1) % n]
        win = np.lib.stride_tricks.sliding_window_view(span, 2 * W + 1, axis=1)
        near = win[rows, k0 - W - lo]
    else:
        off = np.arange(-W, W + 1)
        near = r[rows[:, None], (k0[:, None] + off) % n]
    # float32 correlations give float32 coefficients (their own precision, ~1e-7)
    dtype = np.float32 if near.dtype == np.float32 else np.float64
    return near.astype(dtype, copy=False) @ _local_table(n, W, dtype)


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
        as a polynomial in the sub-sample offset (:func:`_local_table`). The sum over all
        ``n`` lags is the same function as the spectral evaluation; truncated, it costs
        O(support) per peak instead of O(n) and differs from the exact maximum by the far
        lags' share (< 5e-3 samples for ``support = 32`` on noisy spectra, see
        ``tests/test_ambient.py``). ``G`` is not used (may be None). ``r`` may then hold
        only the lags around the peaks (any width; ``k0`` indexes its columns and the
        windows must not wrap around).
    rows : ndarray of int, shape (p,), optional
        Row of ``r`` (and ``G``) that each peak is in (several peaks per correlation);
        default peak ``i`` in row ``i``.

    Returns
    -------
    lag : ndarray, shape (p,)
        Refined lags in samples.
    value : ndarray, shape (p,)
        Correlation value at the refined lag.

    Notes
    -----
    ``"bandlimited"`` maximises the trigonometric polynomial ``r(tau)`` within one sample
    of ``k0``: there it is a polynomial of degree :data:`_PEAK_TERMS` - 1 in the offset
    (:func:`_kernel_polynomials`; from one pass over the spectrum or over the nearby lags),
    exact to ~1e-10 of the spectrum's magnitude, and Newton's method from the parabolic
    estimate runs on that polynomial without touching the spectrum again.
    """
    k0 = np.asarray(k0, dtype=np.int64)
    local = support is not None and 2 * support + 1 < n
    if rows is not None and not local:  # one peak per row of the gathered spectra
        rows = np.asarray(rows)
        if interp == "bandlimited":
            G = G[rows]
        r = r[rows]
        rows = None
    if k0.size == 1 and interp == "bandlimited" and not local and rows is None:
        # one peak (gcc_phat): the parabola in Python floats, numpy's cost per call on
        # one-element arrays being several times the arithmetic (Newton: the same)
        j, r1 = int(k0[0]), r.reshape(-1)
        rm, r0, rp = float(r1[(j - 1) % n]), float(r1[j % n]), float(r1[(j + 1) % n])
        den = rm - 2.0 * r0 + rp
        d = min(max(0.5 * (rm - rp) / den, -0.5), 0.5) if den < 0 else 0.0
        x, val = _newton_peak(_spectral_coefficients(G, k0, n), np.array([d]))
        return j + x, val
    rows = np.arange(k0.size) if rows is None else np.asarray(rows)
    if interp == "none":
        return k0.astype(float), r[rows, k0 % n]
    # the peak and its neighbours, one gather (few calls: one peak is gcc_phat's case)
    rm, r0, rp = r[rows[:, None], (k0[:, None] + _NEIGHBOURS) % n].T
    den = rm - 2.0 * r0 + rp
    concave = den < 0
    d = np.where(concave, 0.5 * (rm - rp) / np.where(concave, den, -1.0), 0.0)
    d = np.clip(d, -0.5, 0.5)
    if interp == "parabolic":
        return k0 + d, r0 - 0.25 * (rm - rp) * d
    # r(k0 + x) = sum_q c_q x**q for |x| <= 1: from the spectrum or from the nearby lags
    c = (
        _local_coefficients(r, rows, k0, n, int(support))
        if local
        else _spectral_coefficients(G, k0, n)
    )
    x, val = _newton_peak(c, d.astype(c.dtype))
    return k0 + x, val


#: Newton's method on the peak polynomial: at most this many steps of at most half a
#: sample, until a step is under :data:`_NEWTON_TOL` samples (the error is then about
#: ``step**2 / 20``: 1e-11; quadratic convergence from the parabolic estimate takes ~3).
_NEWTON_STEPS = 6
_NEWTON_TOL = 1e-5
_NEIGHBOURS = np.array([-1, 0, 1])


def _newton_peak(c: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximum of each polynomial ``sum_q c[i, q] x**q`` (c (p, Q)) near ``x = 0`` by
    Newton's method on its derivative from ``d`` (p,), where the polynomial is concave
    (else a half-sample step uphill): ``(x, value)``; ``x = d`` where the iteration left
    ``|x| <= 1``. One peak runs the same steps on Python floats (numpy's cost per call on
    one-element arrays is several times the arithmetic)."""
    p, Q = c.shape
    if p == 1:
        cf = c[0].tolist()
        c1 = [q * cf[q] for q in range(1, Q)]  # r'(k0 + x) = sum_q c1[q] x**q
        c2 = [q * c1[q] for q in range(1, Q - 1)]  # r''
        x0 = x = float(d[0])
        for _ in range(_NEWTON_STEPS):
            step = min(max(-_horner(c1, x) / min(_horner(c2, x), -1e-300), -0.5), 0.5)
            x += step
            if abs(step) < _NEWTON_TOL:
                break
        x = x0 if abs(x) > 1.0 else x
        return np.array([x]), np.array([_horner(cf, x)])
    q = np.arange(Q, dtype=c.dtype)[:, None]
    ct = np.ascontiguousarray(c.T)  # (Q, p): one row per power, vectorised over peaks
    c1 = ct[1:] * q[1:]
    c2 = c1[1:] * q[1:-1]
    x = d.astype(c.dtype)
    V = np.empty((Q, p), dtype=c.dtype)
    concave = -np.finfo(c.dtype).tiny
    act, xa, c1a, c2a, Va = None, x, c1, c2, V  # the peaks still moving (all at first)
    for _ in range(_NEWTON_STEPS):
        _powers(xa, Va)
        f1 = np.einsum("ji,ji->i", c1a, Va[: Q - 1])
        f2 = np.einsum("ji,ji->i", c2a, Va[: Q - 2])
        with np.errstate(over="ignore"):  # (a flat float32 peak: inf, clipped)
            step = np.clip(-f1 / np.minimum(f2, concave), -0.5, 0.5)
        xa += step
        moving = np.abs(step) >= _NEWTON_TOL
        if not moving.any():
            break
        if moving.mean() < 0.5:  # iterate on the peaks still moving only
            if act is not None:
                x[act] = xa
            act = np.flatnonzero(moving) if act is None else act[moving]
            xa, c1a, c2a, Va = x[act], c1[:, act], c2[:, act], V[:, act]
    if act is not None:
        x[act] = xa
    x = np.where(np.abs(x) > 1.0, d, x)
    return x, np.einsum("ji,ji->i", ct, _powers(x, V))


def _horner(c: list, x: float) -> float:
    """``sum_q c[q] x**q`` of Python floats."""
    v = 0.0
    for a in reversed(c):
        v = v * x + a
    return v


def _powers(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out[q] = x**q`` for q = 0..Q-1 (out shape (Q, p)), by doubling: log2(Q) products
    of whole blocks instead of a cumulative product along the short axis."""
    Q = out.shape[0]
    out[0] = 1.0
    if Q > 1:
        out[1] = x
    k = 2
    while k < Q:
        h = min(k, Q - k)
        np.multiply(out[:h], out[k - 1] * x, out=out[k : k + h])
        k += h
    return out


def _check_1d(v: object, name: str) -> np.ndarray:
    a = np.asarray(v)
    if not np.issubdtype(a.dtype, np.floating):
        raise DetectorError(f"{name} must be a floating-point array, got dtype {a.dtype}")
    if a.ndim != 1:
        raise DetectorError(f"{name} must be one-dimensional (samples,), got shape {a.shape}")
    if a.size < 2:
        raise DetectorError(f"{name} needs at least 2 samples, got {a.size}")
    a = a.astype(np.float64, copy=False)
    e = float(np.dot(a, a))  # one pass: NaN/inf make it non-finite, silence makes it 0
    if not math.isfinite(e) and not np.all(np.isfinite(a)):
        raise DetectorError(f"{name} has NaN or infinite samples")
    if e == 0 and not np.any(a != 0):
        raise DetectorError(f"{name} is silent (all zeros)")
    return a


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
    # the circular correlation of length n equals the linear one at the searched lags
    # once n >= max(y.size - lo, x.size + hi): a short max_delay halves the FFTs
    n = _fast_len(max(y.size - lo, x.size + hi))
    G = _phat(np.conj(sfft.rfft(x, n)) * sfft.rfft(y, n))[None, :]
    r = sfft.irfft(G, n)
    # lags lo..-1 sit at the end of r, 0..hi at the start (lo <= 0 <= hi < n + lo)
    neg, pos = r[0, n + lo :], r[0, : hi + 1]
    k0 = int(np.argmax(pos))
    if neg.size:
        j = int(np.argmax(neg))
        if neg[j] >= pos[k0]:  # the first maximum in lag order, as over lo..hi
            k0 = lo + j
    tau, val = refine_peak(G, r, np.array([k0]), n, interp)
    t = float(tau[0])
    if max_delay is not None:
        t = min(max(t, -max_delay * fs), max_delay * fs)
    return t / fs, float(val[0])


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


@functools.lru_cache(maxsize=64)
def _fast_len(n: int) -> int:
    return sfft.next_fast_len(n, real=True)


@functools.lru_cache(maxsize=64)
def _pairs(m: int) -> tuple[np.ndarray, np.ndarray]:
    """The channel pairs a < b of m channels (``np.triu_indices(m, 1)``, cached)."""
    ia, ib = np.triu_indices(m, 1)
    ia.flags.writeable = ib.flags.writeable = False
    return ia, ib


#: Scratch arrays of the batched GCC-PHAT, kept per thread between calls: the same few
#: MB every event batch would otherwise be fresh memory, page-faulted in each time (on a
#: virtual machine that costs as much as the arithmetic).
_SCRATCH = threading.local()
#: Largest scratch array kept (bytes); larger ones are allocated per call.
_SCRATCH_MAX = 1 << 23


def _scratch(name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """An uninitialised array of ``shape``, reused between calls of this thread (the
    caller must not return it or keep it past the call)."""
    size = math.prod(shape)
    dt = np.dtype(dtype)
    if size * dt.itemsize > _SCRATCH_MAX:
        return np.empty(shape, dt)
    buf = getattr(_SCRATCH, name, None)
    if buf is None or buf.dtype != dt or buf.size < size:
        buf = np.empty(size, dt)
        setattr(_SCRATCH, name, buf)
    return buf[:size].reshape(shape)


def _phat_pairs(X: np.ndarray) -> np.ndarray:
    """PHAT-weighted cross spectra (:func:`_phat`) ``conj(X_a) X_b`` of the channel pairs
    a < b of the spectra ``X`` (E, m, K), in the order of :func:`_pairs`: (E, p, K), a
    C-contiguous scratch array (:func:`_scratch`).

    One broadcast product per channel a (all b > a at once) writes its pairs' rows in
    place and weights them while they are in cache: no gathered copies of the spectra,
    and rows that reshape to (E * p, K) without a copy (a gather along the channel axis
    returns the pair axis outermost in memory). The magnitudes ``|X_a| |X_b|`` come from
    the m spectra, not from the m (m - 1) / 2 products.
    """
    E, m, K = X.shape
    A = np.abs(X, out=_scratch("abs", X.shape, X.real.dtype))
    G = _scratch("cross", (E, m * (m - 1) // 2, K), X.dtype)
    s = 0
    for a in range(m - 1):
        k = m - 1 - a
        Ga = G[:, s : s + k]
        np.multiply(np.conj(X[:, a : a + 1]), X[:, a + 1 :], out=Ga)
        mag = np.multiply(A[:, a : a + 1], A[:, a + 1 :], out=_scratch("mag", Ga.shape, A.dtype))
        _phat(Ga, mag, overwrite=True)
        s += k
    return G


def _lag_search(
    r: np.ndarray, lo: np.ndarray, hi: np.ndarray, L: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer lag of the largest correlation of each row of ``r`` (E, p, n) within its
    bounds ``lo``/``hi`` (E, p) (and ``+-(L - 1)``, the lags the windows overlap at).

    Returns (k0, pos, neg), each (E, p): the first maximising lag in lag order, the
    largest value and minus the smallest value in the searched lags -- except that
    ``neg`` may be that over all lags ``a..b`` where it is ``<= pos`` (then so is the
    bounded one): ``neg > pos`` and ``max(pos, neg)``, all the polarity vote uses, are
    exact.
    """
    n = r.shape[-1]
    a = min(max(int(lo.min()), -(L - 1)), L - 1)
    b = max(min(int(hi.max()), L - 1), a)
    # lags a..-1 sit at the end of r, 0..b at its start: copied side by side into a
    # contiguous scratch array (argmax would copy a strided view into fresh memory)
    rl = _scratch("lags", (*r.shape[:-1], b - a + 1), r.dtype)
    if a < 0:
        rl[..., : min(b + 1, 0) - a] = r[..., n + a : n + min(b + 1, 0)]
    if b >= 0:
        rl[..., max(a, 0) - a :] = r[..., max(a, 0) : b + 1]
    # over all lags a..b first: where the maximum falls within the row's bounds it is the
    # maximum within them, and an unbounded ``neg`` not above ``pos`` is not either
    j = np.argmax(rl, axis=-1)
    k0 = j + a
    pos = np.take_along_axis(rl, j[..., None], axis=-1)[..., 0]
    neg = -rl.min(axis=-1)
    narrow = (lo > a) | (hi < b)
    redo = ((k0 < lo) | (k0 > hi) | (narrow & (neg > pos))).any(axis=-1)
    if redo.any():  # bounded search, on the events that need it
        e = np.flatnonzero(redo)
        lags = np.arange(a, b + 1)
        sub = rl[e]
        out = (lags < lo[e, :, None]) | (lags > hi[e, :, None])
        np.copyto(sub, -np.inf, where=out)
        j = np.argmax(sub, axis=-1)
        k0[e] = j + a
        pos[e] = np.take_along_axis(sub, j[..., None], axis=-1)[..., 0]
        np.copyto(sub, np.inf, where=out)
        neg[e] = -sub.min(axis=-1)
    return k0, pos, neg


#: Precision of the batched pairwise spectra and correlations (:func:`_pairwise_windows`):
#: single precision halves their memory traffic and FFT time; the delays it gives differ
#: from double precision by < 1e-7 samples on 5 ms clap windows (rounding of spectra
#: whose noise is ~1e-3 of the signal at 30 dB SNR), the peaks by < 1e-7.
PAIR_DTYPE = np.float32


def _pairwise_windows(
    win: np.ndarray,
    lag_lo: np.ndarray,
    lag_hi: np.ndarray,
    interp: str,
    nfft: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """GCC-PHAT between all channel pairs of ``win`` (m, L); lags in samples.

    ``lag_lo``/``lag_hi`` (m, m) bound the integer lag searched for each pair.
    Returns (ia, ib, lag, peak, polarity) for the pairs a < b; ``polarity`` (m,) is +1 or
    -1 per channel (see :func:`channel_polarity`) and the pairs are correlated after it.

    Several windows at once: ``win`` (E, m, L) and bounds (E, m, m) give ``lag``, ``peak``
    (E, p) and ``polarity`` (E, m), the same numbers as E separate calls (one FFT, one
    peak search and one sub-sample refinement over all E * p pairs).

    The spectra and correlations are single precision (:data:`PAIR_DTYPE`); the
    band-limited sub-sample refinement runs in double precision on them (``parabolic``
    on the single-precision values).
    """
    one = win.ndim == 2
    if one:
        win, lag_lo, lag_hi = win[None], lag_lo[None], lag_hi[None]
    E, m, L = win.shape
    n = nfft or _fast_len(2 * L)
    ia, ib = _pairs(m)
    # zero-padded in a scratch array: rfft's own padding costs more than the transform
    x = _scratch("windows", (E, m, n), PAIR_DTYPE)
    x[..., :L] = win
    x[..., L:] = 0.0
    G = _phat_pairs(sfft.rfft(x, axis=-1))
    r = np.fft.irfft(G, n, axis=-1, out=_scratch("corr", (*G.shape[:-1], n), PAIR_DTYPE))
    lo, hi = lag_lo[:, ia, ib], lag_hi[:, ia, ib]  # (E, p)
    k0, pos, neg = _lag_search(r, lo, hi, L)
    pol = np.ones((E, m))
    for e in np.flatnonzero((neg > pos).any(axis=1)):  # some pair's strongest peak is negative
        vote = np.where(neg[e] > pos[e], -1.0, 1.0)
        pol[e] = channel_polarity(m, ia, ib, vote, np.maximum(pos[e], neg[e]))
        sign = pol[e, ia] * pol[e, ib]
        if (sign < 0).any():
            G[e] *= sign[:, None]
            r[e] *= sign[:, None]
            k0[e] = _lag_search(r[e : e + 1], lo[e : e + 1], hi[e : e + 1], L)[0][0]
    p = ia.size
    lag, val = refine_peak(G.reshape(E * p, -1), r.reshape(E * p, n), k0.reshape(-1), n, interp)
    lag, val = lag.reshape(E, p), val.reshape(E, p)
    if one:
        return ia, ib, lag[0], val[0], pol[0]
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
    tau : ndarray, shape (m, m) or (E, m, m)
        Antisymmetric pairwise delays (``tau[b, a] = -tau[a, b]``); a stack of E such
        matrices is checked matrix by matrix.
    valid : ndarray of bool, shape like ``tau``
        Symmetric mask of measured pairs.
    tol : float

    Returns
    -------
    ndarray of bool, shape like ``tau``, symmetric: pairs kept.
    """
    t = np.where(valid, tau, 0.0)
    tT, vT = np.swapaxes(t, -1, -2), np.swapaxes(valid, -1, -2)
    # res[a, b, c] = tau[a, b] - tau[a, c] - tau[c, b]
    res = t[..., :, :, None] - t[..., :, None, :] - tT[..., None, :, :]
    have = valid[..., :, None, :] & vT[..., None, :, :]
    good = have & (np.abs(res) <= tol)
    nh, ng = have.sum(axis=-1), good.sum(axis=-1)
    keep = valid & ((nh == 0) | (2 * ng >= nh))
    return keep & np.swapaxes(keep, -1, -2)


def solve_pairwise(
    tau: np.ndarray, weight: np.ndarray, keep: np.ndarray, tol: float, *, min_pairs: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel times from pairwise delays by weighted least squares with outlier removal.

    Solves ``t[b] - t[a] ~ tau[a, b]`` over the kept pairs (gauge: mean of the solved
    channels is 0), drops the pair with the largest residual while it exceeds ``tol`` and
    repeats. Channels outside the largest connected group of kept pairs, or with fewer
    than ``min_pairs`` kept pairs, are NaN.

    Parameters
    ----------
    tau : ndarray, shape (m, m) or (E, m, m)
        Antisymmetric pairwise delays (any unit; ``tol`` in the same), or a stack of E
        such problems, solved together (each iteration one batched linear solve over the
        problems still dropping pairs; the same numbers as one by one up to rounding).
    weight : ndarray, shape like ``tau``
        Pair weights (symmetric, >= 0; floored at 1e-6 on kept pairs).
    keep : ndarray of bool, shape like ``tau``
        Symmetric mask of the pairs to use.
    tol : float
    min_pairs : int

    Returns
    -------
    t : ndarray, shape (m,) or (E, m)
    keep : ndarray of bool, shape like ``tau``
        The pairs kept.
    """
    tau = np.asarray(tau)
    if tau.ndim == 2:
        t, kept = solve_pairwise(
            tau[None], np.asarray(weight)[None], np.asarray(keep)[None], tol, min_pairs=min_pairs
        )
        return t[0], kept[0]
    E, m, _ = tau.shape
    weight = np.asarray(weight)
    keep = np.array(keep, dtype=bool)
    t_out = np.full((E, m), np.nan)
    upper = np.triu(np.ones((m, m), dtype=bool), 1)
    diag = np.arange(m)
    act = np.arange(E)  # the problems still being solved
    for _ in range(m + 2):
        if not act.size:
            break
        K = keep[act]
        alive = K.sum(axis=2) >= min_pairs
        K &= alive[:, :, None] & alive[:, None, :]
        comp = _largest_components(K)
        cc = comp[:, :, None] & comp[:, None, :]
        pairs = K & cc & upper
        fail = (comp.sum(axis=1) < 2) | ~pairs.any(axis=(1, 2))
        # weighted least squares t_b - t_a ~ tau_ab with sum(t) = 0: the normal equations
        # (graph Laplacian + 1 1^T) t = g on the component, identity rows outside it
        w = np.where(pairs, np.maximum(weight[act], 1e-6), 0.0)
        wt = w * tau[act]
        g = np.where(comp, wt.sum(axis=1) - wt.sum(axis=2), 0.0)
        w += np.swapaxes(w, 1, 2)
        lap = np.where(cc, 1.0 - w, 0.0)
        lap[:, diag, diag] = np.where(comp, w.sum(axis=2) + 1.0, 1.0)
        lap[fail] = np.eye(m)  # (nothing to solve: NaN below)
        t = np.linalg.solve(lap, g[:, :, None])[:, :, 0]
        t[~comp] = np.nan
        with np.errstate(invalid="ignore"):
            res = np.where(pairs, np.abs(t[:, None, :] - t[:, :, None] - tau[act]), -1.0)
        res = res.reshape(act.size, -1)
        worst = np.argmax(res, axis=1)
        done = ~fail & (res[np.arange(act.size), worst] <= tol)
        if done.any():
            Kd = K[done] & cc[done]
            td = t[done]
            td[Kd.sum(axis=2) < min_pairs] = np.nan
            keep[act[done]] = Kd
            t_out[act[done]] = td
        keep[act[fail]] = False
        more = ~fail & ~done  # drop the worst pair and solve again
        K = K[more]
        a, b = np.divmod(worst[more], m)
        r = np.arange(K.shape[0])
        K[r, a, b] = K[r, b, a] = False
        act = act[more]
        keep[act] = K
    keep[act] = False  # (not settled within m + 2 solves)
    return t_out, keep


def _largest_components(adj: np.ndarray) -> np.ndarray:
    """:func:`_largest_component` of each of the adjacency matrices ``adj`` (E, m, m)."""
    m = adj.shape[1]
    deg = adj.sum(axis=2) - adj.diagonal(axis1=1, axis2=2)
    linked = deg > 0
    k = linked.sum(axis=1)
    dmin = np.where(linked, deg, m).min(axis=1)
    comp = linked.copy()
    # every linked node reaches at least half of the others: one component (common case)
    for e in np.flatnonzero((k > 0) & (2 * dmin < k - 1)):
        comp[e] = _largest_component(adj[e])
    return comp


def _largest_component(adj: np.ndarray) -> np.ndarray:
    m = adj.shape[0]
    deg = adj.sum(axis=1) - adj.diagonal()
    linked = deg > 0
    k = int(linked.sum())
    if k and 2 * int(deg[linked].min()) >= k - 1:
        # every linked node reaches at least half of the others: one component (common case)
        return linked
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

    Notes
    -----
    The spectra and correlations are single precision (:data:`PAIR_DTYPE`), the
    band-limited refinement double: on white noise at 40 dB with fractional delays the
    delays are within 7e-4 / 7e-5 / 2e-5 samples for windows of 0.1 / 1 / 10 s at 48 kHz.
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
