"""Process a recording folder end to end: audio -> arrival times -> geometry -> report.

:func:`process` is the Python face of ``soundgeom process``. Steps:

1. read the folder (:func:`pipeline.recording.read_folder`);
2. detect: known-signal times of flight when ``session.toml`` lists speakers (TOA), else
   sound events (TDOA), or delays of continuous sound (talk, music) when the events are
   too few or ``sources = "ambient"`` (:mod:`pipeline.ambient`);
3. solve with :func:`soundgeom.solvers.calibrate`: the microphones' dimension comes from
   the ``receiver_dim`` hint of the session when given, else the sub-model (3-D, coplanar
   or collinear microphones, coplanar speakers) is chosen by evidence;
5. alignment to ``reference.csv`` when present (rigid, mirror allowed; each speaker's
   mirror image in the microphone plane resolved in the coplanar case);
6. outputs, written atomically to OUT, never into the folder.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import platform
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom import __version__, detectors
from soundgeom._resources import fixture
from soundgeom.errors import InputError, SolveError
from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare, robust_procrustes

from . import ambient
from .atomic import staged_dir, write_text
from .lowdim import compare_axial, scene_dim
from .progress import Steps
from .recording import (
    Recording,
    RecordingError,
    Reference,
    Session,
    json_text,
    parse_reference,
    parse_session,
    read_folder,
)
from .solving import undetermined_nodes, undetermined_warnings
from .tables import geometry_json, write_matrix, write_positions

__all__ = ["DEMO", "Result", "Summary", "detect", "from_arrays", "process"]

log = logging.getLogger("soundgeom")

#: The bundled demo recording (package data ``fixtures/demo``).
DEMO = fixture("demo")
#: Smallest number of microphones any solver accepts (TOA: 4 with >= 10 speakers; TDOA: 6
#: with >= 8 events in 3-D).
MIN_MICS = {"toa": 4, "tdoa": 6}
#: Recordings with more samples than this (channels x samples used) are processed without
#: reading them whole: events block by block, speaker arrivals from windows (~270 MB float64;
#: a minute of 16 channels at 48 kHz is streamed).
STREAM_SAMPLES = 1 << 25
#: Block length (samples) of the streamed event detection.
STREAM_BLOCK = 1 << 16
#: ... read in blocks of up to this many samples over all channels decoded (16 MB float64;
#: a multichannel file decodes all its channels) and per channel (STREAM_READ_CHANNEL,
#: 1 MB: libsndfile decodes FLAC slower into more than the cache holds), at least
#: STREAM_BLOCK long (:func:`stream_read_block`): soundfile costs ~60 us per read call and
#: file on top of the decoding.
STREAM_READ, STREAM_READ_CHANNEL = 1 << 21, 1 << 17


def stream_read_block(rec: Recording, channels: int) -> int:
    """Samples per read call of the streamed event detection of ``channels`` channels of
    ``rec`` (:data:`STREAM_READ`): one file decodes all its channels at each call."""
    decoded = rec.n_channels if len(rec.files) == 1 else channels
    return max(STREAM_BLOCK, min(STREAM_READ_CHANNEL, STREAM_READ // max(decoded, 1)))


#: Largest time of flight searched for a known signal, seconds (17 m at 343 m/s).
KNOWN_MAX_TOF = 0.05
#: Samples read before and after a known signal's window (streamed TOA detection).
KNOWN_PAD = 64
#: How long before a speaker's ``start_s`` its sound is searched (seconds): a ``start_s``
#: up to this much too late gives negative times of flight rather than a reflection.
LATE_SEARCH = 0.25
#: Times of flight below minus this many samples are negative (not detection noise).
NEGATIVE_TOL_SAMPLES = 2.0
#: Speeds of sound (m/s) outside this range are implausible for air (a warning).
PLAUSIBLE_SPEED = (300.0, 400.0)
#: Air temperatures (°C) outside this range are implausible for a recording (a warning).
PLAUSIBLE_TEMP = (-30.0, 50.0)
#: Everything ``process`` / ``detect`` may write (stale copies are removed from OUT).
OUTPUTS = (
    "positions.csv", "geometry.json", "arrivals.csv", "toa.csv", "tdoa.csv",
    "confidence.csv", "detection.json", "geometry.png", "residuals.png",
    "uncertainty.png", "timeline.png", "report.html", "view3d.html", "path.png", "tracks.png",
)  # fmt: skip
#: Inlier residual RMS (m) above which the chosen model is reported as doubtful.
RESIDUAL_WARN = 0.005


@dataclass(frozen=True)
class Summary:
    """The numbers of a processed recording, as named fields (SI units).

    Lengths are metres; ``None`` where a quantity is unknown (no reference, no
    covariance, ...). :meth:`rows` gives the labelled display table that the command line
    prints and the report shows; :meth:`to_dict` the JSON form (field names as keys).

    Attributes
    ----------
    mode : {"toa", "tdoa"}
    microphones, sources : int
        Numbers of nodes (including undetermined ones).
    coplanar_microphones : bool
    entries_observed, entries_total, inliers : int
        Entries of the (m, n) matrix: finite, all, used by the estimate.
    residual_rms_m : float
        RMS of the inlier residuals, metres (NaN without residuals).
    speed_of_sound_m_s : float
    speed_of_sound_source : str
        Where the speed of sound came from (option, session.toml, default).
    model : str or None
        The sub-model chosen (``Geometry.model``), when the solver recorded it.
    noise_m : float or None
        Estimated 1-sigma measurement noise, metres.
    mic_sigma_median_m, source_sigma_median_m : float or None
        Median over nodes of the 1-sigma position uncertainty ``sqrt(trace(cov))``, metres.
    rmse_mics_m, rmse_sources_m, rmse_all_m : float or None
        RMS error against ``reference.csv`` after alignment, metres.
    undetermined : tuple of str
        ``"name: reason"`` for each node whose position is not (fully) determined.
    warnings : tuple of str
    collinear_microphones : bool
        The microphones lie on a line (model ``*-receivers-collinear``).
    scene_dim : int
        2 when every node lies in one plane (session ``dim = 2`` or a ``*-planar-scene``
        model): the positions have z = 0.
    latency_s, latency_std_s : float or None
        TOA: the estimated (or given) delay common to every speaker between the sound
        card's output and input, seconds, and its 1-sigma (None when given or not used).
    receiver_delays_s, receiver_delays_std_s : tuple of float or None
        The constant delay per microphone (a channel's latency; TDOA: against the first
        microphone) and its 1-sigma, seconds, when kept (``--receiver-delays``,
        ``receiver_delays`` in ``session.toml``; absent from :meth:`to_dict` otherwise).
    devices : tuple of dict
        Recorders with their own clocks (``[[devices]]``): per device ``name``,
        ``offset_s`` and ``offset_std_s`` (its clock's start against the first device's,
        seconds), ``drift_ppm`` and ``drift_std_ppm`` (0 when not estimated),
        ``drift_estimated``. The first device is the time reference (all 0). Empty (and
        absent from :meth:`to_dict`) for one clock.
    frames, tracks : int or None
        Ambient sound (:mod:`pipeline.ambient`): the frames given to the solver and the
        tracked stretches of sound; None for onsets and speakers.
    """

    mode: str
    microphones: int
    sources: int
    coplanar_microphones: bool
    entries_observed: int
    entries_total: int
    inliers: int
    residual_rms_m: float
    speed_of_sound_m_s: float
    speed_of_sound_source: str = ""
    model: str | None = None
    noise_m: float | None = None
    mic_sigma_median_m: float | None = None
    source_sigma_median_m: float | None = None
    rmse_mics_m: float | None = None
    rmse_sources_m: float | None = None
    rmse_all_m: float | None = None
    undetermined: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    collinear_microphones: bool = False
    scene_dim: int = 3
    latency_s: float | None = None
    latency_std_s: float | None = None
    receiver_delays_s: tuple[float, ...] | None = None
    receiver_delays_std_s: tuple[float, ...] | None = None
    microphone_names: tuple[str, ...] = ()
    devices: tuple[dict[str, Any], ...] = ()
    frames: int | None = None
    tracks: int | None = None

    def rows(self) -> list[tuple[str, str]]:
        """(label, formatted value) pairs of the display table (CLI and report)."""

        def mm(x: float) -> str:
            return f"{1000 * x:.2f}"

        def cm(x: float) -> str:
            return f"{100 * x:.2f}"

        out = [
            ("mode", self.mode),
            ("microphones", str(self.microphones)),
            ("sources", str(self.sources)),
            ("coplanar microphones", str(self.coplanar_microphones)),
        ]
        if self.collinear_microphones:
            out.append(("collinear microphones", "True"))
        if self.scene_dim == 2:
            out.append(("scene dimension", "2 (every node in one plane, results at z = 0)"))
        if self.frames is not None:
            out.append(("ambient frames used", str(self.frames)))
        if self.tracks is not None:
            out.append(("ambient delay tracks", str(self.tracks)))
        if self.model:
            out.append(("model", self.model))
        out += [
            ("entries observed", str(self.entries_observed)),
            ("entries total", str(self.entries_total)),
            ("inliers", str(self.inliers)),
            ("residual RMS (mm)", mm(self.residual_rms_m)),
            ("speed of sound (m/s)", f"{self.speed_of_sound_m_s:.2f}"),
        ]
        for label, v, f in (
            ("estimated noise (mm)", self.noise_m, mm),
            ("mic 1-sigma, median (mm)", self.mic_sigma_median_m, mm),
            ("source 1-sigma, median (mm)", self.source_sigma_median_m, mm),
            ("RMSE vs reference, mics (cm)", self.rmse_mics_m, cm),
            ("RMSE vs reference, sources (cm)", self.rmse_sources_m, cm),
            ("RMSE vs reference, all (cm)", self.rmse_all_m, cm),
        ):
            if v is not None:
                out.append((label, f(v)))
        if self.latency_s is not None:
            sd = "" if self.latency_std_s is None else f" +- {1000 * self.latency_std_s:.4f}"
            out.append(("latency (ms)", f"{1000 * self.latency_s:.4f}{sd}"))
        if self.receiver_delays_s is not None:
            names = self.microphone_names or [f"mic{i + 1}" for i in
                                              range(len(self.receiver_delays_s))]  # fmt: skip
            each = (f"{n} {1000 * v:+.3f}" for n, v in zip(names, self.receiver_delays_s,
                                                          strict=True))  # fmt: skip
            out.append(("receiver delays (ms)", ", ".join(each)))
        for k, d in enumerate(self.devices):
            if k == 0:
                out.append((f"device {d['name']}", "time reference (offset 0, drift 0)"))
                continue
            out.append((f"device {d['name']}: offset (s)",
                        f"{d['offset_s']:+.7f} ± {d['offset_std_s']:.1e}"))  # fmt: skip
            drift = (f"{d['drift_ppm']:+.3f} ± {d['drift_std_ppm']:.3f}"
                     if d["drift_estimated"] else "not estimated")  # fmt: skip
            out.append((f"device {d['name']}: drift (ppm)", drift))
        if self.undetermined:  # nodes with the same reason on one line
            by: dict[str, list[str]] = {}
            for item in self.undetermined:
                name, _, why = item.partition(": ")
                by.setdefault(why, []).append(name)
            out.append(("undetermined", "; ".join(f"{', '.join(v)}: {k}" for k, v in by.items())))
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary with the field names as keys (NaN as ``None``; ``frames``
        and ``tracks`` only for ambient sound)."""
        d = dataclasses.asdict(self)
        if not self.devices:
            del d["devices"]
        if self.receiver_delays_s is None:
            for k in ("receiver_delays_s", "receiver_delays_std_s"):
                del d[k]
        del d["microphone_names"]  # the names of the rows above (positions.csv names them)
        for k in ("frames", "tracks"):
            if d[k] is None:
                del d[k]
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
            elif isinstance(v, tuple):
                d[k] = list(v)
        return d

    def _repr_html_(self) -> str:
        import html

        body = "".join(
            f"<tr><th style='text-align:left'>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>"
            for k, v in self.rows()
        )
        warn = "".join(f"<tr><td colspan='2'>warning: {html.escape(w)}</td></tr>"
                       for w in self.warnings)  # fmt: skip
        return f"<table class='soundgeom-summary'>{body}{warn}</table>"


