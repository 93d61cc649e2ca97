"""Seeded synthetic scenarios (``table``, ``claps``, ``chirps``; ``talker`` and ``music`` in
:mod:`pipeline.synth.ambient`) and their recording folders.

A scenario is built in two steps: :func:`build_scene` draws the geometry and the sounds
(no audio yet), :func:`synthesize` renders the room and the sensor and returns everything
a recording folder holds; :func:`make_scenario` writes that folder. Every random draw comes
from ``numpy.random.SeedSequence([seed, scenario code, stream, take])`` so a scenario is
reproducible bit for bit, and the ``claps`` takes share their microphones.
"""

from __future__ import annotations

import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom._resources import fixture
from soundgeom.errors import InputError

from .. import recording as rec
from . import rooms, signals
from . import transducers as tx
from .catalog import DEFAULTS, LAYOUTS, SCENARIOS

__all__ = [
    "DEFAULTS",
    "SCENARIOS",
    "STREAM_SAMPLES",
    "Scene",
    "SceneSource",
    "StreamedAudio",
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
    """A scenario's geometry and sounds (metres, seconds), before rendering.

    ``n_samples`` fixes the recording's length (default: until the last reverberation
    tail ends). ``transducers`` (:class:`transducers.Transducers`, TOA scenes) adds real
    loudspeakers, microphones and sound-card latency (None: ideal).
    tail ends). ``background = "diffuse"`` replaces the white sensor noise by diffuse
    background noise at the SNR (:class:`rooms.DiffuseNoise`); ``truth`` holds what
    ``truth.json`` carries besides the standard keys (an ambient scene's source path).
    """

    name: str
    room: rooms.RoomSpec
    mics: np.ndarray
    sources: list[SceneSource]
    signals: dict[str, np.ndarray] = field(repr=False)
    fs: int
    mode: str
    receiver_dim: int | None = None
    params: dict[str, Any] = field(default_factory=dict)
    n_samples: int | None = None
    transducers: tx.Transducers | None = None
    background: str | None = None
    truth: dict[str, Any] = field(default_factory=dict)

    @property
    def mic_names(self) -> list[str]:
        return [f"mic{i + 1}" for i in range(len(self.mics))]


@dataclass
class Synthesis:
    """A rendered scenario: the audio plus the folder's session, reference and truth."""

    audio: np.ndarray | StreamedAudio
    fs: int
    session: rec.Session
    reference: rec.Reference
    truth: dict[str, Any]
    signal_files: dict[str, np.ndarray]

    def write(self, out_dir: str | Path, **kw: Any) -> Path:
        """Write it as a recording folder (:func:`pipeline.recording.write_folder`; ``kw``:
        ``audio_format``, ``subtype``, ``per_channel``, ``force``, ``extra_files``)."""
        return rec.write_folder(
            out_dir,
            self.audio,
            self.fs,
            session=self.session,
            reference=self.reference,
            truth=self.truth,
            signals=self.signal_files,
            **kw,
        )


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


STREAM_SAMPLES = 1 << 25
"""Beyond this many samples (over all channels, ~87 s of 8 x 48 kHz) scenarios stream."""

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
    if layout in ("linear", "planar"):
        return _flat_scene(rng, room, centre, fs, layout)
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


def _flat_scene(rng, room: rooms.RoomSpec, centre: np.ndarray, fs: int, layout: str) -> Scene:
    """``linear``: 8 microphones on a line (0.1 m pitch, 1.2 m high), 6 speakers in 3-D
    around it at 1.2-2.2 m (0.5-2.2 m high); ``planar``: 7 microphones and 6 speakers all
    1.2 m high (a 2-D scene). The session carries no dimension hint: the data decide."""
    dims = np.asarray(room.dims)
    mid = np.array([centre[0], centre[1], 1.2])
    if layout == "linear":
        mics = mid + np.outer(np.arange(8) - 3.5, [0.1, 0.0, 0.0])
        mics[:, 0] += rng.uniform(-0.002, 0.002, 8)  # placement jitter along the line
    else:
        half = np.array([0.8, 0.45, 0.0])

        def far(pts, p):
            return pts.size == 0 or np.min(np.linalg.norm(pts - p, axis=1)) > 0.25

        mics = _spread(rng, 7, mid - half, mid + half, far)
        mics[:, 2] = mid[2]
    speakers = []
    for k in range(6):
        ang = k * np.pi / 3 + rng.uniform(-0.3, 0.3)
        r = rng.uniform(1.2, 2.2)
        p = mid + np.array([r * np.cos(ang), r * np.sin(ang), 0.0])
        p[2] = rng.uniform(0.5, 2.2) if layout == "linear" else mid[2]
        speakers.append(np.clip(p, 0.4, dims - 0.4))
    scene = _table_scene(room, mics, speakers, fs, layout)
    scene.receiver_dim = None
    return scene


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


def _check_counts(name: str, n_mics: int, n_sounds: int, duration: float | None, gap: float):
    if n_mics < 6:
        raise InputError(f"{name}: need at least 6 microphones for 3-D geometry, got {n_mics}")
    if n_sounds < 1:
        raise InputError(f"{name}: need at least one sound, got {n_sounds}")
    if duration is not None:
        if not np.isfinite(duration) or duration <= 0:
            raise InputError(f"{name}: duration must be positive seconds, got {duration}")
        if duration / n_sounds < gap:
            raise InputError(
                f"{name}: {n_sounds} sounds in {duration} s are closer than {gap} s apart; "
                "use fewer sounds or a longer duration"
            )


def cluster_mics(seed: int, n_mics: int, dims: np.ndarray) -> tuple[np.ndarray, float]:
    """The ``claps`` microphones: a non-planar 3-D cluster near the room centre.

    Spaced 0.3 m or more, within ``1.5 * grow`` m of each other, where
    ``grow = max(1, (n_mics / 8) ** (1/3))`` (returned); they depend on ``seed`` only.
    """
    centre = np.array([dims[0] / 2, dims[1] / 2, 1.3])
    rng = _rng("claps", seed, 0)  # microphones: shared by every take
    grow = max(1.0, (n_mics / 8) ** (1 / 3))

    def spaced(pts, p):
        if pts.size == 0:
            return True
        d = np.linalg.norm(pts - p, axis=1)
        return bool(np.all((d >= 0.3) & (d <= 1.5 * grow)))

    while True:
        half = np.minimum(
            np.array([0.7, 0.7, 0.45]) * grow, [dims[0] / 2 - 0.4, dims[1] / 2 - 0.4, 0.8]
        )
        mics = _spread(rng, n_mics, centre - half, centre + half, spaced)
        if np.linalg.svd(mics - mics.mean(0), compute_uv=False)[-1] > 0.25:  # non-planar
            break
    return mics, grow


def _claps(
    seed: int,
    take: int,
    fs: int,
    room: rooms.RoomSpec,
    n_mics: int = 8,
    n_sounds: int = 30,
    duration: float | None = None,
) -> Scene:
    """Microphones in a 3-D cluster near the room centre, claps around them at 1-2 m.

    With more than 8 microphones the cluster (and the clap distances) grow as
    ``(n_mics / 8) ** (1/3)`` so that the spacing stays 0.3 m or more. Claps are spread
    evenly over ``duration`` seconds (default: 19 s of claps and the last reverberation
    tail, about 20 s), each jittered by up to 80 ms.
    """
    _check_counts("claps", n_mics, n_sounds, duration, 0.3)
    dims = np.asarray(room.dims)
    mics, grow = cluster_mics(seed, n_mics, dims)
    rng = _rng("claps", seed, 1, take)
    mid = mics.mean(0)
    claps, times = [], []
    t = 0.5
    step = (19.0 if duration is None else duration - 1.0) / n_sounds
    for _ in range(1000 * n_sounds):
        if len(claps) == n_sounds:
            break
        v = rng.standard_normal(3)
        v[2] *= 0.4
        p = mid + rng.uniform(1.0, 2.0) * min(grow, 1.3) * v / np.linalg.norm(v)
        if np.all(p > 0.3) and np.all(p < dims - 0.3) and 0.5 < p[2] < 2.3:
            claps.append(p)
            times.append(_on_grid(t + rng.uniform(-0.08, 0.08), fs))
            t += step
    else:  # pragma: no cover - the room always has room for claps at 1-2.6 m
        raise RuntimeError("could not place the claps in the room")
    sig = {f"clap{j + 1:02d}": signals.clap(rng, fs) for j in range(n_sounds)}
    sources = [
        SceneSource(f"clap{j + 1:02d}", "clap", p, t, f"clap{j + 1:02d}", rng.uniform(0.5, 1.0))
        for j, (p, t) in enumerate(zip(claps, times, strict=True))
    ]
    params = {"take": take, "mics": n_mics, "sounds": n_sounds, "duration_s": duration}
    n = None if duration is None else round(duration * fs)
    return Scene("claps", room, mics, sources, sig, fs, "tdoa", params=params, n_samples=n)


def volume_mics(
    seed: int, n_mics: int, dims: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``chirps`` microphones over a 4 x 4.6 x 1.5 m volume, and that volume.

    Returns the microphones (n_mics, 3), the volume's low corner and its span, metres.
    """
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
    mics = np.clip(mics, 0.2, dims - 0.2)[:n_mics]
    if n_mics > len(mics):
        extra = _rng("chirps", seed, 3)

        def far(pts, p):
            return bool(np.min(np.linalg.norm(pts - p, axis=1)) >= 0.3)

        more = _spread(
            extra, n_mics, low, low + span, lambda pts, p: far(np.vstack([mics, pts]), p)
        )
        mics = np.vstack([mics, more[: n_mics - len(mics)]])
    return mics, low, span


def _chirps(
    seed: int,
    take: int,
    fs: int,
    room: rooms.RoomSpec,
    n_mics: int = 12,
    n_sounds: int = 40,
    duration: float | None = None,
) -> Scene:
    """Microphones over a 4 x 4.6 x 1.5 m volume, a speaker carried through it emitting chirps.

    The first 12 microphones are a jittered structured layout (low corners, high corners,
    mid-height edge midpoints; fewer microphones take the first ones of that list); more
    are drawn uniformly in the volume at least 0.3 m from the others. Chirps are 0.25 s
    apart (up to 20 ms later) or, with ``duration``, spread evenly over it, the path
    sweeping the volume about 1.5 times per 10 s.
    """
    _check_counts("chirps", n_mics, n_sounds, duration, 0.1)
    dims = np.asarray(room.dims)
    mics, low, span = volume_mics(seed, n_mics, dims)
    rng = _rng("chirps", seed, 1, take)
    inset_lo, inset_hi = np.array([0.6, 0.6, 0.5]), np.array([0.6, 0.6, 0.2])
    turns = 1.5 if duration is None else 1.5 * max(1.0, duration / 10.0)
    path = signals.moving_path(rng, n_sounds, low + inset_lo, low + span - inset_hi, turns=turns)
    gap = 0.25 if duration is None else (duration - 0.6) / n_sounds
    times = [_on_grid(0.3 + gap * j + rng.uniform(0, 0.02), fs) for j in range(n_sounds)]
    sources = [
        SceneSource(f"chirp{j + 1:02d}", "speaker", p, t, "chirp")
        for j, (p, t) in enumerate(zip(path, times, strict=True))
    ]
    sig = {"chirp": signals.chirp(fs, 0.05, 2000.0, 10000.0)}
    params = {"take": take, "mics": n_mics, "sounds": n_sounds, "duration_s": duration}
    n = None if duration is None else round(duration * fs)
    return Scene("chirps", room, mics, sources, sig, fs, "tdoa", params=params, n_samples=n)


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
    mics: int | None = None,
    sounds: int | None = None,
    duration: float | None = None,
    transducers: str | tx.Transducers | None = None,
    segment: float | None = None,
) -> Scene:
    """Draw a scenario's geometry and sounds.

    Parameters
    ----------
    name : {"table", "claps", "chirps", "talker", "music"}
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
    layout : {"random", "experiment1", "experiment2", "linear", "planar"}
        ``table`` only: a seeded random layout, the geometry of the real table
        experiment (see :func:`table_experiment_layout`), a linear array with speakers in
        3-D, or a planar scene (every node at one height).
    mics : int, optional
        ``claps``, ``chirps``: number of microphones, >= 6 (8 and 12); the cluster is
        3-D (never coplanar).
    sounds : int, optional
        ``claps``, ``chirps``: number of claps or chirps (30 and 40).
    duration : float, optional
        ``claps``, ``chirps``: recording length, seconds, the sounds spread evenly over
        it; default about 20 s of claps, or chirps every 0.25 s. With a duration the
        file is exactly ``round(duration * fs)`` samples long.
    transducers : {"ideal", "real"} or transducers.Transducers, optional
        ``table`` only: real loudspeakers (directivity, band limits, acoustic centre),
        microphone directivity and an output latency (see :mod:`.transducers`).

    segment : float, optional
        ``talker``, ``music``: the moving source's static segment length, seconds
        (0.1; see :mod:`pipeline.synth.ambient`). Their ``duration`` defaults to 20 s and
        ``mics`` to 8 (talker, the claps cluster) and 12 (music, the chirps layout).

    Raises
    ------
    InputError
        For an unknown scenario or out-of-range options.
    """
    from .ambient import BUILDERS as AMBIENT
    from .ambient import ROOMS as AMBIENT_ROOMS

    builders, dims = {**BUILDERS, **AMBIENT}, {**ROOMS, **AMBIENT_ROOMS}
    if name not in builders:
        raise InputError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
    fs = int(DEFAULTS["fs"] if fs is None else fs)
    if fs < 8000 or fs > 384000:
        raise InputError(f"fs must lie in [8000, 384000] Hz, got {fs}")
    if take < 0:
        raise InputError(f"take must be >= 0, got {take}")
    room = rooms.RoomSpec(
        dims[name],
        rt60=float(DEFAULTS["rt60"] if rt60 is None else rt60),
        max_order=max_order,
        ray_tracing=ray_tracing,
        air_absorption=air_absorption,
    )
    if layout not in LAYOUTS:
        raise InputError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if layout != "random" and name != "table":
        raise InputError(f"layout {layout!r} is for the table scenario only")
    extra: dict[str, Any] = {"layout": layout} if name == "table" else {}
    sized = {"n_mics": mics, "n_sounds": sounds, "duration": duration}
    if name == "table" and any(v is not None for v in sized.values()):
        raise InputError("mics, sounds and duration are for the claps and chirps scenarios")
    if name in AMBIENT:
        if sounds is not None:
            raise InputError(f"{name} sounds continuously: sounds is for claps and chirps")
        if segment is not None:
            extra["segment_s"] = float(segment)
    elif segment is not None:
        raise InputError("segment is for the moving continuous sources (talker, music)")
    extra.update({k: v for k, v in sized.items() if v is not None})
    t = tx.named(transducers)
    if not t.ideal and name != "table":
        raise InputError("transducers other than ideal are for the table scenario (TOA)")
    scene = builders[name](int(seed), int(take), fs, room, **extra)
    scene.params.update({"seed": int(seed), "take": int(take)})
    scene.transducers = None if t.ideal else t
    return scene


def _active(arrival: np.ndarray, emissions: list[rooms.Emission], fs: int, a: int, b: int):
    """Where the direct sound arrives in samples ``[a, b)``: bool, shape (m, b - a)."""
    active = np.zeros((arrival.shape[0], b - a), dtype=bool)
    for j, e in enumerate(emissions):
        for i in range(arrival.shape[0]):
            lo = int(np.floor(arrival[i, j] * fs))
            lo, hi = max(lo, a), min(lo + len(e.signal), b)
            if lo < hi:
                active[i, lo - a : hi - a] = True
    return active


class StreamedAudio:
    """A rendered recording too long to hold: clean audio spooled to disk, noise at write.

    Built by :func:`synthesize` with ``stream=True``: the constructor renders the clean
    signal block by block (:func:`rooms.render_blocks`) into one float64 spool file per
    channel and measures its peak and direct-sound power; :meth:`write` scales, adds the
    sensor noise (drawn channel after channel, as :func:`rooms.add_sensor_noise` draws
    it) and clips, block by block. Memory stays at a few blocks whatever the length; the
    spool takes ``8 * channels * samples`` bytes of disk until written.

    Attributes
    ----------
    n_channels, n_samples : int
    info : dict
        The render's ``c``, ``absorption``, ``max_order``, ``fd_offset``, ``rir_samples``.
    noise : dict
        ``gain``, ``noise_rms`` and, after :meth:`write`, ``clipped_fraction``.
    """

    BLOCK = 1 << 18

    def __init__(self, scene, emissions, seed, rng, snr_db, level_dbfs) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="soundgeom-synth-")
        spool = Path(self._dir.name)
        m, fs = len(scene.mics), scene.fs
        self.n_channels, self._rng = m, rng
        self.info: dict = {}
        pos = np.array([s.position for s in scene.sources])
        emit = np.array([s.emit_s for s in scene.sources])
        blocks = rooms.render_blocks(
            scene.room, scene.mics, emissions, fs, length=scene.n_samples, seed=seed,
            block=self.BLOCK, info=self.info,
        )  # fmt: skip
        arrival = rooms.arrival_times(scene.mics, pos, emit, self.info["c"])
        self._files = [spool / f"clean{i}.f64" for i in range(m)]
        handles = [open(f, "wb") for f in self._files]
        peak, power, count, everything, n = 0.0, 0.0, 0, 0.0, 0
        try:
            for a, x in blocks:
                peak = max(peak, float(np.max(np.abs(x))))
                act = _active(arrival, emissions, fs, a, a + x.shape[1])
                power += float(np.sum(x[act] ** 2))
                count += int(act.sum())
                everything += float(np.sum(x**2))
                for i in range(m):
                    x[i].tofile(handles[i])
                n += x.shape[1]
        finally:
            for h in handles:
                h.close()
        if peak == 0:
            raise InputError("the clean signal is silent")
        self.n_samples = n
        noise_rms = 0.0
        if snr_db is not None and np.isfinite(snr_db):
            p = power / count if count else everything / (m * n)
            noise_rms = float(np.sqrt(p / 10 ** (snr_db / 10)))
        if scene.background is not None and noise_rms > 0:  # added into the spool, in place
            peak = self._add_background(scene, rng, noise_rms)
        gain = 10 ** (level_dbfs / 20) / peak
        noise_rms *= gain
        self.noise = {"gain": gain, "noise_rms": noise_rms, "clipped_fraction": None}
        if scene.background is not None:
            self.noise["background_rms"], self.noise["noise_rms"] = noise_rms, 0.0
        self.sensor: dict | None = None

    def _add_background(self, scene, rng, rms: float) -> float:
        """Add the diffuse background (``rms`` in clean units) to the spool; the new peak."""
        bg = rooms.DiffuseNoise(scene.mics, scene.fs, self.info["c"], rng)
        handles = [open(f, "r+b") for f in self._files]
        peak, at = 0.0, 0
        try:
            for x in bg.blocks(self.n_samples, self.BLOCK):
                for i, h in enumerate(handles):
                    h.seek(8 * at)
                    y = np.fromfile(h, np.float64, count=x.shape[1]) + rms * x[i]
                    h.seek(8 * at)
                    y.tofile(h)
                    peak = max(peak, float(np.max(np.abs(y))))
                at += x.shape[1]
        finally:
            for h in handles:
                h.close()
        return peak

    def _noisy(self, i: int):
        """Channel ``i``'s final samples, block by block (draws its noise: call in order)."""
        with open(self._files[i], "rb") as fh:
            while True:
                x = np.fromfile(fh, dtype=np.float64, count=self.BLOCK)
                if x.size == 0:
                    return
                x = x * self.noise["gain"]
                if self.noise["noise_rms"] > 0:
                    x = x + self._rng.normal(0.0, self.noise["noise_rms"], size=x.shape)
                self._clipped += int(np.count_nonzero(np.abs(x) > 1.0))
                yield np.clip(x, -1.0, 1.0)

    def write(self, writer: rec.AudioWriter) -> None:
        """Write the recording through ``writer`` (once), then delete the spool."""
        if self.noise["clipped_fraction"] is not None:
            raise RuntimeError("this streamed recording has been written already")
        self._clipped = 0
        try:
            if writer.per_channel:
                for i in range(self.n_channels):
                    for x in self._noisy(i):
                        writer.write_channel(i, x)
            else:  # noise channel after channel into a second spool, then interleave
                final = [f.with_suffix(".out") for f in self._files]
                for i in range(self.n_channels):
                    with open(final[i], "wb") as fh:
                        for x in self._noisy(i):
                            x.tofile(fh)
                    self._files[i].unlink()
                handles = [open(f, "rb") for f in final]
                try:
                    while True:
                        parts = [np.fromfile(h, np.float64, count=self.BLOCK) for h in handles]
                        if parts[0].size == 0:
                            break
                        writer.write(np.vstack(parts))
                finally:
                    for h in handles:
                        h.close()
            self.noise["clipped_fraction"] = self._clipped / (self.n_channels * self.n_samples)
            if self.sensor is not None:  # the truth's sensor record
                self.sensor["clipped_fraction"] = self.noise["clipped_fraction"]
        finally:
            self._dir.cleanup()


def _with_background(scene, clean, active, rng, c, snr_db, level_dbfs):
    """In memory: diffuse background at ``snr_db`` over the active samples, then scaled.

    The same noise, in the same blocks, as :meth:`StreamedAudio._add_background`.
    """
    rms = 0.0
    if np.isfinite(snr_db):
        p = float(np.mean(clean[active] ** 2)) if active.any() else float(np.mean(clean**2))
        rms = float(np.sqrt(p / 10 ** (snr_db / 10)))
        bg = rooms.DiffuseNoise(scene.mics, scene.fs, c, rng)
        clean = clean + rms * np.concatenate(
            list(bg.blocks(clean.shape[1], StreamedAudio.BLOCK)), axis=1
        )
    audio, noise = rooms.add_sensor_noise(clean, rng, snr_db=None, level_dbfs=level_dbfs)
    noise["background_rms"] = rms * noise["gain"]
    return audio, noise


def synthesize(
    scene: Scene,
    *,
    snr_db: float | None = None,
    level_dbfs: float = -6.0,
    subtype: str = "PCM_24",
    loopback: bool = False,
    stream: bool = False,
) -> Synthesis:
    """Render a scene: room acoustics, sensor noise, level and clipping; build the folder.

    Parameters
    ----------
    scene : Scene
    snr_db : float, optional
        Sensor SNR in dB over the direct sound (30); ``inf`` for none. For a scene with a
        ``background``, the SNR of the diffuse background noise instead (no white noise).
    level_dbfs : float
        Peak level of the loudest channel before noise, dBFS; above 0 clips.
    subtype : str
        Bit depth written (recorded in truth).
    loopback : bool
        TOA scenarios: add a last channel carrying the emitted signal (the sound card's
        loopback), listed in ``session.toml`` as ``loopback``.
    stream : bool
        Render block by block into a temporary spool (one float64 file per channel, in
        the system's temporary folder) instead of memory: ``Synthesis.audio`` is then a
        :class:`StreamedAudio` that :func:`pipeline.recording.write_folder` writes block
        by block; ``truth["sensor"]["clipped_fraction"]`` is filled when it is written.
        The audio equals the in-memory render to within rounding of the noise level.
    """
    fs = scene.fs
    snr_db = float(DEFAULTS["snr_db"] if snr_db is None else snr_db)
    t = scene.transducers or tx.IDEAL
    pos = np.array([s.position for s in scene.sources])
    centres, sdirs, mdir, lat = tx.apply(t, pos, scene.mics, fs)
    emissions = [
        rooms.Emission(
            c, tx.filtered(t, scene.signals[s.signal], fs), round(s.emit_s * fs) + lat, s.gain, d
        )
        for s, c, d in zip(scene.sources, centres, sdirs, strict=True)
    ]
    if stream and not t.ideal:
        raise InputError("a streamed recording has ideal transducers")
    if np.isnan(snr_db) or snr_db == -np.inf:
        raise InputError(f"snr_db must be a number of dB or inf, got {snr_db}")
    if not np.isfinite(level_dbfs):
        raise InputError(f"level_dbfs must be finite, got {level_dbfs}")
    seed = int(scene.params.get("seed", 0)) * 1000 + int(scene.params.get("take", 0))
    rng = _rng(scene.name, scene.params.get("seed", 0), 2, scene.params.get("take", 0))
    emit = np.array([s.emit_s for s in scene.sources]) + lat / fs  # when sound leaves
    if stream:
        if loopback:
            raise InputError("a streamed recording has no loopback channel")
        audio = StreamedAudio(scene, emissions, seed, rng, snr_db, level_dbfs)
        info, noise, n_samples = audio.info, audio.noise, audio.n_samples
        c = info["c"]
        arrival = rooms.arrival_times(scene.mics, pos, emit, c)
    else:
        clean, info = rooms.render(
            scene.room, scene.mics, emissions, fs, length=scene.n_samples, seed=seed,
            mic_directivity=mdir,
        )  # fmt: skip
        c = info["c"]
        arrival = rooms.arrival_times(scene.mics, centres, emit, c)
        active = _active(arrival, emissions, fs, 0, clean.shape[1])
        if scene.background is not None:
            audio, noise = _with_background(scene, clean, active, rng, c, snr_db, level_dbfs)
        else:
            audio, noise = rooms.add_sensor_noise(
                clean, rng, snr_db=snr_db, active=active, level_dbfs=level_dbfs
            )
        n_samples = audio.shape[1]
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
            for s, e in zip(scene.sources, emissions, strict=True):  # the electrical signal
                sig = scene.signals[s.signal]
                n = min(len(sig), lb.size - e.start)
                lb[e.start : e.start + n] += sig[:n]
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
        senders=centres,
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
        "n_samples": int(n_samples),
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
            **(
                {"background": scene.background, "background_rms": noise["background_rms"]}
                if scene.background is not None
                else {}
            ),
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
                "emission_s": s.emit_s + lat / fs,
                "emission_sample": e.start,
                "signal": s.signal,
                "signal_samples": len(scene.signals[s.signal]),
                "gain": s.gain,
                **({} if t.ideal else {"acoustic_centre": cen.tolist()}),
            }
            for s, e, cen in zip(scene.sources, emissions, centres, strict=True)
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
    if not t.ideal:
        truth["transducers"] = {
            **t.to_dict(),
            "latency_samples": lat,
            "latency_s": lat / fs,
            "speaker_group_delay_1khz_s": tx.group_delay_s(t, fs),
            "speaker_axis": "towards the microphones' centroid",
            "mic_axis": "+z",
        }
        truth["notes"] += (
            " Real transducers: every emission leaves the loudspeaker transducers.latency_s "
            "after its start_s in session.toml (emission_s includes it), from its acoustic "
            "centre (sources[j].acoustic_centre; reference.csv has the reference point); "
            "the loudspeaker's band limits add group delay after that."
        )
    truth.update(scene.truth)
    if isinstance(audio, StreamedAudio):
        audio.sensor = truth["sensor"]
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
    mics: int | None = None,
    sounds: int | None = None,
    duration: float | None = None,
    segment: float | None = None,
    stream: bool | None = None,
    extra_files: dict[str, str] | None = None,
    transducers: str | tx.Transducers | None = None,
    devices: int | None = None,
    device_offset_s: float = 2.0,
    drift_ppm: float = 50.0,
    device_fs: list[int] | None = None,
) -> Path:
    """Render scenario ``name`` and write it as a recording folder at ``out_dir``.

    See :func:`build_scene` and :func:`synthesize` for the parameters and
    :func:`pipeline.recording.write_folder` for the output options. Refuses a non-empty
    ``out_dir`` unless ``force``. ``stream`` renders block by block (see
    :func:`synthesize`); by default it does so when the recording has more than
    :data:`STREAM_SAMPLES` samples over all channels, so a 10-minute 16-channel 48 kHz
    recording is written in a few hundred MB. ``devices`` (with ``device_offset_s``,
    ``drift_ppm``, ``device_fs``) records it on several recorders with their own clocks
    instead (:func:`pipeline.synth.devices.make_device_scenario`).

    Returns
    -------
    Path
        ``out_dir``.
    """
    if devices is not None:
        from .devices import make_device_scenario

        if loopback or stream or extra_files or layout != "random":
            raise InputError("devices: no loopback, streaming, extra files or table layout")
        return make_device_scenario(
            name, out_dir, devices=devices, device_offset_s=device_offset_s,
            drift_ppm=drift_ppm, device_fs=device_fs, seed=seed, take=take, rt60=rt60,
            snr_db=snr_db, fs=fs, force=force, audio_format=audio_format, subtype=subtype,
            per_channel=per_channel, level_dbfs=level_dbfs, mics=mics, sounds=sounds,
            duration=duration, segment=segment, max_order=max_order,
            ray_tracing=ray_tracing, air_absorption=air_absorption,
        )  # fmt: skip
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
        mics=mics,
        sounds=sounds,
        duration=duration,
        transducers=transducers,
        segment=segment,
    )
    if stream is None:
        last = max(s.emit_s for s in scene.sources) + 1.0  # a reverberation tail or so
        n = scene.n_samples or round(last * scene.fs)
        stream = not loopback and not scene.transducers and len(scene.mics) * n > STREAM_SAMPLES
    syn = synthesize(
        scene,
        snr_db=snr_db,
        level_dbfs=level_dbfs,
        subtype=subtype,
        loopback=loopback,
        stream=stream,
    )
    return syn.write(
        out_dir,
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
