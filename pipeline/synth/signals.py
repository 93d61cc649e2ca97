"""Source signals for synthetic recordings: claps, sweeps, chirps, MLS, noise bursts, and the
continuous sounds of the ambient scenarios (speech-like talk, music-like playing) with the
paths their carried sources follow.

Every function returns a mono float64 array of samples at ``fs`` (Hz) with peak magnitude 1,
and is deterministic given its ``rng``. Durations are in seconds, frequencies in Hz.
"""

from __future__ import annotations

import numpy as np
from scipy import signal as sps

from soundgeom.errors import InputError

__all__ = [
    "chirp",
    "clap",
    "mls_burst",
    "moving_path",
    "music",
    "noise_burst",
    "orbit_path",
    "speech",
    "sweep",
]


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


#: Vowel formants (F1, F2, F3), Hz: typical adult values of five vowels (a, e, i, o, u).
VOWELS = np.array(
    [[730, 1090, 2440], [530, 1840, 2480], [270, 2290, 3010], [570, 840, 2410], [300, 870, 2240]],
    dtype=float,
)
#: Formant bandwidths, Hz.
FORMANT_BW = np.array([80.0, 100.0, 140.0])


def _ramp_env(n: int, fs: float, attack_s: float, release_s: float) -> np.ndarray:
    """Raised-cosine attack and release over ``n`` samples (1 in between)."""
    env = np.ones(n)
    for k, rev in (
        (min(round(attack_s * fs), n // 2), False),
        (min(round(release_s * fs), n // 2), True),
    ):
        if k > 0:
            r = 0.5 - 0.5 * np.cos(np.pi * np.arange(k) / k)
            if rev:
                env[n - k :] *= r[::-1]
            else:
                env[:k] *= r
    return env


def _vowel(rng, fs, n, f0_from, f0_to, formants_from, formants_to, fmax) -> np.ndarray:
    """A voiced sound: harmonics of a gliding f0 shaped by gliding formant resonances."""
    u = np.arange(n) / max(n - 1, 1)
    glide = np.clip(u / 0.4, 0.0, 1.0)  # the formants move over the first 40 %
    glide = glide * glide * (3 - 2 * glide)
    f0 = f0_from + (f0_to - f0_from) * u + 3.0 * np.sin(2 * np.pi * 5.5 * u * n / fs)  # vibrato
    F = formants_from[:, None] + (formants_to - formants_from)[:, None] * glide[None, :]
    phase = 2 * np.pi * np.cumsum(f0) / fs + rng.uniform(0, 2 * np.pi)
    out = np.zeros(n)
    for k in range(1, int(fmax / max(f0.max(), 1.0)) + 1):
        f = k * f0
        gain = np.ones(n) / k  # glottal tilt, -6 dB per octave
        for i in range(3):  # second-order resonances, unit gain at 0 Hz
            gain *= F[i] ** 2 / np.sqrt((F[i] ** 2 - f**2) ** 2 + (FORMANT_BW[i] * f) ** 2)
        out += gain * np.sin(k * phase)
    return out


def speech(
    rng: np.random.Generator,
    fs: float,
    duration: float,
    *,
    f0: tuple[float, float] = (95.0, 210.0),
    fmax: float = 5000.0,
) -> np.ndarray:
    """A speech-like signal: phrases of syllables with pauses between them (no corpus).

    Each phrase holds 3-9 syllables and ends in a pause of 0.15-0.7 s. A syllable is an
    optional consonant — a fricative (band-passed noise, 2-7.5 kHz, 40-120 ms) or a plosive
    (a 4-12 ms broadband burst and its aspiration) — then a vowel of 80-260 ms: harmonics of
    a fundamental that glides within ``f0`` (declining over the phrase, with vibrato) up to
    ``fmax``, under three formant resonances that glide from the previous vowel's to this
    one's (:data:`VOWELS`). Syllable levels vary by ±6 dB.

    Parameters
    ----------
    rng : numpy.random.Generator
    fs : float
        Sample rate, Hz.
    duration : float
        Seconds; the signal is exactly ``round(duration * fs)`` samples.
    f0 : (float, float)
        Range of the fundamental, Hz.
    fmax : float
        Highest harmonic frequency, Hz (capped at 0.45 fs).

    Returns
    -------
    ndarray, shape (round(duration * fs),)
        Peak-normalised; zero in the pauses.
    """
    n = _check(fs, duration)
    fmax = min(fmax, 0.45 * fs)
    lo, hi = f0
    if not 0 < lo < hi < fmax:
        raise InputError(f"speech needs 0 < f0 low < f0 high < fmax, got {f0}, fmax={fmax}")
    out = np.zeros(n)
    t = round(rng.uniform(0.05, 0.3) * fs)
    prev = VOWELS[int(rng.integers(len(VOWELS)))]
    sos_fric = None
    while t < n:
        syllables = int(rng.integers(3, 10))
        top = rng.uniform(lo + 0.4 * (hi - lo), hi)
        for k in range(syllables):
            if t >= n:
                break
            level = 10 ** (rng.uniform(-6, 6) / 20)
            kind = rng.random()
            if kind < 0.3:  # fricative
                m = round(rng.uniform(0.04, 0.12) * fs)
                centre = rng.uniform(2000.0, min(7500.0, 0.4 * fs))
                sos_fric = sps.butter(
                    2, [0.7 * centre, min(1.3 * centre, 0.45 * fs)], "bandpass", fs=fs, output="sos"
                )
                burst = sps.sosfilt(sos_fric, rng.standard_normal(m))
                burst *= _ramp_env(m, fs, 0.01, 0.015) * 0.08 / max(np.std(burst), 1e-12)
                seg = burst
            elif kind < 0.5:  # plosive: a short broadband burst and aspiration
                m = round(rng.uniform(0.004, 0.012) * fs)
                a = round(rng.uniform(0.015, 0.035) * fs)
                burst = rng.standard_normal(m + a) * np.concatenate(
                    [np.ones(m), 0.25 * np.exp(-np.arange(a) / (0.3 * a))]
                )
                seg = 0.2 * burst * _ramp_env(m + a, fs, 0.0005, 0.005)
            else:
                seg = np.zeros(0)
            if seg.size:
                e = min(n, t + seg.size)
                out[t:e] += level * seg[: e - t]
                t = e + round(rng.uniform(0.0, 0.02) * fs)
            m = round(rng.uniform(0.08, 0.26) * fs)
            e = min(n, t + m)
            if e - t < 8:
                break
            frac = (k + 1) / syllables
            f_start = top - 0.45 * (hi - lo) * frac * rng.uniform(0.6, 1.0)
            f_end = max(lo, f_start * rng.uniform(0.85, 1.08))
            target = VOWELS[int(rng.integers(len(VOWELS)))] * rng.uniform(0.9, 1.1, 3)
            v = _vowel(rng, fs, e - t, max(lo, f_start), f_end, prev, target, fmax)
            v *= _ramp_env(e - t, fs, 0.015, 0.03)
            out[t:e] += level * 0.3 * v / max(np.std(v), 1e-12)
            prev = target
            t = e + round(rng.uniform(0.01, 0.06) * fs)
        t += round(rng.uniform(0.15, 0.7) * fs)
    return _normalize(out)


def _note(rng, fs, n, freq, decay_s, fmax=10000.0, stretch=0.0008) -> np.ndarray:
    """A plucked tone: a pick noise (3 ms) then slightly inharmonic partials up to ``fmax``
    (amplitude 1/k, the higher ones dying sooner) under an exponential decay."""
    t = np.arange(n) / fs
    out = np.zeros(n)
    for k in range(1, int(min(fmax, 0.45 * fs) / freq) + 1):
        fk = k * freq * np.sqrt(1 + stretch * k * k)
        if fk >= 0.45 * fs:
            break
        out += (
            np.exp(-t * k / (decay_s * 2.5))
            * np.sin(2 * np.pi * fk * t + rng.uniform(0, 2 * np.pi))
            / k
        )
    pick = min(n, round(0.003 * fs))
    out[:pick] += 0.5 * rng.standard_normal(pick) * np.exp(-np.arange(pick) / (0.2 * pick))
    return out * np.exp(-t / decay_s) * _ramp_env(n, fs, 0.001, 0.01)


def music(rng: np.random.Generator, fs: float, duration: float) -> np.ndarray:
    """A music-like signal: chords, a melody and percussion on a beat (no corpus).

    A random tempo (84-132 beats per minute) and key (major or natural minor scale) carry
    a four-chord progression, one chord (three notes, octave 3-4) per bar of four beats
    struck on beats 1 and 3; a melody of eighth and quarter notes from the scale (octave
    4-5) with rests; a kick drum (a 150 -> 50 Hz falling tone) on beats 1 and 3, a snare
    (band-passed noise and a 190 Hz tone) on 2 and 4, a hi-hat (high-passed noise) on
    every eighth and a softer shaker on the sixteenths between. Notes are a pick noise and
    partials (up to 10 kHz, amplitude 1/k) of a slightly stretched harmonic series under a
    plucked envelope.

    Parameters
    ----------
    rng : numpy.random.Generator
    fs : float
        Sample rate, Hz.
    duration : float
        Seconds; the signal is exactly ``round(duration * fs)`` samples.

    Returns
    -------
    ndarray, shape (round(duration * fs),)
        Peak-normalised.
    """
    n = _check(fs, duration)
    out = np.zeros(n)
    beat = 60.0 / rng.uniform(84.0, 132.0)
    root = int(rng.integers(45, 57))  # MIDI note of the key's root (A2 .. G#3)
    scale = np.array([0, 2, 4, 5, 7, 9, 11] if rng.random() < 0.5 else [0, 2, 3, 5, 7, 8, 10])
    degrees = [0, 4, 5, 3] if rng.random() < 0.5 else [0, 5, 3, 4]

    def hz(midi: float) -> float:
        return 440.0 * 2 ** ((midi - 69) / 12)

    def pitch(degree: int, octave: int) -> float:
        return root + 12 * (octave + degree // 7) + scale[degree % 7]

    def add(x: np.ndarray, at: float, gain: float) -> None:
        a = round(at * fs)
        if a < n:
            e = min(n, a + x.size)
            out[a:e] += gain * x[: e - a]

    hat = sps.butter(2, min(6000.0, 0.4 * fs), "highpass", fs=fs, output="sos")
    snare = sps.butter(2, [1000.0, min(7000.0, 0.45 * fs)], "bandpass", fs=fs, output="sos")
    t, bar = rng.uniform(0.0, 0.2), 0
    while t < duration:
        chord = degrees[bar % 4]
        for b in range(4):
            at = t + b * beat
            if b in (0, 2):
                for d in (chord, chord + 2, chord + 4):
                    f = hz(pitch(d, 1 if b == 0 else 0))
                    add(_note(rng, fs, round(1.8 * beat * fs), f, 0.9 * beat), at, 0.18)
                m = round(0.25 * fs)
                tt = np.arange(m) / fs
                kick = np.sin(2 * np.pi * np.cumsum(50 + 100 * np.exp(-tt / 0.03)) / fs)
                add(kick * np.exp(-tt / 0.12), at, 0.6)
            else:
                m = round(0.18 * fs)
                tt = np.arange(m) / fs
                noise = sps.sosfilt(snare, rng.standard_normal(m))
                tone = np.sin(2 * np.pi * 190 * tt)
                add((noise / max(np.std(noise), 1e-12) * 0.3 + tone) * np.exp(-tt / 0.05), at, 0.35)
            for h in (0.0, 0.25, 0.5, 0.75):  # hi-hat on the eighths, shaker between
                m = round(0.06 * fs)
                noise = sps.sosfilt(hat, rng.standard_normal(m))
                env = np.exp(-np.arange(m) / (0.012 * fs))
                add(
                    noise / max(np.std(noise), 1e-12) * env,
                    at + h * beat,
                    0.15 if h in (0.0, 0.5) else 0.06,
                )
            for h in (0.0, 0.5):
                if rng.random() < 0.2:  # a rest
                    continue
                length = beat * (0.5 if rng.random() < 0.7 else 1.0)
                f = hz(pitch(int(rng.integers(0, 9)), 2))
                add(_note(rng, fs, round(1.5 * length * fs), f, 0.6 * length), at + h * beat, 0.3)
        t += 4 * beat
        bar += 1
    return _normalize(out)


def orbit_path(
    rng: np.random.Generator,
    times: np.ndarray,
    centre: np.ndarray,
    *,
    radius: tuple[float, float] = (1.2, 2.0),
    height: tuple[float, float] = (0.9, 1.9),
    speed: float = 0.4,
) -> np.ndarray:
    """Positions of a source carried around ``centre`` (a person walking and talking).

    The horizontal angle advances at about ``speed / radius`` rad/s (walking speed
    ``speed`` m/s, its direction reversing at random now and then); the distance from
    ``centre`` and the height wander smoothly within ``radius`` and ``height`` (sums of
    two slow sinusoids of random phase).

    Parameters
    ----------
    rng : numpy.random.Generator
    times : ndarray, shape (n,)
        Seconds, increasing.
    centre : ndarray, shape (3,)
        Metres; only its x and y are used.
    radius, height : (float, float)
        Ranges, metres.
    speed : float
        Walking speed, m/s.

    Returns
    -------
    ndarray, shape (n, 3)
        Metres.
    """
    t = np.asarray(times, dtype=float)
    if t.ndim != 1 or t.size < 1 or np.any(np.diff(t) < 0):
        raise InputError("orbit_path needs increasing times")
    if not (0 < radius[0] <= radius[1] and height[0] <= height[1] and speed > 0):
        raise InputError("orbit_path needs 0 < radius low <= high, height low <= high, speed > 0")

    def wander(lo: float, hi: float, period: float) -> np.ndarray:
        w = rng.uniform(0.5, 1.0, 2)
        ph = rng.uniform(0, 2 * np.pi, 2)
        s = w[0] * np.sin(2 * np.pi * t / period + ph[0]) + w[1] * np.sin(
            2 * np.pi * t / (0.37 * period) + ph[1]
        )
        s = 0.5 + 0.5 * s / (w[0] + w[1])
        return lo + (hi - lo) * s

    r = wander(*radius, rng.uniform(20.0, 40.0))
    z = wander(*height, rng.uniform(12.0, 25.0))
    direction = np.where(
        np.sin(2 * np.pi * t / rng.uniform(25.0, 45.0) + rng.uniform(0, 6)) > -0.6, 1.0, -1.0
    )
    dt = np.diff(t, prepend=t[0])
    ang = rng.uniform(0, 2 * np.pi) + np.cumsum(direction * speed * dt / r)
    return np.column_stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang), z])