@dataclass(repr=False)
class Result:
    """What :func:`process` found.

    Attributes
    ----------
    geometry : Geometry
        Microphones (receivers) and sources (senders), metres, in the frame of
        ``reference.csv`` when there is one; offsets (metres) in TDOA mode; residuals,
        inliers and covariances from bundle adjustment.
    mode : {"toa", "tdoa"}
    arrivals : ndarray, shape (m, n)
        Seconds on the recording's clock (TDOA: arrival times; TOA: times of flight).
    matrix : ndarray, shape (m, n)
        The solved matrix in metres (TOA distances or TDOA ``c * arrival``).
    confidence : ndarray, shape (m, n)
        Detector confidence in [0, 1].
    receiver_dim : int or None
        2 when the microphones were treated as coplanar.
    chain : list of str
        The solvers used, in order.
    summary : Summary
        The numbers of the printed summary table, as named fields.
    reference_receivers, reference_senders : ndarray, shape (m, 3) / (n, 3), optional
        Reference positions in the estimate's node order (NaN where unknown or where the
        row disagrees and was left out of the alignment), metres.
    detector : dict
        Detector settings (method, speed of sound and where it came from, warnings).
    out : Path or None
        Where the outputs were written.
    emission_s : ndarray, shape (n,), or None
        When each source emitted, seconds on the recording's clock: the speakers'
        ``start_s`` (TOA), ``offset / c`` (TDOA; NaN where undetermined).
    command : str or None
        The command line or Python call that produced the result (provenance).
    ambient : detectors.AmbientTDOA or None
        The ambient detector's frames, delays and tracks (continuous sound only).
    """

    geometry: Geometry
    mode: str
    arrivals: np.ndarray
    matrix: np.ndarray
    confidence: np.ndarray
    receiver_dim: int | None
    chain: list[str]
    summary: Summary
    reference_receivers: np.ndarray | None = None
    reference_senders: np.ndarray | None = None
    detector: dict[str, Any] = field(default_factory=dict)
    out: Path | None = None
    emission_s: np.ndarray | None = None
    command: str | None = None
    ambient: Any = None

    def __repr__(self) -> str:
        s = self.summary
        parts = [f"{s.mode.upper()}", f"{s.microphones} microphones", f"{s.sources} sources"]
        if s.coplanar_microphones:
            parts.append("coplanar microphones")
        line2 = [f"residual RMS {1000 * s.residual_rms_m:.3g} mm"]
        if s.noise_m is not None:
            line2.append(f"noise {1000 * s.noise_m:.3g} mm")
        if s.rmse_all_m is not None:
            line2.append(f"RMSE vs reference {100 * s.rmse_all_m:.3g} cm")
        elif s.rmse_mics_m is not None:
            line2.append(f"RMSE vs reference (mics) {100 * s.rmse_mics_m:.3g} cm")
        if s.undetermined:
            line2.append(f"{len(s.undetermined)} undetermined")
        tail = f",\n  out={str(self.out)!r}" if self.out is not None else ""
        return f"Result({', '.join(parts)},\n  {', '.join(line2)}{tail})"

    def _repr_html_(self) -> str:
        import html

        where = f" &rarr; <code>{html.escape(str(self.out))}</code>" if self.out else ""
        return (
            f"<div class='soundgeom-result'><b>soundgeom Result</b>{where}"
            f"{self.summary._repr_html_()}</div>"
        )

    def figure(self, **kw: Any):
        """The geometry figure (3-D view, top view when planar) as a matplotlib ``Figure``.

        Keyword arguments go to :func:`soundgeom.pipeline.plots.plot_geometry`. The
        caller's pyplot state and backend are not touched.
        """
        from .plots import plot_geometry

        kw.setdefault("reference_receivers", self.reference_receivers)
        kw.setdefault("reference_senders", self.reference_senders)
        kw.setdefault("sender_label", "speakers" if self.mode == "toa" else "claps")
        return plot_geometry(self.geometry, **kw)


