"""Benchmark ambient-sound TDOA (:func:`detectors.ambient_tdoa`) against per-frame GCC-PHAT.

Usage: ``python scripts/bench_ambient.py [--quick]``.

**Scene.** A source moving continuously along a smooth path around an array, rendered
exactly (no static segments): each microphone hears ``g * s(t - d(t) / c)`` for the
direct path and for first-order reflections off the walls of a shoebox room (image
sources with a reflection coefficient), evaluated by a long Kaiser-windowed sinc, so the
true delay of every frame is the geometric one at the frame's centre. Diffuse background
is independent noise per microphone at a given SNR. The source signal is speech-like
(voiced harmonics with a moving pitch, noise bursts, pauses) or noise.

**Accuracy.** Share of frames whose delays (every channel against the reference) are
all within 0.25 samples of the truth, for

- *plain GCC-PHAT*: every frame, the strongest peak of each reference pair
  (``tdoa_frames(..., reference=0, peaks=1)``, the baseline);
- *per-frame consistency*: ``ambient_tdoa(track=False)`` (triplet check, peak re-pick);
- *tracked*: ``ambient_tdoa()`` (plus robust local quadratic tracks).

Frames are counted over all frames with sound; a method that gives no delays for a frame
does not score it. Also the share of the *reported* entries within 0.25 samples.

**Speed and memory.** ``tdoa_frames`` on 8 channels (28 pairs) at 48 kHz with its default
frames, CPU time of one process (one BLAS/FFT thread), against the plain loop of
:func:`detectors.gcc_phat` over pairs and frames in the same run; peak memory of 10
minutes fed block by block (``VmHWM`` of a fresh child process).

The scene helpers (:func:`render_moving`, :func:`speechlike`, :func:`scene`) are also used
by ``tests/test_ambient.py``.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

from dataclasses import dataclass  # noqa: E402

import numpy as np  # noqa: E402

C = 343.0


# -- scene ------------------------------------------------------------------------------
def _sinc_table(half: int, steps: int = 2048, beta: float = 9.0) -> np.ndarray:
    """Kaiser-windowed sinc of half-width ``half`` tabulated at ``steps`` fractions.

    Row ``j`` holds the taps ``-half + 1 .. half`` for the fractional position
    ``j / steps``; one extra row (fraction 1) for linear interpolation between rows.
    """
    frac = np.arange(steps + 1) / steps
    x = frac[:, None] - np.arange(-half + 1, half + 1)[None, :]
    u = np.clip(x / half, -1.0, 1.0)
    return np.sinc(x) * np.i0(beta * np.sqrt(1.0 - u * u)) / np.i0(beta)


def render_moving(
    s: np.ndarray,
    fs: float,
    mics: np.ndarray,
    positions,
    *,
    images=(),
    c: float = C,
    half: int = 24,
    chunk: int = 16384,
) -> np.ndarray:
    """Microphone signals of a source moving along ``positions(t)``.

    Parameters
    ----------
    s : ndarray, shape (N,)
        Emitted signal at ``fs`` (band-limited well below Nyquist for an exact render).
    fs : float
        Sample rate, Hz.
    mics : ndarray, shape (m, 3)
        Microphone positions, metres.
    positions : callable
        ``positions(t)`` -> (k, 3) source positions (metres) at times ``t`` (s). The sample
        received at time ``t`` was emitted at ``t - d / c`` with ``d`` the distance at the
        reception time (the source moves ~1e-3 of the speed of sound: the difference is a
        few micrometres).
    images : sequence of (callable, float)
        Extra paths: a map from source positions (k, 3) to image positions (k, 3) and its
        gain (reflection coefficient).
    c : float
        Speed of sound, m/s.
    half : int
        Half-width of the interpolating kernel (Kaiser-windowed sinc, tabulated at 1/2048
        sample and interpolated linearly), samples.

    Returns
    -------
    ndarray, shape (m, N), float64
        Direct path gains ``1 / d`` (and ``g / d_image``).
    """
    N = s.size
    m = mics.shape[0]
    steps = 2048
    T = _sinc_table(half, steps)
    pad = np.concatenate((np.zeros(half + 1), s, np.zeros(half + 1)))
    out = np.zeros((m, N))
    taps = np.arange(-half + 1, half + 1) + half + 1
    paths = [(lambda p: p, 1.0), *images]
    for a in range(0, N, chunk):
        n = np.arange(a, min(N, a + chunk))
        p = positions(n / fs)
        for img, g in paths:
            q = img(p)
            for i in range(m):
                d = np.linalg.norm(q - mics[i], axis=1)
                x = n - d / c * fs  # emission position, samples
                k0 = np.floor(x).astype(np.int64)
                fj = (x - k0) * steps
                j = np.minimum(fj.astype(np.int64), steps - 1)
                u = (fj - j)[:, None]
                w = T[j] * (1 - u) + T[j + 1] * u  # taps at offsets x - (k0 + tap)
                idx = np.clip(k0, -half - 1, N)[:, None] + taps
                ok = (k0 >= -half) & (k0 < N + half)
                out[i, n] += np.where(ok, g / d, 0.0) * np.einsum("ij,ij->i", pad[idx], w)
    return out


def speechlike(n: int, fs: float, rng: np.random.Generator, *, pauses: bool = True) -> np.ndarray:
    """A speech-like test signal: voiced harmonics (moving pitch) and noise, with pauses.

    Syllables of 0.1-0.3 s, each voiced (harmonics of a pitch gliding in 90-220 Hz, up to
    6 kHz, with a formant-like spectral tilt) or unvoiced (noise above 2 kHz), separated by
    gaps of 0.02-0.1 s and, every second or so, a 0.3 s pause. Band-limited below 0.4 fs.
    """
    from scipy.signal import butter, sosfilt

    s = np.zeros(n)
    t = 0
    while t < n:
        L = int(rng.uniform(0.1, 0.3) * fs)
        L = min(L, n - t)
        tt = np.arange(L) / fs
        env = np.sin(np.pi * np.arange(L) / max(L, 1)) ** 0.5
        if rng.random() < 0.75:
            f0 = rng.uniform(90, 220) * (1 + 0.15 * tt / max(tt[-1], 1e-9) * rng.choice([-1, 1]))
            ph = 2 * np.pi * np.cumsum(f0) / fs
            fmt = rng.uniform(400, 2500)
            x = np.zeros(L)
            for h in range(1, int(6000 / 220) + 1):
                fh = h * f0
                a = np.where(fh < 6000, 1.0 / (1.0 + ((fh - fmt) / 600) ** 2) + 0.05, 0.0)
                x += a * np.cos(h * ph + rng.uniform(0, 2 * np.pi))
        else:
            sos = butter(4, [2000, min(9000, 0.4 * fs)], btype="band", fs=fs, output="sos")
            x = sosfilt(sos, rng.normal(size=L)) * 3
        s[t : t + L] = x * env
        t += L + int(rng.uniform(0.02, 0.1) * fs)
        if pauses and rng.random() < 0.2:
            t += int(0.3 * fs)
    sos = butter(8, 0.4 * fs, fs=fs, output="sos")
    return sosfilt(sos, s)


def noise_signal(n: int, fs: float, rng: np.random.Generator) -> np.ndarray:
    """White noise band-limited below 0.4 fs."""
    from scipy.signal import butter, sosfilt

    return sosfilt(butter(8, 0.4 * fs, fs=fs, output="sos"), rng.normal(size=n))


@dataclass
class Scene:
    audio: np.ndarray  # (m, N)
    fs: float
    mics: np.ndarray  # (m, 3)
    positions: object  # t -> (k, 3)
    max_delay: float
    active: object  # t -> bool: source sounding at time t

    def truth(self, times: np.ndarray, reference: int = 0) -> np.ndarray:
        """True delays (m, F) relative to ``reference`` at the given times, seconds."""
        p = self.positions(np.asarray(times))
        d = np.linalg.norm(p[None, :, :] - self.mics[:, None, :], axis=2) / C
        return d - d[reference]


def shoebox_images(dims, walls=(0, 1, 2, 3, 4, 5)):
    """First-order image maps of a shoebox room ``[0, dims]`` (walls: -x, +x, -y, +y, -z, +z)."""
    out = []
    for w in walls:
        ax, hi = w // 2, w % 2
        L = dims[ax]

        def f(p, ax=ax, hi=hi, L=L):
            q = p.copy()
            q[:, ax] = 2 * L - q[:, ax] if hi else -q[:, ax]
            return q

        out.append(f)
    return out


def scene(
    *,
    m: int = 8,
    fs: float = 48000,
    duration: float = 4.0,
    signal: str = "speech",
    snr_db: float = 30.0,
    reflection: float = 0.0,
    speed: float = 0.5,
    seed: int = 0,
) -> Scene:
    """A source walking around an array of ``m`` microphones in a 6 x 5 x 3 m room.

    Microphones uniformly in a 0.8 m cube at the room centre; the source on an ellipse of
    semi-axes 1.8 and 1.4 m around it at 1.2-1.8 m height, ``speed`` m/s. ``reflection``
    is the reflection coefficient of the six walls (0: free field).
    """
    rng = np.random.default_rng(seed)
    dims = np.array([6.0, 5.0, 3.0])
    centre = np.array([3.0, 2.5, 1.4])
    mics = centre + rng.uniform(-0.4, 0.4, size=(m, 3))
    perim = 2 * np.pi * np.sqrt((1.8**2 + 1.4**2) / 2)
    w = 2 * np.pi * speed / perim
    ph0 = rng.uniform(0, 2 * np.pi)

    def positions(t):
        t = np.atleast_1d(t)
        a = ph0 + w * t
        return np.stack(
            [centre[0] + 1.8 * np.cos(a), centre[1] + 1.4 * np.sin(a), 1.5 + 0.3 * np.sin(3 * a)],
            axis=1,
        )

    N = int(duration * fs)
    s = speechlike(N, fs, rng) if signal == "speech" else noise_signal(N, fs, rng)
    images = [(f, reflection) for f in shoebox_images(dims)] if reflection > 0 else []
    x = render_moving(s, fs, mics, positions, images=images)
    # diffuse background: independent noise per microphone at snr_db below the mean power
    p = np.mean(x[:, np.abs(x[0]) > 0] ** 2) if np.any(x[0]) else 1.0
    bg = noise_signal(x.size, fs, rng).reshape(x.shape) / np.sqrt(0.8)  # unit variance
    x += np.sqrt(p / 10 ** (snr_db / 10)) * bg
    from scipy.ndimage import maximum_filter1d

    env = maximum_filter1d((np.abs(s) > 1e-3 * np.max(np.abs(s))).astype(float), int(0.02 * fs))

    def active(t):
        k = np.clip((np.asarray(t) * fs).astype(int), 0, N - 1)
        return env[k] > 0

    aperture = np.max(np.linalg.norm(mics[:, None] - mics[None], axis=2))
    return Scene(x, fs, mics, positions, aperture / C * 1.05, active)
