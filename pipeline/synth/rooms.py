"""Shoebox room simulation through pyroomacoustics, with exact ground-truth timing.

pyroomacoustics builds every image source's arrival with a windowed-sinc fractional
delay of ``frac_delay_length`` taps centred ``frac_delay_length // 2`` samples late (40
samples by default). :func:`render` computes the room impulse responses with the library
and does the mixing itself, placing each source's signal ``frac_delay_length // 2``
samples early, so a sound emitted at sample ``n0`` from distance ``d`` arrives exactly at
``n0 + d / c * fs`` samples on the recording clock (see :func:`arrival_times`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import fft as sfft
from scipy import signal as sps
from scipy.signal import oaconvolve

from soundgeom._optional import require
from soundgeom.errors import InputError

pra = require("pyroomacoustics", extra="synth", purpose="room simulation (soundgeom synth)")

__all__ = [
    "DiffuseNoise",
    "Emission",
    "RoomSpec",
    "acoustics",
    "add_sensor_noise",
    "arrival_times",
    "fd_offset",
    "render",
    "render_blocks",
]


MAX_IMAGE_ORDER = 100  # beyond this the image-source model takes minutes: use ray tracing


def fd_offset() -> int:
    """The library's global fractional-delay offset, samples (40 by default)."""
    return int(pra.constants.get("frac_delay_length")) // 2


