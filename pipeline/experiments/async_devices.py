"""Monte Carlo: asynchronous devices (issue 13) against the Cramér–Rao bound.

``async``: for a few device counts ``K`` (2 microphones per device, 30 sounds over 60 s,
device offsets up to 5 s, drift up to 50 ppm, as the issue's synthetic target) a fixed
random scene is measured ``trials`` times with i.i.d. Gaussian noise. Every trial is
solved twice:

- ``calibrate``: :func:`soundgeom.solvers.calibrate` with ``devices`` and ``drift=True``,
  no starting guess (the product's path);
- ``BA``: :func:`soundgeom.solvers.refine.bundle_adjust` ``model="tdoa-async"`` started
  from the truth (the efficiency of the estimator itself).

The table gives, per method, the RMS over the trials of the microphone position error
(rigid alignment on the microphones, :func:`soundgeom.solvers.align.compare`), of the
device offsets (metres, the reference device excluded) and of the drifts (ppm), each next
to its bound from :func:`soundgeom.solvers.refine.crlb` (the RMS of the per-node 1-sigma
bounds). Each trial is one task of :func:`pipeline.engine.map_seeds`: the same numbers
serially and on a Dask cluster (``--workers``/``--scheduler``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom.solvers import Geometry

from ..engine import map_seeds
from ..tables import markdown_table
from . import experiment, finish

#: Device counts of the reproduction (2 microphones each) and its noise level (m).
DEVICES = (4, 6, 8)
PER_DEVICE = 2
SOUNDS = 30
SIGMA = 1e-3
#: Speed of sound (m/s) converting the offsets (s) of the scene.
C = 343.0
#: Scene: offsets up to OFFSET_S seconds, drift up to DRIFT_PPM, sounds over SPAN_S s.
OFFSET_S, DRIFT_PPM, SPAN_S = 5.0, 50.0, 60.0


@dataclass
class AsyncMonteCarlo:
    """One device count's Monte Carlo (errors are RMS over the trials).

    Attributes
    ----------
    pos, off, drift : dict
        Per method (``"calibrate"``, ``"BA"``): microphone position RMS (m), device
        offset RMS (m), drift RMS (dimensionless).
    bound_pos, bound_off, bound_drift : float
        The Cramér–Rao bounds of the same (RMS of the per-node bounds).
    failed : int
        Trials the calibration could not solve (left out of its RMS).
    errors : ndarray, shape (trials, 6)
        Per trial: squared-error means (position, offset, drift) of calibrate, then BA.
    """

    K: int
    m: int
    n: int
    sigma: float
    trials: int
    pos: dict
    off: dict
    drift: dict
    bound_pos: float
    bound_off: float
    bound_drift: float
    failed: int
    errors: np.ndarray


def scene(K: int, rng: np.random.Generator, per: int = PER_DEVICE, n: int = SOUNDS) -> Geometry:
    """K devices x ``per`` microphones in [-2, 2]^3, ``n`` sounds in [-3, 3]^3 over 60 s."""
    m = K * per
    R = rng.uniform(-2, 2, (m, 3))
    S = rng.uniform(-3, 3, (n, 3))
    o = np.sort(rng.uniform(0, SPAN_S * C, n))
    dev = np.repeat(np.arange(K), per)
    u = np.r_[0.0, rng.uniform(-OFFSET_S, OFFSET_S, K - 1) * C]
    eps = np.r_[0.0, rng.uniform(-DRIFT_PPM, DRIFT_PPM, K - 1) * 1e-6]
    return Geometry(R, S, o, receiver_devices=dev, device_offsets=u, device_drift=eps)


def measure(truth: Geometry) -> np.ndarray:
    """Noise-free ``z_ij = (1 + eps_d)(||r_i - s_j|| + o_j) + u_d``, metres."""
    dev = truth.receiver_devices
    f = (1 + truth.device_drift[dev])[:, None]
    return f * (truth.distances() + truth.offsets[None]) + truth.device_offsets[dev][:, None]


def _errors(g: Geometry, truth: Geometry) -> list[float]:
    from soundgeom.solvers.align import compare

    c = compare(g, truth)
    return [
        float(np.mean(c.receiver_errors**2)),
        float(np.mean((g.device_offsets - truth.device_offsets)[1:] ** 2)),
        float(np.mean((g.device_drift - truth.device_drift)[1:] ** 2)),
    ]


def trial(task: tuple[Geometry, float], seq: np.random.SeedSequence) -> list[float]:
    """One noisy measurement solved by calibrate (no guess) and by BA from the truth.

    Returns the six squared-error means of :attr:`AsyncMonteCarlo.errors` (NaN for a
    calibration that failed).
    """
    from soundgeom import solvers
    from soundgeom.errors import SoundgeomError
    from soundgeom.solvers.refine import bundle_adjust

    truth, sigma = task
    rng = np.random.default_rng(seq)
    Z = measure(truth) + sigma * rng.normal(size=(truth.m, truth.n))
    try:
        g = solvers.calibrate(Z, model="tdoa", devices=truth.receiver_devices, drift=True)
        cal = _errors(g, truth)
    except SoundgeomError:
        cal = [np.nan] * 3
    ba = bundle_adjust(Z, truth, model="tdoa-async", drift=True, method="schur").geometry
    return cal + _errors(ba, truth)


def montecarlo(
    K: int, trials: int, seed: int, *, sigma: float = SIGMA, client: Any = None
) -> AsyncMonteCarlo:
    """The Monte Carlo of ``K`` devices (see the module docstring).

    The scene comes from ``numpy.random.default_rng(seed)``; trial ``k`` uses the ``k``-th
    child of ``SeedSequence(seed)``, so fewer trials repeat the first ones.
    """
    from soundgeom.solvers.refine import crlb

    truth = scene(K, np.random.default_rng(seed))
    b = crlb(truth, "tdoa-async", sigma=sigma, drift=True)
    desc = f"async K={K} sigma={sigma:g}"
    res = np.array(map_seeds(trial, [(truth, sigma)] * trials, seed, client=client, desc=desc))
    ok = np.isfinite(res[:, 0])

    def rms(col: int, rows: np.ndarray) -> float:
        return float(np.sqrt(np.mean(res[rows, col]))) if rows.any() else float("nan")

    every = np.ones(trials, dtype=bool)
    return AsyncMonteCarlo(
        K, truth.m, truth.n, sigma, trials,
        pos={"calibrate": rms(0, ok), "BA": rms(3, every)},
        off={"calibrate": rms(1, ok), "BA": rms(4, every)},
        drift={"calibrate": rms(2, ok), "BA": rms(5, every)},
        bound_pos=float(b.receiver_rms),
        bound_off=float(np.sqrt(np.mean(b.device_offset_std[1:] ** 2))),
        bound_drift=float(np.sqrt(np.mean(b.device_drift_std[1:] ** 2))),
        failed=int((~ok).sum()),
        errors=res,
    )  # fmt: skip


HEADERS = ("devices", "size", "method", "trials", "position RMS (mm)", "CRLB (mm)",
           "offset RMS (µs)", "CRLB (µs)", "drift RMS (ppm)", "CRLB (ppm)", "failed")  # fmt: skip


def _rows(r: AsyncMonteCarlo) -> list[list[str]]:
    us = 1e6 / C
    out = []
    for meth in ("calibrate", "BA"):
        out.append([
            f"{r.K} x {PER_DEVICE}", f"{r.m}x{r.n}", meth, str(r.trials),
            f"{r.pos[meth] * 1e3:.3f}", f"{r.bound_pos * 1e3:.3f}",
            f"{r.off[meth] * us:.2f}", f"{r.bound_off * us:.2f}",
            f"{r.drift[meth] * 1e6:.4f}", f"{r.bound_drift * 1e6:.4f}",
            str(r.failed) if meth == "calibrate" else "–",
        ])  # fmt: skip
    return out


@experiment(
    "async",
    "asynchronous devices: position, offset and drift errors vs the CRLB (Monte Carlo)",
    trials=True,
)
def run(
    out_dir: Path,
    *,
    quick: bool = False,
    seed: int = 0,
    client: Any = None,
    devices: tuple[int, ...] | None = None,
    trials: int | None = None,
) -> list[AsyncMonteCarlo]:
    trials = trials if trials is not None else (10 if quick else 50)
    devices = DEVICES if devices is None else devices
    results = [montecarlo(K, trials, seed + 13 + K, client=client) for K in devices]
    rows = [row for r in results for row in _rows(r)]
    table = markdown_table(list(HEADERS), rows)
    table += (
        f"\n\n{PER_DEVICE} microphones per device, {SOUNDS} sounds over {SPAN_S:g} s, "
        f"offsets up to {OFFSET_S:g} s, drift up to {DRIFT_PPM:g} ppm, noise "
        f"{SIGMA * 1e3:g} mm. calibrate: no starting guess; BA: bundle adjustment from the "
        "truth. Offsets in µs (metres / c), reference device excluded; the CRLB columns "
        "are the RMS of the per-node bounds."
    )
    data = {"trials": trials, "headers": list(HEADERS), "rows": rows}
    finish(out_dir, "async", "Asynchronous devices vs the CRLB (Monte Carlo)", table, data)
    return results
