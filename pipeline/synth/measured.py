"""Recording folders from measured room impulse responses instead of a simulated room.

A file of measured responses (format below) gives, for every loudspeaker j and microphone
i, what microphone i recorded when loudspeaker j emitted an impulse at sample 0. Each
loudspeaker then plays a known signal (a sweep by default) in turn; the microphone signals
are the signals convolved with the measured responses, placed at known start times, with
white sensor noise at a given SNR: a TOA recording folder (``session.toml`` lists the
speakers, their signal and start time) made from real acoustics and real transducers.

Responses file (``.npz``, :func:`load_rirs`)
------------------------------------------
============== ================== ==========================================================
key            shape              meaning
============== ================== ==========================================================
``rirs``       (m, n, samples)    response from loudspeaker j to microphone i; sample 0 is
                                  the emission (shape (m, samples) for one loudspeaker)
``fs``         ()                 sample rate, Hz
``mics``       (m, 3)             microphone positions, metres
``sources``    (n, 3)             loudspeaker positions, metres
``speed_of_sound`` ()             m/s (optional; 343 when absent)
``direct_s``   (m, n)             annotated direct-path arrivals, seconds after emission
                                  (optional; NaN where not annotated)
``mic_names``  (m,)               optional labels (default ``mic1`` ...)
``source_names`` (n,)             optional labels (default ``spk1`` ...)
============== ================== ==========================================================

The bundled ``fixtures/dechorate/rirs.npz`` (12 microphones, one loudspeaker, measured in
the dEchorate lab, see its ``ATTRIBUTION.md``) is in this format, with two more keys:
``reflections_s`` (m, n, 6), the annotated first-order reflections, and ``mic_ids``, the
dataset's microphone numbers.

>>> from soundgeom.pipeline.synth.measured import load_rirs, DECHORATE
>>> load_rirs(DECHORATE).rirs.shape
(12, 1, 12000)
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.signal import oaconvolve

from soundgeom._resources import fixture
from soundgeom.errors import InputError

from .. import recording as rec
from . import signals as sigs
from .catalog import DEFAULTS

__all__ = [
    "DECHORATE",
    "SIGNALS",
    "MeasuredRirs",
    "load_rirs",
    "make_measured",
    "measured_signal",
    "synthesize_measured",
]

DECHORATE = fixture("dechorate", "rirs.npz")
"""The bundled measured responses (12 microphones, one loudspeaker, dEchorate)."""

SIGNALS = ("sweep", "mls", "chirp")


@dataclass
class MeasuredRirs:
    """Measured impulse responses with their geometry (see the module docstring).

    Attributes
    ----------
    rirs : ndarray, shape (m, n, samples)
        Float64; sample 0 = emission.
    fs : int
        Hz.
    mics : ndarray, shape (m, 3)
    sources : ndarray, shape (n, 3)
        Metres.
    speed_of_sound : float
        m/s.
    direct_s : ndarray, shape (m, n)
        Annotated direct-path arrivals after emission, seconds (NaN: not annotated).
    mic_names, source_names : list of str
    source : str
        Where the responses came from (file name and SHA-256), for the truth record.
    """

    rirs: np.ndarray
    fs: int
    mics: np.ndarray
    sources: np.ndarray
    speed_of_sound: float
    direct_s: np.ndarray
    mic_names: list[str]
    source_names: list[str]
    source: str = ""


def load_rirs(path: str | Path) -> MeasuredRirs:
    """Read a responses file (``.npz``, the format of the module docstring).

    Raises
    ------
    InputError
        Missing keys, inconsistent shapes, non-finite values or a bad sample rate.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"responses file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read {path} as an .npz responses file: {e}") from None
    missing = [k for k in ("rirs", "fs", "mics", "sources") if k not in data]
    if missing:
        raise InputError(f"{path.name} lacks {', '.join(missing)} (see soundgeom synth measured)")
    h = np.asarray(data["rirs"], dtype=float)
    if h.ndim == 2:
        h = h[:, None, :]
    mics = np.asarray(data["mics"], dtype=float)
    src = np.asarray(data["sources"], dtype=float).reshape(-1, 3)
    if h.ndim != 3 or mics.ndim != 2 or mics.shape[1] != 3:
        raise InputError(
            f"{path.name}: rirs must be (m, n, samples) and mics (m, 3), got {h.shape}, "
            f"{mics.shape}"
        )
    m, n, _ = h.shape
    if mics.shape[0] != m or src.shape[0] != n:
        raise InputError(
            f"{path.name}: rirs are {m} microphones x {n} loudspeakers but there are "
            f"{mics.shape[0]} microphone and {src.shape[0]} loudspeaker positions"
        )
    if not (np.all(np.isfinite(h)) and np.all(np.isfinite(mics)) and np.all(np.isfinite(src))):
        raise InputError(f"{path.name}: responses and positions must be finite")
    fs = float(data["fs"])
    if not (fs == round(fs) and 8000 <= fs <= 384000):
        raise InputError(f"{path.name}: fs must be an integer rate in [8000, 384000] Hz, got {fs}")
    c = float(data.get("speed_of_sound", 343.0))
    direct = np.asarray(data.get("direct_s", np.full((m, n), np.nan)), dtype=float)
    if direct.shape != (m, n):
        raise InputError(f"{path.name}: direct_s must be ({m}, {n}), got {direct.shape}")
    names = [str(x) for x in data.get("mic_names", [f"mic{i + 1}" for i in range(m)])]
    snames = [str(x) for x in data.get("source_names", [f"spk{j + 1}" for j in range(n)])]
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return MeasuredRirs(h, int(fs), mics, src, c, direct, names, snames, f"{path.name} {digest}")