@dataclass(frozen=True)
class RoomSpec:
    """A shoebox room.

    Attributes
    ----------
    dims : tuple of 3 floats
        Length, width, height, metres; the room spans ``[0, dims]``.
    rt60 : float
        Reverberation time, seconds; 0 gives an anechoic room (direct path only).
    max_order : int, optional
        Image-source order; default from Sabine's formula (``pra.inverse_sabine``), or 3
        with ray tracing.
    ray_tracing : bool
        Hybrid simulation: low-order image sources plus ray tracing for the late tail.
    air_absorption : bool
        Frequency-dependent air absorption (octave bands).
    temperature_c : float, optional
        Air temperature, °C; sets the speed of sound (343 m/s when omitted).
    """

    dims: tuple[float, float, float]
    rt60: float = 0.3
    max_order: int | None = None
    ray_tracing: bool = False
    air_absorption: bool = False
    temperature_c: float | None = None

    def __post_init__(self) -> None:
        d = np.asarray(self.dims, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise InputError(f"room dims must be 3 positive lengths in metres, got {self.dims}")
        if not np.isfinite(self.rt60) or self.rt60 < 0:
            raise InputError(f"rt60 must be >= 0 seconds, got {self.rt60}")
        if self.max_order is not None and self.max_order < 0:
            raise InputError(f"max_order must be >= 0, got {self.max_order}")


@dataclass
class Emission:
    """One sound in the room.

    Attributes
    ----------
    position : ndarray, shape (3,)
        Metres, inside the room.
    signal : ndarray, shape (samples,)
        What the source emits.
    start : int
        Emission onset on the recording clock, samples (the signal's first sample).
    gain : float
        Amplitude factor applied to ``signal``.
    directivity : pyroomacoustics directivity, optional
        The source's pattern (omnidirectional when None).
    """

    position: np.ndarray
    signal: np.ndarray = field(repr=False)
    start: int
    gain: float = 1.0
    directivity: Any = field(default=None, repr=False)


def acoustics(dims: tuple[float, float, float], rt60: float, c: float = 343.0) -> tuple[float, int]:
    """Wall energy absorption and image order for ``rt60`` seconds (Sabine's formula inverted).

    Returns ``(1.0, 0)`` (anechoic) for ``rt60 == 0``.

    Raises
    ------
    InputError
        When the room is too large for so short a reverberation time.
    """
    if rt60 == 0:
        return 1.0, 0
    try:
        e_abs, order = pra.inverse_sabine(rt60, list(dims), c=c)
    except ValueError:
        raise InputError(
            f"rt60 = {rt60} s is too short for a {dims[0]} x {dims[1]} x {dims[2]} m room "
            "(walls would absorb more than everything); use a longer rt60 or 0 for anechoic"
        ) from None
    return float(e_abs), int(order)


def arrival_times(
    mics: np.ndarray, positions: np.ndarray, emit_s: np.ndarray, c: float
) -> np.ndarray:
    """Direct-path arrival times, seconds, shape (m, n): ``emit_s[j] + ||r_i - s_j|| / c``."""
    d = np.linalg.norm(np.asarray(mics)[:, None, :] - np.asarray(positions)[None, :, :], axis=2)
    return np.asarray(emit_s, dtype=float)[None, :] + d / c


def _check_inside(name: str, pts: np.ndarray, dims: np.ndarray) -> None:
    bad = np.flatnonzero(np.any((pts <= 0) | (pts >= dims), axis=1))
    if bad.size:
        raise InputError(f"{name} {int(bad[0])} at {pts[bad[0]].tolist()} m is outside the room")


def _simulation(room: RoomSpec, fs: int) -> tuple[float, float, int, dict]:
    """Speed of sound, wall absorption, image order and ShoeBox keywords for ``room``."""
    kw: dict = {}
    if room.temperature_c is not None:
        kw["temperature"] = room.temperature_c
    probe = pra.ShoeBox(list(room.dims), fs=fs, max_order=0, **kw)
    c = float(probe.c)
    absorption, order = acoustics(room.dims, room.rt60, c)
    if room.ray_tracing and room.rt60 > 0:
        order = 3
    if room.max_order is not None:
        order = room.max_order
    elif order > MAX_IMAGE_ORDER:
        raise InputError(
            f"rt60 = {room.rt60} s needs image order {order} in this room (more than "
            f"{MAX_IMAGE_ORDER}, too slow): use ray tracing or set max_order"
        )
    return c, absorption, order, kw


def _emission_response(
    room: RoomSpec,
    mics: np.ndarray,
    e: Emission,
    fs: int,
    order: int,
    absorption: float,
    kw,
    mic_directivity=None,
) -> tuple[np.ndarray, int]:
    """What every microphone hears of one emission, shape (m, samples), and the RIR length."""
    tracing = room.ray_tracing and room.rt60 > 0
    sim = pra.ShoeBox(
        list(room.dims),
        fs=fs,
        materials=pra.Material(absorption),
        max_order=order,
        air_absorption=room.air_absorption,
        ray_tracing=tracing,
        **kw,
    )
    if tracing:
        sim.set_ray_tracing(receiver_radius=0.5, n_rays=2000, energy_thres=1e-5)
    sim.add_source(np.asarray(e.position, dtype=float), directivity=e.directivity)
    sim.add_microphone_array(mics.T, directivity=mic_directivity)
    sim.compute_rir()
    sig = e.gain * np.asarray(e.signal, dtype=float)
    rirs = [np.asarray(sim.rir[i][0], dtype=float) for i in range(mics.shape[0])]
    n = max(len(h) for h in rirs)
    y = np.zeros((mics.shape[0], n + len(sig) - 1))
    for i, h in enumerate(rirs):
        y[i, : len(h) + len(sig) - 1] = oaconvolve(h, sig)
    return y, n


def render_blocks(
    room: RoomSpec,
    mics: np.ndarray,
    emissions: list[Emission],
    fs: int,
    *,
    length: int | None = None,
    seed: int = 0,
    block: int = 1 << 18,
    info: dict | None = None,
    mic_directivity: Any = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Noise-free microphone signals of ``emissions``, block by block in time order.

    Each emission's room impulse responses are computed once, when the first block it
    reaches is built (one simulation per emission, so memory holds only the emissions
    that overlap the current block, never every response at once), convolved with its
    signal and added into the blocks it overlaps, in emission order. The concatenated
    blocks are what :func:`render` returns.

    Parameters
    ----------
    room, mics, emissions, fs, length, seed
        As for :func:`render`; the ray tracer is seeded with ``seed + j`` for emission j.
    block : int
        Samples per block (the last one may be shorter).
    info : dict, optional
        Filled with ``c``, ``absorption``, ``max_order``, ``fd_offset`` at once and
        ``rir_samples`` (the longest response, samples) when the iterator is exhausted.
    mic_directivity : list of pyroomacoustics directivities, optional
        One per microphone (omnidirectional when None).

    Yields
    ------
    start : int
        First sample of the block.
    clean : ndarray, shape (m, samples)
        Float64, arbitrary scale.
    """
    mics = np.asarray(mics, dtype=float).reshape(-1, 3)
    dims = np.asarray(room.dims, dtype=float)
    if not emissions:
        raise InputError("render needs at least one emission")
    if fs <= 0:
        raise InputError(f"fs must be a positive sample rate, got {fs}")
    if block < 1:
        raise InputError(f"block must be >= 1 sample, got {block}")
    _check_inside("microphone", mics, dims)
    _check_inside("source", np.array([e.position for e in emissions], dtype=float), dims)
    c, absorption, order, kw = _simulation(room, fs)
    off = fd_offset()
    info = {} if info is None else info
    info.update({"c": c, "absorption": absorption, "max_order": int(order), "fd_offset": off})
    sim = (order, absorption, kw, mic_directivity)
    return _blocks(room, mics, emissions, fs, length, seed, block, info, sim)


def _blocks(room, mics, emissions, fs, length, seed, block, info, sim):
    off = info["fd_offset"]
    order = sorted(range(len(emissions)), key=lambda j: emissions[j].start)
    last = max(e.start + len(e.signal) for e in emissions)
    live: dict[int, tuple[int, np.ndarray]] = {}  # emission -> (first sample, response)
    rir_len, nxt, a = 0, 0, 0
    total = None if length is None else int(length)
    while total is None or a < total:
        b = a + block if total is None else min(a + block, total)
        while nxt < len(order) and emissions[order[nxt]].start - off < b:
            j = order[nxt]
            if room.ray_tracing and room.rt60 > 0:  # its generators (numpy and C++)
                pra.random.seed(numpy=int(seed) + j, libroom=(int(seed) + j) % 2**63)
            y, n = _emission_response(room, mics, emissions[j], fs, *sim)
            live[j] = (int(emissions[j].start) - off, y)
            rir_len = max(rir_len, n)
            nxt += 1
        if nxt == len(order) and total is None:
            total = last + rir_len - off
            b = min(b, total)
        out = np.zeros((mics.shape[0], b - a))
        for j in sorted(live):
            at, y = live[j]
            lo, hi = max(a, at), min(b, at + y.shape[1])
            if lo < hi:
                out[:, lo - a : hi - a] += y[:, lo - at : hi - at]
            if at + y.shape[1] <= b:
                del live[j]
        yield a, out
        a = b
    info["rir_samples"] = int(rir_len)


def render(
    room: RoomSpec,
    mics: np.ndarray,
    emissions: list[Emission],
    fs: int,
    *,
    length: int | None = None,
    seed: int = 0,
    mic_directivity: Any = None,
) -> tuple[np.ndarray, dict]:
    """Noise-free microphone signals of ``emissions`` in ``room``.

    Parameters
    ----------
    room : RoomSpec
    mics : ndarray, shape (m, 3)
        Microphone positions, metres.
    emissions : list of Emission
    fs : int
        Sample rate, Hz.
    length : int, optional
        Samples in the output; default long enough for every reverberation tail.
    seed : int
        Seeds the library's global random generators (used by its ray tracer; the
        image-source model is deterministic) so that renders repeat exactly.
    mic_directivity : list of pyroomacoustics directivities, optional
        One per microphone (omnidirectional when None); source patterns are
        :attr:`Emission.directivity`.

    Returns
    -------
    clean : ndarray, shape (m, length)
        What each microphone hears (float64, arbitrary scale).
    info : dict
        ``c`` (m/s), ``absorption``, ``max_order``, ``fd_offset`` (samples), ``rir_samples``.

    See Also
    --------
    render_blocks : the same, block by block, for recordings too long to hold.
    """
    info: dict = {}
    blocks = render_blocks(
        room, mics, emissions, fs, length=length, seed=seed, info=info,
        mic_directivity=mic_directivity,
    )  # fmt: skip
    parts = [x for _, x in blocks]
    return np.concatenate(parts, axis=1), info


def add_sensor_noise(
    clean: np.ndarray,
    rng: np.random.Generator,
    *,
    snr_db: float | None,
    active: np.ndarray | None = None,
    level_dbfs: float = -6.0,
) -> tuple[np.ndarray, dict]:
    """Scale to a peak level, add white sensor noise at ``snr_db``, clip to [-1, 1].

    Parameters
    ----------
    clean : ndarray, shape (m, samples)
    rng : numpy.random.Generator
    snr_db : float or None
        Signal-to-noise ratio in dB: mean power of the clean signal over the ``active``
        samples (all samples when omitted) over the noise power, the same noise level on
        every channel. None or ``inf`` adds no noise.
    active : ndarray of bool, shape (m, samples), optional
        Where sound is arriving (the direct sound of each emission).
    level_dbfs : float
        Peak of the clean signal over all channels, dB relative to full scale; above 0 the
        recording clips.

    Returns
    -------
    audio : ndarray, shape (m, samples)
        In [-1, 1].
    info : dict
        ``gain``, ``noise_rms``, ``clipped_fraction``.
    """
    peak = float(np.max(np.abs(clean)))
    if peak == 0:
        raise InputError("the clean signal is silent")
    gain = 10 ** (level_dbfs / 20) / peak
    x = clean * gain
    noise_rms = 0.0
    if snr_db is not None and np.isfinite(snr_db):
        p = float(np.mean(x[active] ** 2)) if active is not None and active.any() else None
        p = float(np.mean(x**2)) if p is None else p
        noise_rms = float(np.sqrt(p / 10 ** (snr_db / 10)))
        x = x + rng.normal(0.0, noise_rms, size=x.shape)
    clipped = float(np.mean(np.abs(x) > 1.0))
    return np.clip(x, -1.0, 1.0), {
        "gain": gain,
        "noise_rms": noise_rms,
        "clipped_fraction": clipped,
    }


class DiffuseNoise:
    """Diffuse background noise at the microphones: plane waves from every direction.

    ``directions`` independent noise signals arrive as plane waves from directions drawn
    uniformly on the sphere (a spherically isotropic field: the coherence between two
    microphones approaches ``sinc(2 pi f d / c)`` as directions are added), each delayed
    to every microphone by its position along the direction (fractional delays applied
    in the frequency domain over padded blocks). Each signal is white noise through a
    first-order low-pass at ``corner_hz`` plus a white floor 20 dB down (room noise
    weighted to low frequencies). The sum has unit power per microphone (in expectation).

    Blocks are produced in time order (:meth:`blocks`); the same generator state gives
    the same noise whatever the consumer, so streamed and in-memory renders agree.

    Parameters
    ----------
    mics : ndarray, shape (m, 3)
        Metres.
    fs : int
        Hz.
    c : float
        Speed of sound, m/s.
    rng : numpy.random.Generator
    directions : int
        Number of plane waves.
    corner_hz : float
        Corner of the low-pass, Hz.
    """

    TAPS = 64  # fractional-delay margin beyond the largest delay, samples
    FRAME = 8192  # new samples per transform

    def __init__(
        self,
        mics: np.ndarray,
        fs: int,
        c: float,
        rng: np.random.Generator,
        *,
        directions: int = 24,
        corner_hz: float = 800.0,
    ) -> None:
        mics = np.asarray(mics, dtype=float).reshape(-1, 3)
        if directions < 1:
            raise InputError(f"directions must be >= 1, got {directions}")
        self.fs, self.rng, self.directions = int(fs), rng, int(directions)
        u = rng.standard_normal((directions, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        self.tau = -((mics - mics.mean(axis=0)) @ u.T) / c * fs  # (m, D) samples
        self.pad = int(np.ceil(np.max(np.abs(self.tau)))) + self.TAPS
        b, a = sps.butter(1, min(corner_hz, 0.45 * fs), fs=fs)
        self._b, self._a = b + 0.1 * a, a  # low-pass plus a white floor 20 dB down
        h = sps.lfilter(self._b, self._a, np.r_[1.0, np.zeros(8 * fs // max(int(corner_hz), 1))])
        self._scale = 1.0 / np.sqrt(float(np.sum(h * h)) * directions)
        self._zi = np.zeros((directions, max(len(self._a), len(self._b)) - 1))
        self._tail = self._draw(2 * self.pad)
        self._delay: np.ndarray | None = None
        self._nfft = 0

    def _draw(self, k: int) -> np.ndarray:
        w = self.rng.standard_normal((k, self.directions))  # time-major: any chunking
        y, self._zi = sps.lfilter(self._b, self._a, w, axis=0, zi=self._zi.T)
        self._zi = self._zi.T
        return y.T * self._scale

    def next(self, k: int) -> np.ndarray:
        """The next ``k`` samples of every microphone, shape (m, k)."""
        return np.concatenate(
            [self._frame(min(self.FRAME, k - a)) for a in range(0, k, self.FRAME)], axis=1
        ) if k > 0 else np.zeros((self.tau.shape[0], 0))  # fmt: skip

    def _frame(self, k: int) -> np.ndarray:
        p = self.pad
        win = np.concatenate([self._tail, self._draw(k)], axis=1)  # samples [-p, k + p)
        self._tail = win[:, -2 * p :]
        if self._delay is None:  # the plane waves' delays, (bins, m, D), once
            self._nfft = sfft.next_fast_len(self.FRAME + 2 * p, real=True)
            w = 2 * np.pi * np.arange(self._nfft // 2 + 1) / self._nfft
            self._delay = np.exp(-1j * w[:, None, None] * self.tau[None, :, :])
        spec = sfft.rfft(win, self._nfft, axis=1)  # (D, bins)
        out = np.matmul(self._delay, spec.T[:, :, None])[:, :, 0]  # (bins, m)
        return sfft.irfft(out.T, self._nfft, axis=1)[:, p : p + k]

    def blocks(self, n: int, block: int) -> Iterator[np.ndarray]:
        """``n`` samples in blocks of ``block`` (the last may be shorter), shape (m, <= block)."""
        for a in range(0, n, block):
            yield self.next(min(block, n - a))
