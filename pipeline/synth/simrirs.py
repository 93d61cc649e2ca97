"""Simulated impulse responses in the measured-responses format: proxies of real arrays.

A measured-response recording (:mod:`pipeline.synth.measured`) is what a real array in a
real room gives: one impulse response per loudspeaker and microphone, convolved with a known
signal. :func:`simulate_rirs` makes such a file from a shoebox room instead
(pyroomacoustics, :mod:`pipeline.synth.rooms`) with the real transducers of
:mod:`pipeline.synth.transducers` inside the responses — directivities, the band-limited
loudspeaker, its acoustic centre off the reference point, the sound card's latency as a
delay of every response — so that ``synth measured --rirs`` and ``process`` run on it
exactly as on a measured file, with the truth known.

:func:`linear_office` is the layout of issue 14's held-out case: microphones on a line at
a fixed pitch, loudspeakers in one horizontal plane (the plane of the line, or another
height) in an office.

>>> from soundgeom.pipeline.synth.simrirs import linear_office     # doctest: +SKIP
>>> mics, spk, room = linear_office(12, 5, seed=0)                # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soundgeom.errors import InputError

from . import rooms
from . import transducers as tx
from .measured import MeasuredRirs

__all__ = ["OFFICE", "linear_office", "save_rirs", "simulate_rirs"]

#: An office: 5.5 x 4.2 x 2.8 m.
OFFICE = (5.5, 4.2, 2.8)


def linear_office(
    n_mics: int = 32,
    n_speakers: int = 9,
    *,
    pitch: float = 0.03,
    height: float = 1.0,
    speaker_height: float | None = None,
    distance: tuple[float, float] = (1.0, 2.6),
    seed: int = 0,
    dims: tuple[float, float, float] = OFFICE,
) -> tuple[np.ndarray, np.ndarray]:
    """Microphones on a line and loudspeakers in one horizontal plane around it.

    Parameters
    ----------
    n_mics, n_speakers : int
        Counts (>= 3 and >= 2).
    pitch : float
        Microphone spacing along the line (the x axis), metres.
    height : float
        Height of the line, metres.
    speaker_height : float, optional
        Height of the loudspeakers' plane, metres (default ``height``: the plane of the
        line, a 2-D scene).
    distance : (float, float)
        Loudspeaker distances from the array centre, metres (drawn uniformly); their
        directions spread over the full circle with seeded jitter.
    seed : int
    dims : tuple of 3 floats
        The room, metres; the array is centred in it.

    Returns
    -------
    mics : ndarray, shape (n_mics, 3)
    speakers : ndarray, shape (n_speakers, 3)
        Metres, room frame.
    """
    if n_mics < 3 or n_speakers < 2:
        raise InputError(f"need >= 3 microphones and >= 2 speakers, got {n_mics}, {n_speakers}")
    if not (np.isfinite(pitch) and pitch > 0):
        raise InputError(f"pitch must be a positive number of metres, got {pitch}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6C696E]))
    d = np.asarray(dims, dtype=float)
    zs = height if speaker_height is None else float(speaker_height)
    centre = np.array([d[0] / 2, d[1] / 2, height])
    mics = centre + np.outer(np.arange(n_mics) - (n_mics - 1) / 2, [pitch, 0.0, 0.0])
    ang = np.linspace(0, 2 * np.pi, n_speakers, endpoint=False)
    ang = ang + rng.uniform(-0.3, 0.3, n_speakers) * (2 * np.pi / n_speakers)
    r = rng.uniform(*distance, n_speakers)
    spk = np.column_stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang)])
    spk = np.clip(spk, 0.3, d[:2] - 0.3)
    spk = np.column_stack([spk, np.full(n_speakers, zs)])
    for name, p in (("microphone", mics), ("speaker", spk)):
        if ((p <= 0) | (p >= d)).any():
            raise InputError(f"a {name} is outside the {dims} m room")
    return mics, spk


def simulate_rirs(
    mics: np.ndarray,
    speakers: np.ndarray,
    *,
    dims: tuple[float, float, float] = OFFICE,
    rt60: float = 0.6,
    fs: int = 48000,
    transducers: str | tx.Transducers | None = "real",
    length_s: float | None = None,
    max_order: int | None = None,
    seed: int = 0,
) -> MeasuredRirs:
    """Impulse responses of a shoebox room in the format of a measured file.

    Parameters
    ----------
    mics : ndarray, shape (m, 3)
    speakers : ndarray, shape (n, 3)
        Reference points, metres, inside the room.
    dims, rt60 : tuple, float
        The room (metres) and its reverberation time (seconds).
    fs : int
        Hz.
    transducers : {"ideal", "real"} or Transducers
        What the responses include: loudspeaker j's response is its band-limited
        impulse response radiated from its acoustic centre with its directivity, picked
        up by directional microphones, delayed by the sound card's latency (sample 0 is
        the nominal emission, as in a measured file).
    length_s : float, optional
        Responses cut to this length, seconds (default ``rt60`` plus the longest direct
        path).
    max_order : int, optional
        Image-source order (default: from ``rt60``, Sabine); a lower order keeps the
        early reflections and shortens the simulation (tests).
    seed : int
        Seeds the ray tracer (unused by the image-source model).

    Returns
    -------
    MeasuredRirs
        ``rirs`` (m, n, samples), ``mics`` and ``sources`` the reference points (not the
        acoustic centres), ``direct_s`` NaN (not annotated); ``source`` says how it was
        made.
    """
    mics = np.asarray(mics, dtype=float).reshape(-1, 3)
    speakers = np.asarray(speakers, dtype=float).reshape(-1, 3)
    t = tx.named(transducers)
    room = rooms.RoomSpec(tuple(float(v) for v in dims), rt60=float(rt60), max_order=max_order)
    centres, sdirs, mdir, lat = tx.apply(t, speakers, mics, fs)
    off = rooms.fd_offset()
    impulse = tx.filtered(t, np.array([1.0]), fs)
    far = float(np.linalg.norm(mics[:, None] - centres[None], axis=2).max())
    L = round(((rt60 + far / 343.0) if length_s is None else length_s) * fs)
    m, n = len(mics), len(speakers)
    h = np.zeros((m, n, L))
    for j in range(n):
        e = rooms.Emission(centres[j], impulse, off + lat, 1.0, sdirs[j])
        y, _ = rooms.render(
            room, mics, [e], fs, length=off + L, seed=seed + j, mic_directivity=mdir
        )
        h[:, j] = y[:, off:]
    info = {"transducers": t.to_dict(), "rt60": rt60, "dims": list(dims), "latency_samples": lat}
    return MeasuredRirs(
        rirs=h,
        fs=int(fs),
        mics=mics,
        sources=speakers,
        speed_of_sound=343.0,
        direct_s=np.full((m, n), np.nan),
        mic_names=[f"mic{i + 1}" for i in range(m)],
        source_names=[f"spk{j + 1}" for j in range(n)],
        source=f"simulated shoebox {info}",
    )


def save_rirs(r: MeasuredRirs, path: str | Path) -> Path:
    """Write ``r`` as a responses file (``.npz``, :func:`pipeline.synth.measured.load_rirs`)."""
    path = Path(path)
    np.savez_compressed(
        path, rirs=r.rirs, fs=r.fs, mics=r.mics, sources=r.sources,
        speed_of_sound=r.speed_of_sound, direct_s=r.direct_s,
        mic_names=np.array(r.mic_names), source_names=np.array(r.source_names),
    )  # fmt: skip
    return path
