"""Scale benchmark (issue 15): calibration and bundle adjustment growth, batch throughput.

**Calibration.** TDOA, ``m`` microphones in a 6 x 5 x 3 m room, ``n`` senders,
sigma = 1 cm, 5 % of the entries gross outliers (+0.2 to +2 m). For every (m, n) in a
fresh subprocess on one BLAS thread (so the peak RSS is that case's alone):

- ``calibrate``: :func:`soundgeom.solvers.tdoa.calibrate` from scratch;
- ``bundle adjustment``: :func:`soundgeom.solvers.refine.bundle_adjust` (huber, the
  default ``method="schur"``) from the truth perturbed by 5 cm.

Baselines in the same run, at every size: ``calibrate`` with the code path before issue
15 (full SVD of the long factorization matrices, multi-threaded BLAS, every RANSAC
hypothesis extended to all senders, the Schur LM without sender sweeps) and
``bundle_adjust`` with the Schur LM before issue 15 (joint re-weighted steps only). A
case still running after ``--timeout`` seconds is stopped and shown as ``> T``. The
growth exponent is ``log(t(n_max) / t(n_min)) / log(n_max / n_min)`` per microphone
count.

**Batch.** ``pipeline.batch.process_many`` on copies of ``fixtures/demo`` at 1 and 2
workers (a ``LocalCluster``) against a serial loop of ``process`` over the same folders,
each row a fresh process, alternated 3 times (best of): folders per minute, and the
cluster's start / tasks / close split.

**Front end.** ``detect_events`` on 60 s of 8-channel 48 kHz claps (CPU time, one
thread; arrivals within 0.25 samples) against ``librosa.onset.onset_detect`` per channel;
``gcc_phat`` against a plain rfft GCC-PHAT with parabolic interpolation
(:func:`plain_gcc_phat`), error and CPU time per call.

**Long recordings.** ``soundgeom process`` on ``synth claps --mics 16`` recordings of 60 s
and 600 s (one clap a second; or existing folders with ``--long FOLDER...``), each in a
fresh process: peak RSS, CPU time, real-time factor, microphone RMSE; baseline: the first
recording read whole into memory. Written to the ``scale-frontend`` section.

Usage::

    python scripts/bench_scale.py            # the tables, written to docs/benchmarks.md
    python scripts/bench_scale.py --quick    # tiny sizes, printed only (smoke test)
    python scripts/bench_scale.py --no-solvers --long FOLDER...  # front end, batch, long
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

SIGMA = 0.01
OUTLIERS = 0.05
PERTURB = 0.05
MICS = (8, 16, 32)
SENDERS = (1000, 3000, 10000)
QUICK_MICS = (8,)
QUICK_SENDERS = (60, 120)


def _problem(m: int, n: int, seed: int = 0):
    import numpy as np

    from soundgeom.solvers import Geometry

    rng = np.random.default_rng(seed)
    room = np.array([6.0, 5.0, 3.0])
    r = rng.uniform(0, 1, (m, 3)) * room
    s = rng.uniform(0.1, 0.9, (n, 3)) * room
    o = rng.uniform(-1, 1, n)
    truth = Geometry(r, s, offsets=o)
    Z = truth.tdoa() + SIGMA * rng.normal(size=(m, n))
    bad = rng.random(Z.shape) < OUTLIERS
    Z[bad] += rng.uniform(0.2, 2.0, int(bad.sum()))
    start = Geometry(
        r + PERTURB * rng.normal(size=r.shape),
        s + PERTURB * rng.normal(size=s.shape),
        offsets=o + PERTURB * rng.normal(size=n),
    )
    return truth, Z, start


def _old_path() -> None:
    """The calibration's code path before issue 15 (full SVDs, threaded BLAS)."""
    import contextlib

    import numpy as np

    import soundgeom.solvers.robust.estimator as est
    import soundgeom.solvers.toa.factorization as fac

    def full_svd(A):
        U, s, Vt = np.linalg.svd(A, full_matrices=True)
        k = len(s)
        return U[:, :k], s, Vt[:k]

    fac.thin_svd = full_svd
    est.single_thread = contextlib.nullcontext
    _old_solver()


def _old_solver() -> None:
    """The Schur LM and the robust estimator's sender handling before issue 15."""
    import soundgeom.solvers.refine.schur as schur
    import soundgeom.solvers.robust.estimator as est

    schur.SENDER_ITER = 0  # no per-sender sweeps
    schur.NEWTON_REL = 0.0  # re-weighted joint steps only
    schur.FAR_K = math.inf  # senders drifting to the far field are followed
    est.SUBSET_SENDERS = 10**12  # every hypothesis extended to all senders


