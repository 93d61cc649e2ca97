"""Monte Carlo: bundle adjustment reaches the Cramér–Rao bound and its covariance is honest.

For each configuration a fixed random geometry is measured ``TRIALS`` times with i.i.d.
Gaussian noise, refined from ground truth perturbed by 2 cm, aligned rigidly to the truth,
and compared with :func:`solvers.refine.crlb`:

- RMS position error over all trials within 10 % of the CRLB prediction;
- average NEES (normalized by its degrees of freedom) inside the 95 % interval of
  ``chi2(TRIALS * dof) / (TRIALS * dof)``.

Reduced run by default (40 trials); ``SOUNDGEOM_FULL=1`` runs the 200 trials of issue 4.
"""

from __future__ import annotations

import pytest
from conftest import FULL
from scipy.stats import chi2

from soundgeom.pipeline.experiments.crlb_montecarlo import CONFIGS, SIGMAS, montecarlo

TRIALS = 200 if FULL else 40
CONFIGS = list(CONFIGS)
SIGMAS = list(SIGMAS)


def _run(model: str, m: int, n: int, sigma: float, trials: int, seed: int, method: str = "trf"):
    r = montecarlo(model, m, n, sigma, trials, seed, method=method)
    assert r.trials == trials and r.errors.shape == (trials,)
    return r.rms, r.bound, r.nees, r.dof


@pytest.mark.slow
@pytest.mark.parametrize("model,m,n", CONFIGS)
@pytest.mark.parametrize("sigma", SIGMAS)
def test_rms_reaches_crlb_and_nees_is_consistent(model, m, n, sigma):
    seed = 7 + SIGMAS.index(sigma) + 10 * CONFIGS.index((model, m, n))
    rms, bound, nees_sum, dof = _run(model, m, n, sigma, TRIALS, seed)
    ratio = rms / bound
    lo, hi = chi2.ppf([0.025, 0.975], dof)
    print(
        f"{model} {m}x{n} sigma={sigma:g}: trials={TRIALS} RMS={rms:.4g} m CRLB={bound:.4g} m "
        f"ratio={ratio:.3f} NEES/dof={nees_sum / dof:.3f} in [{lo / dof:.3f}, {hi / dof:.3f}]"
    )
    assert 0.9 <= ratio <= 1.1, f"RMS {rms:.3g} m vs CRLB {bound:.3g} m (ratio {ratio:.3f})"
    assert lo <= nees_sum <= hi, (
        f"NEES/dof {nees_sum / dof:.3f} outside [{lo / dof:.3f}, {hi / dof:.3f}]"
    )


@pytest.mark.slow
@pytest.mark.parametrize("model,m,n", CONFIGS)
def test_schur_method_reaches_crlb_and_nees_is_consistent(model, m, n):
    """method="schur" (the optimizer of the robust calibrations), sigma = 1 mm."""
    seed = 8 + 10 * CONFIGS.index((model, m, n))
    rms, bound, nees_sum, dof = _run(model, m, n, 1e-3, TRIALS, seed, method="schur")
    lo, hi = chi2.ppf([0.025, 0.975], dof)
    print(f"schur {model} {m}x{n}: RMS/CRLB={rms / bound:.3f} NEES/dof={nees_sum / dof:.3f}")
    assert 0.9 <= rms / bound <= 1.1
    assert lo <= nees_sum <= hi
