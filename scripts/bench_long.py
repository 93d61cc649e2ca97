"""Benchmark ``soundgeom process`` on a long recording: memory and time, streamed vs whole.

Usage: ``python scripts/bench_long.py [--quick] [--minutes M]``. The sized 16-microphone
recordings of issue 15 (10 minutes, 600 claps) are ``python scripts/bench_scale.py
--no-batch --no-solvers``'s long-recording table, which runs this script's child.

**Takes (default).** Renders the ``claps``
scenario (8 microphones, 48 kHz) for a few takes with the same microphones, writes them
one after the other (each followed by as much near-silence) into one long 8-channel FLAC
recording, and processes it twice, each in a fresh Python process:

- **streamed** (forced here; the default beyond ``pipeline.process.STREAM_SAMPLES``):
  events detected block by block from the file, the timeline envelope likewise;
- **whole file in memory** (baseline, the behaviour before): the recording read at once.

Prints peak resident memory (``VmHWM`` of the child, Linux), wall time and the microphone RMSE
against the rendered truth (rigid alignment), and writes the ``pipeline-long`` section of
``docs/benchmarks.md``. Target: memory bounded independently of the length.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import soundfile as sf  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine, table, write_section  # noqa: E402

CHILD = r"""
import json, re, sys, time
import numpy as np
import soundgeom.pipeline.process as P
from soundgeom.solvers.align import procrustes, rmse
if sys.argv[2] != "auto":
    P.STREAM_SAMPLES = 1 << 62 if sys.argv[2] == "whole" else 0
t0, c0 = time.perf_counter(), time.process_time()
try:
    res = P.process(sys.argv[1], out=sys.argv[3], plots=sys.argv[2] != "auto")
    truth = np.array(json.loads(sys.argv[4]))
    R = res.geometry.receivers
    T = procrustes(R, truth, reflection=True)
    r = {"mic_rmse_cm": 100 * rmse(T.apply(R), truth), "events": int(res.geometry.n),
         "model": res.geometry.model}
except Exception as exc:  # report the failure in the table
    r = {"error": f"{type(exc).__name__}: {exc}"}
t, cpu = time.perf_counter() - t0, time.process_time() - c0
# VmHWM: peak RSS of this program (ru_maxrss would include the parent's before exec)
hwm = int(re.search(r"VmHWM:\s+(\d+)", open("/proc/self/status").read()).group(1))
print(json.dumps({"time_s": t, "cpu_s": cpu, "maxrss_mb": hwm / 1024, **r}))
"""

SYNTH = r"""
import json, re, sys, time
from soundgeom.pipeline.synth import make_scenario
s = float(sys.argv[2])
t0, c0 = time.perf_counter(), time.process_time()
make_scenario("claps", sys.argv[1], mics=int(sys.argv[3]), sounds=round(s), duration=s, fs=48000)
t, cpu = time.perf_counter() - t0, time.process_time() - c0
hwm = int(re.search(r"VmHWM:\s+(\d+)", open("/proc/self/status").read()).group(1))
print(json.dumps({"time_s": t, "cpu_s": cpu, "maxrss_mb": hwm / 1024}))
"""


def _child(code: str, *args: str) -> dict:
    p = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, check=True
    )
    return json.loads(p.stdout.strip().splitlines()[-1])


def build(tmp: Path, minutes: float, takes: int) -> tuple[Path, np.ndarray, float]:
    """The long recording folder, the true microphone positions (m, 3) and its length (s)."""
    from soundgeom.pipeline.synth import make_takes

    folders = make_takes("claps", tmp / "takes", takes=takes, seed=0, fs=48000)
    truth = json.loads((folders[0] / "truth.json").read_text())
    mics = np.array(truth["geometry"]["receivers"], dtype=float)
    out = tmp / "long"
    out.mkdir()
    shutil.copy(folders[0] / "session.toml", out / "session.toml")
    rng = np.random.default_rng(0)
    info = sf.info(str(folders[0] / "audio.flac"))
    fs, ch = int(info.samplerate), int(info.channels)
    total = int(minutes * 60 * fs)
    written = 0
    with sf.SoundFile(str(out / "audio.flac"), "w", fs, ch, subtype="PCM_24") as dst:
        k = 0
        while written < total:
            x = sf.read(str(folders[k % takes] / "audio.flac"), always_2d=True)[0]
            quiet = 1e-4 * rng.standard_normal(x.shape)  # a pause as long as the take
            for part in (x, quiet):
                part = part[: total - written]
                dst.write(part)
                written += len(part)
            k += 1
    return out, mics, written / fs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="2 minutes, 2 takes")
    ap.add_argument("--minutes", type=float, default=None, help="length (default 10)")
    args = ap.parse_args()
    minutes = args.minutes or (2.0 if args.quick else 10.0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder, mics, seconds = build(Path(tmp), minutes, 2 if args.quick else 5)
        for mode, name in (("whole", "whole file in memory (baseline)"), ("stream", "streamed")):
            out = Path(tmp) / f"out-{mode}"
            r = _child(CHILD, str(folder), mode, str(out), json.dumps(mics.tolist()))
            rows.append(
                [
                    name,
                    f"{seconds / 60:.1f}",
                    f"{r['maxrss_mb']:,.0f}",
                    f"{r['time_s']:.1f}",
                    f"{seconds / r['time_s']:.0f}x",
                    r.get("events", ""),
                    f"{r['mic_rmse_cm']:.3f}" if "mic_rmse_cm" in r else r["error"][:90],
                ]
            )
    headers = [
        "process (with plots and report)",
        "audio (min)",
        "peak RSS (MB)",
        "time (s)",
        "real-time factor",
        "events",
        "mic RMSE (cm)",
    ]
    body = (
        "## Long recordings (`scripts/bench_long.py`)\n\n"
        f"{machine()}; one core (BLAS threads = 1); 8 channels, 48 kHz, claps takes with\n"
        "pauses, one FLAC file; each mode in a fresh process (peak RSS includes Python and\n"
        "the libraries). The 8-channel float64 audio alone is 184 MB per minute; `process`\n"
        "streams by itself beyond `STREAM_SAMPLES` (2^25 samples, ~1.5 min of 8 x 48 kHz).\n\n"
        + table(headers, rows)
    )
    print(body)
    write_section("pipeline-long", body)


if __name__ == "__main__":
    main()
