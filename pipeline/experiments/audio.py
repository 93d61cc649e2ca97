"""End-to-end experiments from simulated audio (``soundgeom reproduce table-audio|claps``).

- ``table-audio``: the table experiment re-created as audio (7 microphones on a table, 4
  speakers on the same sound card, the geometry of the real experiment 1), rendered in a
  reverberant room and processed from the WAV/FLAC files.
- ``claps``: the TDOA paper's real-data protocol on synthetic recordings: five clap
  recordings with the same 8 microphones, each processed independently; the average
  distance of every microphone to its mean position across recordings (the paper reports
  2.60 cm on its real data) and the error against the truth.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare, procrustes

from ..atomic import staged_dir, write_text
from ..process import Result, process
from ..progress import progress
from ..tables import markdown_table
from . import experiment


def _truth_errors(res: Result, folder: Path) -> dict[str, float]:
    """RMSE (m) of microphones / sources / all against truth.json, rigid + mirror."""
    from ..recording import read_folder

    truth = read_folder(folder, load_signals=False).truth_geometry()
    g = res.geometry
    ref_s = res.reference_senders
    if ref_s is None:
        ref_s = np.full((g.n, 3), np.nan)
    t = Geometry(truth.receivers, ref_s)
    c = compare(g, t, reflection=True)
    return {"mics": c.receiver_rmse, "sources": c.sender_rmse, "all": c.rmse}


# --------------------------------------------------------------------- table-audio
def table_audio(
    work: Path, *, seed: int = 0, rt60: float = 0.4, snr_db: float = 30.0, fs: int = 48000
) -> tuple[Result, dict[str, float]]:
    """Render the table set-up, process it, return the result and its errors (metres)."""
    from ..synth import make_scenario

    folder = make_scenario(
        "table", work / "recording", seed=seed, rt60=rt60, snr_db=snr_db, fs=fs,
        layout="experiment1", force=True,
    )  # fmt: skip
    res = process(folder, work / "out")
    return res, _truth_errors(res, folder)


@experiment("table-audio", "table set-up re-created as audio in a room, processed end to end")
def run_table_audio(out_dir: Path, *, quick: bool = False, seed: int = 0) -> dict:
    fs = 16000 if quick else 48000
    with tempfile.TemporaryDirectory() as tmp:
        res, err = table_audio(Path(tmp), seed=seed, fs=fs)
        rows = [
            ["microphones", f"{1000 * err['mics']:.2f}"],
            ["speakers", f"{1000 * err['sources']:.2f}"],
            ["all 11 nodes", f"{1000 * err['all']:.2f}"],
        ]
        table = markdown_table(["nodes", "RMSE vs truth (mm)"], rows)
        title = f"Table set-up from audio (RT60 0.4 s, SNR 30 dB, {fs} Hz), end to end"
        dest = Path(out_dir) / "table-audio"
        with staged_dir(dest) as st:
            for name in ("geometry.png", "residuals.png", "timeline.png", "positions.csv"):
                src = Path(tmp) / "out" / name
                if src.exists():
                    (st / name).write_bytes(src.read_bytes())
            data = {"errors_m": err, "summary": res.summary.to_dict(), "chain": res.chain}
            write_text(st / "results.json", json.dumps(data, indent=2) + "\n")
            write_text(st / "table.md", f"# {title}\n\n{table}\n")
    print(f"{title}\n\n{table}\n\nwritten to {dest}/")
    return err


# --------------------------------------------------------------------------- claps
@dataclass
class ClapsResult:
    """Per-take errors and the consistency of the microphones across takes (metres)."""

    mic_rmse: list[float]
    consistency: float  # mean distance of each microphone to its mean position
    per_mic: np.ndarray  # (m,) that distance per microphone
    n_events: list[int]


def consistency(mics: list[np.ndarray], iterations: int = 5) -> tuple[float, np.ndarray]:
    """Average distance of each microphone to its mean position across recordings.

    The recordings are brought into one frame by generalized Procrustes (rigid, mirror
    allowed): each is aligned to the current mean, the mean is updated, repeated.

    Parameters
    ----------
    mics : list of ndarray, each shape (m, 3)
        Microphone positions of each recording, metres.

    Returns
    -------
    mean_distance : float
        Metres, averaged over microphones and recordings.
    per_mic : ndarray, shape (m,)
        Mean distance per microphone.
    """
    X = [np.asarray(x, dtype=float) for x in mics]
    mean = X[0]
    for _ in range(iterations):
        X = [procrustes(x, mean, reflection=True).apply(x) for x in X]
        mean = np.mean(X, axis=0)
    dist = np.stack([np.linalg.norm(x - mean, axis=1) for x in X])  # (takes, m)
    return float(dist.mean()), dist.mean(axis=0)


def claps(work: Path, *, takes: int = 5, seed: int = 0, fs: int = 48000, **kw) -> ClapsResult:
    """Five clap recordings with the same microphones, processed independently."""
    from ..synth import make_takes

    folders = make_takes("claps", work / "recordings", takes=takes, seed=seed, fs=fs, **kw)
    mics, rmse, nev = [], [], []
    for k, f in enumerate(progress(folders, desc="claps takes", total=len(folders))):
        res = process(f, work / f"out-{k}", plots=False)
        mics.append(res.geometry.receivers)
        rmse.append(_truth_errors(res, f)["mics"])
        nev.append(res.geometry.n)
    cons, per_mic = consistency(mics)
    return ClapsResult(rmse, cons, per_mic, nev)


@experiment("claps", "TDOA paper protocol: 5 clap recordings, same 8 mics, consistency")
def run_claps(out_dir: Path, *, quick: bool = False, seed: int = 0) -> ClapsResult:
    takes = 3 if quick else 5
    fs = 16000 if quick else 48000
    with tempfile.TemporaryDirectory() as tmp:
        res = claps(Path(tmp), takes=takes, seed=seed, fs=fs)
    rows = [[k, res.n_events[k], f"{1000 * e:.2f}"] for k, e in enumerate(res.mic_rmse)]
    table = markdown_table(["take", "events", "mic RMSE vs truth (mm)"], rows)
    table += (
        f"\n\nconsistency: mean distance of a microphone to its mean position across the "
        f"{takes} recordings = {1000 * res.consistency:.3f} mm (paper, real data: 2.60 cm)"
    )
    title = f"Clap recordings ({takes} takes, 8 microphones, {fs} Hz), each processed alone"
    dest = Path(out_dir) / "claps"
    with staged_dir(dest) as st:
        data = {
            "mic_rmse_m": res.mic_rmse,
            "consistency_m": res.consistency,
            "per_mic_m": res.per_mic.tolist(),
            "events": res.n_events,
        }
        write_text(st / "results.json", json.dumps(data, indent=2) + "\n")
        write_text(st / "table.md", f"# {title}\n\n{table}\n")
    print(f"{title}\n\n{table}\n\nwritten to {dest}/")
    return res