# ------------------------------------------------------------------------ detection
def _streamed(rec: Recording, channels: int) -> bool:
    """Whether the recording is too long to hold ``channels`` channels in memory at once."""
    return not rec.loaded and channels * rec.n_samples > STREAM_SAMPLES


def _channels(rec: Recording, channels: list[int]) -> np.ndarray:
    """``rec.audio[channels]``, a view (no copy of the samples) for consecutive channels."""
    if channels and channels == list(range(channels[0], channels[-1] + 1)):
        return rec.audio[channels[0] : channels[-1] + 1]
    return rec.audio[channels]


def _early(sess: Session, j: int) -> float:
    """How long before speaker ``j``'s ``start_s`` its sound is searched, seconds.

    :data:`LATE_SEARCH`, less when another speaker started shortly before (at most half
    the gap, so that speaker's sound is not taken for this one's), never before 0.
    """
    t = sess.speakers[j].start_s
    gaps = [t - s.start_s for s in sess.speakers if s.start_s < t]
    return max(0.0, min([LATE_SEARCH, t, *(0.5 * g for g in gaps)]))


def _detect_toa(rec: Recording, mics: list[int]) -> tuple[np.ndarray, np.ndarray, dict]:
    """Times of flight (m, n) in seconds and a confidence, per listed speaker.

    A long recording is read only around each emission (the detector looks at most
    ``len(signal) + max_tof`` past the start), so it never has to fit in memory. The
    search starts up to :data:`LATE_SEARCH` before each ``start_s`` (:func:`_early`), so a
    ``start_s`` that is too late shows as negative times of flight, not as a reflection.
    """
    sess = rec.session
    cols, conf = [], []
    loop = sess.loopback
    chans = mics if loop is None else [*mics, loop]
    streamed = _streamed(rec, len(chans))
    settings = {"method": "known-signal matched filter", "loopback": loop}
    for j, spk in enumerate(sess.speakers):
        if not 0 <= spk.start_s < rec.duration:
            raise InputError(
                f"speaker {spk.name}: start_s = {spk.start_s:g} s lies outside the recording "
                f"(0 .. {rec.duration:.4g} s): check its start_s in session.toml"
            )
        pre = _early(sess, j)
        t0 = spk.start_s - pre
        if streamed:
            s0 = int(np.floor(t0 * rec.fs))
            w0 = max(s0 - KNOWN_PAD, 0)
            w1 = s0 + len(spk.audio) + int(np.ceil((KNOWN_MAX_TOF + pre) * rec.fs)) + KNOWN_PAD
            audio, start = rec.read(w0, w1, chans), t0 - w0 / rec.fs
        else:
            audio, start = rec.audio[chans], t0
        k = detectors.detect_known(
            audio,
            rec.fs,
            spk.audio,
            np.array([start]),
            max_tof=KNOWN_MAX_TOF + pre,
            loopback=None if loop is None else len(mics),
            full_output=True,
        )
        cols.append(k.tof[:, 0] - (pre if loop is None else 0.0))
        conf.append(np.clip(k.peak[:, 0], 0.0, 1.0))
    return np.column_stack(cols), np.column_stack(conf), settings


def _detect_tdoa(
    rec: Recording, mics: list[int], max_delay: float | None
) -> tuple[np.ndarray, np.ndarray, dict]:
    if _streamed(rec, len(mics)):  # block by block: memory bounded by the block size
        from soundgeom.detectors.stream import detect_events_read

        block = stream_read_block(rec, len(mics))
        with rec.reader(mics) as read:  # decoded straight into the detector's buffer
            ev = detect_events_read(read, rec.fs, len(mics), block=block, max_delay=max_delay)
    else:
        ev = detectors.detect_events(_channels(rec, mics), rec.fs, max_delay=max_delay)
    settings = {
        "method": "onsets + association + GCC-PHAT",
        "max_delay_s": max_delay,
        "rejected_candidates": int(ev.rejected),
    }
    return ev.times, ev.confidence, settings


def _detect_sources(rec: Recording, mics: list[int], max_delay: float | None):
    """TDOA: onset events, or continuous sound (``sources`` in session.toml; "auto":
    ambient when the onsets are too few, :func:`pipeline.ambient.too_few_onsets`)."""
    how = rec.session.sources or "auto"
    stream = _streamed(rec, len(mics))
    if how == "ambient":
        return ambient.detect_ambient(rec, mics, max_delay, block=STREAM_BLOCK, stream=stream)
    arrivals, conf, settings = _detect_tdoa(rec, mics, max_delay)
    if how == "auto" and ambient.too_few_onsets(arrivals):
        n = int(arrivals.shape[1])
        return ambient.detect_ambient(rec, mics, max_delay, block=STREAM_BLOCK, stream=stream,
                                      onsets=n)  # fmt: skip
    return arrivals, conf, settings


def _enough_mics(mics: list[int], mode: str) -> None:
    if len(mics) < MIN_MICS[mode]:
        raise InputError(
            f"too few microphones for any solver: {len(mics)} (need at least "
            f"{MIN_MICS[mode]} in {mode.upper()} mode)"
        )


def _names(rec: Recording, channels: list[int]) -> str:
    return ", ".join(rec.mic_name(ch) for ch in channels)


def _note(notes: list[str], msg: str) -> None:
    """Record a warning for the summary and report, and show it once."""
    if msg not in notes:
        notes.append(msg)
        log.warning("warning: %s", msg)


def _detector_note(w: Warning, names: list[str]) -> str:
    """A detector warning in the user's words: channels named as the microphones are."""
    if isinstance(w, detectors.PolarityWarning):
        return "; ".join(
            f"{names[c]} arrives with inverted polarity in {k} of {n} events (a swapped "
            "microphone cable?): its delays were measured with the polarity corrected"
            for c, k, n in zip(w.channels, w.events, w.of, strict=True)
        )
    return str(w)


