"""The one robust estimator (solvers.robust) through its TOA and TDOA models.

Sparse patterns, the no-solvable-pattern message, single gross entries, overflowing values,
node-level decisions, flags, covariances, shift invariance, exact and noisy data; the real
dechorate and pyramic sets when their fixtures are present.
"""

from __future__ import annotations

import csv
import json
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from soundgeom.solvers import Geometry, InputError
from soundgeom.solvers.align import compare
from soundgeom.solvers.errors import SolveError
from soundgeom.solvers.robust import BlockSampler
from soundgeom.solvers.tdoa import TdoaModel
from soundgeom.solvers.tdoa import calibrate as tdoa_calibrate
from soundgeom.solvers.toa import calibrate as toa_calibrate

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def room(seed: int, m: int = 12, n: int = 12) -> Geometry:
    r = np.random.default_rng(seed)
    box = np.array([4.0, 4.0, 2.4])
    return Geometry(
        r.uniform(0, 1, (m, 3)) * box, r.uniform(0, 1, (n, 3)) * box, r.uniform(-2, 2, n)
    )


def sparse_pattern(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((12, 12)) >= 0.22


def blocks(obs: np.ndarray, rows: int, cols: int) -> int:
    return sum(
        obs[:, list(c)].all(axis=1).sum() >= rows for c in combinations(range(obs.shape[1]), cols)
    )


def test_sparse_12x12_without_a_complete_9x5_block():
    obs = sparse_pattern(21)
    assert 0.20 <= 1 - obs.mean() <= 0.25
    assert blocks(obs, 9, 5) == 0  # the linear 9r/5s problem has no block at all
    g = room(1021)
    errs = []
    for noise in (0.0, 1e-4, 1e-3):
        Z = g.tdoa() + noise * np.random.default_rng(5).normal(size=(12, 12))
        Z[~obs] = np.nan
        e = tdoa_calibrate(Z)
        assert e.metadata["minimal_problem"] == "7r/6s"
        assert np.isfinite(e.receivers).all() and np.isfinite(e.senders).all()
        errs.append(compare(e, g).rmse)
    assert errs[0] < 1e-9
    assert errs[0] < errs[1] < errs[2] < 0.01  # measured 4 mm at 1 mm noise


def test_no_solvable_pattern_says_what_is_missing():
    obs = sparse_pattern(2)
    assert blocks(obs, 9, 5) == blocks(obs, 7, 6) == blocks(obs, 6, 8) == 0
    Z = room(3).tdoa()
    Z[~obs] = np.nan
    with pytest.raises(SolveError, match=r"no solvable minimal problem") as exc:
        tdoa_calibrate(Z)
    msg = str(exc.value)
    for need in ("9r/5s needs 5 senders observed by the same 9 receivers", "7r/6s", "6r/8s"):
        assert need in msg
    assert "common receivers found" in msg
    # the sampler names the largest block it found, below what the problem needs
    model = TdoaModel(Z, 3)
    with pytest.raises(SolveError):
        BlockSampler(model.obs, model.problems())


@pytest.mark.parametrize("value", [1.0, 1e9])
def test_tdoa_single_gross_entry_equals_entry_missing(value):
    g = room(1, 12, 30)
    Z = g.tdoa() + 1e-3 * np.random.default_rng(1).normal(size=(12, 30))
    Zm, Zo = Z.copy(), Z.copy()
    Zm[3, 5] = np.nan
    Zo[3, 5] += value
    em, eo = tdoa_calibrate(Zm), tdoa_calibrate(Zo)
    assert not eo.inliers[3, 5]
    assert eo.inliers[:, 5].sum() == em.inliers[:, 5].sum() == 11  # not the whole column
    assert compare(eo, em).rmse < 0.3e-3  # within the noise (1 mm)
    assert abs(compare(eo, g).receiver_rmse - compare(em, g).receiver_rmse) < 0.1e-3


def test_toa_placeholder_is_one_outlier():
    g = room(2, 12, 20)
    h = Geometry(g.receivers, g.senders)
    D = h.distances() + 1e-3 * np.random.default_rng(2).normal(size=(12, 20))
    Dm, Do = D.copy(), D.copy()
    Dm[4, 7] = np.nan
    Do[4, 7] = 9999.0  # a placeholder: kept out of every solver from the start
    em, eo = toa_calibrate(Dm), toa_calibrate(Do)
    assert not eo.inliers[4, 7] and eo.metadata["screened_entries"] == 1
    assert compare(eo, em).rmse < 1e-9


@pytest.mark.parametrize("calibrate", [toa_calibrate, tdoa_calibrate])
def test_overflowing_value_is_rejected_quickly(calibrate):
    g = room(3, 12, 20)
    M = g.distances()
    M[2, 2] = 1e160  # its square overflows: the SVD would never return
    # rejected at the boundary, before any factorization (tests/test_solver_input.py
    # checks that no LAPACK call is reached)
    with pytest.raises(InputError, match=r"calibrate: M\[2, 2\] = 1e\+160 m is beyond"):
        calibrate(M)


@pytest.mark.parametrize("model", ["toa", "tdoa"])
def test_microphone_with_a_constant_latency_stays_placed(model):
    # every entry of microphone 3 is 8 mm late (a channel latency): model error of that
    # node, not 8 outliers
    g = room(4, 12, 8)
    rng = np.random.default_rng(4)
    if model == "toa":
        M, cal = Geometry(g.receivers, g.senders).distances(), toa_calibrate
    else:
        M, cal = g.tdoa(), tdoa_calibrate
    M = M + 1e-3 * rng.normal(size=M.shape)
    M[3] += 0.008
    e = cal(M)
    assert np.isfinite(e.receivers).all()
    assert e.inliers[3].sum() >= 6
    assert not e.receiver_flags[3].startswith("undetermined")
    assert compare(e, g).receiver_errors[3] < 0.03


def test_flags_covariances_and_undetermined_nodes():
    g = room(5, 12, 30)
    rng = np.random.default_rng(5)
    Z = g.tdoa() + 1e-3 * rng.normal(size=(12, 30))
    Z[7] += rng.uniform(0.3, 2.0, 30) * rng.choice([-1, 1], 30)  # a receiver with garbage
    e = tdoa_calibrate(Z)
    assert np.isnan(e.receivers[7]).all()
    assert e.receiver_flags[7].startswith("undetermined")
    assert 7 in e.metadata["undetermined"]["receivers"]
    assert len(e.receiver_flags) == 12 and len(e.sender_flags) == 30
    assert all(f == "" for i, f in enumerate(e.receiver_flags) if i != 7)
    assert 0.5e-3 < e.noise_m < 2e-3
    placed = np.isfinite(e.receivers).all(axis=1)
    assert e.receiver_cov.shape == (12, 3, 3) and e.sender_cov.shape == (30, 3, 3)
    assert np.isfinite(e.receiver_cov[placed]).all() and np.isnan(e.receiver_cov[~placed]).all()
    assert np.isfinite(e.sender_cov).all() and np.isfinite(e.offset_std).all()
    # the predicted error is the right size (1-sigma vs the actual error after alignment)
    none = np.zeros((0, 3))
    err = compare(Geometry(e.receivers[placed], none), Geometry(g.receivers[placed], none))
    pred = np.sqrt(np.trace(e.receiver_cov[placed], axis1=1, axis2=2).mean())
    assert 0.3 < err.receiver_rmse / pred < 3.0


def test_far_field_senders_are_flagged_range_undetermined():
    # a 30 cm array and speakers 3.5-4 m away (Pyramic): directions, not ranges
    rng = np.random.default_rng(6)
    r = rng.uniform(-0.15, 0.15, (16, 3))
    u = rng.normal(size=(40, 3))
    s = u / np.linalg.norm(u, axis=1)[:, None] * rng.uniform(3.5, 4.0, (40, 1))
    g = Geometry(r, s, rng.uniform(-1, 1, 40))
    e = tdoa_calibrate(g.tdoa() + 1e-3 * rng.normal(size=(16, 40)))  # Pyramic: 1.2 mm
    none = np.zeros((0, 3))
    assert compare(Geometry(e.receivers, none), Geometry(r, none)).receiver_rmse < 2e-3
    ok = np.isfinite(e.senders).all(axis=1)
    for j in range(40):
        has_cov = ok[j] and np.isfinite(e.sender_cov[j]).all()
        assert has_cov or "range undetermined" in e.sender_flags[j]
    assert sum("range undetermined, direction only" in f for f in e.sender_flags) >= 30


@pytest.mark.parametrize("shift", [0.0, 1e3, 1e6])
def test_tdoa_column_shifts_do_not_change_the_geometry(shift):
    g = room(7, 12, 30)
    Z = g.tdoa() + 1e-3 * np.random.default_rng(7).normal(size=(12, 30))
    base = tdoa_calibrate(Z)
    c = shift * np.random.default_rng(8).uniform(0, 1, 30)
    e = tdoa_calibrate(Z + c[None])
    assert compare(e, base).rmse < 1e-6
    assert np.abs((e.offsets - c) - base.offsets).max() < 1e-6 * max(shift, 1.0)


@pytest.mark.parametrize("model", ["toa", "tdoa"])
def test_exact_and_noisy(model):
    g = room(9, 12, 30)
    M0 = Geometry(g.receivers, g.senders).distances() if model == "toa" else g.tdoa()
    cal = toa_calibrate if model == "toa" else tdoa_calibrate
    rng = np.random.default_rng(9)
    errs = [compare(cal(M0 + s * rng.normal(size=M0.shape)), g).rmse for s in (0.0, 1e-3, 1e-2)]
    assert errs[0] < 1e-9
    assert errs[0] < errs[1] < errs[2] < 0.05


# ---------------------------------------------------------------- real sets (fixtures)
DECH = FIXTURES / "dechorate"
PYR = FIXTURES / "pyramic"
#: Bundle adjustment of the 30 x 4 matrix started from the reference ends this far from it
#: (microphone RMS, rigid; ../shared/data/README.md): the target of a calibration.
DECHORATE_BA_M = 0.089


def _rms_rigid(X: np.ndarray, Y: np.ndarray) -> float:
    from soundgeom.solvers.align import procrustes, rmse

    return rmse(procrustes(Y, X, reflection=True).apply(Y), X)


@pytest.mark.skipif(
    not (DECH / "echo_pickpeaking.csv").exists(), reason="fixtures/dechorate missing"
)
def test_dechorate_every_microphone_placed():
    D = np.full((30, 4), np.nan)
    with open(DECH / "echo_pickpeaking.csv") as f:
        for r in csv.DictReader(f):
            D[int(float(r["mic"])), int(float(r["src"]))] = float(r["direct"]) * 345.844
    with open(DECH / "mic_positions_30.csv") as f:
        mics = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in csv.DictReader(f)])
    g = toa_calibrate(D)
    assert np.isfinite(g.receivers).all()  # was 8 of 30 (noise scale collapsed)
    assert _rms_rigid(mics, g.receivers) <= 1.1 * DECHORATE_BA_M  # measured 7.98 cm
    assert np.isfinite(g.receiver_cov).all()


