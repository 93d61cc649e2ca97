"""Monte Carlo: bundle adjustment reaches the Cramér–Rao bound, and its covariance is honest.

``crlb-montecarlo``: for each configuration a fixed random geometry is measured ``trials``
times with i.i.d. Gaussian noise, refined from the truth perturbed by 2 cm, aligned
rigidly (reflection allowed) to the truth and compared with :func:`solvers.refine.crlb`:
the RMS position error over the trials against the bound, and the NEES summed over the
trials against its ``chi2(sum of dof)`` 95 % interval. Each trial is one task of
:func:`pipeline.engine.map_seeds` (same numbers serially and on a Dask cluster).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom.solvers import Geometry
from soundgeom.solvers.align import procrustes

from ..engine import map_seeds
from ..tables import markdown_table
from . import experiment, finish

#: (model, receivers, senders) of the reproduction, and its noise levels (m).
CONFIGS = (("toa", 10, 20), ("tdoa", 12, 40))
SIGMAS = (1e-4, 1e-3, 1e-2)
#: Standard deviation (m) of the perturbation of the truth that starts each refinement.
START_NOISE = 0.02


@dataclass
class MonteCarlo:
    """One configuration's Monte Carlo.

    Attributes
    ----------
    rms : float
        RMS position error over trials and points after rigid alignment, m.
    bound : float
        The CRLB's prediction of that RMS, m.
    nees : float
        NEES summed over the trials; ``dof`` its degrees of freedom (sum over trials).
    errors : ndarray, shape (trials,)
        Per trial: the sum of squared position errors, m^2.
    """

    model: str
    m: int
    n: int
    sigma: float
    method: str
    trials: int
    rms: float
    bound: float
    nees: float
    dof: int
    errors: np.ndarray

    @property
    def ratio(self) -> float:
        return self.rms / self.bound

    def interval(self, level: float = 0.95) -> tuple[float, float]:
        """Two-sided ``level`` interval of ``nees`` for a consistent estimator."""
        from scipy.stats import chi2

        a = (1 - level) / 2
        lo, hi = chi2.ppf([a, 1 - a], self.dof)
        return float(lo), float(hi)


def scene(model: str, m: int, n: int, rng: np.random.Generator) -> Geometry:
    """Receivers in [-1, 1]^3, senders in [-2, 2]^3, TDOA offsets in [-1, 1] m."""
    r = rng.uniform(-1, 1, (m, 3))
    s = rng.uniform(-2, 2, (n, 3))
    o = rng.uniform(-1, 1, n) if model == "tdoa" else None
    return Geometry(r, s, offsets=o)


def trial(task: tuple[Geometry, str, float, str], seq: np.random.SeedSequence):
    """One noisy measurement of ``truth`` refined from a perturbed start.

    Returns ``(squared error sum (m^2), NEES, dof, converged)``.
    """
    from soundgeom.solvers.refine import bundle_adjust, nees

    truth, model, sigma, method = task
    rng = np.random.default_rng(seq)
    clean = truth.distances() if model == "toa" else truth.tdoa()
    M = clean + sigma * rng.normal(size=clean.shape)
    start = Geometry(
        truth.receivers + START_NOISE * rng.normal(size=truth.receivers.shape),
        truth.senders + START_NOISE * rng.normal(size=truth.senders.shape),
        offsets=None if model == "toa" else truth.offsets + START_NOISE * rng.normal(size=truth.n),
    )
    ref = bundle_adjust(M, start, model=model, sigma=sigma, method=method)
    est = ref.geometry
    T = procrustes(est.points, truth.points, reflection=True)
    sq = float(np.sum((T.apply(est.points) - truth.points) ** 2))
    v, dof = nees(est, truth, ref.covariance, ref.layout)
    return sq, float(v), int(dof), bool(ref.success)


def montecarlo(
    model: str,
    m: int,
    n: int,
    sigma: float,
    trials: int,
    seed: int,
    *,
    method: str = "trf",
    client: Any = None,
) -> MonteCarlo:
    """The Monte Carlo of one configuration (see the module docstring).

    The geometry comes from ``numpy.random.default_rng(seed)``; trial ``k`` uses the
    ``k``-th child of ``SeedSequence(seed)``, so fewer trials repeat the first ones.

    Raises
    ------
    SolveError
        A refinement that did not converge (the bound does not apply then).
    """
    from soundgeom.errors import SolveError
    from soundgeom.solvers.refine import crlb

    truth = scene(model, m, n, np.random.default_rng(seed))
    bound = crlb(truth, model, sigma=sigma)
    desc = f"crlb {model} {m}x{n} sigma={sigma:g}"
    res = map_seeds(trial, [(truth, model, sigma, method)] * trials, seed, client=client, desc=desc)
    if not all(ok for *_, ok in res):
        raise SolveError(f"{desc}: a bundle adjustment did not converge")
    sq = np.array([r[0] for r in res])
    rms = float(np.sqrt(np.mean(sq) / (m + n)))
    nees_sum = float(sum(r[1] for r in res))
    dof = int(sum(r[2] for r in res))
    return MonteCarlo(model, m, n, sigma, method, trials, rms, bound.rms, nees_sum, dof, sq)


HEADERS = ("model", "size", "sigma (m)", "method", "trials", "RMS error (m)", "CRLB (m)",
           "RMS / CRLB", "NEES / dof", "95 % interval")  # fmt: skip


def _row(r: MonteCarlo) -> list[str]:
    lo, hi = r.interval()
    return [r.model, f"{r.m}x{r.n}", f"{r.sigma:.0e}", r.method, str(r.trials),
            f"{r.rms:.4g}", f"{r.bound:.4g}", f"{r.ratio:.3f}", f"{r.nees / r.dof:.3f}",
            f"[{lo / r.dof:.3f}, {hi / r.dof:.3f}]"]  # fmt: skip


@experiment(
    "crlb-montecarlo",
    "bundle adjustment vs the Cramér–Rao bound, NEES consistency (Monte Carlo)",
    trials=True,
)
def run(
    out_dir: Path, *, quick: bool = False, seed: int = 0, client: Any = None
) -> list[MonteCarlo]:
    trials = 40 if quick else 200
    results = []
    for c, (model, m, n) in enumerate(CONFIGS):
        for k, sigma in enumerate(SIGMAS):
            results.append(
                montecarlo(model, m, n, sigma, trials, seed + 7 + k + 10 * c, client=client)
            )
        results.append(
            montecarlo(model, m, n, 1e-3, trials, seed + 8 + 10 * c, method="schur", client=client)
        )
    rows = [_row(r) for r in results]
    table = markdown_table(list(HEADERS), rows)
    table += (
        "\n\nRMS error over all trials and points after a rigid alignment to the truth; "
        f"each trial starts from the truth perturbed by {100 * START_NOISE:.0f} cm. NEES "
        "summed over the trials, its 95 % interval from chi2(trials x dof)."
    )
    data = {"trials": trials, "headers": list(HEADERS), "rows": rows}
    finish(out_dir, "crlb-montecarlo", "Bundle adjustment vs the CRLB (Monte Carlo)", table, data)
    return results
