"""Seeded synthetic scenarios (``table``, ``claps``, ``chirps``) and their recording folders.

A scenario is built in two steps: :func:`build_scene` draws the geometry and the sounds
(no audio yet), :func:`synthesize` renders the room and the sensor and returns everything
a recording folder holds; :func:`make_scenario` writes that folder. Every random draw comes
from ``numpy.random.SeedSequence([seed, scenario code, stream, take])`` so a scenario is
reproducible bit for bit, and the ``claps`` takes share their microphones.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom._resources import fixture
from soundgeom.errors import InputError

from .. import recording as rec
from . import rooms, signals
from .catalog import DEFAULTS, LAYOUTS, SCENARIOS

__all__ = [
    "DEFAULTS",
    "SCENARIOS",
    "Scene",
    "SceneSource",
    "Synthesis",
    "build_scene",
    "make_scenario",
    "make_takes",
    "synthesize",
]


@dataclass
class SceneSource:
    """One emitted sound: ``signal`` is a key of :attr:`Scene.signals`; ``emit_s`` seconds."""

    name: str
    kind: str
    position: np.ndarray
    emit_s: float
    signal: str
    gain: float = 1.0


@dataclass
class Scene:
    """A scenario's geometry and sounds (metres, seconds), before rendering."""

    name: str
    room: rooms.RoomSpec
    mics: np.ndarray
    sources: list[SceneSource]
    signals: dict[str, np.ndarray] = field(repr=False)
    fs: int
    mode: str
    receiver_dim: int | None = None
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def mic_names(self) -> list[str]:
        return [f"mic{i + 1}" for i in range(len(self.mics))]


@dataclass
class Synthesis:
    """A rendered scenario: the audio plus the folder's session, reference and truth."""

    audio: np.ndarray
    fs: int
    session: rec.Session
    reference: rec.Reference
    truth: dict[str, Any]
    signal_files: dict[str, np.ndarray]


def _rng(name: str, seed: int, stream: int, take: int = 0) -> np.random.Generator:
    code = zlib.crc32(name.encode())
    return np.random.default_rng(np.random.SeedSequence([int(seed), code, stream, int(take)]))


def _on_grid(t: float, fs: int) -> float:
    """Round an emission time to the sample grid (so truth is exact in samples)."""
    return round(t * fs) / fs


def _spread(rng, n, low, high, ok, tries=20000) -> np.ndarray:
    """Draw ``n`` points uniformly in the box one by one, keeping those ``ok`` accepts."""
    pts: list[np.ndarray] = []
    for _ in range(tries):
        p = rng.uniform(low, high)
        if ok(np.array(pts).reshape(-1, 3), p):
            pts.append(p)
            if len(pts) == n:
                return np.array(pts)
    raise RuntimeError("could not place the points (constraints too tight)")  # pragma: no cover


TABLE_FIXTURES = fixture("table-experiment")