def _one(kind: str, m: int, n: int) -> dict:
    """One case in this process: time, peak RSS, accuracy."""
    import resource

    import numpy as np

    from soundgeom.solvers.align import procrustes, rmse

    truth, Z, start = _problem(m, n)
    c0 = time.process_time()
    if kind in ("calibrate", "calibrate-old"):
        from soundgeom.solvers.tdoa import calibrate

        if kind == "calibrate-old":
            _old_path()
        t0 = time.perf_counter()
        g = calibrate(Z, sigma=SIGMA, seed=0)
        dt = time.perf_counter() - t0
    else:
        from soundgeom.solvers.refine import bundle_adjust

        if kind == "ba-old":
            _old_solver()
        t0 = time.perf_counter()
        g = bundle_adjust(Z, start, model="tdoa", loss="huber", method="schur").geometry
        dt = time.perf_counter() - t0
    ok = np.isfinite(g.receivers).all(1)
    err = None
    if ok.sum() >= 4:
        est, ref = g.receivers[ok], truth.receivers[ok]
        err = 100 * rmse(procrustes(est, ref, reflection=True).apply(est), ref)
    return {
        "time": dt,
        "cpu": time.process_time() - c0,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "mic_rmse_cm": err,
    }


def _spawn(kind: str, m: int, n: int, timeout: float) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if kind == "calibrate-old":  # the old path ran on the default BLAS threads
        for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.pop(k, None)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", kind, str(m), str(n)]
    try:
        out = subprocess.run(
            cmd, capture_output=True, text=True, env=env, check=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return {"time": None, "timeout": timeout, "peak_mb": None, "mic_rmse_cm": None}
    except subprocess.CalledProcessError as exc:
        return {"time": None, "error": exc.stderr.strip().splitlines()[-1:], "peak_mb": None}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _fmt_time(r: dict) -> str:
    if r.get("time") is not None:
        return f"{r['time']:.2f}"
    if r.get("timeout") is not None:
        return f"> {r['timeout']:.0f}"
    return "error"


def _fmt(v: float | None, digits: int) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _exponent(t0: float | None, t1: float | None, n0: int, n1: int) -> str:
    if t0 is None or t1 is None or t0 <= 0:
        return "–"
    return f"{math.log(t1 / t0) / math.log(n1 / n0):.2f}"


def solver_tables(
    mics, senders, timeout: float, baseline_timeout: float | None = None
) -> tuple[str, dict]:
    """The calibration / bundle-adjustment table and the raw results (``baseline_timeout``:
    the baselines' own limit, default ``timeout``)."""
    t_base = timeout if baseline_timeout is None else baseline_timeout
    from _bench import table

    res: dict = {}
    for kind in ("calibrate", "ba"):
        for m in mics:
            for n in senders:
                res[kind, m, n] = _spawn(kind, m, n, timeout)
                print(kind, m, n, res[kind, m, n], file=sys.stderr, flush=True)
    for kind in ("calibrate-old", "ba-old"):
        for m in mics:
            for n in senders:
                res[kind, m, n] = _spawn(kind, m, n, t_base)
                print(kind, m, n, res[kind, m, n], file=sys.stderr, flush=True)
    rows = []
    for kind, base, label in (
        ("calibrate", "calibrate-old", "calibrate"),
        ("ba", "ba-old", "bundle adjustment (schur)"),
    ):
        for m in mics:
            for n in senders:
                r = res[kind, m, n]
                b = res.get((base, m, n))
                ratio = "–"
                if b is not None:
                    if b.get("time") and r.get("time"):
                        ratio = f"{b['time'] / r['time']:.1f}x"
                    elif b.get("timeout") and r.get("time"):
                        ratio = f"> {b['timeout'] / r['time']:.1f}x"
                rows.append(
                    [
                        label,
                        m,
                        n,
                        _fmt_time(r),
                        _fmt(r.get("cpu"), 2),
                        _fmt(r.get("peak_mb"), 0),
                        _fmt(r.get("mic_rmse_cm"), 2),
                        "–" if b is None else _fmt_time(b),
                        "–" if b is None else _fmt(b.get("mic_rmse_cm"), 2),
                        ratio,
                    ]
                )
    body = table(
        [
            "solver",
            "mics",
            "senders",
            "time (s)",
            "CPU (s)",
            "peak RSS (MB)",
            "mic RMSE (cm)",
            "baseline (s)",
            "baseline mic RMSE (cm)",
            "speed-up",
        ],
        rows,
    )
    grow = []
    kinds = ("calibrate", "calibrate-old", "ba", "ba-old")
    for m in mics:
        t = {k: [res[k, m, n].get("cpu") for n in (senders[0], senders[-1])] for k in kinds}
        grow.append([m] + [_exponent(*t[k], senders[0], senders[-1]) for k in kinds])
    body += (
        f"\n\nGrowth exponents from {senders[0]:,} to {senders[-1]:,} senders "
        "(CPU time: wall times on the shared machine follow its load):\n\n"
    )
    body += table(["mics", "calibrate", "(baseline)", "bundle adjustment", "(baseline)"], grow)
    return body, res


def _demo_copies(root: Path, k: int) -> list[Path]:
    from soundgeom._resources import fixture

    demo = fixture("demo")
    out = []
    for i in range(k):
        dst = root / f"take{i:02d}"
        shutil.copytree(demo, dst)
        out.append(dst)
    return out


def _batch_child(kind: str, root: str, out: str) -> dict:
    """One row of the batch table, in this (fresh) process: ``kind`` "serial" or a count.

    "serial": :func:`pipeline.process.process` on every folder of ``root`` in turn;
    otherwise ``process_many(folders, out, workers=int(kind), force=True)`` with the
    start / tasks / close split of its cluster (a timing wrapper of
    :func:`pipeline.engine.cluster`, the one it opens).
    """
    import contextlib

    from soundgeom.pipeline import batch, progress

    progress.QUIET = True
    folders = sorted(Path(root).iterdir())
    if kind == "serial":
        from soundgeom.pipeline.process import process

        t0 = time.perf_counter()
        for i, f in enumerate(folders):
            process(f, Path(out) / f"r{i}")
        return {"ok": len(folders), "tasks": time.perf_counter() - t0}
    split: dict = {}
    opened = batch.cluster

    @contextlib.contextmanager
    def timed(*args, **kw):
        t0 = time.perf_counter()
        with opened(*args, **kw) as client:
            split["start"] = time.perf_counter() - t0
            t1 = time.perf_counter()
            yield client
            t2 = time.perf_counter()
            split["tasks"] = t2 - t1
        split["close"] = time.perf_counter() - t2

    batch.cluster = timed
    rows = batch.process_many(folders, out, workers=int(kind), force=True)
    return {"ok": sum(r["status"] == "ok" for r in rows), **split}


def batch_table(copies: int, workers: tuple[int, ...], repeat: int = 3) -> str:
    """Folders per minute: a serial loop of ``process`` vs ``process_many`` on N workers.

    Every row is a fresh process (interpreter, imports, cluster: what a command costs),
    the rows alternate ``repeat`` times and each shows its fastest run; ``wall`` is the
    whole child process, start / tasks / close split the time inside ``process_many``.
    """
    from _bench import table

    kinds = ["serial", *map(str, workers)]
    best: dict[str, dict] = {}
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        _demo_copies(Path(tmp) / "in", copies)
        for _ in range(repeat):
            for kind in kinds:
                out = Path(tmp) / f"out-{kind}"
                cmd = [sys.executable, str(Path(__file__).resolve()), "--batch-child", kind]
                t0 = time.perf_counter()
                res = subprocess.run(
                    [*cmd, str(Path(tmp) / "in"), str(out)],
                    capture_output=True, text=True, check=True,
                )  # fmt: skip
                r = json.loads(res.stdout.strip().splitlines()[-1])
                r["wall"] = time.perf_counter() - t0
                print("batch", kind, r, file=sys.stderr, flush=True)
                if kind not in best or r["wall"] < best[kind]["wall"]:
                    best[kind] = r
                shutil.rmtree(out, ignore_errors=True)
    load.append(os.getloadavg()[0])
    serial = best["serial"]["wall"]
    rows = []
    for kind in kinds:
        r = best[kind]
        split = [f"{r[k]:.1f}" if k in r else "–" for k in ("start", "tasks", "close")]
        rows.append(
            [
                "serial loop of `process` (baseline)" if kind == "serial" else "process_many",
                "–" if kind == "serial" else kind,
                f"{r['ok']}/{copies}",
                f"{r['wall']:.1f}",
                *split,
                f"{60 * copies / r['wall']:.1f}",
                f"{serial / r['wall']:.2f}x",
            ]
        )
    head = ["batch", "workers", "folders ok", "wall (s)", "start (s)", "tasks (s)", "close (s)"]
    return table([*head, "folders / min", "vs serial"], rows) + (
        f"\n\nEach row a fresh process (wall: the whole process, imports included), best of "
        f"{repeat} alternating runs; start / tasks / close: the LocalCluster's start, the "
        "tasks, its close, inside `process_many`. Figures on (the defaults). Load average "
        f"(1 min) {load[0]:.1f} before, {load[1]:.1f} after."
    )


# -- front end (detection and GCC-PHAT), long recordings ------------------------------
FS = 48000
#: Targets of issue 15 for the front end.
DETECT_TARGET = 1000.0


def _cpu(fn, repeat: int) -> float:
    """Best CPU time of ``fn`` over ``repeat`` calls, seconds (this process)."""
    from _bench import best_time

    return best_time(fn, repeat=repeat, clock=time.process_time)


def plain_gcc_phat(x, y, fs: float, max_delay: float) -> float:
    """Baseline: a plain rfft GCC-PHAT with parabolic interpolation (delay of y, seconds)."""
    import numpy as np

    n = x.size + y.size
    R = np.conj(np.fft.rfft(x, n)) * np.fft.rfft(y, n)
    R /= np.abs(R) + 1e-20
    cc = np.fft.irfft(R, n)
    md = int(np.ceil(max_delay * fs))
    cc = np.concatenate((cc[-md:], cc[: md + 1]))
    k = int(np.argmax(cc))
    d = 0.0
    if 0 < k < cc.size - 1:
        a, b, c = cc[k - 1], cc[k], cc[k + 1]
        d = 0.5 * (a - c) / (a - 2 * b + c)
    return (k - md + d) / fs


def frontend_table(seconds: float, gcc_trials: int) -> str:
    """Detection throughput and accuracy (8 channels, 48 kHz) and GCC-PHAT vs plain rfft."""
    import numpy as np
    from _bench import table
    from bench_detectors import clap, delayed, scene, sweep
    from threadpoolctl import threadpool_limits

    import soundgeom.detectors as D

    rng = np.random.default_rng(2026)
    rows = []
    with threadpool_limits(1):
        x, truth, md = scene(rng, 8, seconds)
        ev = D.detect_events(x, FS, max_delay=md)
        cpu = _cpu(lambda: D.detect_events(x, FS, max_delay=md), 5)
        e = (ev.times - truth) * FS if ev.times.shape == truth.shape else np.full(truth.shape, 9.0)
        e = e - np.nanmean(e, axis=0)
        rows.append(
            [
                "detect_events (default: energy onsets + GCC-PHAT)",
                f"{1e3 * cpu:.0f}",
                f"{seconds / cpu:.0f}x",
                f"{ev.n}/{truth.shape[1]}",
                f"{100 * np.mean(np.abs(e) <= 0.25):.1f} %",
                f"{np.sqrt(np.nanmean(e**2)):.4f}",
                f">= {DETECT_TARGET:.0f}x: " + ("yes" if seconds / cpu >= DETECT_TARGET else "no"),
            ]
        )
        import librosa

        xs = x[:, : min(x.shape[1], 10 * FS)]  # slow: measured on <= 10 s, scaled

        def lib():
            for row in xs:
                librosa.onset.onset_detect(y=row, sr=FS, units="samples")

        lib()
        cpu = _cpu(lib, 3) * x.shape[1] / xs.shape[1]
        rows.append(
            [
                "baseline: librosa.onset.onset_detect per channel (onsets only)",
                f"{1e3 * cpu:.0f}",
                f"{seconds / cpu:.0f}x",
                "–",
                "–",
                "–",
                "",
            ]
        )
        det = table(
            [
                "detection, 8 channels, 48 kHz",
                "CPU (ms)",
                "real time (CPU)",
                "events",
                "arrivals within 0.25 samples",
                "TDOA RMS (samples)",
                "target",
            ],
            rows,
        )
        rows = []
        for kind in ("clap", "sweep"):
            cases = []
            for _ in range(gcc_trials):
                s = clap(rng) if kind == "clap" else sweep()
                N, d = 16384, rng.uniform(-30, 30)
                a, b = delayed(s, 4000, N), delayed(s, 4000 + d, N)
                sig = np.sqrt(np.mean(s**2) / 1000)  # 30 dB
                a = (a + sig * rng.standard_normal(N))[3000:9000]
                b = (b + sig * rng.standard_normal(N))[3000:9000]
                cases.append((a, b, d))
            res = {}
            for name, fn in (
                ("baseline: plain rfft GCC-PHAT + parabolic", plain_gcc_phat),
                (
                    "gcc_phat (band-limited)",
                    lambda a, b, fs, md: D.gcc_phat(a, b, fs, max_delay=md)[0],
                ),
            ):
                err = np.array([fn(a, b, FS, 0.002) * FS - d for a, b, d in cases])
                a0, b0, _ = cases[0]
                t = _cpu(lambda fn=fn, a0=a0, b0=b0: [fn(a0, b0, FS, 0.002) for _ in range(20)], 7)
                res[name] = (np.sqrt(np.mean(err**2)), np.max(np.abs(err)), t / 20)
            t_base = res["baseline: plain rfft GCC-PHAT + parabolic"][2]
            for name, (rms, mx, t) in res.items():
                rows.append(
                    [
                        kind,
                        name,
                        f"{rms:.4f}",
                        f"{mx:.4f}",
                        f"{1e6 * t:.0f}",
                        f"{t_base / t:.2f}x",
                    ]
                )
        gcc = table(
            [
                "signal",
                "GCC-PHAT, 6000-sample windows, max delay 2 ms",
                "RMS error (samples)",
                "max error (samples)",
                "CPU per call (µs)",
                "speed vs baseline",
            ],
            rows,
        )
    return (
        det + f"\n\n{seconds:.0f} s of claps (one per 0.7 s) at 8 microphones, 30 dB white noise "
        "(`scripts/bench_detectors.py`'s scene), best of 5, one thread. GCC-PHAT: "
        f"{gcc_trials} random delays in +-30 samples at 30 dB, best of 7 x 20 calls.\n\n" + gcc
    )


def _as_wav(src: Path, dst: Path) -> Path:
    """A copy of recording folder ``src`` with its FLAC files as WAV of the same bit depth."""
    import shutil

    import soundfile as sf

    dst.mkdir()
    for f in sorted(src.iterdir()):
        if f.suffix == ".flac":
            info = sf.info(str(f))
            x, fs = sf.read(str(f), dtype="int32", always_2d=True)
            sf.write(str(dst / (f.stem + ".wav")), x, fs, subtype=info.subtype)
        elif f.is_file():
            shutil.copy(f, dst / f.name)
    return dst


def long_table(folders: list[str], synth: list[tuple[int, float]]) -> str:
    """``soundgeom process`` on long clap recordings: time, peak memory, accuracy.

    ``folders``: existing ``synth claps`` folders; ``synth``: (mics, seconds) to render
    first (one clap a second, FLAC). Each in a fresh process (``scripts/bench_long.py``'s
    child); baseline in the same run: the first recording read whole into memory. The
    longest recording is also processed as WAV of the same bit depth (what multichannel
    recorders write), which shows what FLAC decoding costs.
    """
    import soundfile as sf
    from _bench import table
    from bench_long import CHILD, SYNTH, _child

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-long-") as tmp:
        paths = [Path(f) for f in folders]
        for m, sec in synth:
            f = Path(tmp) / f"claps-{m}-{sec:g}"
            r = _child(SYNTH, str(f), str(sec), str(m))
            print("synth", m, sec, r, file=sys.stderr, flush=True)
            paths.append(f)

        def audio(f: Path) -> tuple[list[Path], float]:
            files = sorted(f.glob("*.flac")) or sorted(f.glob("*.wav"))
            info = sf.info(str(files[0]))
            return files, info.frames / info.samplerate

        runs = []  # (folder, mode, label)
        for i, f in enumerate(paths):
            if i == 0:
                runs.append((f, "whole", "whole file in memory (baseline)"))
            runs.append((f, "auto", "default (streamed beyond STREAM_SAMPLES)"))
        longest = max(paths, key=lambda f: audio(f)[1]) if paths else None
        if longest is not None and audio(longest)[0][0].suffix == ".flac":
            wav = _as_wav(longest, Path(tmp) / f"{longest.name}-wav")
            runs.append((wav, "auto", "default, the same recording as WAV"))
        for k, (f, mode, label) in enumerate(runs):
            truth = json.loads((f / "truth.json").read_text())["geometry"]["receivers"]
            files, sec = audio(f)
            info = sf.info(str(files[0]))
            out = Path(tmp) / f"out-{k}-{mode}"
            r = _child(CHILD, str(f), mode, str(out), json.dumps(truth))
            print("process", f, mode, r, file=sys.stderr, flush=True)
            ok = "mic_rmse_cm" in r
            rows.append(
                [
                    label,
                    f"{len(truth)} x {sec:.0f} s",
                    f"{len(files)} x {info.format} {info.subtype}",
                    r.get("events", "–"),
                    f"{r['maxrss_mb']:,.0f}",
                    f"{r['time_s']:.1f}",
                    f"{r['cpu_s']:.1f}",
                    f"{sec / r['cpu_s']:.0f}x",
                    f"{r['mic_rmse_cm']:.3f}" if ok else r.get("error", "")[:80],
                ]
            )
    return table(
        [
            "soundgeom process (no plots in the default rows)",
            "mics x audio",
            "files",
            "events",
            "peak RSS (MB)",
            "wall (s)",
            "CPU (s)",
            "real time (CPU)",
            "mic RMSE (cm) / error",
        ],
        rows,
    ) + (
        "\n\nTargets (issue 15) for 10 minutes, 16 microphones, 600 claps: mic RMSE <= 1 cm, "
        "peak memory <= 500 MB, >= 50x real time on one core. Each run in a fresh process "
        "(BLAS threads = 1); peak RSS is the child's VmHWM; the baseline row also writes plots."
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, no doc update")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per case")
    ap.add_argument(
        "--baseline-timeout", type=float, help="seconds per baseline case (default: --timeout)"
    )
    ap.add_argument("--copies", type=int, default=4, help="demo copies of the batch table")
    ap.add_argument("--no-batch", action="store_true", help="skip the batch table")
    ap.add_argument("--no-solvers", action="store_true", help="skip the calibration tables")
    ap.add_argument("--no-frontend", action="store_true", help="skip the detection tables")
    ap.add_argument(
        "--long",
        nargs="*",
        metavar="FOLDER",
        help="long-recording rows on these `synth claps` folders (default: render a 60 s "
        "and a 600 s 16-microphone recording; none with --quick); `--long` alone: none",
    )
    ap.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--batch-child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.batch_child:
        print(json.dumps(_batch_child(*args.batch_child)))
        return 0
    if args.one:
        kind, m, n = args.one
        print(json.dumps(_one(kind, int(m), int(n))))
        return 0
    from _bench import machine, write_section

    mics, senders = (QUICK_MICS, QUICK_SENDERS) if args.quick else (MICS, SENDERS)
    text = ""
    if not args.no_solvers:
        body, _ = solver_tables(mics, senders, args.timeout, args.baseline_timeout)
        text = "## Scale: calibration and bundle adjustment (issue 15)\n\n" + body
        text += (
            f"\n\nTDOA, sigma = {100 * SIGMA:.0f} cm, {100 * OUTLIERS:.0f} % gross outliers; "
            f"one BLAS thread per case, timeout {args.timeout:.0f} s"
            + (
                f" ({args.baseline_timeout:.0f} s for the baselines)"
                if args.baseline_timeout is not None
                else ""
            )
            + "; baselines: `calibrate` "
            "before issue 15 (full SVDs, threaded BLAS, all senders in RANSAC, Schur LM "
            "without sweeps), `bundle_adjust` with the Schur LM before issue 15. "
            f"Measured on {machine()}."
        )
    front = ""
    if not args.no_batch:
        copies = 1 if args.quick else args.copies
        workers = (1,) if args.quick else (1, 2)
        front += "## Scale: batch throughput on copies of fixtures/demo\n\n"
        front += batch_table(copies, workers, 1 if args.quick else 3) + "\n\n"
    if not args.no_frontend:
        front += "## Scale: front end (detection, GCC-PHAT)\n\n"
        front += frontend_table(10.0 if args.quick else 60.0, 10 if args.quick else 40)
        front += "\n\n"
    if args.long is None:
        folders, synth = [], ([] if args.quick else [(16, 60.0), (16, 600.0)])
    else:
        folders, synth = args.long, []
    if folders or synth:
        front += "## Scale: long recordings (16 microphones, one clap a second)\n\n"
        front += long_table(folders, synth) + "\n\n"
    if front:
        front += f"Measured on {machine()}."
    print(text + ("\n\n" if text and front else "") + front)
    if not args.quick:
        if text:
            write_section("scale", text)
        if front:
            write_section("scale-frontend", front)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
