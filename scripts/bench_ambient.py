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

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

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
    table: float = 0.0,
    speed: float = 0.5,
    seed: int = 0,
) -> Scene:
    """A source walking around an array of ``m`` microphones in a 6 x 5 x 3 m room.

    Microphones uniformly in a 0.8 m cube at the room centre; the source on an ellipse of
    semi-axes 1.8 and 1.4 m around it at 1.2-1.8 m height, ``speed`` m/s. ``reflection``
    is the reflection coefficient of the six walls (0: free field); ``table`` that of a
    table top 0.1 m below the lowest microphone (a strong early reflection that reaches
    every microphone within the array's delay range).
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
    if table > 0:
        zt = mics[:, 2].min() - 0.1

        def mirror(p, zt=zt):
            q = p.copy()
            q[:, 2] = 2 * zt - q[:, 2]
            return q

        images.append((mirror, table))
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


# -- accuracy ---------------------------------------------------------------------------
def _share_rows(sc: Scene, fr, active: np.ndarray) -> list[list[object]]:
    """One row per method: frames with sound, share all within 0.25 samples, ..."""
    from soundgeom import detectors as D

    fs = sc.fs
    m = sc.mics.shape[0]
    truth = sc.truth(fr.times) * fs  # (m, F) relative to channel 0
    ref = np.flatnonzero(fr.pairs[:, 0] == 0)[: m - 1]  # pairs (0, b), b = 1..m-1
    plain = np.full((m, fr.n_frames), np.nan)
    plain[0] = 0.0
    plain[fr.pairs[ref, 1]] = fr.delays[:, ref, 0].T * fs
    methods = [("plain GCC-PHAT (strongest peak per reference pair)", plain)]
    for label, kw in (
        ("per-frame consistency (`track=False`)", {"track": False}),
        ("tracked (`smooth=False`)", {"smooth": False}),
        ("tracked + smoothed (default)", {}),
    ):
        res = D.ambient_tdoa(fr, **kw)
        methods.append((label, res.delays * fs))
    rows = []
    for label, u in methods:
        e = (u - truth)[1:, active]
        rep = np.isfinite(e)
        good = np.all(np.where(rep, np.abs(e), np.inf) < 0.25, axis=0)
        rows.append(
            [
                label,
                f"{good.mean():.1%}",
                f"{rep.mean():.1%}",
                f"{np.mean(np.abs(e[rep]) < 0.25):.1%}",
                f"{np.mean(np.abs(e[rep]) > 2):.1%}",
                f"{np.sqrt(np.mean(e[rep] ** 2)):.3f}",
            ]
        )
    return rows


def bench_accuracy(duration: float, seed: int = 4):
    from soundgeom import detectors as D

    cases = [
        ("noise, free field, 20 dB", {"signal": "noise", "snr_db": 20.0}),
        ("speech-like, free field, 20 dB", {"signal": "speech", "snr_db": 20.0}),
        (
            "speech-like, walls 0.8 + table 0.5, 20 dB",
            {"signal": "speech", "snr_db": 20.0, "reflection": 0.8, "table": 0.5},
        ),
    ]
    out = []
    for name, kw in cases:
        t0 = time.perf_counter()
        sc = scene(m=8, fs=48000, duration=duration, seed=seed, **kw)
        t1 = time.perf_counter()
        fr = D.tdoa_frames(sc.audio, sc.fs, max_delay=sc.max_delay, peaks=3)
        active = sc.active(fr.times)
        rows = _share_rows(sc, fr, active)
        print(f"  {name}: rendered in {t1 - t0:.0f} s, {active.sum()} frames with sound")
        out += [[name, *r] for r in rows]
    return out


# -- speed ------------------------------------------------------------------------------
def _noise_blocks(m: int, fs: float, seconds: float, block: int, seed: int = 0):
    """Noise reaching channel i ``3 i`` samples late, block by block (float32)."""
    rng = np.random.default_rng(seed)
    lag = 3 * np.arange(m)
    tail = np.zeros(lag.max())
    for _ in range(int(seconds * fs) // block):
        s = np.concatenate((tail, rng.standard_normal(block)))
        tail = s[-lag.max() :]
        yield np.stack([s[lag.max() - k : lag.max() - k + block] for k in lag]).astype(np.float32)


def bench_speed(seconds: float):
    from _bench import best_time

    def _cpu(fn, repeat: int) -> float:
        return best_time(fn, repeat=repeat, clock=time.process_time)

    from soundgeom import detectors as D

    fs, m, md = 48000.0, 8, 0.003
    x = np.concatenate(list(_noise_blocks(m, fs, seconds, 48000)), axis=1)
    fr = None

    def run():
        nonlocal fr
        fr = D.tdoa_frames(x, fs, max_delay=md)

    cpu = _cpu(run, 3)
    cpu50 = _cpu(lambda: D.tdoa_frames(x, fs, max_delay=md, hop_s=0.05), 3)
    # baseline: the plain per-frame, per-pair loop of gcc_phat (first 40 frames)
    L, H = round(fr.frame_s * fs), round(fr.hop_s * fs)
    taper = np.hanning(L + 2)[1:-1]
    nb = 40

    def loop():
        for f in range(nb):
            w = x[:, f * H : f * H + L].astype(np.float64) * taper
            for a, b in fr.pairs:
                D.gcc_phat(w[a], w[b], fs, max_delay=md)

    cpu_loop = _cpu(loop, 2) / nb * fr.n_frames
    t_amb = _cpu(lambda: D.ambient_tdoa(fr), 1)
    return [
        [
            "`tdoa_frames` (3 peaks, band-limited)",
            f"{cpu:.2f}",
            f"{seconds / cpu:.0f}x",
            f"{cpu_loop / cpu:.1f}x",
        ],
        [
            "`tdoa_frames(hop_s=0.05)` (frames 40 ms every 50 ms)",
            f"{cpu50:.2f}",
            f"{seconds / cpu50:.0f}x",
            "",
        ],
        [
            "plain loop of `gcc_phat` (1 peak)",
            f"{cpu_loop:.2f}",
            f"{seconds / cpu_loop:.0f}x",
            "1x",
        ],
        ["`ambient_tdoa` on those frames (tracks)", f"{t_amb:.2f}", f"{seconds / t_amb:.0f}x", ""],
    ], fr


def _vm(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def memory_child(seconds: float) -> None:
    """Feed ``seconds`` of 8-channel 48 kHz noise block by block; print memory and time."""
    from soundgeom import detectors as D

    rss0 = _vm("VmHWM")
    gen = 0.0  # CPU time spent making the blocks (not the detector's)

    def blocks():
        nonlocal gen
        it = _noise_blocks(8, 48000.0, seconds, 65536)
        while True:
            t = time.process_time()
            b = next(it, None)
            gen += time.process_time() - t
            if b is None:
                return
            yield b

    t0 = time.process_time()
    fr = D.tdoa_frames(blocks(), 48000.0, max_delay=0.003)
    t1 = time.process_time()
    res = D.ambient_tdoa(fr, n_frames=200)
    t2 = time.process_time()
    err = np.nanmax(np.abs(res.Z * 48000 - 3 * np.arange(8)[:, None]))
    print(rss0, _vm("VmHWM"), fr.n_frames, t1 - t0 - gen, t2 - t1, res.n, err)


def bench_memory(seconds: float):
    out = subprocess.run(
        [sys.executable, __file__, "--memory-child", str(seconds)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    rss0, rss1, nfr, t_fr, t_amb, _n, err = map(float, out)
    return [
        [
            f"{seconds / 60:g} min, blocks of 65536",
            f"{rss0:.0f}",
            f"{rss1:.0f}",
            f"{int(nfr)}",
            f"{t_fr:.1f} ({seconds / t_fr:.0f}x)",
            f"{t_amb:.1f}",
            f"{err:.3f}",
        ]
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short scenes, 1 minute of memory")
    ap.add_argument("--memory-child", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        memory_child(args.memory_child)
        return
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _bench import machine, table, write_section

    duration = 4.0 if args.quick else 12.0
    print(f"accuracy: 8 microphones, 48 kHz, {duration:g} s scenes ...")
    acc = bench_accuracy(duration)
    t_acc = table(
        [
            "scene",
            "method",
            "frames all within 0.25 smp",
            "entries reported",
            "reported within 0.25 smp",
            "reported > 2 smp",
            "RMS (smp)",
        ],
        acc,
    )
    print(t_acc)
    secs = 20.0 if args.quick else 60.0
    print(f"speed: {secs:g} s of 8 channels at 48 kHz ...")
    sp, fr = bench_speed(secs)
    t_sp = table(["", "CPU s", "x real time", "vs loop"], sp)
    print(t_sp)
    mem_s = 60.0 if args.quick else 600.0
    print(f"memory: {mem_s:g} s streamed ...")
    mem = bench_memory(mem_s)
    t_mem = table(
        [
            "input",
            "RSS after imports (MB)",
            "peak RSS (MB)",
            "frames",
            "tdoa_frames CPU s (x RT)",
            "ambient_tdoa CPU s",
            "max error (smp)",
        ],
        mem,
    )
    print(t_mem)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    body = f"""## Ambient sound: windowed TDOA and delay tracks (`scripts/bench_ambient.py`)

