"""Benchmark synthetic-recording rendering: seconds per scenario at 48 kHz.

Usage: ``python scripts/bench_synth.py [--rt60 S] [--fs HZ]``. For each scenario it times
building the scene, rendering the room (pyroomacoustics image sources + our mixing with
the fractional-delay compensation), the sensor model, and writing the FLAC folder. The
baseline, measured in the same run on the same room and sources, is pyroomacoustics' own
``Room.simulate()`` (RIRs plus its mixing, without timing compensation or sensor model).
Prints a Markdown table and writes it to ``docs/benchmarks.md`` (section ``synth``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import pyroomacoustics as pra

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine, table, write_section

from soundgeom.pipeline.recording import write_folder
from soundgeom.pipeline.synth import build_scene, synthesize
from soundgeom.pipeline.synth.rooms import acoustics


def baseline(scene) -> float:
    """Seconds for pyroomacoustics' Room.simulate() on the same scene."""
    t0 = time.perf_counter()
    absorption, order = acoustics(scene.room.dims, scene.room.rt60)
    room = pra.ShoeBox(
        list(scene.room.dims), fs=scene.fs, materials=pra.Material(absorption), max_order=order
    )
    for s in scene.sources:
        room.add_source(s.position, signal=s.gain * scene.signals[s.signal], delay=s.emit_s)
    room.add_microphone_array(scene.mics.T)
    room.simulate()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rt60", type=float, default=0.3, help="reverberation time, s")
    ap.add_argument("--fs", type=int, default=48000, help="sample rate, Hz")
    args = ap.parse_args()
    rows = []
    for name in ("table", "claps", "chirps"):
        t0 = time.perf_counter()
        scene = build_scene(name, seed=0, fs=args.fs, rt60=args.rt60)
        t1 = time.perf_counter()
        syn = synthesize(scene)
        t2 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            write_folder(
                Path(tmp) / "r",
                syn.audio,
                syn.fs,
                session=syn.session,
                reference=syn.reference,
                truth=syn.truth,
                signals=syn.signal_files,
            )
            t3 = time.perf_counter()
            size = sum(f.stat().st_size for f in (Path(tmp) / "r").rglob("*") if f.is_file())
        base = baseline(scene)
        total = t3 - t0
        dur = syn.audio.shape[1] / syn.fs
        rows.append(
            [
                name,
                f"{len(scene.mics)} × {len(scene.sources)}",
                f"{dur:.1f}",
                syn.truth["room"]["max_order"],
                f"{t2 - t1:.2f}",
                f"{base:.2f}",
                f"{(t2 - t1) / base:.2f}",
                f"{t3 - t2:.2f}",
                f"{total:.2f}",
                f"{total / dur:.2f}",
                f"{size / 1e6:.1f}",
            ]
        )
        print(name, rows[-1], flush=True)
    body = (
        "## Synthetic rooms (`scripts/bench_synth.py`)\n\n"
        f"{machine()}; seed 0, {args.fs} Hz, RT60 {args.rt60} s (image order from Sabine), "
        "SNR 30 dB, FLAC PCM_24, one run each.\n"
        "Baseline: pyroomacoustics' own `Room.simulate()` on the same room and sources "
        "(same run). *render* is RIRs plus our mixing with the 40-sample fractional-delay "
        "compensation and the sensor model.\n\n"
        + table(
            [
                "scenario",
                "mics × sources",
                "audio (s)",
                "image order",
                "render (s)",
                "pra simulate (s)",
                "render / baseline",
                "write FLAC (s)",
                "total (s)",
                "total / audio length",
                "folder (MB)",
            ],
            rows,
        )
    )
    print(body)
    write_section("synth", body)


if __name__ == "__main__":
    main()
