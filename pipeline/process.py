"""Process a recording folder end to end: audio -> arrival times -> geometry -> report.

:func:`process` is the Python face of ``soundgeom process``. Steps:

1. read the folder (:func:`pipeline.recording.read_folder`);
2. detect: known-signal times of flight when ``session.toml`` lists speakers (TOA), else
   sound events (TDOA);
3. choose the model and solver: the microphones' dimension comes from the
   ``receiver_dim`` hint of the session when given, else it is estimated from the data
   (coplanar microphones -> the lower-dimensional solvers);
4. robust initialization and bundle adjustment with uncertainty;
5. alignment to ``reference.csv`` when present (rigid, mirror allowed; each speaker's
   mirror image in the microphone plane resolved in the coplanar case);
6. outputs, written atomically to OUT, never into the folder.
"""

from __future__ import annotations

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
from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare, procrustes

from .atomic import staged_dir, write_text
from .errors import CLIError
from .progress import Steps
from .recording import Recording, RecordingError, read_folder
from .tables import write_matrix, write_positions

__all__ = ["DEMO", "Result", "estimate_receiver_dim", "process"]

log = logging.getLogger("soundgeom")

#: The bundled demo recording (package data ``fixtures/demo``).
DEMO = fixture("demo")
#: Smallest number of microphones any solver accepts (TOA: 4 with >= 10 speakers; TDOA: 6
#: with >= 8 events in 3-D).
MIN_MICS = {"toa": 4, "tdoa": 6}
#: Recordings with more samples than this (channels x samples used) are processed without
#: reading them whole: events block by block, speaker arrivals from windows (~0.5 GB float64).
STREAM_SAMPLES = 1 << 26
#: Block length (samples) of the streamed event detection.
STREAM_BLOCK = 1 << 16
#: Largest time of flight searched for a known signal, seconds (17 m at 343 m/s).
KNOWN_MAX_TOF = 0.05
#: Samples read before and after a known signal's window (streamed TOA detection).
KNOWN_PAD = 64
#: Everything ``process`` / ``detect`` may write (stale copies are removed from OUT).
OUTPUTS = (
    "positions.csv", "geometry.json", "arrivals.csv", "toa.csv", "tdoa.csv",
    "confidence.csv", "detection.json", "geometry.png", "residuals.png",
    "uncertainty.png", "timeline.png", "report.html",
)  # fmt: skip
#: Inlier residual RMS (m) above which the chosen model is reported as doubtful.
RESIDUAL_WARN = 0.005
#: Relative size of the 3rd singular value of the double-compacted squared-distance matrix
#: below which the microphones count as coplanar.
PLANAR_TOL = 0.02