{machine()}{", quick" if args.quick else ""}. A speech-like or noise source walking at
0.5 m/s on an ellipse (1.8 x 1.4 m) around 8 microphones in a 0.8 m cube, rendered
exactly (continuous motion, Kaiser-windowed sinc; reflections as image sources), 48 kHz,
frames of {fr.frame_s * 1e3:g} ms every {fr.hop_s * 1e3:g} ms, 3 peaks. Delays against
channel 0 per frame with sound, compared with the geometric truth at the frame centre;
"frames all within" counts a frame only when all 7 delays are reported and within
0.25 samples. *Plain GCC-PHAT* is the baseline: the strongest peak of each pair (0, b).

{t_acc}

Speed: {secs:g} s of 8-channel noise, CPU time of one process (one thread), best of 3;
the loop baseline is `gcc_phat` (float64, exact band-limited refinement) per pair and
frame, timed on 40 frames. Load average at the end of the run: {load} on
{os.cpu_count()} cores (other jobs share the cores, which inflates CPU times too).
Target: >= 100x real time.

{t_sp}

Memory: 10 minutes of 8 channels streamed through `tdoa_frames` as blocks (fresh child
process, `VmHWM`), then `ambient_tdoa(n_frames=200)`. Target: <= 500 MB.

{t_mem}
"""
    write_section("ambient", body)
    print("wrote docs/benchmarks.md (ambient)")


if __name__ == "__main__":
    main()