def _envelope(rec: Recording, mics: list[int], max_points: int = 4000):
    """Peak envelope of the microphone channels and its rate: (m, k) array, Hz."""
    if not _streamed(rec, len(mics)):
        return _channels(rec, mics), float(rec.fs)
    hop = max(1, rec.n_samples // max_points)
    parts = []
    block = max(STREAM_BLOCK // hop, 1) * hop
    for b in rec.blocks(mics, block):
        k = b.shape[1] // hop
        if k:
            parts.append(np.abs(b[:, : k * hop]).reshape(len(mics), k, hop).max(axis=2))
    return np.concatenate(parts, axis=1), rec.fs / hop


# ------------------------------------------------------------------------ solving
def _solve(
    M: np.ndarray,
    mode: str,
    hint: int | None,
    chain: list[str],
    seed: int = 0,
    dim: int = 3,
    latency: bool | str = False,
    receiver_delays: bool | str = "auto",
) -> Geometry:
    """Geometry of the matrix: :func:`soundgeom.solvers.calibrate` chooses the sub-model."""
    from soundgeom.solvers import calibrate

    g = calibrate(M, mode, dim=dim, receiver_dim=hint, seed=seed, latency=latency,
                  receiver_delays=receiver_delays)  # fmt: skip
    if dim == 2:  # the session's 2-D scene
        g.metadata["scene_dim"] = 2
    choice = g.metadata["model_choice"]
    how = "given" if choice["forced"] else "chosen by the information criterion"
    chain.append(f"solvers.calibrate: {g.model} ({how})")
    solver = g.metadata.get("solver", f"{mode}.calibrate")
    problem = g.metadata.get("minimal_problem", "")
    chain.append(f"{solver} ({problem} RANSAC + bundle adjustment)")
    return g


def _rms(res: np.ndarray | None) -> float:
    if res is None:
        return math.nan
    r = res[np.isfinite(res)]
    return float(np.sqrt(np.mean(r**2))) if r.size else math.nan


# ------------------------------------------------------------------ reference frame
def _reference_arrays(
    rec: Recording, g: Geometry, mode: str
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Reference positions in the estimate's node order (NaN where unknown)."""
    ref = rec.reference
    if ref is None:
        return None, None
    pos = dict(zip(ref.names, ref.positions))
    R = np.array([pos.get(n, [np.nan] * 3) for n in g.receiver_names], dtype=float)
    if mode == "toa":
        S = np.array([pos.get(n, [np.nan] * 3) for n in g.sender_names], dtype=float)
        return R, S
    # events have no names in the reference: match them geometrically after aligning on
    # the microphones (an assignment with a 0.5 m gate)
    _, cand = ref.select(("clap", "speaker"))
    S = np.full((g.n, 3), np.nan)
    ok = np.isfinite(R).all(axis=1)
    if len(cand) == 0 or ok.sum() < 4:
        return R, S
    from scipy.optimize import linear_sum_assignment

    T = robust_procrustes(g.receivers[ok], R[ok], reflection=True).transform
    best = None
    # coplanar microphones leave the mirror image across their plane undetermined: try both
    for flip in (False, True):
        src = g.senders.copy()
        if flip:
            c0 = g.receivers[ok].mean(axis=0)
            normal = np.linalg.svd(g.receivers[ok] - c0)[2][-1]
            src -= 2.0 * ((src - c0) @ normal)[:, None] * normal
        cost = np.linalg.norm(T.apply(src)[:, None, :] - cand[None, :, :], axis=2)
        cost[~np.isfinite(cost)] = 0.5  # an undetermined source is matched to nothing
        rows, cols = linear_sum_assignment(np.minimum(cost, 0.5))
        score = float(np.minimum(cost[rows, cols], 0.5).sum())
        if best is None or score < best[0]:
            best = (score, rows, cols, cost)
        if g.receiver_dim is None or g.receiver_dim >= g.dim:
            break  # a 3-D array fixes the mirror
    _, rows, cols, cost = best
    for i, j in zip(rows, cols):
        if cost[i, j] < 0.5:
            S[i] = cand[j]
    return R, S


# ------------------------------------------------------------- speaker consistency
def _negative_times(
    rec: Recording, mics: list[int], tof: np.ndarray, conf: np.ndarray, notes: list[str]
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Speakers whose times of flight are negative: named with the likely cause.

    Before any solver runs. Most (or every) speaker negative is an error: with a loopback
    channel it is probably the wrong channel, else the start times are late together.
    Otherwise those speakers are returned (and named); :func:`_process` estimates and
    removes their offsets (:mod:`soundgeom.pipeline.consistency`).
    """
    sess = rec.session
    tol = NEGATIVE_TOL_SAMPLES / rec.fs
    neg = (np.nan_to_num(tof, nan=0.0) < -tol).any(axis=0)
    if not neg.any():
        return tof, conf, []
    cols = [int(j) for j in np.flatnonzero(neg)]
    names = ", ".join(sess.speakers[j].name for j in cols)
    n, loop = tof.shape[1], sess.loopback
    lowest = -1000 * float(np.nanmin(tof))
    if loop is not None and len(cols) >= max(2, n / 2):
        raise InputError(
            f"times of flight are negative for speaker(s) {names} (down to -{lowest:.1f} "
            f"ms): the sound reaches microphones before it reaches the loopback channel "
            f"{loop} ({rec.channel_names[loop]}), so loopback = {loop} in session.toml is "
            "probably not the channel that records the speaker output"
        )
    if n - len(cols) < 3:
        every = "every speaker" if len(cols) == n else f"speaker(s) {names}"
        raise InputError(
            f"times of flight are negative for {every} (down to -{lowest:.1f} ms): the "
            "sounds arrive before their start_s, so the start_s in session.toml are too "
            "late (or the output latency was counted twice"
            + (", or the loopback channel is wrong)" if loop is not None else ")")
            + f"; too few other speakers ({n - len(cols)}) to estimate the error"
        )
    for j in cols:
        t = tof[:, j]
        k = int((t < -tol).sum())
        _note(
            notes,
            f"{sess.speakers[j].name}: times of flight are negative (down to "
            f"{1000 * float(np.nanmin(t)):.1f} ms on {k} of {int(np.isfinite(t).sum())} "
            "microphones): it sounded before its start_s (start_s too late, or an output "
            "latency or loopback error)",
        )
    return tof, conf, cols


def _speaker_note(name: str, o, c: float, start: float, corrected: bool) -> str:
    ms = 1000 * o.offset_m / c
    what = "later" if ms > 0 else "earlier"
    cause = "early" if ms > 0 else "late"
    msg = (
        f"{name} sounded {abs(ms):.2f} ms {what} than its start_s = {start:g} s says "
        f"(its times of flight disagree with the other speakers by {100 * o.offset_m:+.1f} "
        f"cm, {abs(o.offset_m) / max(o.sigma_m, 1e-12):.0f} sigma): start_s {cause}, an "
        "output latency of that speaker, or a wrong loopback channel"
    )
    if corrected:
        msg += f"; corrected: taken as emitted at {start + ms / 1000:.4f} s"
    return msg


def _check_speakers(det: Detection, M: np.ndarray, g: Geometry | None, hint, notes, seed: int = 0):
    """Per-speaker consistency (TOA): offsets estimated and, when large, removed.

    With ``g`` None (before the first solve) only the speakers with negative times of
    flight are estimated. Returns the corrected matrix and the offsets removed (metres).
    """
    from .consistency import speaker_offsets

    sess, c = det.recording.session, det.c
    shifts = np.zeros(M.shape[1])
    if g is None:
        late = det.settings.get("late_speakers", [])
        if not late:
            return M, shifts
        found = speaker_offsets(M, receiver_dim=hint, forced=late, seed=seed)
        if len(found) < len(late):
            names = ", ".join(sess.speakers[j].name for j in late)
            raise InputError(
                f"speaker(s) {names}: negative times of flight, and their error cannot be "
                "estimated from the other speakers: check their start_s in session.toml"
            )
    else:
        if g.residuals is None or M.shape[1] < 4:
            return M, shifts
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            col = np.sqrt(np.nanmean(g.residuals**2, axis=0))
        S = g.senders if g.dim == 3 else None
        found = speaker_offsets(M, receiver_dim=hint, column_rms=col, senders=S, seed=seed)
    for o in found:
        fix = g is None or o.large
        spk = sess.speakers[o.index]
        _note(notes, _speaker_note(spk.name, o, c, spk.start_s, fix))
        if fix:
            shifts[o.index] = o.offset_m
    return M - shifts, shifts


def _reference_notes(cmp_, g: Geometry, notes: list[str]) -> bool:
    """Name the reference rows the robust alignment left out; False: do not use it."""
    rows = [(g.receiver_names[i], e) for i, e in enumerate(cmp_.receiver_errors)
            if cmp_.receiver_outliers is not None and cmp_.receiver_outliers[i]]  # fmt: skip
    rows += [(g.sender_names[j], e) for j, e in enumerate(cmp_.sender_errors)
             if cmp_.sender_outliers is not None and cmp_.sender_outliers[j]]  # fmt: skip
    n_ref = int((~np.isnan(cmp_.receiver_errors)).sum() + (~np.isnan(cmp_.sender_errors)).sum())
    t = cmp_.threshold or 0.0
    listed = ", ".join(f"{name} (off by {e:.3g} m)" if np.isfinite(e) else
                       f"{name} (off by more than 1e300 m)" for name, e in rows[:4])  # fmt: skip
    if len(rows) > 4:
        listed += f" and {len(rows) - 4} more"
    if not cmp_.trusted:
        _note(notes, f"reference.csv is not used: only {n_ref - len(rows)} of its {n_ref} rows "
              f"agree with the estimate within {100 * t:.0f} cm (disagreeing: {listed}): "
              "positions stay in the solver's frame")  # fmt: skip
        return False
    if rows:
        msg = (f"reference.csv row(s) {listed} disagree with the other {n_ref - len(rows)} "
               f"rows (by more than {100 * t:.0f} cm): left out of the alignment")  # fmt: skip
        for kind, a, b in cmp_.swapped:
            names = g.receiver_names if kind == "receiver" else g.sender_names
            msg += (f"; {names[a]} and {names[b]} look swapped (exchanging their reference "
                    "rows makes both agree: two channels or cables exchanged?)")  # fmt: skip
        _note(notes, msg)
    return True


# ------------------------------------------------------------------------ detect
@dataclass
class Detection:
    """Arrival times of a recording folder (the first half of :func:`process`)."""

    recording: Recording
    mics: list[int]
    mode: str
    c: float
    arrivals: np.ndarray
    confidence: np.ndarray
    settings: dict[str, Any]

    @property
    def matrix(self) -> np.ndarray:
        """Metres: TOA distances or TDOA ``c * arrival``, shape (m, n)."""
        return self.c * self.arrivals

    @property
    def receiver_names(self) -> list[str]:
        """The microphones' names, tied to their channels (:meth:`Recording.mic_name`)."""
        return [self.recording.mic_name(ch) for ch in self.mics]

    @property
    def sender_names(self) -> list[str]:
        """The speakers' session names (TOA), else ``event1`` ... ``eventN``."""
        if self.mode == "toa":
            return [s.name for s in self.recording.session.speakers]
        kind = "frame" if ambient.is_ambient(self.settings) else "event"
        return [f"{kind}{j + 1}" for j in range(self.arrivals.shape[1])]


def _aperture_delay(rec: Recording, c: float) -> float | None:
    """Largest inter-microphone delay (s) from the reference microphones, with 20 % margin.

    None (the detector's default) without a reference: the aperture is then unknown.
    """
    if rec.reference is None:
        return None
    _, mic_pos = rec.reference.select("mic")
    if len(mic_pos) < 2:
        return None
    span = float(np.max(np.linalg.norm(mic_pos[:, None] - mic_pos[None], axis=2)))
    return 1.2 * span / c + 1e-3


def _implausible_speed(c: float) -> bool:
    """Outside :data:`PLAUSIBLE_SPEED` (sound in air, about -50 to 125 °C)."""
    return not PLAUSIBLE_SPEED[0] <= c <= PLAUSIBLE_SPEED[1]


def _speed_fix(source: str) -> str:
    """Where to correct the speed of sound, by where it came from."""
    return {
        "command line": "check --speed-of-sound (the speed_of_sound argument)",
        "temperature": "check temperature_c in session.toml",
        "temperature+humidity": "check temperature_c in session.toml",
    }.get(source, "check speed_of_sound in session.toml")


def _speed_words(source: str, sess) -> str:
    """Where the speed of sound came from (the ``speed_of_sound_source`` code), in words."""
    words = {
        "command line": "given on the command line / as an argument",
        "given": "session.toml: speed_of_sound",
        "temperature": f"session.toml: temperature_c = {sess.temperature_c} °C (dry air)",
        "temperature+humidity": f"session.toml: temperature_c = {sess.temperature_c} °C, "
        f"humidity_pct = {sess.humidity_pct} % (Cramer 1993)",
        "default": "default (343 m/s; session.toml gives neither speed_of_sound nor temperature_c)",
    }
    return words.get(source, source)


def _check_out(folder: Path, out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"the output {out} exists and is not a folder")
    try:
        inside = out.resolve().is_relative_to(folder.resolve())
    except OSError:
        inside = False
    if inside:
        raise InputError(f"the output folder {out} must not be inside the recording {folder}")


#: ``Recording.path`` of a recording built from arrays.
IN_MEMORY = Path("<arrays>")


def from_arrays(
    audio: np.ndarray,
    fs: int,
    session: Session | dict[str, Any] | str | None = None,
    *,
    signals: dict[str, np.ndarray] | None = None,
    reference: Reference | str | None = None,
) -> Recording:
    """A :class:`Recording` of audio already in memory (what a folder would hold).

    Parameters
    ----------
    audio : ndarray, shape (channels, samples)
        Samples, float in [-1, 1].
    fs : int
        Sample rate, Hz.
    session : Session, dict or str, optional
        What ``session.toml`` would say: a :class:`Session`, the parsed table, or the TOML
        text. None: an empty session (TDOA, every channel a microphone).
    signals : dict of str to ndarray, optional
        Each speaker's emitted mono signal (at ``fs``), by speaker name or by its
        ``signal`` entry; needed for speakers whose ``audio`` is not set.
    reference : Reference or str, optional
        Known positions: a :class:`Reference` or the text of a ``reference.csv``.

    Raises
    ------
    RecordingError
        Bad shapes, sample rate, session, missing speaker signals.
    """
    x = np.asarray(audio, dtype=float)
    if x.ndim != 2 or x.shape[1] == 0:
        raise RecordingError(f"audio must have shape (channels, samples), got {x.shape}")
    if not np.isfinite(x).all():
        raise RecordingError("audio has non-finite samples")
    if isinstance(fs, bool) or not float(fs).is_integer() or fs <= 0:
        raise RecordingError(f"fs must be a positive whole number of Hz, got {fs!r}")
    if session is None:
        sess = Session()
    elif isinstance(session, Session):
        sess = session
    else:
        sess = parse_session(session, n_channels=x.shape[0])
    for spk in sess.speakers:
        if spk.audio is None:
            sig = (signals or {}).get(spk.name, (signals or {}).get(spk.signal))
            if sig is None:
                raise RecordingError(f"no signal for speaker {spk.name!r}: pass signals=")
            spk.audio = np.asarray(sig, dtype=float).reshape(-1)
    ref = parse_reference(reference) if isinstance(reference, str) else reference
    return Recording(
        path=IN_MEMORY, fs=int(fs), channel_names=[f"ch{i}" for i in range(x.shape[0])],
        session=sess, reference=ref, frames=x.shape[1], _audio=x,
    )  # fmt: skip


def detect(
    folder: str | Path | Recording | None = None,
    out: str | Path | None = None,
    *,
    speed_of_sound: float | None = None,
    max_delay: float | None = None,
) -> Detection:
    """Read a recording folder and detect its arrival times (``soundgeom detect``).

    ``folder`` may also be a :class:`Recording` already in memory (:func:`from_arrays`).
    With ``out``, writes ``arrivals.csv`` (seconds), ``toa.csv`` or ``tdoa.csv`` (metres,
    the input of ``soundgeom solve``), ``confidence.csv`` and ``detection.json``.

    Raises
    ------
    InputError
        Bad input: the folder, its audio or session (a :class:`RecordingError`), the
        detector's input (:class:`soundgeom.detectors.DetectorError`), too few microphones.
    SolveError
        Nothing was detected.
    """
    if isinstance(folder, Recording):
        rec, folder = folder, folder.path
    else:
        folder = DEMO if folder is None else Path(folder)
        if out is not None:
            _check_out(folder, Path(out))
        rec = read_folder(folder)
    sess = rec.session
    mode = sess.mode
    c = float(speed_of_sound) if speed_of_sound is not None else sess.c()
    if not (math.isfinite(c) and c > 0):
        raise InputError(f"speed of sound must be a positive number of m/s, got {c}")
    mics = rec.mic_channels
    _enough_mics(mics, mode)
    notes: list[str] = []
    source = "command line" if speed_of_sound is not None else sess.c_source
    if _implausible_speed(c):
        _note(notes, f"speed of sound {c:g} m/s is implausible for air "
              f"({PLAUSIBLE_SPEED[0]:g}-{PLAUSIBLE_SPEED[1]:g} m/s) and positions scale with "
              f"it: {_speed_fix(source)}")  # fmt: skip
    t = sess.temperature_c
    if speed_of_sound is None and t is not None and not PLAUSIBLE_TEMP[0] <= t <= PLAUSIBLE_TEMP[1]:
        _note(notes, f"temperature_c = {t:g} °C in session.toml is implausible for a "
              f"recording ({PLAUSIBLE_TEMP[0]:g}...{PLAUSIBLE_TEMP[1]:g} °C): a typo, or "
              "Fahrenheit?")  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", detectors.DetectorWarning)
        while True:  # a silent channel is left out (named), not fatal
            try:
                if mode == "toa":
                    arrivals, conf, settings = _detect_toa(rec, mics)
                else:
                    if max_delay is None:
                        max_delay = _aperture_delay(rec, c)
                    if rec.devices:  # recorders with their own clocks
                        from .devices_ambient import detect_devices_sources

                        arrivals, conf, settings = detect_devices_sources(rec, mics, max_delay)
                    else:
                        arrivals, conf, settings = _detect_sources(rec, mics, max_delay)
                break
            except detectors.SilentChannelError as exc:
                dead = [mics[i] for i in exc.channels]
                mics = [ch for ch in mics if ch not in dead]
                _note(notes, f"{_names(rec, dead)} silent (all samples zero): left out")
                _enough_mics(mics, mode)
            except detectors.DetectorError as exc:
                raise detectors.DetectorError(f"detection: {exc}") from exc
    drop = np.zeros(len(mics), dtype=bool)
    for w in caught:
        if isinstance(w.message, detectors.DuplicateChannelWarning):
            for grp in w.message.groups:  # keep the first of identical channels
                drop[grp[1:]] = True
                _note(
                    notes,
                    f"{_names(rec, [mics[i] for i in grp[1:]])} "
                    f"{'carries' if len(grp) == 2 else 'carry'} the same audio as "
                    f"{rec.mic_name(mics[grp[0]])} (a duplicated or mis-routed channel?): "
                    "left out",
                )
        elif issubclass(w.category, detectors.DetectorWarning):
            _note(notes, _detector_note(w.message, [rec.mic_name(ch) for ch in mics]))
    if drop.any():
        mics = [ch for ch, d in zip(mics, drop, strict=True) if not d]
        arrivals, conf = arrivals[~drop], conf[~drop]
        _enough_mics(mics, mode)
    empty = ~np.isfinite(arrivals).any(axis=1)
    if empty.any() and not empty.all():  # a dead channel: nothing detected on it
        dead = [ch for ch, e in zip(mics, empty, strict=True) if e]
        _note(notes, f"{_names(rec, dead)}: no arrivals detected (dead channel?): left out")
        mics = [ch for ch, e in zip(mics, empty, strict=True) if not e]
        arrivals, conf = arrivals[~empty], conf[~empty]
        _enough_mics(mics, mode)
    if arrivals.shape[1] == 0 or not np.isfinite(arrivals).any():
        what = "no events detected" if mode == "tdoa" else "no speaker arrivals detected"
        raise SolveError(f"{what} in {folder}")
    late: list[int] = []
    if mode == "toa":
        arrivals, conf, late = _negative_times(rec, mics, arrivals, conf, notes)
    settings["speed_of_sound"] = c
    settings["speed_of_sound_source"] = source
    settings["warnings"] = notes
    settings["late_speakers"] = late
    det = Detection(rec, mics, mode, c, arrivals, conf, settings)
    if out is not None:
        with staged_dir(Path(out), owned=OUTPUTS) as tmp:
            _write_matrices(tmp, mode, arrivals, det.matrix, conf,
                            det.receiver_names, det.sender_names)  # fmt: skip
            info = {"mode": mode, "microphone_channels": mics, **ambient.public(settings)}
            write_text(tmp / "detection.json", json.dumps(info, indent=2) + "\n")
    return det


# ---------------------------------------------------------------------------- main
def process(
    folder: str | Path | Recording | None = None,
    out: str | Path | None = None,
    *,
    audio: np.ndarray | None = None,
    fs: int | None = None,
    session: Session | dict[str, Any] | str | None = None,
    signals: dict[str, np.ndarray] | None = None,
    reference: Reference | str | None = None,
    receiver_dim: int | None = None,
    speed_of_sound: float | None = None,
    max_delay: float | None = None,
    plots: bool = True,
    command: str | None = None,
    seed: int = 0,
    receiver_delays: bool | str | None = None,
) -> Result:
    """Geometry of a recording folder, end to end.

    Parameters
    ----------
    folder : path or Recording, optional
        A recording folder (see ``docs/recording-folder.md``); the bundled demo when None
        (and no ``audio``).
    out : path, optional
        Output folder (written atomically; must not be inside ``folder``). Nothing is
        written when None.
    audio, fs, session, signals, reference
        Instead of a folder, audio already in memory: ``audio`` (channels, samples) at
        ``fs`` Hz, with what ``session.toml`` and ``reference.csv`` would say (see
        :func:`from_arrays`). Same code path as a folder.
    receiver_dim : int, optional
        Override: 1 when the microphones lie on a line, 2 in a plane, 3 when they do not.
        Default: the session's hint, else chosen by :func:`soundgeom.solvers.calibrate`.
    speed_of_sound : float, optional
        m/s; default from the session (or 343 m/s).
    max_delay : float, optional
        Largest inter-microphone delay in seconds for event association (TDOA).
    plots : bool
        Write the figures, ``report.html`` and ``view3d.html``.
    command : str, optional
        How the run was asked for, recorded in the report's provenance (the command line
        passes its own); default: this Python call.
    seed : int
        Randomness of the robust estimator (RANSAC sampling of
        :func:`soundgeom.solvers.calibrate`).
    receiver_delays : bool or "auto", optional
        A constant delay per microphone (``calibrate(receiver_delays=...)``): "auto" kept
        when the criterion says they pay and the data determine them, True always, False
        never. Default: ``receiver_delays`` of ``session.toml``, else "auto".

    Returns
    -------
    Result

    Raises
    ------
    InputError
        Bad input: folder, audio, session, too few microphones, a matrix too small for the
        requested model (a :class:`ValueError`).
    SolveError
        The data cannot be solved: no events, degenerate geometry
        (:class:`soundgeom.errors.DegenerateError`), no model found.
    """
    if audio is not None:
        if folder is not None:
            raise InputError("give either a folder or audio arrays, not both")
        if fs is None:
            raise InputError("audio needs its sample rate: fs=")
        folder = from_arrays(audio, fs, session, signals=signals, reference=reference)
    elif fs is not None or session is not None or signals is not None or reference is not None:
        raise InputError("fs, session, signals and reference go with audio=")
    if not isinstance(folder, Recording):
        folder = DEMO if folder is None else Path(folder)
    if receiver_dim is not None and receiver_dim not in (1, 2, 3):
        raise InputError(
            f"receiver_dim must be 1 (collinear microphones), 2 (coplanar) or 3, got {receiver_dim}"
        )
    if out is not None and not isinstance(folder, Recording):
        _check_out(folder, Path(out))
    steps = Steps(["read + detect", "solve + refine", "align", "write"], desc="process")
    try:
        res = _process(folder, out, steps, receiver_dim, speed_of_sound, max_delay, plots,
                       command or _python_call(folder, out, receiver_dim, speed_of_sound,
                                               max_delay, plots, seed, receiver_delays),
                       seed=seed, receiver_delays=receiver_delays)  # fmt: skip
        return res
    finally:
        steps.close()


def _python_call(folder, out, receiver_dim, speed_of_sound, max_delay, plots, seed=0,
                 receiver_delays=None) -> str:  # fmt: skip
    """The Python call that :func:`process` was given, as text (report provenance)."""
    kw = {"receiver_dim": receiver_dim, "speed_of_sound": speed_of_sound,
          "max_delay": max_delay, "plots": plots, "seed": seed or None,
          "receiver_delays": receiver_delays}  # fmt: skip
    args = [repr(str(folder)), repr(None if out is None else str(out))]
    args += [f"{k}={v!r}" for k, v in kw.items() if v is not None and not (k == "plots" and v)]
    return f"soundgeom.pipeline.process.process({', '.join(args)})"


def _process(folder, out, steps, receiver_dim, speed_of_sound, max_delay, plots, command,
             seed=0, receiver_delays=None) -> Result:  # fmt: skip
    det = detect(folder, speed_of_sound=speed_of_sound, max_delay=max_delay)
    steps.done("read + detect")
    rec, mics, mode, c = det.recording, det.mics, det.mode, det.c
    arrivals, conf, sess = det.arrivals, det.confidence, det.recording.session
    hint = receiver_dim
    if hint is None and sess.receiver_dim is not None:
        if sess.receiver_dim not in (1, 2, 3):
            raise RecordingError(
                f"session.toml: receiver_dim = {sess.receiver_dim} is not supported by "
                "'process' (use 1 for collinear microphones, 2 for coplanar or 3)"
            )
        hint = sess.receiver_dim
    dim = sess.dim or 3
    if hint is not None and hint > dim:
        raise RecordingError(f"receiver_dim = {hint} exceeds the session's dim = {dim}")
    M = c * arrivals
    lat = sess.latency_s if mode == "toa" else None
    # Without a loopback channel an output latency is unknown: by default it is fitted and
    # kept when the information criterion says it pays for its parameter ("auto"); forced by
    # latency_s = "estimate" (measured: forcing it moves the two real table experiments away
    # from their reference, 1.01 -> 2.36 cm and 3.93 -> 5.01 cm; docs/recording-folder.md).
    if lat is None and mode == "toa" and sess.loopback is None:
        lat = "auto"
    estimate_latency: bool | str = True if lat == "estimate" else "auto" if lat == "auto" else False
    if mode == "toa" and not estimate_latency and lat:  # a known latency: removed
        M = M - c * float(lat)
    # per-microphone delays: the argument (--receiver-delays), else session.toml, else auto
    delays = receiver_delays if receiver_delays is not None else sess.receiver_delays
    delays = "auto" if delays is None else delays
    if delays not in (True, False, "auto"):
        raise InputError(f"receiver_delays must be True, False or 'auto', got {delays!r}")
    chain: list[str] = []
    notes = list(det.settings.get("warnings", []))
    what = "speakers" if mode == "toa" else "events"
    shifts = np.zeros(M.shape[1])
    try:
        if mode == "toa":
            M, shifts = _check_speakers(det, M, None, hint, notes, seed)
        if rec.devices:
            from . import devices

            if delays is True:
                raise InputError(
                    "receiver delays and [[devices]] are exclusive (device clocks are delays)"
                )
            g = devices.solve(M, rec, mics, hint, chain, seed, dim)
        else:
            g = _solve(M, mode, hint, chain, seed, dim, estimate_latency, delays)
        if mode == "toa":  # per speaker, on the matrix with the common latency removed
            common = g.latency_m or 0.0
            M, more = _check_speakers(det, M - common, g, hint, notes, seed)
            M = M + common
            if more.any():
                shifts = shifts + more
                chain.clear()
                g = _solve(M, mode, hint, chain, seed, dim, estimate_latency, delays)
        p = g.receiver_dim
    except (InputError, SolveError) as exc:
        if _implausible_speed(c):  # the solver's own advice would mislead
            raise SolveError(
                f"no geometry fits {len(mics)} microphones x {M.shape[1]} {what} with a speed "
                f"of sound of {c:g} m/s, which is implausible for air ({PLAUSIBLE_SPEED[0]:g}-"
                f"{PLAUSIBLE_SPEED[1]:g} m/s): {_speed_fix(det.settings['speed_of_sound_source'])}"
            ) from exc
        if isinstance(exc, SolveError):
            raise
        raise InputError(f"{len(mics)} microphones x {M.shape[1]} {what}: {exc}") from exc
    placed = np.isfinite(g.receivers).all(axis=1)
    if placed.sum() < 3 or not np.isfinite(g.senders).all(axis=1).any():
        raise SolveError(
            f"only {int(placed.sum())} of {g.m} microphones could be placed: the data do not "
            "determine the geometry"
        )
    steps.done("solve + refine")
    g = g.padded(3)
    if scene_dim(g) == 2 and (p is None or p >= 2):  # microphones in the scene's plane
        p = g.receiver_dim = 2
    g.receiver_names = det.receiver_names
    g.sender_names = det.sender_names
    amb = det.settings.pop("_ambient", None)
    ref_r, ref_s = _reference_arrays(rec, g, mode)
    cmp_ = None
    for w in undetermined_warnings(g):
        _note(notes, w)
    if ref_r is not None and np.isfinite(ref_r).all(axis=1).sum() < 3:
        notes.append(
            "reference.csv is not used: fewer than 3 of its rows are named like the "
            f"microphones ({', '.join(g.receiver_names[:3])}, ...)"
        )
        log.warning("warning: %s", notes[-1])
        ref_r = ref_s = None
    if ref_r is not None and p == 1 and scene_dim(g) == 3:  # known up to a rotation:
        cmp_ = compare_axial(g, ref_r, ref_s, robust=True)  # the axis stays (axial frame)
        ref_r, ref_s = cmp_.reference.receivers, cmp_.reference.senders
    elif ref_r is not None:
        cmp_ = compare(g, Geometry(ref_r, ref_s), reflection=True, robust=True)
    if cmp_ is not None:
        if not _reference_notes(cmp_, g, notes):
            cmp_ = ref_r = ref_s = None
        else:  # the rows left out are not drawn or compared
            ref_r = np.where(cmp_.receiver_outliers[:, None], np.nan, ref_r)
            ref_s = np.where(cmp_.sender_outliers[:, None], np.nan, ref_s)
    if cmp_ is not None:
        meta = g.metadata
        g = cmp_.estimate
        g.metadata = meta
    c_words = _speed_words(det.settings.get("speed_of_sound_source", ""), sess)
    summary = _summary(g, M, mode, p, cmp_, c, c_words)
    if mode == "toa" and g.latency_m is not None:  # estimated (forced or kept by evidence)
        std = g.latency_std_m
        summary = dataclasses.replace(
            summary,
            latency_s=float(g.latency_m) / c,
            latency_std_s=float(std) / c if std is not None else None,
        )
    elif mode == "toa" and lat not in (None, "auto", "estimate"):  # given and removed
        summary = dataclasses.replace(summary, latency_s=float(lat))
    tried = g.metadata.get("model_choice", {}).get("latency")
    if tried and not tried.get("estimated"):
        est = tried.get("latency_m")
        what = "" if est is None else f" ({1000 * est / c:+.3f} ms)"
        chain.append(f"output latency: fitted{what}, not kept (the criterion prefers none)")
    elif tried:
        chain.append("output latency: estimated (kept by the information criterion)")
    rd = g.metadata.get("model_choice", {}).get("receiver_delays")
    if g.receiver_delays_m is not None:
        how = "kept by the information criterion" if rd else "asked for"
        chain.append(f"receiver delays: estimated ({how})")
        summary = dataclasses.replace(
            summary,
            receiver_delays_s=tuple(float(v) / c for v in g.receiver_delays_m),
            receiver_delays_std_s=tuple(float(v) / c for v in g.receiver_delays_std_m),
            microphone_names=tuple(g.receiver_names or ()),
        )
    elif rd:
        why = rd.get("reason") or rd.get("error") or "the criterion prefers none"
        chain.append(f"receiver delays: fitted, not kept ({why})")
    if rec.devices:
        from .devices import summary_devices

        summary = dataclasses.replace(summary, devices=summary_devices(g, c))
    if summary.residual_rms_m > RESIDUAL_WARN:
        notes.append(
            f"residual RMS {1000 * summary.residual_rms_m:.1f} mm is large for the chosen model "
            f"({chain[0] if chain else mode}): check the detections, or the set-up "
            "(for example coplanar speakers rather than coplanar microphones)"
        )
        log.warning("warning: %s", notes[-1])
    if notes:
        summary = dataclasses.replace(summary, warnings=tuple(notes))
    if amb is not None:
        summary = dataclasses.replace(summary, frames=amb.n, tracks=amb.n_tracks)
    g.metadata.update(
        {
            "solver_chain": chain,
            "mode": mode,
            "receiver_dim": p,
            "speed_of_sound": c,
            "speed_of_sound_source": det.settings["speed_of_sound_source"],
            "detector": det.settings,
            "folder": str(rec.path),
            "versions": _versions(),
            "command": command,
            "summary": summary.to_dict(),
        }
    )
    res = Result(g, mode, arrivals, M, conf, p, chain, summary, ref_r, ref_s, det.settings,
                 command=command, ambient=amb)  # fmt: skip
    res.emission_s = _emission_times(g, mode, sess, c)
    if mode == "toa":
        res.emission_s = res.emission_s + shifts / c
    steps.done("align")
    if out is not None:
        _write_outputs(res, rec, mics, Path(out), plots)
        res.out = Path(out)
    steps.done("write")
    return res


def _noise(g: Geometry) -> float | None:
    """The estimated noise: ``Geometry.noise_m``, else what the solver chain recorded."""
    if g.noise_m is not None:
        return float(g.noise_m)
    # until every solver fills noise_m: toa/tdoa.calibrate record "sigma_m"
    v = g.metadata.get("sigma_m")
    return None if v is None or not np.isfinite(v) else float(v)


def _median_sigma(cov: np.ndarray | None) -> float | None:
    if cov is None:
        return None
    sd = np.sqrt(np.trace(cov, axis1=1, axis2=2))
    sd = sd[np.isfinite(sd)]
    return float(np.median(sd)) if sd.size else None


def _summary(
    g: Geometry, M: np.ndarray, mode: str, p: int | None, cmp_, c: float, c_source: str
) -> Summary:
    obs = np.isfinite(M)
    inl = g.inliers if g.inliers is not None else obs
    rmse: dict[str, float | None] = {"mics": None, "sources": None, "all": None}
    if cmp_ is not None:
        rmse["mics"] = float(cmp_.receiver_rmse)
        if np.isfinite(cmp_.sender_errors).any():
            rmse["sources"] = float(cmp_.sender_rmse)
            rmse["all"] = float(cmp_.rmse)
    return Summary(
        mode=mode,
        microphones=g.m,
        sources=g.n,
        coplanar_microphones=bool(p == 2),
        entries_observed=int(obs.sum()),
        entries_total=int(M.size),
        inliers=int((inl & obs).sum()),
        residual_rms_m=_rms(np.where(inl, g.residuals, np.nan))
        if g.residuals is not None
        else math.nan,
        speed_of_sound_m_s=float(c),
        speed_of_sound_source=c_source,
        model=g.model,
        noise_m=_noise(g),
        mic_sigma_median_m=_median_sigma(g.receiver_cov),
        source_sigma_median_m=_median_sigma(g.sender_cov),
        rmse_mics_m=rmse["mics"],
        rmse_sources_m=rmse["sources"],
        rmse_all_m=rmse["all"],
        undetermined=undetermined_nodes(g),
        collinear_microphones=bool(p == 1),
        scene_dim=scene_dim(g),
    )


#: Distributions whose versions the provenance records (besides soundgeom and Python).
VERSIONED = ("numpy", "scipy", "soundfile", "librosa", "matplotlib", "pyroomacoustics")


def _emission_times(g: Geometry, mode: str, sess, c: float) -> np.ndarray | None:
    """Seconds on the recording's clock per source: ``start_s`` (TOA), ``offset / c`` (TDOA)."""
    if mode == "toa":
        return np.array([s.start_s for s in sess.speakers], dtype=float)
    return None if g.offsets is None else np.asarray(g.offsets, dtype=float) / c


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"soundgeom": __version__, "python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def summary_json(res: Result) -> str:
    """``soundgeom process --json``: the summary, with the emission times (seconds, by
    source name), where the speed of sound came from and the output folder, as JSON."""
    g = res.geometry
    d: dict[str, Any] = res.summary.to_dict()
    if res.emission_s is not None:
        d["emission_s"] = dict(zip(g.sender_names, res.emission_s.tolist()))
    d["out"] = None if res.out is None else str(res.out)
    return json_text(d)


def format_summary(res: Result) -> str:
    """The summary as an aligned two-column table (the command line's output)."""
    return "\n".join(f"  {k:<34} {v}" for k, v in res.summary.rows())


# -------------------------------------------------------------------------- output
def _write_matrices(tmp: Path, mode, arrivals, matrix, conf, mic_names, src_names) -> None:
    """``arrivals.csv``, ``toa.csv`` / ``tdoa.csv`` and ``confidence.csv``, labelled:
    microphone names in the first column, speaker / event names in the header."""
    names = {"row_names": mic_names, "col_names": src_names, "corner": "mic"}
    write_matrix(tmp / "arrivals.csv", arrivals, **names)
    write_matrix(tmp / f"{mode}.csv", matrix, **names)
    write_matrix(tmp / "confidence.csv", conf, fmt="%.4f", **names)


def _write_outputs(res: Result, rec: Recording, mics: list[int], out: Path, plots: bool) -> None:
    g = res.geometry
    kind = "speaker" if res.mode == "toa" else "clap"
    with staged_dir(out, owned=OUTPUTS) as tmp:
        write_positions(tmp / "positions.csv", g, receiver_kind="mic", sender_kind=kind,
                        emission_s=res.emission_s)  # fmt: skip
        emission = None if res.emission_s is None else dict(zip(g.sender_names, res.emission_s))
        write_text(
            tmp / "geometry.json",
            geometry_json(
                g,
                speed_of_sound=g.metadata.get("speed_of_sound"),
                speed_of_sound_source=g.metadata.get("speed_of_sound_source"),
                emission_s=emission,
            ),
        )
        _write_matrices(tmp, res.mode, res.arrivals, res.matrix, res.confidence,
                        g.receiver_names, g.sender_names)  # fmt: skip
        if plots:
            _write_figures(res, rec, mics, tmp)


def _write_figures(res: Result, rec: Recording, mics: list[int], tmp: Path) -> None:
    """The figures, ``report.html`` (figures embedded) and ``view3d.html`` into ``tmp``."""
    from .plots import plot_geometry, plot_timeline
    from .plots_refine import plot_residuals, plot_uncertainty
    from .report import write_report
    from .view3d import write_view3d

    g = res.geometry
    sender_label = "speakers" if res.mode == "toa" else "frames" if res.ambient else "claps"
    plot_geometry(
        g,
        tmp / "geometry.png",
        reference_receivers=res.reference_receivers,
        reference_senders=res.reference_senders,
        title=f"{rec.path.name}: {res.mode.upper()}, {g.m} microphones, {g.n} sources",
        sender_label=sender_label,
        view="top" if res.summary.scene_dim == 2 else (
            "axial" if res.summary.collinear_microphones else None),
    )  # fmt: skip
    if g.residuals is not None:
        plot_residuals(g, tmp / "residuals.png", title="residuals (measured - model)")
    if g.receiver_cov is not None and g.sender_cov is not None:
        plot_uncertainty(g, tmp / "uncertainty.png", title="1-sigma uncertainty")
    arr = res.arrivals
    emis = None
    if res.mode == "toa":  # draw absolute arrival times on the recording clock
        starts = np.array([s.start_s for s in rec.session.speakers])
        arr = arr + starts[None, :]
        emis = starts if res.emission_s is None else res.emission_s
    if res.ambient is not None:  # a frame's sound reaches the microphones at its time
        arr = res.arrivals if rec.devices else res.ambient.times[None, :] + res.arrivals
        _ambient_figures(res, rec, tmp)
    env, env_fs = _envelope(rec, mics)
    plot_timeline(env, env_fs, arr, tmp / "timeline.png", channel_names=g.receiver_names,
                  emissions=emis)  # fmt: skip
    write_view3d(tmp / "view3d.html", res, title=rec.path.name)
    write_report(tmp / "report.html", res, rec)


def _ambient_figures(res: Result, rec: Recording, tmp: Path) -> None:
    """``path.png`` (the recovered source path) and ``tracks.png`` (delays per pair)."""
    g = res.geometry
    ref_path = None
    if res.reference_receivers is not None and rec.reference is not None:
        _, ref_path = rec.reference.select(("speaker", "clap"))
        ref_path = ref_path if len(ref_path) else None
    ambient.plot_path(g, res.ambient.times, tmp / "path.png", reference_path=ref_path,
                      reference_receivers=res.reference_receivers,
                      title=f"{rec.path.name}: source path ({g.n} frames)")  # fmt: skip
    fs = res.detector.get("fs", rec.fs)  # the frames' rate (on devices: the first one used)
    ambient.plot_tracks(res.ambient, fs, tmp / "tracks.png", channel_names=g.receiver_names)
