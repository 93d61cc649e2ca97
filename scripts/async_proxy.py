"""Real-data proxy of the xtdoa set-up: 12 unsynchronised microphones, one per device.

The bundled tdoa-chirps data1 (12 microphones x 89 chirps, motion-capture microphone
positions ``rgt``) is turned into the set-up of El Badawy, Larsson, Pollefeys and
Dokmanić ("Localizing unsynchronized sensors with unknown sources", IEEE TSP): every
microphone gets its own random start offset (uniform in +-``--offset-s`` seconds, times
the speed of sound), so each microphone is a device with an unknown offset and each sound
keeps its unknown emission time. Subsets of the sounds are drawn at random:

``23 clean``
    23 of the *clean* sounds (every entry an inlier of the reference fit: the plain TDOA
    calibration of all 89 sounds, :func:`soundgeom.solvers.calibrate`), all entries.
``21 missing``
    21 of the clean sounds with ``--missing`` of the entries removed at random (every
    microphone keeps at least 8 sounds, every sound at least 6 microphones).
``21 raw``
    21 of all 89 sounds (gross outliers included) with the same missing entries.

With ``--noise SIGMA`` the matrix is replaced by the reference fit's own prediction (its
microphones and sounds: data1's real geometry) plus i.i.d. Gaussian noise of SIGMA metres,
and errors are measured against the reference fit's microphones: the same subsets at a
chosen noise level (how low the noise must be for a given accuracy).

``--set pyramic``: the bundled pyramic set (48 microphones of a 30 cm array, TDOA to
microphone 0, every 3rd turntable angle: 540 directions) instead; per trial 12 random
microphones x 23 random directions, each microphone with its own offset, errors against
the calibrated microphone positions (no oracle / CRLB columns: the sources are not known).

Every subset is calibrated with ``calibrate(Z, model="tdoa", devices=range(12))``; the
microphones are aligned rigidly (rotation, reflection, translation) onto ``rgt`` and the
per-microphone errors ``||r_i - r_i,gt||`` summarised per trial as their mean (the
published figure), median and RMS. The table gives, per setting, the mean / median /
worst over the trials of those per-trial figures, and two references on the same
subsets: the bundle adjustment started from the truth (``oracle BA``: what the data allow
when the initialisation is perfect) and the Cramér–Rao bound of the receiver RMS at the
reference fit's geometry and noise. Published (xtdoa): mean 7.89 cm with 23 clean sounds,
median 6.44 cm with 21 sounds and missing entries.

Usage::

    python scripts/async_proxy.py [--trials 30] [--seed 0] [--write docs/async.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from real_sets import align  # noqa: E402

SETTINGS = ("23 clean", "21 missing", "21 raw")


def load() -> tuple[np.ndarray, np.ndarray]:
    """data1's matrix (12, 89), metres, and the motion-capture microphones (12, 3)."""
    from soundgeom._resources import fixture

    with np.load(fixture("tdoa-chirps", "data1.npz")) as d:
        return np.asarray(d["z"], float), np.asarray(d["rgt"], float).T


def load_pyramic() -> tuple[np.ndarray, np.ndarray]:
    """pyramic's TDOA matrix (48, 540), metres, and the calibrated microphones (48, 3)."""
    import json

    from soundgeom._resources import fixture

    with open(fixture("pyramic", "pyramic_tdoa.json")) as f:
        d = json.load(f)
    delays = np.asarray(d["delays"], float)[:, ::3, :]
    c = float(d["sound_speed_mps"])
    Z = np.vstack([np.zeros((1, delays[0].size)), c * delays.reshape(47, -1)])
    with open(fixture("pyramic", "calibrated_locations.json")) as f:
        return Z, np.asarray(json.load(f)["microphones"], float)


def pyramic(trials: int, seed: int, offset_s: float) -> list:
    """The pyramic rows of the table (see the module docstring)."""
    from soundgeom import solvers

    Z, cal = load_pyramic()
    rng = np.random.default_rng(seed)
    res: dict[str, list[float]] = {"mean": [], "median": [], "rms": []}
    t_sum = 0.0
    for _ in range(trials):
        rows = np.sort(rng.choice(Z.shape[0], 12, replace=False))
        cols = np.sort(rng.choice(Z.shape[1], 23, replace=False))
        u = rng.uniform(-offset_s, offset_s, 12) * 343.0
        t0 = time.perf_counter()
        try:
            g = solvers.calibrate(
                Z[np.ix_(rows, cols)] + u[:, None], model="tdoa", devices=range(12)
            )
            e = errors(cal[rows], g.receivers)
        except Exception as exc:
            print(f"  pyramic: {type(exc).__name__}: {exc}", file=sys.stderr)
            e = np.full(12, np.inf)
        t_sum += time.perf_counter() - t0
        res["mean"].append(float(np.mean(e)))
        res["median"].append(float(np.median(e)))
        res["rms"].append(float(np.sqrt(np.mean(e**2))))
    return [
        "pyramic 12 x 23",
        trials,
        summary(res["mean"]),
        summary(res["median"]),
        summary(res["rms"]),
        f"{t_sum / trials:.2f}",
    ]


