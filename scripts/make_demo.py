"""Regenerate the demo recording in ``fixtures/demo/`` (synthetic, about 1 MB).

Usage: ``python scripts/make_demo.py [--out DIR]``. Equivalent to
``soundgeom synth table --seed 0 --fs 16000 --bit-depth 16 --out fixtures/demo --force``
plus a README describing the recording.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from soundgeom.pipeline.synth import make_scenario

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {"seed": 0, "fs": 16000, "rt60": 0.3, "snr_db": 30.0, "subtype": "PCM_16"}

README = """# Demo recording (synthetic)

This folder is **synthetic**: no microphone recorded it. It was rendered by soundgeom's room
simulator (pyroomacoustics image-source model) with `python scripts/make_demo.py`, i.e.

    soundgeom synth table --seed 0 --fs 16000 --rt60 0.3 --snr 30 --bit-depth 16 \\
        --out fixtures/demo --force

It is free of third-party content (everything here is generated), under the project's licence.

* `audio.flac` — 7 channels, 16 kHz, 16-bit FLAC, about 6.8 s: seven microphones lying on
  a table plane (z = 0.75 m) in a 6 × 5 × 2.8 m room with RT60 = 0.3 s and 30 dB sensor noise.
* `session.toml` — speed of sound 343 m/s, `receiver_dim = 2`, and four `[[speakers]]` driven
  by the same sound card: each plays `signals/sweep.wav` (1 s log sweep, 100 Hz – 7.2 kHz)
  at its `start_s` (0.3, 1.9, 3.5, 5.1 s), so emission times are known (TOA mode).
* `reference.csv` — the true positions (metres) of the microphones and speakers.
* `truth.json` — full ground truth: emission times, exact direct-path arrival time of every
  speaker at every microphone, room and sensor parameters, and the geometry as a
  `solvers.Geometry` dictionary.

The folder layout is documented in `docs/recording-folder.md`.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "fixtures" / "demo")
    args = ap.parse_args()
    s = SETTINGS
    out = make_scenario(
        "table",
        args.out,
        seed=s["seed"],
        fs=s["fs"],
        rt60=s["rt60"],
        snr_db=s["snr_db"],
        subtype=s["subtype"],
        force=True,
        extra_files={"README.md": README},
    )
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {out} ({size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