@dataclass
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
    summary : dict
        The numbers of the printed summary table.
    out : Path or None
        Where the outputs were written.
    """

    geometry: Geometry
    mode: str
    arrivals: np.ndarray
    matrix: np.ndarray
    confidence: np.ndarray
    receiver_dim: int | None
    chain: list[str]
    summary: dict[str, Any]
    reference_receivers: np.ndarray | None = None
    reference_senders: np.ndarray | None = None
    detector: dict[str, Any] = field(default_factory=dict)
    out: Path | None = None


# ------------------------------------------------------------------------ detection
def _streamed(rec: Recording, channels: int) -> bool:
    """Whether the recording is too long to hold ``channels`` channels in memory at once."""
    return not rec.loaded and channels * rec.n_samples > STREAM_SAMPLES


def _detect_toa(rec: Recording, mics: list[int]) -> tuple[np.ndarray, np.ndarray, dict]:
    """Times of flight (m, n) in seconds and a confidence, per listed speaker.

    A long recording is read only around each emission (the detector looks at most
    ``len(signal) + max_tof`` past the start), so it never has to fit in memory.
    """
    sess = rec.session
    cols, conf = [], []
    loop = sess.loopback
    chans = mics if loop is None else [*mics, loop]
    streamed = _streamed(rec, len(chans))
    settings = {"method": "known-signal matched filter", "loopback": loop}
    for spk in sess.speakers:
        if streamed:
            s0 = int(np.floor(spk.start_s * rec.fs))
            w0 = max(s0 - KNOWN_PAD, 0)
            w1 = s0 + len(spk.audio) + int(np.ceil(KNOWN_MAX_TOF * rec.fs)) + KNOWN_PAD
            audio, start = rec.read(w0, w1, chans), spk.start_s - w0 / rec.fs
        else:
            audio, start = rec.audio[chans], spk.start_s
        k = detectors.detect_known(
            audio,
            rec.fs,
            spk.audio,
            np.array([start]),
            max_tof=KNOWN_MAX_TOF,
            loopback=None if loop is None else len(mics),
            full_output=True,
        )
        cols.append(k.tof[:, 0])
        conf.append(np.clip(k.peak[:, 0], 0.0, 1.0))
    return np.column_stack(cols), np.column_stack(conf), settings


def _detect_tdoa(
    rec: Recording, mics: list[int], max_delay: float | None
) -> tuple[np.ndarray, np.ndarray, dict]:
    if _streamed(rec, len(mics)):  # block by block: memory bounded by the block size
        ev = detectors.detect_events_stream(
            rec.blocks(mics, STREAM_BLOCK), rec.fs, channels=len(mics), max_delay=max_delay
        )
    else:
        ev = detectors.detect_events(rec.audio[mics], rec.fs, max_delay=max_delay)
    settings = {
        "method": "onsets + association + GCC-PHAT",
        "max_delay_s": max_delay,
        "rejected_candidates": int(ev.rejected),
    }
    return ev.times, ev.confidence, settings


def _envelope(rec: Recording, mics: list[int], max_points: int = 4000):
    """Peak envelope of the microphone channels and its rate: (m, k) array, Hz."""
    if not _streamed(rec, len(mics)):
        return rec.audio[mics], float(rec.fs)
    hop = max(1, rec.n_samples // max_points)
    parts = []
    block = max(STREAM_BLOCK // hop, 1) * hop
    for b in rec.blocks(mics, block):
        k = b.shape[1] // hop
        if k:
            parts.append(np.abs(b[:, : k * hop]).reshape(len(mics), k, hop).max(axis=2))
    return np.concatenate(parts, axis=1), rec.fs / hop


# ------------------------------------------------------------------- model choice
def estimate_receiver_dim(D: np.ndarray) -> int | None:
    """2 when a TOA matrix has the rank of a planar configuration, else None.

    Uses the double-compacted matrix ``T[i, j] = d_ij^2 - d_i0^2 - d_0j^2 + d_00^2`` (rows
    and columns with missing entries dropped), whose rank is the smaller of the dimensions
    spanned by the receivers and by the senders: 3 in general, 2 when either side is
    coplanar. Which side it is cannot be told from the rank; :func:`process` fits both.

    Parameters
    ----------
    D : ndarray, shape (m, n)
        Distances in metres, NaN where missing.
    """
    D2 = np.asarray(D, dtype=float) ** 2
    rows = np.isfinite(D2).all(axis=1)
    cols = np.isfinite(D2[rows]).all(axis=0)
    D2 = D2[rows][:, cols]
    if D2.shape[0] < 5 or D2.shape[1] < 4:
        return None
    T = D2[1:, 1:] - D2[1:, :1] - D2[:1, 1:] + D2[0, 0]
    sv = np.linalg.svd(T, compute_uv=False)
    return 2 if sv[2] < PLANAR_TOL * sv[0] else None


def _planarity(points: np.ndarray) -> float:
    """Thickness of a point set: smallest over largest principal standard deviation."""
    X = points - points.mean(axis=0)
    sv = np.linalg.svd(X, compute_uv=False)
    return float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0


# ------------------------------------------------------------------------ solving
def _toa_planar(D: np.ndarray, chain: list[str]) -> Geometry:
    """Receivers coplanar, senders in 3-D: linear solver + robust bundle adjustment."""
    from soundgeom.solvers import toa
    from soundgeom.solvers.refine import bundle_adjust

    if np.isnan(D).any():
        g = toa.calibrate(D, dim=3, receiver_dim=2)
        chain.append("toa.calibrate (RANSAC over the lower-dimensional solver, p=2)")
        return g
    sols = toa.solve_lower_dim(D, 2, clamp_heights=True)
    if not sols:
        hint = toa.diagnose_lower_dim(D, 2)
        raise DegenerateError(hint or "the linear TOA solver found no real solution")
    chain.append("toa.solve_lower_dim (p=2)")
    ref = bundle_adjust(D, sols[0], model="toa", receiver_dim=2, loss="huber")
    chain.append(f"refine.bundle_adjust (toa, receiver_dim=2, huber): {ref.message}")
    g = ref.geometry
    g.metadata["sigma"] = ref.sigma
    return g


def _swap(g: Geometry) -> Geometry:
    """Exchange the roles of receivers and senders (TOA is symmetric in them)."""
    t = lambda a: None if a is None else a.T  # noqa: E731
    return Geometry(
        receivers=g.senders, senders=g.receivers, residuals=t(g.residuals),
        inliers=t(g.inliers), receiver_cov=g.sender_cov, sender_cov=g.receiver_cov,
        metadata=g.metadata,
    )  # fmt: skip


def _solve_toa(D: np.ndarray, hint: int | None, chain: list[str]) -> tuple[Geometry, int | None]:
    """TOA geometry; ``hint`` 2 (coplanar microphones), 3 (general) or None (choose)."""
    from soundgeom.solvers import toa

    if hint == 2:
        return _toa_planar(D, chain), 2
    if hint == 3 or estimate_receiver_dim(D) != 2:
        g = toa.calibrate(D, dim=3)
        chain.append("toa.calibrate (RANSAC + bundle adjustment, 3-D)")
        return g, None
    # The TOA matrix has the rank of a planar configuration: the microphones or the
    # speakers are coplanar (the rank cannot tell which). Fit each model and keep the one
    # that explains the data; a planar model is preferred when it fits as well as 3-D.
    cands: list[tuple[float, str, Geometry, int | None, list[str]]] = []
    for label, fit in (
        ("microphones coplanar", lambda c: (_toa_planar(D, c), 2)),
        ("speakers coplanar", lambda c: (_swap(_toa_planar(D.T, c)), None)),
        ("3-D", lambda c: (toa.calibrate(D, dim=3), None)),
    ):
        sub: list[str] = []
        try:
            g, p = fit(sub)
        except (DegenerateError, InputError) as exc:
            log.info("TOA model '%s' not used: %s", label, exc)
            continue
        penalty = 1.0 if label != "3-D" else 1.5
        cands.append((penalty * _rms(g.residuals), label, g, p, sub))
    if not cands:
        raise DegenerateError("no TOA model fits: the microphones or speakers are degenerate")
    _, label, g, p, sub = min(cands, key=lambda c: c[0])
    chain.append(f"model chosen by residual: {label} (TOA matrix has planar rank)")
    chain.extend(sub)
    return g, p


def _solve_tdoa(Z: np.ndarray, hint: int | None, chain: list[str]) -> tuple[Geometry, int | None]:
    """TDOA geometry; ``hint`` 2 (coplanar microphones), 3 (general) or None (choose)."""
    from soundgeom.solvers import tdoa

    if hint == 2:
        g = tdoa.calibrate(Z, dim=3, receiver_dim=2)
        chain.append("tdoa.calibrate (receiver_dim=2)")
        return g, 2
    try:
        g = tdoa.calibrate(Z, dim=3)
    except DegenerateError as exc:
        if hint == 3:
            raise
        log.info("3-D TDOA calibration failed (%s); trying coplanar microphones", exc)
        g = tdoa.calibrate(Z, dim=3, receiver_dim=2)
        chain.append("tdoa.calibrate (receiver_dim=2, after the 3-D solver failed)")
        return g, 2
    chain.append("tdoa.calibrate (dim=3)")
    if hint is None and _planarity(g.receivers) < PLANAR_TOL:
        try:
            g2 = tdoa.calibrate(Z, dim=3, receiver_dim=2)
        except (DegenerateError, InputError):
            return g, None
        if _rms(g2.residuals) <= 1.2 * _rms(g.residuals):
            chain.append("tdoa.calibrate (receiver_dim=2: the microphones came out coplanar)")
            return g2, 2
    return g, None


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

    T = procrustes(g.receivers[ok], R[ok], reflection=True)
    best = None
    # coplanar microphones leave the mirror image across their plane undetermined: try both
    for flip in (False, True):
        src = g.senders.copy()
        if flip:
            c0 = g.receivers[ok].mean(axis=0)
            normal = np.linalg.svd(g.receivers[ok] - c0)[2][-1]
            src -= 2.0 * ((src - c0) @ normal)[:, None] * normal
        cost = np.linalg.norm(T.apply(src)[:, None, :] - cand[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(np.minimum(cost, 0.5))
        score = float(np.minimum(cost[rows, cols], 0.5).sum())
        if best is None or score < best[0]:
            best = (score, rows, cols, cost)
        if _planarity(g.receivers[ok]) > PLANAR_TOL:
            break  # a 3-D array fixes the mirror
    _, rows, cols, cost = best
    for i, j in zip(rows, cols):
        if cost[i, j] < 0.5:
            S[i] = cand[j]
    return R, S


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


def _check_out(folder: Path, out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise CLIError(f"the output {out} exists and is not a folder")
    try:
        inside = out.resolve().is_relative_to(folder.resolve())
    except OSError:
        inside = False
    if inside:
        raise CLIError(f"the output folder {out} must not be inside the recording {folder}")


def detect(
    folder: str | Path | None = None,
    out: str | Path | None = None,
    *,
    speed_of_sound: float | None = None,
    max_delay: float | None = None,
) -> Detection:
    """Read a recording folder and detect its arrival times (``soundgeom detect``).

    With ``out``, writes ``arrivals.csv`` (seconds), ``toa.csv`` or ``tdoa.csv`` (metres,
    the input of ``soundgeom solve``), ``confidence.csv`` and ``detection.json``.

    Raises
    ------
    CLIError
        Exit code 2 for bad input, 1 when nothing is detected.
    """
    folder = DEMO if folder is None else Path(folder)
    if out is not None:
        _check_out(folder, Path(out))
    try:
        rec = read_folder(folder)
    except RecordingError as exc:
        raise CLIError(str(exc)) from None
    sess = rec.session
    mode = sess.mode
    c = float(speed_of_sound) if speed_of_sound is not None else sess.c()
    if not (math.isfinite(c) and c > 0):
        raise CLIError(f"speed of sound must be a positive number of m/s, got {c}")
    mics = rec.mic_channels
    if len(mics) < MIN_MICS[mode]:
        raise CLIError(
            f"too few microphones for any solver: {len(mics)} (need at least "
            f"{MIN_MICS[mode]} in {mode.upper()} mode)"
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", detectors.ClippingWarning)
        try:
            if mode == "toa":
                arrivals, conf, settings = _detect_toa(rec, mics)
            else:
                if max_delay is None:
                    max_delay = _aperture_delay(rec, c)
                arrivals, conf, settings = _detect_tdoa(rec, mics, max_delay)
        except detectors.DetectorError as exc:
            raise CLIError(f"detection: {exc}") from None
        except RecordingError as exc:  # an audio file that fails mid-way
            raise CLIError(str(exc)) from None
    notes = []
    for w in caught:
        msg = str(w.message)
        if issubclass(w.category, detectors.ClippingWarning) and msg not in notes:
            notes.append(msg)
            log.warning("warning: %s", msg)
    if arrivals.shape[1] == 0 or not np.isfinite(arrivals).any():
        what = "no events detected" if mode == "tdoa" else "no speaker arrivals detected"
        raise CLIError(f"{what} in {folder}", code=1)
    settings["speed_of_sound"] = c
    settings["warnings"] = notes
    det = Detection(rec, mics, mode, c, arrivals, conf, settings)
    if out is not None:
        with staged_dir(Path(out), owned=OUTPUTS) as tmp:
            write_matrix(tmp / "arrivals.csv", arrivals)
            write_matrix(tmp / f"{mode}.csv", det.matrix)
            write_matrix(tmp / "confidence.csv", conf, fmt="%.4f")
            info = {"mode": mode, "microphone_channels": mics, **settings}
            write_text(tmp / "detection.json", json.dumps(info, indent=2) + "\n")
    return det


# ---------------------------------------------------------------------------- main
def process(
    folder: str | Path | None = None,
    out: str | Path | None = None,
    *,
    receiver_dim: int | None = None,
    speed_of_sound: float | None = None,
    max_delay: float | None = None,
    plots: bool = True,
) -> Result:
    """Geometry of a recording folder, end to end.

    Parameters
    ----------
    folder : path, optional
        A recording folder (see ``docs/recording-folder.md``); the bundled demo when None.
    out : path, optional
        Output folder (written atomically; must not be inside ``folder``). Nothing is
        written when None.
    receiver_dim : int, optional
        Override: 2 when the microphones lie in a plane, 3 when they do not. Default: the
        session's hint, else estimated from the data.
    speed_of_sound : float, optional
        m/s; default from the session (or 343 m/s).
    max_delay : float, optional
        Largest inter-microphone delay in seconds for event association (TDOA).
    plots : bool
        Write the figures and ``report.html``.

    Returns
    -------
    Result

    Raises
    ------
    CLIError
        With exit code 2 for bad input (folder, audio, session, too few microphones) and
        1 when the data cannot be solved (no events, degenerate geometry).
    """
    folder = DEMO if folder is None else Path(folder)
    if receiver_dim is not None and receiver_dim not in (2, 3):
        raise CLIError(f"receiver_dim must be 2 (coplanar microphones) or 3, got {receiver_dim}")
    if out is not None:
        _check_out(folder, Path(out))
    steps = Steps(["read + detect", "solve + refine", "align", "write"], desc="process")
    try:
        return _process(folder, out, steps, receiver_dim, speed_of_sound, max_delay, plots)
    finally:
        steps.close()


def _process(folder, out, steps, receiver_dim, speed_of_sound, max_delay, plots) -> Result:
    det = detect(folder, speed_of_sound=speed_of_sound, max_delay=max_delay)
    steps.done("read + detect")
    rec, mics, mode, c = det.recording, det.mics, det.mode, det.c
    arrivals, conf, sess = det.arrivals, det.confidence, det.recording.session
    hint = receiver_dim
    if hint is None and sess.receiver_dim is not None:
        if sess.receiver_dim not in (2, 3):
            raise CLIError(
                f"session.toml: receiver_dim = {sess.receiver_dim} is not supported by "
                "'process' (use 2 for coplanar microphones or 3)"
            )
        hint = sess.receiver_dim
    M = c * arrivals
    chain: list[str] = []
    what = "speakers" if mode == "toa" else "events"
    try:
        if mode == "toa":
            g, p = _solve_toa(M, hint, chain)
        else:
            g, p = _solve_tdoa(M, hint, chain)
    except DegenerateError as exc:
        raise CLIError(f"cannot solve: {exc}", code=1) from None
    except InputError as exc:
        raise CLIError(
            f"cannot solve {len(mics)} microphones x {M.shape[1]} {what}: {exc}"
        ) from None
    if not np.isfinite(g.points).all():
        raise CLIError("cannot solve: the solution has non-finite coordinates", code=1)
    steps.done("solve + refine")
    g = g.padded(3)
    g.receiver_names = [f"mic{i + 1}" for i in range(g.m)]
    if mode == "toa":
        g.sender_names = [s.name for s in sess.speakers]
    else:
        g.sender_names = [f"event{j + 1}" for j in range(g.n)]
    ref_r, ref_s = _reference_arrays(rec, g, mode)
    cmp_ = None
    notes = list(det.settings.get("warnings", []))
    if ref_r is not None and np.isfinite(ref_r).all(axis=1).sum() < 3:
        notes.append(
            "reference.csv is not used: fewer than 3 of its rows are named like the "
            f"microphones ({', '.join(g.receiver_names[:3])}, ...)"
        )
        log.warning("warning: %s", notes[-1])
        ref_r = ref_s = None
    if ref_r is not None:
        cmp_ = compare(g, Geometry(ref_r, ref_s), reflection=True)
        meta = g.metadata
        g = cmp_.estimate
        g.metadata = meta
    summary = _summary(g, M, mode, p, cmp_, c)
    if summary["residual RMS (mm)"] > 1000 * RESIDUAL_WARN:
        notes.append(
            f"residual RMS {summary['residual RMS (mm)']:.1f} mm is large for the chosen model "
            f"({chain[0] if chain else mode}): check the detections, or the set-up "
            "(for example coplanar speakers rather than coplanar microphones)"
        )
        log.warning("warning: %s", notes[-1])
    if notes:
        summary["warnings"] = notes
    g.metadata.update(
        {
            "solver_chain": chain,
            "mode": mode,
            "receiver_dim": p,
            "speed_of_sound": c,
            "detector": det.settings,
            "folder": str(folder),
            "versions": _versions(),
            "summary": summary,
        }
    )
    res = Result(g, mode, arrivals, M, conf, p, chain, summary, ref_r, ref_s, det.settings)
    steps.done("align")
    if out is not None:
        _write_outputs(res, rec, mics, Path(out), plots)
        res.out = Path(out)
    steps.done("write")
    return res


def _summary(g: Geometry, M: np.ndarray, mode: str, p: int | None, cmp_, c: float) -> dict:
    obs = np.isfinite(M)
    inl = g.inliers if g.inliers is not None else obs
    s: dict[str, Any] = {
        "mode": mode,
        "microphones": g.m,
        "sources": g.n,
        "coplanar microphones": bool(p == 2),
        "entries observed": int(obs.sum()),
        "entries total": int(M.size),
        "inliers": int((inl & obs).sum()),
        "residual RMS (mm)": 1000 * _rms(np.where(inl, g.residuals, np.nan))
        if g.residuals is not None
        else math.nan,
        "speed of sound (m/s)": c,
    }
    sig = g.metadata.get("sigma")
    if sig is not None:
        s["estimated noise (mm)"] = 1000 * float(sig)
    if g.receiver_cov is not None:
        tr = np.sqrt(np.trace(g.receiver_cov, axis1=1, axis2=2))
        s["mic 1-sigma, median (mm)"] = 1000 * float(np.median(tr))
    if cmp_ is not None:
        s["RMSE vs reference, mics (cm)"] = 100 * cmp_.receiver_rmse
        if np.isfinite(cmp_.sender_errors).any():
            s["RMSE vs reference, sources (cm)"] = 100 * cmp_.sender_rmse
            s["RMSE vs reference, all (cm)"] = 100 * cmp_.rmse
    return s


def _versions() -> dict[str, str]:
    import scipy

    return {
        "soundgeom": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }


def format_summary(res: Result) -> str:
    """The summary as an aligned two-column table."""
    lines = []
    for k, v in res.summary.items():
        if k == "warnings":
            continue
        if isinstance(v, float):
            v = f"{v:.2f}"
        lines.append(f"  {k:<34} {v}")
    return "\n".join(lines)


# -------------------------------------------------------------------------- output
def _write_outputs(res: Result, rec: Recording, mics: list[int], out: Path, plots: bool) -> None:
    g = res.geometry
    kind = "speaker" if res.mode == "toa" else "clap"
    with staged_dir(out, owned=OUTPUTS) as tmp:
        write_positions(tmp / "positions.csv", g, receiver_kind="mic", sender_kind=kind)
        write_text(tmp / "geometry.json", json.dumps(g.to_dict(), indent=2) + "\n")
        write_matrix(tmp / "arrivals.csv", res.arrivals)
        write_matrix(tmp / f"{res.mode}.csv", res.matrix)
        write_matrix(tmp / "confidence.csv", res.confidence, fmt="%.4f")
        if plots:
            from .plots import plot_geometry, plot_timeline
            from .plots_refine import plot_residuals, plot_uncertainty
            from .report import write_report

            plot_geometry(
                tmp / "geometry.png",
                g,
                reference_receivers=res.reference_receivers,
                reference_senders=res.reference_senders,
                title=f"{rec.path.name}: {res.mode.upper()}, {g.m} microphones, {g.n} sources",
                sender_label="speakers" if res.mode == "toa" else "events",
            )
            if g.residuals is not None:
                plot_residuals(g, tmp / "residuals.png", title="residuals (measured - model)")
            if g.receiver_cov is not None and g.sender_cov is not None:
                plot_uncertainty(g, tmp / "uncertainty.png", title="1-sigma uncertainty")
            arr = res.arrivals
            emis = None
            if res.mode == "toa":  # draw absolute arrival times on the recording clock
                starts = np.array([s.start_s for s in rec.session.speakers])
                arr = arr + starts[None, :]
                emis = starts
            env, env_fs = _envelope(rec, mics)
            plot_timeline(
                tmp / "timeline.png",
                env,
                env_fs,
                arr,
                channel_names=g.receiver_names,
                emissions=emis,
            )
            write_report(tmp / "report.html", res, rec)