@pytest.mark.skipif(not (PYR / "pyramic_tdoa.json").exists(), reason="fixtures/pyramic missing")
def test_pyramic_microphones_and_speakers():
    with open(PYR / "pyramic_tdoa.json") as f:
        d = json.load(f)
    delays = np.asarray(d["delays"], float)[:, ::9, :]  # every 9th turntable angle
    Z = np.vstack([np.zeros((1, delays[0].size)), d["sound_speed_mps"] * delays.reshape(47, -1)])
    with open(PYR / "calibrated_locations.json") as f:
        cal = np.asarray(json.load(f)["microphones"], float)
    g = tdoa_calibrate(Z)
    assert np.isfinite(g.receivers).all()
    assert _rms_rigid(cal, g.receivers) <= 2.5e-3
    for j in range(g.n):
        assert np.isfinite(g.sender_cov[j]).all() or "range undetermined" in g.sender_flags[j]


def _fine_room(seed: int = 1, n: int = 100, sigma: float = 5e-5):
    """Issue 15's 16 x 600 recording in small: 16 microphones in the middle of a room, claps
    around them, 0.05 mm noise (the second RANSAC pass runs at 0.5 mm)."""
    rng = np.random.default_rng(seed)
    R = rng.uniform([2.5, 2, 0.8], [4.5, 4, 1.8], (16, 3))
    S = rng.uniform([0.5, 0.5, 0.5], [6.5, 5.5, 2.0], (n, 3))
    truth = Geometry(R, S, rng.uniform(0, 10, n))
    return truth, truth.tdoa() + sigma * rng.normal(size=(16, n))