def errors(R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Per-microphone error (m) after rigid alignment of P onto R (NaN rows: infinite)."""
    ok = np.isfinite(P).all(axis=1)
    e = np.full(len(R), np.inf)
    if ok.sum() >= 4:
        e[ok] = np.linalg.norm(align(R[ok], P[ok], False) - R[ok], axis=1)
    return e


def draw(rng, setting: str, clean: np.ndarray, n_all: int, m: int, missing: float):
    """Columns and observation mask of one trial."""
    if setting == "23 clean":
        return np.sort(rng.choice(clean, 23, replace=False)), np.ones((m, 23), bool)
    pool = clean if setting == "21 missing" else np.arange(n_all)
    cols = np.sort(rng.choice(pool, 21, replace=False))
    while True:
        mask = rng.random((m, 21)) >= missing
        if mask.sum(1).min() >= 8 and mask.sum(0).min() >= 6:
            return cols, mask


def summary(vals: list[float]) -> str:
    a = np.asarray(vals) * 100
    return f"{np.mean(a):.2f} / {np.median(a):.2f} / {np.max(a):.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30, help="subsets per setting")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--offset-s", type=float, default=2.0, help="microphone offsets, +- s")
    ap.add_argument("--missing", type=float, default=0.15, help="fraction of entries removed")
    ap.add_argument("--noise", type=float, help="semi-synthetic: reference geometry + noise (m)")
    ap.add_argument("--set", default="data1", choices=("data1", "pyramic"))
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--no-oracle", action="store_true", help="skip the oracle / CRLB columns")
    ap.add_argument("--write", type=Path, help="replace the table in this Markdown file")
    args = ap.parse_args(argv)

    from soundgeom import solvers
    from soundgeom.solvers import Geometry
    from soundgeom.solvers.refine.crlb import crlb
    from soundgeom.solvers.refine.schur import refine_nodes

    if args.set == "pyramic":
        from soundgeom.pipeline.tables import markdown_table

        heads = ["set", "trials", "mean error (cm)", "median error (cm)", "RMS error (cm)"]
        line = pyramic(args.trials, args.seed, args.offset_s)
        print(markdown_table([*heads, "s / trial"], [line]))
        return 0
    Z, Rgt = load()
    m, n_all = Z.shape
    ref = solvers.calibrate(Z, model="tdoa")
    clean = np.flatnonzero(ref.inliers.all(axis=0))
    sigma = float(ref.noise_m)
    if args.noise:
        D = np.linalg.norm(ref.receivers[:, None] - ref.senders[None], axis=2)
        nrng = np.random.default_rng(args.seed + 1)
        Z = D + ref.offsets[None] + args.noise * nrng.normal(size=D.shape)
        Rgt, sigma = ref.receivers, float(args.noise)
    c = 343.27
    rng = np.random.default_rng(args.seed)
    rows = []
    for setting in args.settings.split(","):
        res: dict[str, list[float]] = {k: [] for k in ("mean", "median", "rms", "oracle", "crlb")}
        t_sum = 0.0
        for _ in range(args.trials):
            cols, mask = draw(rng, setting, clean, n_all, m, args.missing)
            u = rng.uniform(-args.offset_s, args.offset_s, m) * c
            Zs = np.where(mask, Z[:, cols] + u[:, None], np.nan)
            t0 = time.perf_counter()
            try:
                g = solvers.calibrate(Zs, model="tdoa", devices=range(m))
                e = errors(Rgt, g.receivers)
            except Exception as exc:  # a failed trial counts as infinitely wrong
                print(f"  {setting}: {type(exc).__name__}: {exc}", file=sys.stderr)
                e = np.full(m, np.inf)
            t_sum += time.perf_counter() - t0
            res["mean"].append(float(np.mean(e)))
            res["median"].append(float(np.median(e)))
            res["rms"].append(float(np.sqrt(np.mean(e**2))))
            if not args.no_oracle:
                S, o = ref.senders[cols], ref.offsets[cols] + u[0]
                fit = refine_nodes(
                    Zs,
                    Rgt,
                    S,
                    o,
                    mask & np.isfinite(Zs),
                    loss="huber",
                    f_scale=4 * sigma,
                    devices=np.arange(m),
                    device_offsets=u - u[0],
                    device_drift=np.zeros(m),
                )
                res["oracle"].append(float(np.sqrt(np.mean(errors(Rgt, fit.receivers) ** 2))))
                G = Geometry(
                    ref.receivers,
                    S,
                    offsets=o,
                    receiver_devices=np.arange(m),
                    device_offsets=np.zeros(m),
                    device_drift=np.zeros(m),
                )
                res["crlb"].append(crlb(G, "tdoa-async", sigma=sigma, mask=mask).receiver_rms)
        line = [setting, args.trials, summary(res["mean"]), summary(res["median"])]
        line += [summary(res["rms"])]
        if not args.no_oracle:
            line += [summary(res["oracle"]), f"{np.mean(res['crlb']) * 100:.2f}"]
        line += [f"{t_sum / args.trials:.2f}"]
        rows.append(line)
        print(" | ".join(str(v) for v in line), flush=True)
    heads = ["setting", "trials", "mean error (cm)", "median error (cm)", "RMS error (cm)"]
    if not args.no_oracle:
        heads += ["oracle BA RMS (cm)", "CRLB RMS (cm)"]
    heads += ["s / trial"]
    from soundgeom.pipeline.tables import markdown_table

    text = markdown_table(heads, rows)
    note = (
        "Each cell: mean / median / worst over the trials of the per-trial figure; "
        f"noise {sigma * 100:.2f} cm ({'Gaussian' if args.noise else 'reference fit'}), "
        f"offsets +-{args.offset_s:g} s, "
        f"{args.missing:.0%} missing, seed {args.seed}."
    )
    print(text + "\n" + note)
    if args.write:
        body = args.write.read_text() if args.write.exists() else ""
        start, end = "<!-- proxy -->", "<!-- /proxy -->"
        block = f"{start}\n{text}\n\n{note}\n{end}"
        if start in body and end in body:
            pre, rest = body.split(start, 1)
            body = pre + block + rest.split(end, 1)[1]
        else:
            body = body.rstrip() + "\n\n" + block + "\n"
        args.write.write_text(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
