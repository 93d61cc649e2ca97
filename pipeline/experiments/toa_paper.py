"""Experiments of the TOA dimension-difference paper (Burgess, Kuang, Åström, EUSIPCO 2013).

- ``toa-fig1``: relative errors of the minimal solver, 1000 runs each for p = 2, 3, 4.
- ``toa-fig2``: relative error vs Gaussian noise on D for several (m, n), p = 2, and the
  share of complex solutions.
- ``table-experiment``: the two real table experiments (7 microphones on a table, 4
  speakers), RMSE against the computer-vision reference (published: 2.35 cm and 3.95 cm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom._resources import fixture
from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare, relative_errors
from soundgeom.solvers.synthetic import lower_dim_scene, rng_from
from soundgeom.solvers.toa import min_receivers, solve_lower_dim, solve_lower_dim_batch

from ..engine import map_seeds
from ..progress import progress
from ..tables import markdown_table
from . import experiment, finish

PUBLISHED_RMSE_M = {1: 0.0235, 2: 0.0395}


# ----------------------------------------------------------------------- helpers
def _scenes(N: int, m: int, n: int, p: int, rng: np.random.Generator) -> list[Geometry]:
    return [lower_dim_scene(m, n, p, seed=rng) for _ in range(N)]


def _rel_errors(est_r: np.ndarray, est_s: np.ndarray, truth: Geometry, p: int):
    """Relative receiver and sender errors after rigid+mirror alignment to the truth."""
    est = Geometry(est_r, est_s, receiver_dim=p)
    c = compare(est, truth, reflection=True)
    er = relative_errors(c.estimate.receivers, truth.receivers)
    es = relative_errors(c.estimate.senders, truth.senders)
    return er, es


# --------------------------------------------------------------------- Figure 1
@dataclass
class Fig1Result:
    """log10 relative errors per p: ``receivers[p]`` and ``senders[p]`` arrays."""

    receivers: dict[int, np.ndarray]
    senders: dict[int, np.ndarray]
    complex_count: dict[int, int]
    runs: int

    def rows(self) -> list[list[object]]:
        out = []
        for p in sorted(self.receivers):
            r, s = self.receivers[p], self.senders[p]
            out.append(
                [
                    p,
                    f"{min_receivers(p)}r/{p + 1}s",
                    self.runs,
                    self.complex_count[p],
                    f"{np.median(r):.2f}",
                    f"{np.percentile(r, 99):.2f}",
                    f"{np.median(s):.2f}",
                    f"{np.percentile(s, 99):.2f}",
                ]
            )
        return out

    HEADERS = (
        "p",
        "size",
        "runs",
        "complex",
        "median log10 rel. err (receivers)",
        "99th pct (receivers)",
        "median log10 rel. err (senders)",
        "99th pct (senders)",
    )


def fig1(runs: int = 1000, ps: tuple[int, ...] = (2, 3, 4), seed: int = 0) -> Fig1Result:
    """Relative errors of the minimal solver on exact data (the paper's Fig. 1).

    Parameters
    ----------
    runs : int
        Random instances per p.
    ps : tuple of int
        Receiver-subspace dimensions.
    seed : int
        Randomness.

    Returns
    -------
    Fig1Result
        log10 of the relative errors of every receiver (except the one at the origin of
        the ground truth, which is never exactly zero anyway) and every sender.
    """
    rng = rng_from(seed)
    rec, snd, cplx = {}, {}, {}
    for p in ps:
        m, n = min_receivers(p), p + 1
        scenes = _scenes(runs, m, n, p, rng)
        D = np.stack([g.distances() for g in scenes])
        sol = solve_lower_dim_batch(D, p)
        er_all, es_all = [], []
        for k in progress(range(runs), desc=f"fig1 p={p}", total=runs):
            if not sol.real[k]:
                continue
            er, es = _rel_errors(sol.receivers[k], sol.senders[k], scenes[k], p)
            er_all.append(er)
            es_all.append(es)
        floor = 1e-18  # exact agreement would give log10(0)
        rec[p] = np.log10(np.maximum(np.concatenate(er_all), floor))
        snd[p] = np.log10(np.maximum(np.concatenate(es_all), floor))
        cplx[p] = int((~sol.real).sum())
    return Fig1Result(rec, snd, cplx, runs)


def plot_fig1(res: Fig1Result, path: Path) -> None:
    from ..plots import new_figure

    ps = sorted(res.receivers)
    fig = new_figure(figsize=(4 * len(ps), 6))
    axes = fig.subplots(2, len(ps), squeeze=False)
    bins = np.linspace(-17, -8, 46)
    for col, p in enumerate(ps):
        for row, (label, data) in enumerate(
            (("receivers", res.receivers[p]), ("senders", res.senders[p]))
        ):
            ax = axes[row, col]
            ax.hist(np.clip(data, bins[0], bins[-1]), bins=bins, color="C0" if row else "C3")
            ax.set_title(f"p = {p}: {label}")
            ax.set_xlabel("log10 relative error")
            ax.set_ylabel("count")
    fig.suptitle(f"Minimal solver on exact data, {res.runs} runs per p (cf. paper Fig. 1)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# --------------------------------------------------------------------- Figure 2
FIG2_SIZES = ((6, 3), (10, 3), (6, 6), (10, 6), (20, 10))
FIG2_SIGMAS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)


@dataclass
class Fig2Result:
    """Median relative errors (real solutions only) and complex shares per size and noise."""

    sizes: tuple[tuple[int, int], ...]
    sigmas: tuple[float, ...]
    receiver_median: np.ndarray  # (len(sizes), len(sigmas))
    sender_median: np.ndarray
    complex_pct: np.ndarray
    c_not_pd_pct: np.ndarray
    runs: int

    def rows(self) -> list[list[object]]:
        out = []
        for a, (m, n) in enumerate(self.sizes):
            for b, s in enumerate(self.sigmas):
                out.append(
                    [
                        f"{m}r/{n}s",
                        f"{s:.0e}",
                        f"{self.receiver_median[a, b]:.2e}",
                        f"{self.sender_median[a, b]:.2e}",
                        f"{self.complex_pct[a, b]:.1f}",
                        f"{self.c_not_pd_pct[a, b]:.1f}",
                    ]
                )
        return out

    HEADERS = (
        "size",
        "sigma (m)",
        "median rel. err receivers",
        "senders",
        "complex % (any cause)",
        "complex % (C not PD)",
    )


def fig2(
    runs: int = 1000,
    sizes: tuple[tuple[int, int], ...] = FIG2_SIZES,
    sigmas: tuple[float, ...] = FIG2_SIGMAS,
    seed: int = 0,
    client: Any = None,
) -> Fig2Result:
    """Relative error vs additive Gaussian noise on D, p = 2 (the paper's Fig. 2).

    Noise of standard deviation ``sigma`` (metres; the scene spans about 1 m) is added to
    every distance. Errors are taken over real solutions only, as in the paper. A solution
    is complex when C is not positive definite or any sender's squared height comes out
    negative; the share due to C alone is reported too (a sender near the receiver plane
    easily gets a negative squared height under noise, and with many senders one of them
    usually does).

    Each (size, sigma) cell is one task of :func:`pipeline.engine.map_seeds` with its own
    seed: the same numbers serially and on a Dask ``client``.
    """
    p = 2
    jobs = [(a, b) for a in range(len(sizes)) for b in range(len(sigmas))]
    cells = [(*sizes[a], sigmas[b], runs, p) for a, b in jobs]
    out = map_seeds(_fig2_cell, cells, seed, client=client, desc="fig2")
    rmed = np.full((len(sizes), len(sigmas)), np.nan)
    smed = np.full_like(rmed, np.nan)
    cpct = np.zeros_like(rmed)
    pdpct = np.zeros_like(rmed)
    for (a, b), (r, s_, c, pd) in zip(jobs, out, strict=True):
        rmed[a, b], smed[a, b], cpct[a, b], pdpct[a, b] = r, s_, c, pd
    return Fig2Result(tuple(sizes), tuple(sigmas), rmed, smed, cpct, pdpct, runs)


def _fig2_cell(
    cell: tuple[int, int, float, int, int], seq: np.random.SeedSequence
) -> tuple[float, float, float, float]:
    """One cell of Fig. 2: ``runs`` scenes m x n with noise sigma, solved in one batch.

    Returns the median receiver and sender relative errors (NaN without a real solution),
    the complex share (%) and the share with C not positive definite (%).
    """
    m, n, sigma, runs, p = cell
    rng = np.random.default_rng(seq)
    scenes = _scenes(runs, m, n, p, rng)
    D = np.stack([g.distances() for g in scenes])
    D = D + sigma * rng.normal(size=D.shape)
    D = np.abs(D)
    sol = solve_lower_dim_batch(D, p)
    er_all, es_all = [], []
    for k in np.flatnonzero(sol.real):
        er, es = _rel_errors(sol.receivers[k], sol.senders[k], scenes[k], p)
        er_all.append(np.median(er))
        es_all.append(np.median(es))
    rmed = float(np.median(er_all)) if er_all else math.nan
    smed = float(np.median(es_all)) if es_all else math.nan
    cpct = 100.0 * float((~sol.real).mean())
    # the rest of the complex cases are negative squared heights (step 8)
    pdpct = 100.0 * float((~solve_lower_dim_batch(D, p, clamp_heights=True).real).mean())
    return rmed, smed, cpct, pdpct


def plot_fig2(res: Fig2Result, path: Path) -> None:
    from ..plots import new_figure

    fig = new_figure(figsize=(12, 4.5))
    ax1, ax2 = fig.subplots(1, 2)
    for a, (m, n) in enumerate(res.sizes):
        ax1.loglog(res.sigmas, res.receiver_median[a], "o-", color=f"C{a}", label=f"{m}r/{n}s")
        ax1.loglog(res.sigmas, res.sender_median[a], "x--", color=f"C{a}")
    ax1.set_xlabel("noise std on D (m)")
    ax1.set_ylabel("median relative error (o receivers, x senders)")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend()
    width = 0.8 / len(res.sizes)
    x = np.arange(len(res.sigmas))
    for a, (m, n) in enumerate(res.sizes):
        ax2.bar(x + a * width, res.complex_pct[a], width, color=f"C{a}", label=f"{m}r/{n}s")
        ax2.bar(x + a * width, res.c_not_pd_pct[a], width * 0.5, color="k", alpha=0.5)
    ax2.set_xticks(x + 0.4 - width / 2, [f"{s:.0e}" for s in res.sigmas])
    ax2.set_xlabel("noise std on D (m)")
    ax2.set_ylabel("complex solutions (%); black: C not positive definite")
    fig.suptitle(f"p = 2, {res.runs} runs per point (cf. paper Fig. 2)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# -------------------------------------------------------------- table experiment
@dataclass
class TableResult:
    """One real table experiment solved with the linear solver, p = 2."""

    experiment: int
    D: np.ndarray
    estimate: Geometry
    rmse: float
    receiver_rmse: float
    sender_rmse: float
    comparison: object


def load_table_experiment(k: int) -> tuple[np.ndarray, Geometry]:
    """The bundled table experiment ``k`` (1 or 2): D (7, 4) in metres, reference geometry.

    The reference is a computer-vision reconstruction known only up to scale.
    """
    path = fixture("table-experiment", f"experiment{k}.npz")
    with np.load(path) as z:
        D, ref = z["D"], z["reference"]
    return D, Geometry(receivers=ref[:7], senders=ref[7:])


def table_experiment(k: int) -> TableResult:
    """Solve table experiment ``k`` with p = 2 and compare as the paper does.

    The reference is aligned to the solution with a similarity transform (rotation or
    reflection, translation, scale), each speaker's mirror image in the table plane is
    resolved, and the RMSE is taken over all 11 points.
    """
    D, ref = load_table_experiment(k)
    [g] = solve_lower_dim(D, 2)
    c = compare(g, ref, scale=True, reflection=True, direction="reference_to_estimate")
    return TableResult(k, D, c.estimate, c.rmse, c.receiver_rmse, c.sender_rmse, c)


def plot_table(results: list[TableResult], path: Path) -> None:
    from ..plots import new_figure

    fig = new_figure(figsize=(6 * len(results), 5.5))
    for i, r in enumerate(results):
        ax = fig.add_subplot(1, len(results), i + 1, projection="3d")
        est, ref = r.comparison.estimate, r.comparison.reference
        for g, color, lab in ((est, "red", "linear solver"), (ref, "blue", "computer vision")):
            ax.scatter(*g.receivers.T, marker="+", s=60, color=color, label=f"{lab}: mics")
            ax.scatter(*g.senders.T, marker="x", s=60, color=color, label=f"{lab}: speakers")
        for a, b in zip(est.points, ref.points):
            ax.plot(*np.stack([a, b]).T, color="gray", lw=0.6)
        ax.set_title(f"experiment {r.experiment}: RMSE {100 * r.rmse:.2f} cm")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("Table experiments: reconstruction (red) vs reference (blue), cf. paper Fig. 3b")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ------------------------------------------------------------ registered commands
@experiment("toa-fig1", "TOA paper Fig. 1: minimal-solver error histograms, p = 2, 3, 4")
def run_fig1(out_dir: Path, *, quick: bool = False, seed: int = 0) -> Fig1Result:
    res = fig1(runs=100 if quick else 1000, seed=seed)
    table = markdown_table(list(Fig1Result.HEADERS), res.rows())
    data = {"runs": res.runs, "rows": res.rows(), "headers": list(Fig1Result.HEADERS)}
    finish(out_dir, "toa-fig1", "TOA paper, Fig. 1", table, data,
            [("fig1.png", lambda p: plot_fig1(res, p))])  # fmt: skip
    return res


@experiment(
    "toa-fig2", "TOA paper Fig. 2: relative error vs noise, complex-solution share", trials=True
)
def run_fig2(
    out_dir: Path, *, quick: bool = False, seed: int = 0, client: Any = None
) -> Fig2Result:
    res = fig2(runs=100 if quick else 1000, seed=seed, client=client)
    table = markdown_table(list(Fig2Result.HEADERS), res.rows())
    data = {"runs": res.runs, "rows": res.rows(), "headers": list(Fig2Result.HEADERS)}
    finish(out_dir, "toa-fig2", "TOA paper, Fig. 2", table, data,
            [("fig2.png", lambda p: plot_fig2(res, p))])  # fmt: skip
    return res


@experiment("table-experiment", "real table experiments (7 mics x 4 speakers): linear + BA")
def run_table(out_dir: Path, *, quick: bool = False, seed: int = 0) -> list[TableResult]:
    from .refine_table import refine_table

    results = [table_experiment(k) for k in (1, 2)]
    refined = {r.experiment: refine_table(r.experiment).refined for r in results}
    headers = [
        "experiment",
        "RMSE all 11 (cm)",
        "published (cm)",
        "mics (cm)",
        "speakers (cm)",
        "after bundle adjustment (cm)",
    ]
    rows = [
        [
            r.experiment,
            f"{100 * r.rmse:.2f}",
            f"{100 * PUBLISHED_RMSE_M[r.experiment]:.2f}",
            f"{100 * r.receiver_rmse:.2f}",
            f"{100 * r.sender_rmse:.2f}",
            f"{100 * refined[r.experiment].rmse:.2f}",
        ]
        for r in results
    ]
    data = {
        "headers": headers,
        "rows": rows,
        "solutions": {r.experiment: r.estimate.to_dict() for r in results},
    }
    finish(
        out_dir,
        "table-experiment",
        "Table experiments: linear solver (p = 2), then bundle adjustment with coplanar "
        "microphones; similarity alignment of the reference",
        markdown_table(headers, rows),
        data,
        [("table-experiment.png", lambda p: plot_table(results, p))],
    )
    return results
