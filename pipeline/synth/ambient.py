"""Ambient scenarios: a carried source sounding continuously (``talker``, ``music``).

A moving source is rendered as **short static segments, cross-faded**: the source signal
is cut into segments of ``segment_s`` seconds (0.1 s by default); segment ``k`` is emitted
from the path's position at its centre time, and neighbouring segments overlap by
``crossfade_s`` (20 ms) under complementary raised-cosine (sin² / cos²) weights, so the
emitted signal sums back to the source signal exactly. Silent segments (the talker's
pauses) are not rendered. Every segment is one :class:`rooms.Emission`, so the room
simulation and the streamed writer are those of the other scenarios.

``truth.json`` carries the path: ``path.times_s`` (segment centres, seconds on the
recording clock), ``path.positions`` (metres), ``path.start_s`` (each segment's first
weighted sample), ``path.emitted`` (False for silent segments), ``path.segment_s``,
``path.crossfade_s`` and ``path.rendering``. The background is diffuse noise at the SNR
(:class:`rooms.DiffuseNoise`) instead of white sensor noise.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from soundgeom.errors import InputError

from . import rooms, signals
from .scenarios import Scene, SceneSource, _rng, cluster_mics, volume_mics

__all__ = ["BUILDERS", "CROSSFADE_S", "ROOMS", "SEGMENT_S", "segments"]

#: Default segment length and cross-fade of a moving source, seconds.
SEGMENT_S = 0.1
CROSSFADE_S = 0.02
#: Default recording length of the ambient scenarios, seconds.
DURATION_S = 20.0
ROOMS = {"talker": (7.0, 6.0, 3.0), "music": (6.0, 6.6, 2.7)}


def segments(
    x: np.ndarray, fs: int, segment_s: float, crossfade_s: float
) -> list[tuple[int, np.ndarray, float]]:
    """Cut ``x`` into cross-faded segments that sum back to ``x``.

    Returns
    -------
    list of (start, piece, centre_s)
        First sample of each weighted piece, the piece, and the segment's centre time
        (seconds), in order.
    """
    n = x.shape[0]
    step = round(segment_s * fs)
    half = round(crossfade_s * fs / 2)
    if step < 1 or half < 0 or 2 * half > step:
        raise InputError(
            f"segment {segment_s} s and cross-fade {crossfade_s} s: need 0 <= cross-fade "
            "<= segment and a segment of at least one sample"
        )
    bounds = [*range(0, n, step), n]
    if len(bounds) > 2 and n - bounds[-2] < step / 2:  # a short tail joins the last segment
        del bounds[-2]
    ramp = np.sin(0.5 * np.pi * (np.arange(2 * half) + 0.5) / (2 * half)) ** 2 if half else None
    out = []
    for k in range(len(bounds) - 1):
        a = 0 if k == 0 else bounds[k] - half
        b = n if k == len(bounds) - 2 else bounds[k + 1] + half
        w = np.ones(b - a)
        if ramp is not None:
            if k > 0:
                w[: 2 * half] = ramp
            if k < len(bounds) - 2:
                w[-2 * half :] = 1.0 - ramp
        out.append((a, x[a:b] * w, 0.5 * (bounds[k] + bounds[k + 1]) / fs))
    return out


def _ambient_scene(name, room, mics, fs, sound, path_of, n, params, segment_s, crossfade_s):
    pieces = segments(sound, fs, segment_s, crossfade_s)
    centres = np.array([c for _, _, c in pieces])
    path = path_of(centres)
    sources, sig, emitted = [], {}, []
    for k, ((start, piece, _), p) in enumerate(zip(pieces, path, strict=True)):
        live = bool(np.any(piece != 0.0))
        emitted.append(live)
        if live:
            key = f"seg{k + 1:04d}"
            sig[key] = piece
            sources.append(SceneSource(key, "speaker", p, start / fs, key))
    if not sources:
        raise InputError(f"{name}: the source is silent")
    truth: dict[str, Any] = {
        "path": {
            "rendering": "static segments, cross-faded (sin^2 / cos^2 weights)",
            "segment_s": segment_s,
            "crossfade_s": crossfade_s,
            "times_s": centres.tolist(),
            "start_s": [a / fs for a, _, _ in pieces],
            "positions": path.tolist(),
            "emitted": emitted,
        }
    }
    params = {**params, "segment_s": segment_s, "crossfade_s": crossfade_s}
    return Scene(name, room, mics, sources, sig, fs, "tdoa", params=params, n_samples=n,
                 background="diffuse", truth=truth)  # fmt: skip


def _check(name: str, n_mics: int, duration: float) -> None:
    if n_mics < 6:
        raise InputError(f"{name}: need at least 6 microphones for 3-D geometry, got {n_mics}")
    if not np.isfinite(duration) or duration <= 0:
        raise InputError(f"{name}: duration must be positive seconds, got {duration}")


def _talker(
    seed: int,
    take: int,
    fs: int,
    room: rooms.RoomSpec,
    n_mics: int = 8,
    duration: float | None = None,
    segment_s: float = SEGMENT_S,
    crossfade_s: float = CROSSFADE_S,
) -> Scene:
    """The ``claps`` microphones; a person walks around them at about 0.4 m/s, talking.

    The mouth stays 1.2-2.0 m (scaled like the cluster) from the cluster's centre and
    0.9-1.9 m high (:func:`signals.orbit_path`); the speech is :func:`signals.speech`.
    """
    duration = DURATION_S if duration is None else float(duration)
    _check("talker", n_mics, duration)
    dims = np.asarray(room.dims)
    mics, grow = cluster_mics(seed, n_mics, dims)
    rng = _rng("talker", seed, 1, take)
    n = round(duration * fs)
    sound = signals.speech(rng, fs, duration)
    centre = mics.mean(axis=0)
    reach = min(
        2.0 * min(grow, 1.3), float(np.min(dims[:2] / 2 - np.abs(centre[:2] - dims[:2] / 2))) - 0.3
    )

    def path_of(t):
        return signals.orbit_path(rng, t, centre, radius=(min(1.2, reach), reach),
                                  height=(0.9, min(1.9, dims[2] - 0.3)))  # fmt: skip

    params = {"take": take, "mics": n_mics, "duration_s": duration}
    return _ambient_scene("talker", room, mics, fs, sound, path_of, n, params, segment_s,
                          crossfade_s)  # fmt: skip


def _music(
    seed: int,
    take: int,
    fs: int,
    room: rooms.RoomSpec,
    n_mics: int = 12,
    duration: float | None = None,
    segment_s: float = SEGMENT_S,
    crossfade_s: float = CROSSFADE_S,
) -> Scene:
    """The ``chirps`` microphones; a loudspeaker playing music is carried through them.

    The path is :func:`signals.moving_path` inside the microphones' volume (inset as for
    ``chirps``), sweeping it about once per 20 s; the sound is :func:`signals.music`.
    """
    duration = DURATION_S if duration is None else float(duration)
    _check("music", n_mics, duration)
    dims = np.asarray(room.dims)
    mics, low, span = volume_mics(seed, n_mics, dims)
    rng = _rng("music", seed, 1, take)
    n = round(duration * fs)
    sound = signals.music(rng, fs, duration)
    lo, hi = low + np.array([0.6, 0.6, 0.5]), low + span - np.array([0.6, 0.6, 0.2])

    def path_of(t):
        return signals.moving_path(rng, len(t), lo, hi, turns=max(1.0, duration / 20.0))

    params = {"take": take, "mics": n_mics, "duration_s": duration}
    return _ambient_scene("music", room, mics, fs, sound, path_of, n, params, segment_s,
                          crossfade_s)  # fmt: skip


BUILDERS = {"talker": _talker, "music": _music}