def test_fine_threshold_pass_stops_on_the_completed_inlier_ratio():
    """At the second pass's fine threshold (10 noise scales) hypotheses from noisy minimal
    samples leave senders unplaced; counted as outliers they made the adaptive rule draw
    all 200 samples on a matrix with no outlier."""
    truth, Z = _fine_room()
    e = tdoa_calibrate(Z)
    md = e.metadata
    assert md["ransac_passes"] == 2 and md["ransac_threshold_m"] < 1e-3
    assert md["ransac_iterations"] < 100  # was 210 (10 + the 200 of the second pass)
    assert e.inliers.all()
    assert compare(e, truth).receiver_rmse < 1e-4


def test_candidates_with_one_fit_are_polished_once(monkeypatch):
    """The passes' best hypotheses and runners-up converge to one minimum: one polish, the
    geometry of polishing every candidate."""
    from soundgeom.solvers.robust import estimator

    _, Z = _fine_room()
    e = tdoa_calibrate(Z)
    assert e.metadata["polish_candidates"] == 6
    assert e.metadata["polishes"] < 3
    monkeypatch.setattr(estimator, "SAME_FIT", -1.0)  # every candidate polished
    a = tdoa_calibrate(Z)
    assert a.metadata["polishes"] == 6
    assert np.abs(a.receivers - e.receivers).max() < 1e-9
    assert np.abs(a.residuals - e.residuals).max() < 1e-9
    assert np.array_equal(a.inliers, e.inliers)
