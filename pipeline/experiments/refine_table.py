"""``soundgeom reproduce table-ba``: bundle adjustment of the two real table experiments.

7 microphones on a table (a plane) and 4 speakers in the room (Burgess, Kuang, Åström).
Each experiment is solved with the linear lower-dimensional solver (p = 2), then refined
by maximum-likelihood bundle adjustment with the microphones kept coplanar
(``receiver_dim=2``). Both are compared with the computer-vision reference as the paper
does: the reference is aligned to the solution by a similarity transform, each speaker's
mirror image in the table plane is resolved, RMSE over all 11 points.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soundgeom.solvers import Geometry
from soundgeom.solvers.align import Comparison, compare
from soundgeom.solvers.refine import Refinement, bundle_adjust
from soundgeom.solvers.toa import solve_lower_dim

from ..atomic import staged_dir, write_text
from ..plots_refine import plot_residuals, plot_uncertainty
from . import experiment

#: Linear solution as published, and the issue-4 targets after bundle adjustment (metres).
PUBLISHED_LINEAR_M = {1: 0.0235, 2: 0.0395}
TARGET_BA_M = {1: 0.0105, 2: 0.0395}


def load(k: int) -> tuple[np.ndarray, Geometry]:
    """Table experiment ``k``: D (7, 4) in metres (rows = microphones), reference geometry."""
    from .toa_paper import load_table_experiment

    return load_table_experiment(k)


@dataclass
class TableBA:
    """One refined table experiment."""

    experiment: int
    linear: Comparison
    refined: Comparison
    refinement: Refinement

    def row(self) -> list[object]:
        r = self.refinement
        g = r.geometry
        pred = np.sqrt(
            (np.trace(g.receiver_cov, axis1=1, axis2=2).sum()
             + np.trace(g.sender_cov, axis1=1, axis2=2).sum()) / (g.m + g.n)
        )  # fmt: skip
        return [
            self.experiment,
            f"{100 * self.linear.rmse:.2f}",
            f"{100 * PUBLISHED_LINEAR_M[self.experiment]:.2f}",
            f"{100 * self.refined.rmse:.2f}",
            f"{100 * TARGET_BA_M[self.experiment]:.2f}",
            f"{100 * self.refined.receiver_rmse:.2f}",
            f"{100 * self.refined.sender_rmse:.2f}",
            f"{1000 * r.sigma:.2f}",
            f"{100 * pred:.2f}",
            r.iterations,
        ]

    HEADERS = (
        "experiment",
        "linear RMSE (cm)",
        "published linear (cm)",
        "BA RMSE (cm)",
        "target (cm)",
        "BA mics (cm)",
        "BA speakers (cm)",
        "sigma from residuals (mm)",
        "predicted 1-σ RMS (cm)",
        "iterations",
    )


def refine_table(k: int) -> TableBA:
    """Linear solution, then bundle adjustment with coplanar microphones, both compared."""
    D, ref = load(k)
    [g] = solve_lower_dim(D, 2)
    kw = {"scale": True, "reflection": True, "direction": "reference_to_estimate"}
    lin = compare(g, ref, **kw)
    r = bundle_adjust(D, g, model="toa", receiver_dim=2)
    return TableBA(k, lin, compare(r.geometry, ref, **kw), r)


def _table(results: list[TableBA]) -> str:
    rows = [r.row() for r in results]
    out = ["| " + " | ".join(TableBA.HEADERS) + " |", "|" + "---|" * len(TableBA.HEADERS)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


@experiment("table-ba", "table experiments refined by bundle adjustment (receiver_dim=2)")
def run(out_dir: Path, *, quick: bool = False, seed: int = 0) -> list[TableBA]:
    """Refine both experiments; write table.md, results.json, geometries and plots."""
    results = [refine_table(k) for k in (1, 2)]
    table = _table(results)
    title = "Table experiments after bundle adjustment (receiver_dim=2)"
    note = (
        "RMSE over all 11 points after aligning the computer-vision reference to the "
        "solution with a similarity transform (per-speaker mirror resolved). sigma is "
        "estimated from the 28 residuals (5 degrees of freedom), so the predicted RMS is "
        "rough."
    )
    dest = Path(out_dir) / "table-ba"
    data = {
        "headers": list(TableBA.HEADERS),
        "rows": [r.row() for r in results],
        "experiments": {
            str(r.experiment): {
                "linear_rmse_m": r.linear.rmse,
                "ba_rmse_m": r.refined.rmse,
                "status": r.refinement.status,
                "message": r.refinement.message,
                "sigma_m": r.refinement.sigma,
            }
            for r in results
        },
    }
    with staged_dir(dest) as tmp:
        for r in results:
            k = r.experiment
            g = r.refinement.geometry
            plot_residuals(g, tmp / f"residuals_exp{k}.png", title=f"experiment {k}: residuals")
            plot_uncertainty(
                r.refined.estimate,
                tmp / f"uncertainty_exp{k}.png",
                reference=r.refined.reference,
                title=f"experiment {k}: BA RMSE {100 * r.refined.rmse:.2f} cm (top view)",
            )
            write_text(tmp / f"geometry_exp{k}.json", json.dumps(g.to_dict(), indent=1) + "\n")
        write_text(tmp / "table.md", f"# {title}\n\n{table}\n\n{note}\n")
        write_text(tmp / "results.json", json.dumps(data, indent=2) + "\n")
    print(f"{title}\n\n{table}\n\n{note}\n\nwritten to {dest}/")
    return results
