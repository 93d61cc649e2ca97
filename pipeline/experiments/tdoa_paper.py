"""Reproductions of the stratified TDOA paper (Kuang and Åström) and the real chirp data.

- ``tdoa-fig2``: offset and position errors vs noise for the solvers 10r/5s (Pollefeys and
  Nistér, the baseline), 9r/5s, 7r/6s and 6r/8s, at their minimal sizes and with 20
  receivers and 20 senders (paper §4.1: Gaussian positions, offsets N(0, 10^2)).
- ``tdoa-fig3``: bundle adjustment started from random offsets vs from our 6r/8s solver,
  8–20 receivers, 8 senders, noise 1e-4.
- ``tdoa-chirps``: :func:`solvers.tdoa.calibrate` on the real 12 x 89 chirp data
  (bundled in ``fixtures/tdoa-chirps/``), microphones against motion capture.

Protocol details that the paper leaves open are stated in each table's notes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom._resources import fixture
from soundgeom.solvers import DegenerateError, Geometry, InputError
from soundgeom.solvers.align import compare, procrustes, rmse
from soundgeom.solvers.refine.schur import refine_nodes
from soundgeom.solvers.tdoa import calibrate, solve_offsets, solve_offsets_pollefeys
from soundgeom.solvers.tdoa._extend import locate
from soundgeom.solvers.tdoa.offsets_poly import solve_offsets_poly_batch
from soundgeom.solvers.tdoa.upgrade import positions_from_offsets, screen_offsets
from soundgeom.solvers.toa import solve_factorization

from ..engine import map_seeds
from ..progress import progress
from ..tables import markdown_table
from . import experiment, finish

SOLVERS = {  # name: (receivers, senders, offset solver kind)
    "10r/5s [PN08]": (10, 5, "pollefeys"),
    "9r/5s": (9, 5, "linear"),
    "7r/6s": (7, 6, "poly"),
    "6r/8s": (6, 8, "poly"),
}
NOISE = (0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
#: The real chirp recording's TDOA matrix and motion-capture microphones (bundled copy of
#: ``../shared/data/tdoa-chirps/data1.mat``, see fixtures/tdoa-chirps/ATTRIBUTION.md).
DATA1 = fixture("tdoa-chirps", "data1.npz")


def _scene(rng: np.random.Generator, m: int, n: int) -> Geometry:
    return Geometry(rng.normal(size=(m, 3)), rng.normal(size=(n, 3)), 10 * rng.normal(size=n))


def _offset_candidates(Z: np.ndarray, kind: str, m0: int) -> list[np.ndarray]:
    if kind == "pollefeys":
        return [solve_offsets_pollefeys(Z, 3)]
    if kind == "linear":
        return solve_offsets(Z, 3, method="linear")
    return solve_offsets(Z[:m0], 3)


def _geometry_from_block(Z: np.ndarray, o: np.ndarray, n0: int) -> Geometry | None:
    """Positions of all nodes from offsets of the first n0 senders (TOA + trilateration)."""
    try:
        sols = positions_from_offsets(Z[:, :n0], o, dim=3)
    except (InputError, DegenerateError):
        return None
    if not sols:
        return None
    g = sols[0]
    n = Z.shape[1]
    if n == n0:
        return g
    X, _ = locate(g.receivers, Z[:, n0:].T, np.ones((n - n0, Z.shape[0]), bool), tdoa=True)
    S = np.vstack([g.senders, X[:, :3]])
    off = np.concatenate([o, X[:, 3]])
    if not np.isfinite(S).all():
        return None
    return Geometry(g.receivers, S, off)


@dataclass
class Fig2Result:
    runs: int
    rows: list[list[str]] = field(default_factory=list)
    curves: dict = field(default_factory=dict)  # (solver, size) -> (noise, off, pos)

    HEADERS = ("solver", "size", "noise (m)", "offset err (median)", "position err (median)",
               "solved")  # fmt: skip


def fig2(
    runs: int = 100,
    seed: int = 0,
    noise: tuple[float, ...] = NOISE,
    solvers: tuple[str, ...] | None = None,
    sizes: tuple[str, ...] = ("minimal", "20x20"),
    client: Any = None,
) -> Fig2Result:
    """Median offset / position errors (m) vs noise, minimal sizes and 20 x 20.

    Each (solver, size, noise) cell is one task of :func:`pipeline.engine.map_seeds`
    with its own seed: the same numbers serially and on a Dask ``client``.
    """
    res = Fig2Result(runs)
    cells, keys = [], []
    for name, (m0, n0, kind) in SOLVERS.items():
        if solvers is not None and name not in solvers:
            continue
        for size in sizes:
            m, n = (m0, n0) if size == "minimal" else (20, 20)
            for sigma in noise:
                cells.append((m, n, m0, n0, kind, sigma, runs))
                keys.append((name, size))
    out = map_seeds(_fig2_cell, cells, seed, client=client, desc="tdoa fig2")
    for (m, n, _, _, _, sigma, _), key, (mo, mp, solved) in zip(cells, keys, out, strict=True):
        _, offs, poss = res.curves.setdefault(key, (noise, [], []))
        offs.append(mo)
        poss.append(mp)
        res.rows.append(
            [key[0], f"{m}r/{n}s", f"{sigma:.0e}", f"{mo:.2e}", f"{mp:.2e}", f"{solved}/{runs}"]
        )
    return res


def _fig2_cell(
    cell: tuple[int, int, int, int, str, float, int], seq: np.random.SeedSequence
) -> tuple[float, float, int]:
    """One cell of Fig. 2: ``runs`` scenes m x n, noise sigma, offsets from an m0 x n0 block.

    Returns the median offset error, the median position error (m; inf when unsolved)
    and the number of solved runs.
    """
    m, n, m0, n0, kind, sigma, runs = cell
    rng = np.random.default_rng(seq)
    eo, ep, solved = [], [], 0
    scenes = [_scene(rng, m, n) for _ in range(runs)]
    Zs = [g.tdoa() + sigma * rng.normal(size=(m, n)) for g in scenes]
    if kind == "poly":  # all paths of all trials at once
        batch = solve_offsets_poly_batch(np.array([Z[:m0, :n0] for Z in Zs]), 3)
    for t, (g, Z) in enumerate(zip(scenes, Zs, strict=True)):
        if kind == "poly":
            cands = screen_offsets(Z[:m0, :n0], batch[t])
        else:
            try:
                cands = _offset_candidates(Z[:, :n0], kind, m0)
            except (InputError, DegenerateError):
                cands = []
        best = None
        for o in cands:
            est = _geometry_from_block(Z, o, n0)
            if est is None:
                continue
            r = float(np.sqrt(np.mean((Z - est.tdoa()) ** 2)))
            if best is None or r < best[0]:
                best = (r, est)
        if best is None:
            eo.append(np.inf)
            ep.append(np.inf)
            continue
        solved += 1
        est = best[1]
        eo.append(float(np.mean(np.abs(est.offsets - g.offsets))))
        ep.append(compare(est, g).rmse)
    return float(np.median(eo)), float(np.median(ep)), solved


def plot_fig2(res: Fig2Result, path: Path) -> None:
    from ..plots import new_figure

    fig = new_figure(figsize=(10, 7))
    ax = fig.subplots(2, 2, sharex=True)
    for (name, size), (noise, offs, poss) in res.curves.items():
        row = 0 if size == "minimal" else 1
        x = np.maximum(np.array(noise), 1e-7)
        ax[row, 0].loglog(x, np.maximum(offs, 1e-16), "o-", label=name)
        ax[row, 1].loglog(x, np.maximum(poss, 1e-16), "o-", label=name)
    for r, size in enumerate(("minimal sizes", "20 receivers x 20 senders")):
        ax[r, 0].set_ylabel(f"offset error (m)\n{size}")
        ax[r, 1].set_ylabel("position error (m)")
    for a in ax.ravel():
        a.grid(True, which="both", alpha=0.3)
    ax[1, 0].set_xlabel("noise std (m); 0 plotted at 1e-7")
    ax[1, 1].set_xlabel("noise std (m); 0 plotted at 1e-7")
    ax[0, 0].legend(fontsize=8)
    fig.suptitle("TDOA solvers under Gaussian noise (paper Fig. 2)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


@dataclass
class Fig3Result:
    runs: int
    rows: list[list[str]] = field(default_factory=list)
    curves: dict = field(default_factory=dict)


def _ba(Z: np.ndarray, g: Geometry) -> Geometry:
    fit = refine_nodes(Z, g.receivers, g.senders, g.offsets, max_iter=200)
    return Geometry(fit.receivers, fit.senders, fit.offsets)


def fig3(
    runs: int = 50, seed: int = 0, sigma: float = 1e-4, ms: tuple[int, ...] = tuple(range(8, 21, 2))
) -> Fig3Result:
    """Bundle adjustment from random offsets vs from the 6r/8s solver, 8 senders."""
    rng = np.random.default_rng(seed)
    res = Fig3Result(runs)
    ms = list(ms)
    med_r, med_o, ok_r, ok_o = [], [], [], []
    for m in progress(ms, desc="tdoa-fig3"):
        er, eo = [], []
        for _ in range(runs):
            g = _scene(rng, m, 8)
            Z = g.tdoa() + sigma * rng.normal(size=(m, 8))
            # (a) random offsets, positions from the TOA solver (random if it fails)
            o_rand = 10 * rng.normal(size=8)
            try:
                sols = solve_factorization(Z - o_rand[None], 3)
            except (InputError, DegenerateError):
                sols = []
            if sols:
                start = Geometry(sols[0].receivers, sols[0].senders, o_rand)
            else:
                start = Geometry(rng.normal(size=(m, 3)), rng.normal(size=(8, 3)), o_rand)
            er.append(compare(_ba(Z, start), g).rmse)
            # (b) our 6r/8s solver on the first 6 receivers, the others trilaterated
            best = None
            for o in screen_offsets(Z[:6], solve_offsets(Z[:6], 3)):
                est = _geometry_from_6r8s(Z, o)
                if est is not None:
                    r = float(np.sqrt(np.mean((Z - est.tdoa()) ** 2)))
                    if best is None or r < best[0]:
                        best = (r, est)
            eo.append(compare(_ba(Z, best[1]), g).rmse if best else np.inf)
        er, eo = np.array(er), np.array(eo)
        med_r.append(float(np.median(er)))
        med_o.append(float(np.median(eo)))
        ok_r.append(float(np.mean(er < 100 * sigma)))
        ok_o.append(float(np.mean(eo < 100 * sigma)))
        res.rows.append(
            [str(m), f"{med_r[-1]:.2e}", f"{100 * ok_r[-1]:.0f} %", f"{med_o[-1]:.2e}",
             f"{100 * ok_o[-1]:.0f} %"]
        )  # fmt: skip
    res.curves = {"m": ms, "random": med_r, "ours": med_o, "ok_random": ok_r, "ok_ours": ok_o}
    return res


def _geometry_from_6r8s(Z: np.ndarray, o: np.ndarray) -> Geometry | None:
    try:
        sols = positions_from_offsets(Z[:6], o, dim=3)
    except (InputError, DegenerateError):
        return None
    if not sols:
        return None
    g = sols[0]
    m = Z.shape[0]
    R = g.receivers
    if m > 6:
        Y, _ = locate(g.senders, (Z[6:] - o[None]), np.ones((m - 6, 8), bool))
        R = np.vstack([R, Y])
    if not np.isfinite(R).all():
        return None
    return Geometry(R, g.senders, o)


def plot_fig3(res: Fig3Result, path: Path) -> None:
    from ..plots import new_figure

    c = res.curves
    fig = new_figure(figsize=(10, 4))
    ax = fig.subplots(1, 2)
    ax[0].semilogy(c["m"], c["random"], "o-", label="random offsets")
    ax[0].semilogy(c["m"], c["ours"], "s-", label="6r/8s solver")
    ax[0].set_ylabel("median position error after BA (m)")
    ax[1].plot(c["m"], 100 * np.array(c["ok_random"]), "o-", label="random offsets")
    ax[1].plot(c["m"], 100 * np.array(c["ok_ours"]), "s-", label="6r/8s solver")
    ax[1].set_ylabel("converged to the truth (%)")
    for a in ax:
        a.set_xlabel("receivers (8 senders, noise 1e-4 m)")
        a.grid(True, alpha=0.3)
        a.legend()
    fig.suptitle("Bundle adjustment initialization (paper Fig. 3)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


@dataclass
class ChirpsResult:
    mic_rmse: float
    time_s: float
    geometry: Geometry
    rgt: np.ndarray
    ablation: list[list[str]]


def chirps(seed: int = 0, ablation: bool = True) -> ChirpsResult:
    """calibrate() on data1: microphone RMS error after a rigid alignment to rgt."""
    import importlib

    with np.load(DATA1) as d:
        Z, rgt = d["z"], d["rgt"].T
    calibrate(Z[:, :20], dim=3)  # warm-up: imports and caches
    t0 = time.perf_counter()
    g = calibrate(Z, dim=3, seed=seed)
    elapsed = time.perf_counter() - t0
    T = procrustes(g.receivers, rgt, reflection=True)
    err = rmse(T.apply(g.receivers), rgt)
    rows = []
    if ablation:
        cal = importlib.import_module("soundgeom.solvers.tdoa.calibrate")
        keep = cal.HUBER_K
        try:
            for k in (1.345, 2.0, 3.0, 4.0, 6.0):
                cal.HUBER_K = k
                errs = []
                for s in range(3):
                    gk = calibrate(Z, dim=3, seed=s)
                    Tk = procrustes(gk.receivers, rgt, reflection=True)
                    errs.append(rmse(Tk.apply(gk.receivers), rgt))
                rows.append([f"{k:g}", ", ".join(f"{100 * e:.2f}" for e in errs)])
        finally:
            cal.HUBER_K = keep
    out = g.copy()
    out.receivers, out.senders = T.apply(g.receivers), T.apply(g.senders)
    return ChirpsResult(err, elapsed, out, rgt, rows)


def plot_chirps(res: ChirpsResult, path: Path) -> None:
    from ..plots import new_figure

    g = res.geometry
    fig = new_figure(figsize=(11, 4.5))
    ax = fig.subplots(1, 2)
    ax[0].plot(res.rgt[:, 0], res.rgt[:, 1], "k+", ms=12, label="microphones, motion capture")
    ax[0].plot(g.receivers[:, 0], g.receivers[:, 1], "ro", mfc="none", label="microphones, ours")
    ok = np.isfinite(g.senders).all(axis=1)
    ax[0].plot(g.senders[ok, 0], g.senders[ok, 1], "b.", ms=4, label="chirps, ours")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x (m)")
    ax[0].set_ylabel("y (m)")
    ax[0].legend(fontsize=8)
    ax[0].set_title(f"data1: microphone RMS {100 * res.mic_rmse:.2f} cm")
    r = g.residuals[np.isfinite(g.residuals)]
    ax[1].hist(np.clip(r, -0.3, 0.3), bins=120, color="0.4")
    ax[1].set_yscale("log")
    ax[1].set_xlabel("residual (m), clipped to +-0.3")
    ax[1].set_title(f"{int(g.inliers.sum())} inliers of {r.size} entries")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


@experiment(
    "tdoa-fig2", "TDOA paper Fig. 2: offset/position errors vs noise, 4 solvers", trials=True
)
def run_fig2(
    out_dir: Path, *, quick: bool = False, seed: int = 0, client: Any = None
) -> Fig2Result:
    res = fig2(runs=10 if quick else 100, seed=seed, client=client)
    notes = (
        "\n\nMedian over runs of the mean absolute offset error and of the RMS position "
        "error after a rigid alignment (reflection allowed). Among several real solutions "
        "the one with the smallest TDOA residual is kept. 20x20: the solver runs on its "
        "senders (all 20 receivers for the linear ones, the first 7 / 6 for 7r/6s / 6r/8s), "
        "then the TOA factorization with all receivers and TDOA trilateration of the other "
        "senders; no bundle adjustment."
    )
    table = markdown_table(list(Fig2Result.HEADERS), res.rows) + notes
    data = {"runs": res.runs, "headers": list(Fig2Result.HEADERS), "rows": res.rows}
    finish(out_dir, "tdoa-fig2", "TDOA paper, Fig. 2", table, data,
            [("fig2.png", lambda p: plot_fig2(res, p))])  # fmt: skip
    return res


@experiment("tdoa-fig3", "TDOA paper Fig. 3: bundle adjustment from random offsets vs 6r/8s")
def run_fig3(out_dir: Path, *, quick: bool = False, seed: int = 0) -> Fig3Result:
    res = fig3(runs=5 if quick else 50, seed=seed)
    headers = ["receivers", "random: median err (m)", "random: converged",
               "6r/8s: median err (m)", "6r/8s: converged"]  # fmt: skip
    notes = (
        "\n\n8 senders, noise 1e-4 m, Levenberg–Marquardt bundle adjustment (least "
        "squares). Random start: offsets N(0, 10^2) and the TOA factorization's positions "
        "for them (random positions when it has no real solution). Converged: error "
        "< 100 x noise."
    )
    table = markdown_table(headers, res.rows) + notes
    data = {"runs": res.runs, "headers": headers, "rows": res.rows, "curves": res.curves}
    finish(out_dir, "tdoa-fig3", "TDOA paper, Fig. 3", table, data,
            [("fig3.png", lambda p: plot_fig3(res, p))])  # fmt: skip
    return res


@experiment("tdoa-chirps", "real TDOA chirps (12 mics x 89 sounds): robust calibrate vs mocap")
def run_chirps(out_dir: Path, *, quick: bool = False, seed: int = 0) -> ChirpsResult:
    res = chirps(seed=seed, ablation=not quick)
    g = res.geometry
    headers = ["method", "mic RMS (cm)", "time (s)", "inliers"]
    rows = [
        ["soundgeom.solvers.tdoa.calibrate (this run)", f"{100 * res.mic_rmse:.2f}",
         f"{res.time_s:.2f}", f"{int(g.inliers.sum())} / {int(np.isfinite(g.residuals).sum())}"],
        ["authors' MATLAB system under Octave (figures quoted in issue 3, not re-run)",
         "5.2", "~94", "-"],
    ]  # fmt: skip
    table = markdown_table(headers, rows)
    table += (
        "\n\nRigid alignment to the motion-capture microphones (reflection allowed, no "
        "scaling), speed of sound fixed by the data (343.27 m/s)."
    )
    if res.ablation:
        table += "\n\nSensitivity to the Huber scale (in robust sigmas), seeds 0, 1, 2:\n\n"
        table += markdown_table(["HUBER_K", "mic RMS (cm)"], res.ablation)
    data = {"headers": headers, "rows": rows, "ablation": res.ablation,
            "geometry": g.to_dict()}  # fmt: skip
    finish(out_dir, "tdoa-chirps", "Real chirp data (data1)", table, data,
            [("chirps.png", lambda p: plot_chirps(res, p))])  # fmt: skip
    return res
