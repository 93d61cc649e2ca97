"""Input that cannot hang: every public solver entry rejects absurd values at its boundary.

One finite entry of 1e160 used to hang ``soundgeom solve toa`` (its square overflows and
the SVD never returned). Every entry now raises InputError naming itself before any
factorization: the tests replace the numpy / scipy factorizations by a function that fails
the test, so "fast" is checked by the absence of such calls, not by a wall clock.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soundgeom.solvers import Geometry, InputError
from soundgeom.solvers._input import MAX_ABS, check_matrix
from soundgeom.solvers.refine import bundle_adjust
from soundgeom.solvers.tdoa import (
    positions_from_offsets,
    solve_offsets,
    solve_offsets_linear,
    solve_offsets_pollefeys,
    solve_offsets_poly,
    solve_offsets_poly_batch,
    solve_tdoa,
    solve_tdoa_planar,
)
from soundgeom.solvers.tdoa.offsets_6r8s import solve_offsets_6r8s_batch
from soundgeom.solvers.tdoa.offsets_7r6s import solve_offsets_7r6s
from soundgeom.solvers.toa import (
    diagnose_lower_dim,
    solve_factorization,
    solve_lower_dim,
    solve_lower_dim_batch,
)


def _matrix(m: int, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r, s = rng.uniform(-2, 2, (m, 3)), rng.uniform(-3, 3, (n, 3))
    return np.linalg.norm(r[:, None] - s[None], axis=2)


def _geometry(m: int, n: int) -> Geometry:
    rng = np.random.default_rng(1)
    return Geometry(rng.uniform(-2, 2, (m, 3)), rng.uniform(-3, 3, (n, 3)), np.zeros(n))


# (entry name in the message, call, shape of its matrix)
ENTRIES = [
    ("solve_offsets", lambda M: solve_offsets(M, 3), (9, 5)),
    ("solve_offsets_linear", lambda M: solve_offsets_linear(M, 3), (9, 5)),
    ("solve_offsets_pollefeys", lambda M: solve_offsets_pollefeys(M, 3), (10, 5)),
    ("solve_offsets_poly", lambda M: solve_offsets_poly(M, 3), (7, 6)),
    ("solve_offsets_poly_batch", lambda M: solve_offsets_poly_batch(M[None], 3), (7, 6)),
    ("solve_offsets_6r8s", lambda M: solve_offsets_6r8s_batch(M[None]), (6, 8)),
    ("solve_offsets_7r6s", solve_offsets_7r6s, (7, 6)),
    ("solve_tdoa", lambda M: solve_tdoa(M, 3), (9, 5)),
    ("solve_tdoa", lambda M: solve_tdoa(M, 3, receiver_dim=2), (9, 5)),
    ("solve_tdoa_planar", lambda M: solve_tdoa_planar(M, 2), (9, 5)),
    ("positions_from_offsets", lambda M: positions_from_offsets(M, np.zeros(5)), (10, 5)),
    ("solve_lower_dim", lambda M: solve_lower_dim(M, 2), (6, 4)),
    ("solve_lower_dim_batch", lambda M: solve_lower_dim_batch(M[None], 2), (6, 4)),
    ("diagnose_lower_dim", lambda M: diagnose_lower_dim(M, 2), (6, 4)),
    ("solve_factorization", lambda M: solve_factorization(M, 3), (10, 4)),
    ("bundle_adjust", lambda M: bundle_adjust(M, _geometry(*M.shape), model="tdoa"), (6, 8)),
]
IDS = [f"{name}-{i}" for i, (name, _f, _s) in enumerate(ENTRIES)]


@pytest.fixture
def no_factorizations(monkeypatch):
    """Every dense factorization the solvers use fails the test when called."""

    def boom(*args, **kwargs):
        raise AssertionError("a factorization was reached with invalid input")

    for name in ("svd", "solve", "lstsq", "eig", "eigh", "eigvals", "qr", "pinv", "det", "inv"):
        monkeypatch.setattr(np.linalg, name, boom)
    import scipy.linalg

    for name in ("svd", "solve", "lstsq", "qr", "eig", "eigh", "lu_factor", "cho_factor"):
        monkeypatch.setattr(scipy.linalg, name, boom)
    monkeypatch.setattr("soundgeom.solvers.refine.bundle.least_squares", boom)
    for name in ("_gesdd", "_getrf", "_getri", "_potrf", "_gesv"):  # LAPACK bound directly
        monkeypatch.setattr(f"soundgeom.solvers.toa.lower_dim.{name}", boom)


@pytest.mark.parametrize("entry", ENTRIES, ids=IDS)
@pytest.mark.parametrize("value", [1e160, -1e160, 2 * MAX_ABS, np.inf])
def test_huge_or_infinite_entry_is_rejected_before_any_factorization(
    entry, value, no_factorizations
):
    name, call, shape = entry
    M = _matrix(*shape)
    M[2, 1] = value
    with pytest.raises(InputError, match=name) as err:
        call(M)
    what = "infinite" if np.isinf(value) else "beyond 1e+12 m"
    assert what in str(err.value)


@pytest.mark.parametrize("entry", ENTRIES, ids=IDS)
def test_the_guard_catches_the_factorizations_of_valid_input(entry, no_factorizations):
    """The guard is real: with valid input every entry reaches a factorization."""
    _name, call, shape = entry
    with pytest.raises((AssertionError, TypeError, AttributeError)):
        call(_matrix(*shape) + 3.0)


@pytest.mark.parametrize("entry", [e for e in ENTRIES if e[0] != "bundle_adjust"], ids=IDS[:-1])
def test_missing_entry_is_rejected_where_a_complete_matrix_is_needed(entry, no_factorizations):
    name, call, shape = entry
    M = _matrix(*shape)
    M[0, 0] = np.nan
    with pytest.raises(InputError, match=f"{name}.*missing entries"):
        call(M)


def test_the_message_names_the_offending_entry():
    M = _matrix(9, 5)
    M[4, 3] = 1e160
    with pytest.raises(InputError, match=r"Z\[4, 3\] = 1e\+160 m"):
        solve_offsets(M, 3)
    M[4, 3] = np.inf
    with pytest.raises(InputError, match=r"infinite entries \(first at index \(4, 3\)\)"):
        solve_offsets(M, 3)


def test_check_matrix_accepts_the_limit_missing_entries_and_rejects_negative_distances():
    M = _matrix(6, 4)
    M[0, 0] = MAX_ABS
    assert check_matrix(M, "x") is not None
    M[0, 0] = np.nan
    assert np.isnan(check_matrix(M, "x", missing=True)[0, 0])
    assert np.isnan(check_matrix(np.full((3, 3), np.nan), "x", missing=True)).all()
    M[0, 0] = -1.0
    with pytest.raises(InputError, match="x: D has negative distances"):
        check_matrix(M, "x", name="D", nonnegative=True)
    with pytest.raises(InputError, match=r"x: Z must have shape \(m, n\)"):
        check_matrix(np.ones(3), "x")


def test_bundle_adjust_still_takes_nan_as_missing():
    g = _geometry(6, 8)
    M = g.tdoa()
    M[1, 2] = np.nan
    ref = bundle_adjust(M, g, model="tdoa")
    assert ref.success and np.abs(ref.residuals[np.isfinite(M)]).max() < 1e-9


def test_offsets_near_the_limit_still_solve():
    """Offsets of 1e9 m (a month of sound travel): the column shift keeps them solvable."""
    rng = np.random.default_rng(5)
    r, s = rng.uniform(-2, 2, (9, 3)), rng.uniform(-3, 3, (5, 3))
    o = rng.uniform(0, 1e9, 5)
    Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    [est] = solve_offsets(Z, 3)
    assert np.abs(est - o).max() < 1e-3  # the input itself is rounded to 1.2e-7 m


@pytest.mark.parametrize("model", ["toa", "tdoa"])
def test_cli_with_a_1e160_entry_exits_2_without_hanging(tmp_path, model):
    """The reported hang, end to end, in a subprocess with a timeout."""
    M = _matrix(10, 6)
    M[3, 2] = 1e160
    path = tmp_path / "M.csv"
    np.savetxt(path, M, delimiter=",")
    cmd = [sys.executable, "-m", "soundgeom", "solve", model, str(path)]
    cmd += ["--out", str(tmp_path / "out")]
    env = _environment()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 2, done.stderr
    assert f"soundgeom solve {model}" in done.stderr and "[3, 2] = 1e+160 m" in done.stderr


def _environment() -> dict[str, str]:
    """This run's environment, with ``soundgeom`` importable from where it is imported here."""
    import os

    import soundgeom

    env = dict(os.environ)
    parent = str(Path(soundgeom.__file__).parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([parent, env.get("PYTHONPATH", "")])
    return env
