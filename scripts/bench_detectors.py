"""Benchmark the detectors: throughput, streamed memory, GCC-PHAT accuracy vs pyroomacoustics.

Usage::

    python scripts/bench_detectors.py            # full run (1-hour stream), writes docs
    python scripts/bench_detectors.py --quick    # 2-minute stream, prints only

Everything is synthesized here (48 kHz, clap-like bursts and sweeps with exact fractional
delays, white noise at 30 dB SNR). Baselines measured in the same run:
``librosa.onset.onset_detect`` per channel (throughput) and
``pyroomacoustics.experimental.localization.tdoa`` (GCC-PHAT with FFT upsampling).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _bench import best_time, machine, table, write_section

import soundgeom.detectors as D

FS = 48000
C = 343.0


def clap(rng, n=2400):
    return rng.standard_normal(n) * np.exp(-np.arange(n) / (0.003 * FS))


def sweep(n=4800, f0=200.0, f1=16000.0):
    t = np.arange(n) / FS
    T = n / FS
    k = np.log(f1 / f0)
    return np.sin(2 * np.pi * f0 * T / k * (np.exp(t / T * k) - 1)) * np.hanning(n)


def delayed(s, d, N):
    b = np.zeros(N)
    b[: s.size] = s
    f = np.fft.rfftfreq(N)
    return np.fft.irfft(np.fft.rfft(b) * np.exp(-2j * np.pi * f * d), N)


def scene(rng, m, dur_s, spacing_s=0.7, snr_db=30.0):
    """Anechoic claps at m microphones in a 3 m cube, one every ``spacing_s``."""
    mics = rng.uniform(0, 3, (m, 3))
    t0 = np.arange(0.2, dur_s - 0.3, spacing_s)
    N = int(dur_s * FS)
    f = np.fft.rfftfreq(N)
    X = np.zeros((m, f.size), complex)
    truth = np.zeros((m, t0.size))
    for j, t in enumerate(t0):
        b = np.zeros(N)
        b[:2400] = clap(rng)
        B = np.fft.rfft(b)
        src = rng.uniform(0, 3, 3)
        d = t * FS + np.linalg.norm(mics - src, axis=1) / C * FS
        truth[:, j] = d / FS
        X += B * np.exp(-2j * np.pi * f * d[:, None])
    x = np.fft.irfft(X, N)
    x += np.sqrt(np.mean(clap(rng) ** 2) / 10 ** (snr_db / 10)) * rng.standard_normal(x.shape)
    md = 1.05 * np.max(np.linalg.norm(mics[:, None] - mics[None], axis=2)) / C
    return x, truth, md


# -- 1. throughput -----------------------------------------------------------------------
def best_cpu(fn, repeat: int) -> tuple[float, float]:
    """Best wall time and best CPU time (this process, all threads) of ``fn``, seconds."""
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def bench_throughput(rng, dur_s):
    import librosa

    x, truth, md = scene(rng, 8, dur_s)
    rows = []
    for method in ("energy", "flux"):
        ev = D.detect_events(x, FS, max_delay=md, method=method)
        wall, cpu = best_cpu(
            lambda method=method: D.detect_events(x, FS, max_delay=md, method=method), 5
        )
        e = (ev.times - truth) * FS if ev.times.shape == truth.shape else None
        rms = np.sqrt(np.nanmean((e - np.nanmean(e, 0)) ** 2)) if e is not None else float("nan")
        rows.append(
            [
                f"detect_events ({method})",
                f"{wall * 1e3:.0f} / {cpu * 1e3:.0f}",
                f"{dur_s / wall:.0f}x / {dur_s / cpu:.0f}x",
                f"{ev.n}/{truth.shape[1]}",
                f"{rms:.4f}",
            ]
        )

    xs = x[:, : 10 * FS]  # the baseline is slow: measured on 10 s, scaled to the full length

    def lib():
        for i in range(xs.shape[0]):
            librosa.onset.onset_detect(y=xs[i], sr=FS, units="samples")

    lib()
    wall, cpu = best_cpu(lib, 3)
    wall, cpu = wall * dur_s / 10.0, cpu * dur_s / 10.0
    rows.append(
        [
            "baseline: librosa.onset.onset_detect, 8 channels, default hop (onsets only)",
            f"{wall * 1e3:.0f} / {cpu * 1e3:.0f}",
            f"{dur_s / wall:.0f}x / {dur_s / cpu:.0f}x",
            "-",
            "-",
        ]
    )
    load = os.getloadavg()[0]
    head = [
        "method",
        "wall / CPU time (ms)",
        "real time (wall / CPU)",
        "events found",
        "TDOA RMS (samples)",
    ]
    return f"Load average during the run: {load:.1f} on 2 cores.\n\n" + table(head, rows)


# -- 2. streamed memory ------------------------------------------------------------------
def _vm(key: str) -> float:
    """VmRSS / VmHWM (peak RSS) of this process from /proc, MB (fresh after exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def memory_child(dur_s: float, block: int) -> None:
    """Stream ``dur_s`` seconds of 8-channel audio synthesized block by block."""
    rng = np.random.default_rng(5)
    m = 8
    delays = rng.uniform(0, 300, m)  # fractional arrival offsets (samples) of every clap
    s = clap(rng)
    pulses = np.stack([delayed(s, 64 + d, 3072) for d in delays])
    period = int(0.7 * FS)
    rss0 = _vm("VmHWM")
    det = D.StreamingDetector(FS, m, max_delay=0.008)
    n_blocks = int(dur_s * FS) // block
    n_events, errs = 0, []
    t_det = 0.0
    t0 = time.perf_counter()
    sigma = np.sqrt(np.mean(s**2) / 1000)
    for k in range(n_blocks):
        b = sigma * rng.standard_normal((m, block))
        g0 = k * block
        first = -(-(g0 - 3072) // period)
        for p in range(max(first, 1), (g0 + block) // period + 1):  # p = 0: no quiet before
            a = p * period - g0
            lo, hi = max(a, 0), min(a + 3072, block)
            if hi > lo:
                b[:, lo:hi] += pulses[:, lo - a : hi - a]
        t1 = time.process_time()
        ev = det.feed(b)
        t_det += time.process_time() - t1
        n_events += ev.n
        if ev.n:
            e = ev.times * FS - (np.round(ev.times[0] * FS / period) * period)[None, :]
            e = e - (64 + delays)[:, None]
            errs.append(e - np.nanmean(e, axis=0))
    t1 = time.process_time()
    ev = det.finish()
    t_det += time.process_time() - t1
    n_events += ev.n
    dt = time.perf_counter() - t0
    rss1 = _vm("VmHWM")
    e = np.concatenate(errs, axis=1) if errs else np.zeros((1, 0))
    expect = (n_blocks * block - 3072) // period
    print(
        f"{rss0:.1f} {rss1:.1f} {det.peak_buffer} {n_events} {expect} "
        f"{np.sqrt(np.nanmean(e**2)):.5f} {dt:.1f} {t_det:.1f}"
    )


def bench_memory(dur_s: float, block: int = 65536):
    out = subprocess.run(
        [sys.executable, __file__, "--memory-child", str(dur_s), str(block)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    rss0, rss1, buf, n_ev, expect, rms, dt, t_det = out
    whole = dur_s * FS * 8 * 8 / 2**20
    rows = [
        [
            f"{dur_s / 3600:.2f} h" if dur_s >= 3600 else f"{dur_s:.0f} s",
            block,
            f"{float(rss0):.0f}",
            f"{float(rss1):.0f}",
            f"{int(buf) / FS * 1e3:.0f} ms ({int(buf)} samples)",
            f"{n_ev}/{expect}",
            rms,
            f"{dur_s / float(t_det):.0f}x CPU ({dur_s / float(dt):.0f}x wall with synthesis)",
            f"{whole:.0f} (not allocated)",
        ]
    ]
    return table(
        [
            "stream",
            "block (samples)",
            "peak RSS before streaming (MB)",
            "peak RSS after (MB)",
            "largest buffer",
            "events",
            "TDOA RMS (samples)",
            "detector real time",
            "baseline: whole file as float64 (MB)",
        ],
        rows,
    )


# -- 3. GCC-PHAT accuracy ----------------------------------------------------------------
def bench_gcc(rng, trials):
    from pyroomacoustics.experimental.localization import tdoa as pra_tdoa

    rows = []
    for kind in ("clap", "sweep"):
        cases = []
        for _ in range(trials):
            s = clap(rng) if kind == "clap" else sweep()
            N = 16384
            d = rng.uniform(-30, 30)
            x = delayed(s, 4000, N)
            y = delayed(s, 4000 + d, N)
            sig = np.sqrt(np.mean(s**2) / 1000)
            x = (x + sig * rng.standard_normal(N))[3000:9000]
            y = (y + sig * rng.standard_normal(N))[3000:9000]
            cases.append((x, y, d))
        methods = {
            "gcc_phat interp='none'": lambda x, y: (
                D.gcc_phat(x, y, FS, max_delay=0.002, interp="none")[0] * FS
            ),
            "gcc_phat interp='parabolic'": lambda x, y: (
                D.gcc_phat(x, y, FS, max_delay=0.002, interp="parabolic")[0] * FS
            ),
            "gcc_phat interp='bandlimited'": lambda x, y: (
                D.gcc_phat(x, y, FS, max_delay=0.002)[0] * FS
            ),
            "baseline: pyroomacoustics tdoa (interp=1)": lambda x, y: (
                -pra_tdoa(x, y, interp=1, fs=FS) * FS
            ),
            "baseline: pyroomacoustics tdoa (interp=16)": lambda x, y: (
                -pra_tdoa(x, y, interp=16, fs=FS) * FS
            ),
        }
        for name, fn in methods.items():
            e = np.array([fn(x, y) - d for x, y, d in cases])
            x0, y0, _ = cases[0]
            t = best_time(lambda fn=fn, x0=x0, y0=y0: fn(x0, y0), repeat=5, number=5)
            rows.append(
                [
                    kind,
                    name,
                    f"{np.sqrt(np.mean(e**2)):.4f}",
                    f"{np.max(np.abs(e)):.4f}",
                    f"{t * 1e3:.2f}",
                ]
            )
    return table(
        ["signal", "method", "RMS error (samples)", "max error (samples)", "ms per call"], rows
    )


def bench_events_interp(rng):
    x, truth, md = scene(rng, 8, 10.0, snr_db=30)
    rows = []
    for interp in ("parabolic", "bandlimited"):
        ev = D.detect_events(x, FS, max_delay=md, interp=interp)
        e = (ev.times - truth) * FS
        e = e - np.nanmean(e, axis=0)
        rows.append(
            [interp, f"{np.sqrt(np.nanmean(e**2)):.4f}", f"{np.nanmax(np.abs(e)):.4f}", ev.n]
        )
    return table(["detect_events interp", "TDOA RMS (samples)", "max (samples)", "events"], rows)


# -- 4. reverberant rooms ---------------------------------------------------------------
def room_claps(rt60, n_claps, dur_s, max_order, seed, hpf=False):
    """8 mics, n claps in a 6 x 5 x 3 m pyroomacoustics shoebox, 30 dB noise (as the tests).

    The RIR high-pass (zero-phase, non-causal) is switched off; ground truth includes the
    fractional-delay filter offset ``frac_delay_length // 2``.
    """
    import pyroomacoustics as pra

    pra.constants.set("rir_hpf_enable", hpf)
    rng = np.random.default_rng(seed)
    dim = np.array([6.0, 5.0, 3.0])
    e_abs, order = pra.inverse_sabine(rt60, dim)
    order = order if max_order is None else min(order, max_order)
    room = pra.ShoeBox(dim, fs=FS, materials=pra.Material(e_abs), max_order=order)
    mics = np.c_[rng.uniform(1.5, 4.5, 8), rng.uniform(1.2, 3.8, 8), rng.uniform(0.8, 2.0, 8)]
    room.add_microphone_array(mics.T)
    gaps = rng.uniform(0.35, 1.0, n_claps)
    t = np.cumsum(gaps) - gaps[0]
    t = np.round((0.2 + t * min(1.0, (dur_s - 0.9) / t[-1])) * FS) / FS
    srcs = np.c_[
        rng.uniform(0.5, 5.5, n_claps),
        rng.uniform(0.5, 4.5, n_claps),
        rng.uniform(0.5, 2.5, n_claps),
    ]
    n = int(0.02 * FS)
    for j in range(n_claps):
        room.add_source(
            srcs[j], signal=rng.standard_normal(n) * np.exp(-np.arange(n) / 96.0), delay=t[j]
        )
    room.simulate()
    x = room.mic_array.signals[:, : int(dur_s * FS)]
    dist = np.linalg.norm(mics[:, None, :] - srcs[None], axis=2)
    truth = t[None, :] + dist / room.c + (pra.constants.get("frac_delay_length") // 2) / FS
    x = x + np.sqrt(np.mean(x**2) / 1000) * rng.standard_normal(x.shape)
    md = 1.05 * np.max(np.linalg.norm(mics[:, None] - mics[None], axis=2)) / room.c
    return x, truth, md, order


def bench_rooms(full: bool):
    from pyroomacoustics.experimental.localization import tdoa as pra_tdoa

    size = (30, 20.0, None) if full else (8, 6.0, 12)
    rows = []
    for rt60, seed, hpf in ((0.3, 1, False), (0.45, 3, False), (0.6, 2, False), (0.6, 0, True)):
        x, truth, md, order = room_claps(rt60, *size, seed, hpf)
        t0 = time.perf_counter()
        ev = D.detect_events(x, FS, max_delay=md)
        dt = time.perf_counter() - t0
        tm = np.median(truth, axis=0)
        cols = [int(np.argmin(np.abs(tm - np.nanmedian(ev.times[:, j])))) for j in range(ev.n)]
        tt = np.full(truth.shape, np.nan)
        tt[:, cols] = ev.times
        e = (tt - truth) * FS
        ok_cols = np.isfinite(e).any(axis=0)
        e[:, ok_cols] -= np.nanmedian(e[:, ok_cols], axis=0)
        within = np.mean(np.abs(e) <= 0.25)
        gross = int(np.sum(np.abs(e) > 1.0))
        # baseline: pyroomacoustics GCC-PHAT (16x upsampling) on one common window per
        # event (the same detected events), channel 0 as reference
        eb = np.full(truth.shape, np.nan)
        ea = np.full(truth.shape, np.nan)
        D_ = int(np.ceil(md * FS))
        for j, c in enumerate(cols):
            lo = int(np.nanmin(ev.onsets[:, j]) * FS) - 24
            w = x[:, lo : lo + 240 + D_]
            d = np.array([-pra_tdoa(w[0], w[i], interp=16, fs=FS) * FS for i in range(8)])
            eb[:, c] = d - (truth[:, c] - truth[0, c]) * FS
            # the same GCC on this package's per-channel windows (onset - 0.5 ms, 5 ms)
            if np.all(np.isfinite(ev.onsets[:, j])):
                st = np.floor(ev.onsets[:, j] * FS).astype(int) - 24
                wi = [x[i, st[i] : st[i] + 240] for i in range(8)]
                d = np.array(
                    [
                        st[i] - st[0] - pra_tdoa(wi[0], wi[i], interp=16, fs=FS) * FS
                        for i in range(8)
                    ]
                )
                ea[:, c] = d - (truth[:, c] - truth[0, c]) * FS
        eb -= np.nanmedian(eb, axis=0)
        ea -= np.nanmedian(ea, axis=0)
        within_b = np.mean(np.abs(eb) <= 0.25)
        within_a = np.mean(np.abs(ea) <= 0.25)
        rows.append(
            [
                f"{rt60}" + (" (RIR high-pass on)" if hpf else ""),
                order,
                f"{ev.n}/{truth.shape[1]}",
                f"{100 * within:.1f} %",
                int(np.isnan(tt).sum()),
                gross,
                f"{dt * 1e3:.0f}",
                f"{100 * within_b:.1f} %",
                int(np.sum(np.abs(eb) > 1.0)),
                f"{100 * within_a:.1f} %",
                int(np.sum(np.abs(ea) > 1.0)),
            ]
        )
    return table(
        [
            "RT60 (s)",
            "max_order",
            "events",
            "entries within 0.25 samples",
            "NaN entries",
            "kept entries > 1 sample off",
            "detect_events (ms)",
            "baseline pra tdoa x16, common window: within 0.25",
            "> 1 sample off",
            "pra tdoa x16 on our per-channel windows: within 0.25",
            "> 1 sample off",
        ],
        rows,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short stream, do not write docs")
    ap.add_argument("--memory-child", nargs=2, metavar=("SECONDS", "BLOCK"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.memory_child:
        memory_child(float(a.memory_child[0]), int(a.memory_child[1]))
        return
    rng = np.random.default_rng(2026)
    parts = [
        "## Detectors (`scripts/bench_detectors.py`)",
        f"Machine: {machine()}. Synthetic 48 kHz audio, clap bursts / sweeps, 30 dB white noise.",
        "",
        "### Throughput, 8 channels at 48 kHz (60 s of claps, one per 0.7 s; best of 5)",
        "CPU time is this process's (single-threaded numpy); wall time includes waiting for "
        "the shared cores.",
        bench_throughput(rng, 60.0),
        "",
        "### Streaming memory (8 channels synthesized block by block, never on disk)",
        bench_memory(120.0 if a.quick else 3600.0),
        "",
        "### GCC-PHAT sub-sample accuracy (one pair, random delay in +-30 samples, 40 trials)",
        bench_gcc(rng, 40),
        "",
        "### detect_events: parabolic vs band-limited refinement (8 mics, 10 s, 14 claps)",
        bench_events_interp(rng),
        "",
        "### Reverberant shoebox rooms (pyroomacoustics, 6 x 5 x 3 m, 8 mics, 30 dB noise; "
        + ("30 claps over 20 s)" if not a.quick else "reduced: 8 claps over 6 s)"),
        "Errors after removing each clap's common offset (its unknown emission time). "
        "Baseline: `pyroomacoustics.experimental.localization.tdoa` (interp=16) on one window "
        "per detected event (earliest onset - 0.5 ms, 5 ms + max delay), reference channel 0; "
        "and the same function on this package's per-channel onset-aligned windows (no "
        "triplet check, no least squares). Last row: pyroomacoustics' zero-phase RIR "
        "high-pass left on, which smears energy up to ~15 ms before the direct sound "
        "(onsets captured by these precursors must end up NaN or recovered, not wrong).",
        bench_rooms(not a.quick),
    ]
    body = "\n".join(parts)
    print(body)
    if not a.quick:
        write_section("detectors", body)


if __name__ == "__main__":
    main()
