"""Source signals for synthetic recordings: claps, sweeps, chirps, MLS and noise bursts.

Every function returns a mono float64 array of samples at ``fs`` (Hz) with peak magnitude 1,
and is deterministic given its ``rng``. Durations are in seconds, frequencies in Hz.
"""

from __future__ import annotations

import numpy as np
from scipy import signal as sps

from soundgeom.errors import InputError

__all__ = ["chirp", "clap", "mls_burst", "moving_path", "noise_burst", "sweep"]


def _normalize(x: np.ndarray) -> np.ndarray:
    peak = float(np.max(np.abs(x)))
    if peak == 0.0 or not np.isfinite(peak):
        raise InputError("signal is silent or not finite")
    return x / peak


def _fades(x: np.ndarray, fs: float, fade_s: float) -> np.ndarray:
    n = min(round(fade_s * fs), len(x) // 2)
    if n > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
        x = x.copy()
        x[:n] *= ramp
        x[-n:] *= ramp[::-1]
    return x


def _check(fs: float, duration: float) -> int:
    if not np.isfinite(fs) or fs <= 0:
        raise InputError(f"fs must be a positive sample rate in Hz, got {fs}")
    if not np.isfinite(duration) or duration <= 0:
        raise InputError(f"duration must be positive seconds, got {duration}")
    n = round(duration * fs)
    if n < 4:
        raise InputError(f"duration {duration} s is shorter than 4 samples at {fs} Hz")
    return n


def clap(rng: np.random.Generator, fs: float, *, duration: float | None = None) -> np.ndarray:
    """A hand clap: a short broadband burst with a sharp onset and a random spectrum.

    The clap is white noise shaped by one to three random resonances (the cavity between
    the palms, 0.6–3 kHz) on a broadband floor, under an envelope with a 0.1–0.6 ms attack
    and a 2–7 ms exponential decay, preceded at random by a weaker micro-impulse (fingers
    touching first), and a one-pole low-pass of random corner rolls off the highs. The
    first sample is the onset: its emission time is sample 0.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness.
    fs : float
        Sample rate, Hz.
    duration : float, optional
        Length in seconds; default is long enough for the decay (about 40 ms).

    Returns
    -------
    ndarray, shape (samples,)
        Peak-normalised clap.
    """
    tau = rng.uniform(2e-3, 7e-3)
    duration = 8 * tau if duration is None else duration
    n = _check(fs, duration)
    t = np.arange(n) / fs
    attack = rng.uniform(1e-4, 6e-4)
    env = np.where(t < attack, t / attack, np.exp(-(t - attack) / tau))
    if rng.random() < 0.5:  # a weaker pre-impulse 0.5–2 ms before the main one
        lead = rng.uniform(5e-4, 2e-3)
        env = 0.35 * rng.uniform(0.5, 1.0) * np.exp(-t / 5e-4) + np.interp(
            t - lead, t, env, left=0.0
        )
    noise = rng.standard_normal(n)
    # random spectrum: broadband floor plus a few resonances
    nyq = fs / 2
    shaped = 0.4 * noise
    for _ in range(int(rng.integers(1, 4))):
        f0 = min(rng.uniform(600.0, 3000.0), 0.45 * fs)
        q = rng.uniform(1.0, 4.0)
        b, a = sps.iirpeak(f0 / nyq, q)
        shaped = shaped + rng.uniform(0.5, 1.5) * sps.lfilter(b, a, noise)
    # gentle random roll-off of the highs (claps carry little energy above ~10 kHz)
    pole = rng.uniform(0.3, 0.8)
    shaped = sps.lfilter([1.0 - pole], [1.0, -pole], shaped)
    out = shaped * env
    out[0] = 0.0 if n > 1 else out[0]
    return _normalize(out)


def sweep(
    fs: float,
    duration: float = 1.0,
    f0: float = 100.0,
    f1: float | None = None,
    *,
    kind: str = "log",
    fade_s: float = 0.01,
) -> np.ndarray:
    """A sine sweep from ``f0`` to ``f1`` Hz (default ``0.45 fs``), logarithmic or linear.

    Returns
    -------
    ndarray, shape (round(duration * fs),)
        Peak-normalised sweep with raised-cosine fades of ``fade_s`` seconds.
    """
    n = _check(fs, duration)
    f1 = 0.45 * fs if f1 is None else f1
    if not 0 < f0 < f1 <= fs / 2:
        raise InputError(f"sweep needs 0 < f0 < f1 <= fs/2, got f0={f0}, f1={f1}, fs={fs}")
    if kind not in ("log", "linear"):
        raise InputError(f"kind must be 'log' or 'linear', got {kind!r}")
    t = np.arange(n) / fs
    method = "logarithmic" if kind == "log" else "linear"
    x = sps.chirp(t, f0=f0, t1=duration, f1=f1, method=method, phi=-90)
    return _normalize(_fades(x, fs, fade_s))


def chirp(
    fs: float,
    duration: float = 0.05,
    f0: float = 2000.0,
    f1: float = 10000.0,
    *,
    taper: float = 0.2,
) -> np.ndarray:
    """A short linear chirp under a Tukey window (the moving-speaker sound).

    Parameters
    ----------
    fs : float
        Sample rate, Hz; ``f1`` is capped at ``0.45 fs``.
    duration : float
        Seconds.
    f0, f1 : float
        Start and end frequency, Hz.
    taper : float
        Tukey window taper fraction in [0, 1].
    """
    n = _check(fs, duration)
    f1 = min(f1, 0.45 * fs)
    if not 0 < f0 < f1:
        raise InputError(f"chirp needs 0 < f0 < f1, got f0={f0}, f1={f1} (fs={fs})")
    t = np.arange(n) / fs
    x = sps.chirp(t, f0=f0, t1=duration, f1=f1, method="linear", phi=-90)
    return _normalize(x * sps.windows.tukey(n, taper))


def mls_burst(nbits: int = 12, *, repeats: int = 1) -> np.ndarray:
    """A maximum-length sequence of ``2**nbits - 1`` samples as ±1, repeated ``repeats`` times."""
    if not 2 <= nbits <= 24:
        raise InputError(f"nbits must lie in [2, 24], got {nbits}")
    if repeats < 1:
        raise InputError(f"repeats must be >= 1, got {repeats}")
    seq = sps.max_len_seq(nbits)[0].astype(float) * 2.0 - 1.0
    return np.tile(seq, repeats)


def noise_burst(
    rng: np.random.Generator,
    fs: float,
    duration: float = 0.1,
    *,
    band: tuple[float, float] | None = None,
    fade_s: float = 0.002,
) -> np.ndarray:
    """A white (or band-passed, ``band`` in Hz) Gaussian noise burst with short fades."""
    n = _check(fs, duration)
    x = rng.standard_normal(n)
    if band is not None:
        lo, hi = band
        if not 0 < lo < hi < fs / 2:
            raise InputError(f"band must satisfy 0 < lo < hi < fs/2, got {band} at fs={fs}")
        sos = sps.butter(4, [lo, hi], btype="bandpass", fs=fs, output="sos")
        x = sps.sosfiltfilt(sos, x)
    return _normalize(_fades(x, fs, fade_s))


def moving_path(
    rng: np.random.Generator,
    n: int,
    low: np.ndarray,
    high: np.ndarray,
    *,
    turns: float = 1.5,
) -> np.ndarray:
    """Positions of a speaker carried smoothly through a box, one per emitted sound.

    The path is a random Lissajous-like curve (each coordinate a sum of two sinusoids of
    random phase) scaled into the box ``[low, high]``; consecutive points are close, as
    for a person walking with a speaker.

    Parameters
    ----------
    rng : numpy.random.Generator
    n : int
        Number of positions.
    low, high : ndarray, shape (3,)
        Corners of the box the path stays in, metres.
    turns : float
        Roughly how many times the path sweeps across the box.

    Returns
    -------
    ndarray, shape (n, 3)
        Metres.
    """
    low = np.asarray(low, dtype=float)
    high = np.asarray(high, dtype=float)
    if n < 1 or low.shape != high.shape or np.any(high <= low):
        raise InputError("moving_path needs n >= 1 and a box with high > low")
    u = np.linspace(0.0, 1.0, n)
    d = low.shape[0]
    freq = turns * rng.uniform(0.7, 1.3, size=(d, 2)) * np.array([1.0, 2.1])
    phase = rng.uniform(0, 2 * np.pi, size=(d, 2))
    w = rng.uniform(0.3, 1.0, size=(d, 2))
    s = (w[:, :1] * np.sin(2 * np.pi * freq[:, :1] * u + phase[:, :1])) + (
        0.4 * w[:, 1:] * np.sin(2 * np.pi * freq[:, 1:] * u + phase[:, 1:])
    )
    s = 0.5 + 0.475 * s / np.max(np.abs(s), axis=1, keepdims=True)  # inside (0, 1)
    return (low[:, None] + s * (high - low)[:, None]).T