def measured_signal(name: str, fs: int) -> np.ndarray:
    """The emitted signal ``name``: ``sweep`` (1 s log sweep from 100 Hz, as the table
    scenario), ``mls`` (an MLS of 2^14 - 1 samples) or ``chirp`` (50 ms, 2-10 kHz)."""
    if name == "sweep":
        return sigs.sweep(fs, 1.0, 100.0)
    if name == "mls":
        return sigs.mls_burst(14)
    if name == "chirp":
        return sigs.chirp(fs, 0.05, 2000.0, 10000.0)
    raise InputError(f"signal must be one of {', '.join(SIGNALS)}, got {name!r}")


def synthesize_measured(
    rirs: MeasuredRirs,
    *,
    signal: str = "sweep",
    snr_db: float | None = None,
    level_dbfs: float = -6.0,
    subtype: str = "PCM_24",
    seed: int = 0,
    first_s: float = 0.3,
    gap_s: float = 0.1,
):
    """Render a TOA recording from measured responses (see the module docstring).

    Loudspeaker j starts ``signal`` at ``emission_s[j]``: the first at ``first_s``, each
    next one when the previous signal and its response have ended plus ``gap_s``.

    Parameters
    ----------
    rirs : MeasuredRirs
    signal : {"sweep", "mls", "chirp"}
    snr_db : float, optional
        Sensor SNR over the direct sound, dB (30); ``inf`` for none.
    level_dbfs, subtype
        As for :func:`pipeline.synth.synthesize`.
    seed : int
        Seeds the sensor noise.
    first_s, gap_s : float
        Seconds.

    Returns
    -------
    Synthesis
        Audio, session, reference and truth; ``truth["arrival_s"]`` holds the geometric
        direct-path arrivals (emission + distance / c) and ``truth["annotated_arrival_s"]``
        the annotated ones (emission + ``direct_s``; null where not annotated).
    """
    from . import rooms
    from .scenarios import Synthesis

    fs = rirs.fs
    snr = float(DEFAULTS["snr_db"] if snr_db is None else snr_db)
    if np.isnan(snr) or snr == -np.inf:
        raise InputError(f"snr_db must be a number of dB or inf, got {snr}")
    if not (np.isfinite(first_s) and first_s >= 0 and np.isfinite(gap_s) and gap_s >= 0):
        raise InputError("first_s and gap_s must be >= 0 seconds")
    s = measured_signal(signal, fs)
    m, n, L = rirs.rirs.shape
    starts = [round(first_s * fs) + j * (len(s) + L + round(gap_s * fs)) for j in range(n)]
    total = starts[-1] + len(s) + L - 1
    clean = np.zeros((m, total))
    for j, a in enumerate(starts):
        for i in range(m):
            clean[i, a : a + len(s) + L - 1] += oaconvolve(rirs.rirs[i, j], s)
    emit = np.array(starts, dtype=float) / fs
    c = rirs.speed_of_sound
    arrival = rooms.arrival_times(rirs.mics, rirs.sources, emit, c)
    annotated = emit[None, :] + rirs.direct_s
    when = np.where(np.isfinite(annotated), annotated, arrival)
    active = np.zeros(clean.shape, dtype=bool)  # the direct sound of each emission
    for j in range(n):
        for i in range(m):
            lo = int(np.floor(when[i, j] * fs))
            active[i, lo : lo + len(s)] = True
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6D656173]))
    audio, noise = rooms.add_sensor_noise(
        clean, rng, snr_db=snr, active=active, level_dbfs=level_dbfs
    )
    session = rec.Session(speed_of_sound=c)
    rel = f"signals/{signal}.wav"
    for j, name in enumerate(rirs.source_names):
        session.speakers.append(rec.Speaker(name, rel, float(emit[j])))
    reference = rec.Reference(
        rirs.mic_names + rirs.source_names,
        ["mic"] * m + ["speaker"] * n,
        np.vstack([rirs.mics, rirs.sources]),
    )
    from soundgeom.solvers import Geometry

    geom = Geometry(
        receivers=rirs.mics,
        senders=rirs.sources,
        offsets=c * emit,
        receiver_names=rirs.mic_names,
        sender_names=rirs.source_names,
        metadata={"source": "soundgeom synth measured", "speed_of_sound": c},
    )
    truth: dict[str, Any] = {
        "format": "soundgeom-synth-truth",
        "version": 1,
        "scenario": "measured",
        "mode": "toa",
        "seed": int(seed),
        "params": {"signal": signal, "responses": rirs.source},
        "fs": fs,
        "speed_of_sound": c,
        "n_samples": int(audio.shape[1]),
        "room": {"measured": rirs.source, "rir_samples": int(L)},
        "sensor": {
            "snr_db": snr if np.isfinite(snr) else None,
            "noise_rms": noise["noise_rms"],
            "level_dbfs": level_dbfs,
            "clipped_fraction": noise["clipped_fraction"],
            "subtype": subtype,
        },
        "microphones": [
            {"name": nm, "channel": i, "position": p.tolist()}
            for i, (nm, p) in enumerate(zip(rirs.mic_names, rirs.mics, strict=True))
        ],
        "sources": [
            {
                "name": nm,
                "kind": "speaker",
                "position": p.tolist(),
                "emission_s": float(emit[j]),
                "emission_sample": int(starts[j]),
                "signal": signal,
                "signal_samples": len(s),
            }
            for j, (nm, p) in enumerate(zip(rirs.source_names, rirs.sources, strict=True))
        ],
        "emission_s": emit.tolist(),
        "arrival_s": arrival.tolist(),
        "annotated_arrival_s": [
            [float(v) if np.isfinite(v) else None for v in row] for row in annotated
        ],
        "geometry": geom.to_dict(),
        "notes": (
            "Measured responses, not a simulation: arrival_s[i][j] is the geometric "
            "direct-path arrival (emission_s[j] + distance / speed_of_sound) and "
            "annotated_arrival_s[i][j] the annotated one (emission_s[j] + direct_s); the "
            "responses include the real loudspeaker and microphones, so the true acoustic "
            "arrival differs from both by their uncertainty."
        ),
    }
    return Synthesis(audio, fs, session, reference, truth, {rel: s})


def make_measured(
    rirs_file: str | Path,
    out_dir: str | Path,
    *,
    force: bool = False,
    audio_format: str = "flac",
    subtype: str = "PCM_24",
    per_channel: bool = False,
    **kwargs: Any,
) -> Path:
    """Write :func:`synthesize_measured` of ``rirs_file`` as a recording folder at ``out_dir``.

    Other keyword arguments go to :func:`synthesize_measured`; the output options are
    those of :func:`pipeline.recording.write_folder`.

    Returns
    -------
    Path
        ``out_dir``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        raise rec.RecordingError(f"output folder {out_dir} is not empty (use --force to overwrite)")
    rec._check_subtype("." + audio_format.lower(), subtype)
    syn = synthesize_measured(load_rirs(rirs_file), subtype=subtype, **kwargs)
    return syn.write(
        out_dir, audio_format=audio_format, subtype=subtype, per_channel=per_channel, force=force
    )
