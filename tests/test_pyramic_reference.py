"""scripts/pyramic_reference.py: its plane-wave fit recovers a far-field layout exactly and
is biased on near-field data (the measurement behind docs/real-sets.md's Pyramic section)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "pyramic_reference.py"


def _script():
    spec = importlib.util.spec_from_file_location("pyramic_reference", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _layout(rng, m=8, n=24):
    R = rng.uniform(-0.15, 0.15, (m, 3))
    U = rng.normal(size=(n, 3))
    return R, U / np.linalg.norm(U, axis=1, keepdims=True)


def test_far_field_fit_exact_on_plane_waves(rng):
    pr = _script()
    R, U = _layout(rng)
    Z = -(R @ U.T) + rng.uniform(-1, 1, U.shape[0])[None]
    start = R + 0.01 * rng.normal(size=R.shape)
    Ustart = U + 0.05 * rng.normal(size=U.shape)
    Ustart /= np.linalg.norm(Ustart, axis=1, keepdims=True)
    fit = pr.far_field_fit(Z, np.ones(Z.shape, bool), start, Ustart)
    assert pr.errors(fit, R).max() < 1e-6  # mm


def test_far_field_fit_biased_on_curved_wavefronts(rng):
    pr = _script()
    R, U = _layout(rng)
    errs = []
    for dist in (40.0, 4.0, 2.0):  # the nearer the sources, the larger the model error
        S = U * dist
        Z = np.linalg.norm(R[:, None] - S[None], axis=2)
        errs.append(pr.errors(pr.far_field_fit(Z, np.ones(Z.shape, bool), R, U), R).max())
    assert errs[0] < errs[1] < errs[2]
    assert errs[1] > 0.5  # mm: a far-field calibration of a 30 cm array at 4 m