def table_experiment_layout(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Microphones and speakers of the real table experiment, in metres, table frame.

    Reads ``fixtures/table-experiment/{name}.npz`` (the computer-vision reference, known
    only up to scale, and the measured distances ``D``, shape (7, 4)), scales the
    reference to metres by least squares against ``D``, and rotates it so the
    microphones' best-fit plane is ``z = 0`` with the speakers above it; the microphones
    are projected onto the plane (so they are exactly planar).

    Returns
    -------
    mics : ndarray, shape (7, 3)
    speakers : ndarray, shape (4, 3)
        Metres, centred on the microphones' centroid.
    """
    f = TABLE_FIXTURES / f"{name}.npz"
    if not f.is_file():
        raise rec.RecordingError(f"table layout {name!r} needs {f}, which is missing")
    with np.load(f) as data:
        D, ref = np.asarray(data["D"], float), np.asarray(data["reference"], float)
    m, s = ref[:7], ref[7:]
    dr = np.linalg.norm(m[:, None] - s[None], axis=2)
    scale = float(np.sum(dr * D) / np.sum(dr * dr))
    m, s = scale * m, scale * s
    centre = m.mean(axis=0)
    basis = np.linalg.svd(m - centre)[2]
    m, s = (m - centre) @ basis.T, (s - centre) @ basis.T
    if np.mean(s[:, 2]) < 0:  # speakers above the table
        m, s = m * [1, -1, -1], s * [1, -1, -1]
    m[:, 2] = 0.0
    return m, s


def _table(seed: int, take: int, fs: int, room: rooms.RoomSpec, layout: str = "random") -> Scene:
    rng = _rng("table", seed, 0)
    dims = np.asarray(room.dims)
    centre = np.array([dims[0] / 2, dims[1] / 2, 0.75])
    if layout != "random":
        m, s = table_experiment_layout(layout)
        return _table_scene(room, centre + m, list(centre + s), fs, layout)
    half = np.array([0.8, 0.45, 0.0])
    low, high = centre - half, centre + half

    def far(pts, p):
        return pts.size == 0 or np.min(np.linalg.norm(pts - p, axis=1)) > 0.2

    mics = _spread(rng, 7, low, high, far)
    mics[:, 2] = centre[2]
    speakers = []
    for k in range(4):
        ang = np.pi / 4 + k * np.pi / 2 + rng.uniform(-0.35, 0.35)
        r = rng.uniform(1.6, 2.2)
        p = centre + np.array([r * np.cos(ang), r * np.sin(ang), 0.0])
        p[2] = rng.uniform(1.0, 2.2)
        speakers.append(np.clip(p, 0.4, dims - 0.4))
    return _table_scene(room, mics, speakers, fs, layout)


def _table_scene(room, mics, speakers, fs, layout) -> Scene:
    sweep = signals.sweep(fs, 1.0, 100.0)
    sources = [
        SceneSource(f"spk{k + 1}", "speaker", p, _on_grid(0.3 + 1.6 * k, fs), "sweep")
        for k, p in enumerate(speakers)
    ]
    return Scene(
        "table",
        room,
        mics,
        sources,
        {"sweep": sweep},
        fs,
        "toa",
        receiver_dim=2,
        params={"layout": layout},
    )


def _claps(seed: int, take: int, fs: int, room: rooms.RoomSpec, n_claps: int = 30) -> Scene:
    dims = np.asarray(room.dims)
    centre = np.array([dims[0] / 2, dims[1] / 2, 1.3])
    rng = _rng("claps", seed, 0)  # microphones: shared by every take

    def spaced(pts, p):
        if pts.size == 0:
            return True
        d = np.linalg.norm(pts - p, axis=1)
        return bool(np.all((d >= 0.3) & (d <= 1.5)))

    while True:
        half = np.array([0.7, 0.7, 0.45])
        mics = _spread(rng, 8, centre - half, centre + half, spaced)
        if np.linalg.svd(mics - mics.mean(0), compute_uv=False)[-1] > 0.25:  # non-planar
            break
    rng = _rng("claps", seed, 1, take)
    mid = mics.mean(0)
    claps, times = [], []
    t = 0.5
    while len(claps) < n_claps:
        v = rng.standard_normal(3)
        v[2] *= 0.4
        p = mid + rng.uniform(1.0, 2.0) * v / np.linalg.norm(v)
        if np.all(p > 0.3) and np.all(p < dims - 0.3) and 0.5 < p[2] < 2.3:
            claps.append(p)
            times.append(_on_grid(t + rng.uniform(-0.08, 0.08), fs))
            t += 19.0 / n_claps
    sig = {f"clap{j + 1:02d}": signals.clap(rng, fs) for j in range(n_claps)}
    sources = [
        SceneSource(f"clap{j + 1:02d}", "clap", p, t, f"clap{j + 1:02d}", rng.uniform(0.5, 1.0))
        for j, (p, t) in enumerate(zip(claps, times, strict=True))
    ]
    return Scene("claps", room, mics, sources, sig, fs, "tdoa", params={"take": take})


def _chirps(seed: int, take: int, fs: int, room: rooms.RoomSpec, n_chirps: int = 40) -> Scene:
    dims = np.asarray(room.dims)
    rng = _rng("chirps", seed, 0)
    low = np.array([(dims[0] - 4.0) / 2, (dims[1] - 4.6) / 2, 0.4])
    span = np.array([4.0, 4.6, 1.5])
    # four microphones low in the corners of the 4 x 4.6 m footprint, four high ones 0.5 m
    # in from the corners, four at mid height on the edge midpoints; all jittered
    u = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    inward = (0.5 - u) * 2 * 0.35  # 0.5 m diagonally towards the centre
    low_ring = np.column_stack([u, np.zeros(4)]) * span
    high_ring = np.column_stack([u * span[:2] + inward, np.full(4, span[2])])
    mids = np.column_stack([(u + np.roll(u, -1, axis=0)) / 2, np.full(4, 0.5)]) * span
    mics = low + np.vstack([low_ring, high_ring, mids])
    mics += rng.uniform(-0.1, 0.1, size=mics.shape) * np.array([1.0, 1.0, 0.5])
    mics = np.clip(mics, 0.2, dims - 0.2)
    rng = _rng("chirps", seed, 1, take)
    inset_lo, inset_hi = np.array([0.6, 0.6, 0.5]), np.array([0.6, 0.6, 0.2])
    path = signals.moving_path(rng, n_chirps, low + inset_lo, low + span - inset_hi)
    times = [_on_grid(0.3 + 0.25 * j + rng.uniform(0, 0.02), fs) for j in range(n_chirps)]
    sources = [
        SceneSource(f"chirp{j + 1:02d}", "speaker", p, t, "chirp")
        for j, (p, t) in enumerate(zip(path, times, strict=True))
    ]
    sig = {"chirp": signals.chirp(fs, 0.05, 2000.0, 10000.0)}
    return Scene("chirps", room, mics, sources, sig, fs, "tdoa", params={"take": take})


ROOMS = {"table": (6.0, 5.0, 2.8), "claps": (7.0, 6.0, 3.0), "chirps": (6.0, 6.6, 2.7)}
BUILDERS = {"table": _table, "claps": _claps, "chirps": _chirps}


def build_scene(
    name: str,
    *,
    seed: int = 0,
    take: int = 0,
    fs: int | None = None,
    rt60: float | None = None,
    max_order: int | None = None,
    ray_tracing: bool = False,
    air_absorption: bool = False,
    layout: str = "random",
) -> Scene:
    """Draw a scenario's geometry and sounds.

    Parameters
    ----------
    name : {"table", "claps", "chirps"}
    seed : int
        Geometry and sound seed.
    take : int
        For repeated recordings with the same microphones (``claps``, ``chirps``): the
        microphones depend on ``seed`` only, the sources on ``seed`` and ``take``.
    fs : int, optional
        Sample rate, Hz (48000).
    rt60 : float, optional
        Reverberation time, seconds (0.3); 0 is anechoic.
    max_order, ray_tracing, air_absorption
        Room simulation options, see :class:`rooms.RoomSpec`.
    layout : {"random", "experiment1", "experiment2"}
        ``table`` only: a seeded random layout, or the geometry of the real table
        experiment (see :func:`table_experiment_layout`).
    """
    if name not in BUILDERS:
        raise InputError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
    fs = int(DEFAULTS["fs"] if fs is None else fs)
    if fs < 8000 or fs > 384000:
        raise InputError(f"fs must lie in [8000, 384000] Hz, got {fs}")
    if take < 0:
        raise InputError(f"take must be >= 0, got {take}")
    room = rooms.RoomSpec(
        ROOMS[name],
        rt60=float(DEFAULTS["rt60"] if rt60 is None else rt60),
        max_order=max_order,
        ray_tracing=ray_tracing,
        air_absorption=air_absorption,
    )
    if layout not in LAYOUTS:
        raise InputError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if layout != "random" and name != "table":
        raise InputError(f"layout {layout!r} is for the table scenario only")
    extra = {"layout": layout} if name == "table" else {}
    scene = BUILDERS[name](int(seed), int(take), fs, room, **extra)
    scene.params.update({"seed": int(seed), "take": int(take)})
    return scene


def synthesize(
    scene: Scene,
    *,
    snr_db: float | None = None,
    level_dbfs: float = -6.0,
    subtype: str = "PCM_24",
    loopback: bool = False,
) -> Synthesis:
    """Render a scene: room acoustics, sensor noise, level and clipping; build the folder.

    Parameters
    ----------
    scene : Scene
    snr_db : float, optional
        Sensor SNR in dB over the direct sound (30); ``inf`` for none.
    level_dbfs : float
        Peak level of the loudest channel before noise, dBFS; above 0 clips.
    subtype : str
        Bit depth written (recorded in truth).
    loopback : bool
        TOA scenarios: add a last channel carrying the emitted signal (the sound card's
        loopback), listed in ``session.toml`` as ``loopback``.
    """
    fs = scene.fs
    snr_db = float(DEFAULTS["snr_db"] if snr_db is None else snr_db)
    emissions = [
        rooms.Emission(s.position, scene.signals[s.signal], round(s.emit_s * fs), s.gain)
        for s in scene.sources
    ]
    if np.isnan(snr_db) or snr_db == -np.inf:
        raise InputError(f"snr_db must be a number of dB or inf, got {snr_db}")
    if not np.isfinite(level_dbfs):
        raise InputError(f"level_dbfs must be finite, got {level_dbfs}")
    seed = int(scene.params.get("seed", 0)) * 1000 + int(scene.params.get("take", 0))
    clean, info = rooms.render(scene.room, scene.mics, emissions, fs, seed=seed)
    c = info["c"]
    pos = np.array([s.position for s in scene.sources])
    emit = np.array([s.emit_s for s in scene.sources])
    arrival = rooms.arrival_times(scene.mics, pos, emit, c)
    active = np.zeros(clean.shape, dtype=bool)
    for j, e in enumerate(emissions):
        for i in range(len(scene.mics)):
            a = int(np.floor(arrival[i, j] * fs))
            active[i, a : a + len(e.signal)] = True
    rng = _rng(scene.name, scene.params.get("seed", 0), 2, scene.params.get("take", 0))
    audio, noise = rooms.add_sensor_noise(
        clean, rng, snr_db=snr_db, active=active, level_dbfs=level_dbfs
    )
    m = len(scene.mics)
    session = rec.Session(speed_of_sound=c)
    if scene.receiver_dim is not None and scene.receiver_dim < 3:
        session.receiver_dim = scene.receiver_dim
    signal_files: dict[str, np.ndarray] = {}
    if scene.mode == "toa":
        for s in scene.sources:
            rel = f"signals/{s.signal}.wav"
            signal_files[rel] = scene.signals[s.signal]
            session.speakers.append(rec.Speaker(s.name, rel, s.emit_s))
        if loopback:
            lb = np.zeros(audio.shape[1])
            for e in emissions:
                n = min(len(e.signal), lb.size - e.start)
                lb[e.start : e.start + n] += e.signal[:n]
            audio = np.vstack([audio, 0.5 * lb / max(1.0, np.max(np.abs(lb)))])
            session.microphones = list(range(m))
            session.loopback = m
    else:
        for key, sig in scene.signals.items():
            if len(scene.signals) == 1:  # one signal (the chirp): give detectors the template
                signal_files[f"signals/{key}.wav"] = sig
    names = scene.mic_names + [s.name for s in scene.sources]
    kinds = ["mic"] * m + [s.kind for s in scene.sources]
    reference = rec.Reference(names, kinds, np.vstack([scene.mics, pos]))
    from soundgeom.solvers import Geometry

    geom = Geometry(
        receivers=scene.mics,
        senders=pos,
        offsets=c * emit,
        receiver_names=scene.mic_names,
        sender_names=[s.name for s in scene.sources],
        metadata={"source": f"soundgeom synth {scene.name}", "speed_of_sound": c},
    )
    truth = {
        "format": "soundgeom-synth-truth",
        "version": 1,
        "scenario": scene.name,
        "mode": scene.mode,
        "seed": scene.params.get("seed", 0),
        "take": scene.params.get("take", 0),
        "params": {k: v for k, v in scene.params.items() if k not in ("seed", "take")},
        "fs": fs,
        "speed_of_sound": c,
        "n_samples": int(audio.shape[1]),
        "room": {
            "dims": list(scene.room.dims),
            "rt60": scene.room.rt60,
            "absorption": info["absorption"],
            "max_order": info["max_order"],
            "ray_tracing": scene.room.ray_tracing,
            "air_absorption": scene.room.air_absorption,
        },
        "sensor": {
            "snr_db": snr_db if np.isfinite(snr_db) else None,
            "noise_rms": noise["noise_rms"],
            "level_dbfs": level_dbfs,
            "clipped_fraction": noise["clipped_fraction"],
            "subtype": subtype,
        },
        "microphones": [
            {"name": n, "channel": i, "position": p.tolist()}
            for i, (n, p) in enumerate(zip(scene.mic_names, scene.mics, strict=True))
        ],
        "sources": [
            {
                "name": s.name,
                "kind": s.kind,
                "position": s.position.tolist(),
                "emission_s": s.emit_s,
                "emission_sample": e.start,
                "signal": s.signal,
                "signal_samples": len(e.signal),
                "gain": s.gain,
            }
            for s, e in zip(scene.sources, emissions, strict=True)
        ],
        "emission_s": emit.tolist(),
        "arrival_s": arrival.tolist(),
        "geometry": geom.to_dict(),
        "notes": (
            "arrival_s[i][j]: direct-path arrival of source j at microphone i, seconds on "
            "the recording clock (emission_s[j] + distance / speed_of_sound); the "
            f"simulator's {info['fd_offset']}-sample fractional-delay offset is compensated."
        ),
    }
    return Synthesis(audio, fs, session, reference, truth, signal_files)


def make_scenario(
    name: str,
    out_dir: str | Path,
    *,
    seed: int = 0,
    take: int = 0,
    rt60: float | None = None,
    snr_db: float | None = None,
    fs: int | None = None,
    force: bool = False,
    audio_format: str = "flac",
    subtype: str = "PCM_24",
    per_channel: bool = False,
    level_dbfs: float = -6.0,
    loopback: bool = False,
    max_order: int | None = None,
    ray_tracing: bool = False,
    air_absorption: bool = False,
    layout: str = "random",
    extra_files: dict[str, str] | None = None,
) -> Path:
    """Render scenario ``name`` and write it as a recording folder at ``out_dir``.

    See :func:`build_scene` and :func:`synthesize` for the parameters and
    :func:`pipeline.recording.write_folder` for the output options. Refuses a non-empty
    ``out_dir`` unless ``force``.

    Returns
    -------
    Path
        ``out_dir``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        raise rec.RecordingError(f"output folder {out_dir} is not empty (use --force to overwrite)")
    rec._check_subtype("." + audio_format.lower(), subtype)
    scene = build_scene(
        name,
        seed=seed,
        take=take,
        fs=fs,
        rt60=rt60,
        max_order=max_order,
        ray_tracing=ray_tracing,
        air_absorption=air_absorption,
        layout=layout,
    )
    syn = synthesize(
        scene, snr_db=snr_db, level_dbfs=level_dbfs, subtype=subtype, loopback=loopback
    )
    return rec.write_folder(
        out_dir,
        syn.audio,
        syn.fs,
        session=syn.session,
        reference=syn.reference,
        truth=syn.truth,
        signals=syn.signal_files,
        audio_format=audio_format,
        subtype=subtype,
        per_channel=per_channel,
        force=force,
        extra_files=extra_files,
    )


def make_takes(
    name: str, out_dir: str | Path, *, takes: int = 5, seed: int = 0, **kwargs: Any
) -> list[Path]:
    """Several recordings with the same microphones: ``out_dir/take-0``, ``take-1``, ...

    For consistency experiments (the TDOA paper records five sessions with fixed
    microphones): take ``k`` is :func:`make_scenario` with ``take=k``; other keyword
    arguments are passed on.

    Returns
    -------
    list of Path
        The folders written, in take order.
    """
    if takes < 1:
        raise InputError(f"takes must be >= 1, got {takes}")
    out_dir = Path(out_dir)
    return [
        make_scenario(name, out_dir / f"take-{k}", seed=seed, take=k, **kwargs)
        for k in range(takes)
    ]
