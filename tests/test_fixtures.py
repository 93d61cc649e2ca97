"""The bundled real data: unchanged (checksums recorded in fixtures/SHA256SUMS), attributed,
small; and equal to the authors' files in ../shared when that folder is there."""

from __future__ import annotations

import csv
import hashlib
import json

import numpy as np
import pytest
from conftest import SHARED

from soundgeom._resources import fixture

#: Real-data sets bundled in fixtures/ (the demo is synthetic: tests/test_synth.py checks it).
REAL_SETS = ("table-experiment", "tdoa-chirps", "dechorate", "pyramic")
DOCS = {"ATTRIBUTION.md", "README.md"}


def _sums() -> dict[str, str]:
    lines = fixture("SHA256SUMS").read_text().splitlines()
    return {name: digest for digest, name in (line.split(maxsplit=1) for line in lines if line)}


def test_real_data_matches_the_recorded_checksums():
    sums = _sums()
    for name, digest in sums.items():
        got = hashlib.sha256(fixture(name).read_bytes()).hexdigest()
        assert got == digest, f"fixtures/{name} changed (sha256 {got})"
    present = {
        f"{s}/{p.name}" for s in REAL_SETS for p in fixture(s).iterdir() if p.name not in DOCS
    }
    assert present == set(sums), "every real-data file is listed in fixtures/SHA256SUMS"


@pytest.mark.parametrize("name", REAL_SETS)
def test_each_real_set_names_its_source_and_licence(name):
    text = " ".join(fixture(name, "ATTRIBUTION.md").read_text().split())
    assert any(w in text for w in ("MIT", "CC BY", "free of charge for academic research"))
    assert "20" in text  # the cited paper's or dataset's year
    assert "SHA256SUMS" in text


def test_fixtures_are_small():
    """The wheel carries fixtures/: the demo (~1 MB) and the real sets (~1.2 MB, mostly the
    pyramic delays and the dEchorate impulse responses, 0.25 s of each in float32). 2.5 MB
    leaves room for a small addition, not for another recording."""
    total = sum(p.stat().st_size for p in fixture().rglob("*") if p.is_file())
    assert total < 2_500_000, total


def test_dechorate_direct_paths_fit_the_geometry():
    """direct-path arrival x c against the authors' positions: RMS 2.4 cm (their annotation
    and calibration), every one of the 120 arrivals present."""
    c = 345.844
    mics = {
        int(r["mic_id"]) - 1: [float(r[k]) for k in ("x_m", "y_m", "z_m")]
        for r in csv.DictReader(fixture("dechorate", "mic_positions_30.csv").open())
    }
    src = {
        int(r["pickpeak_src_index"]): [float(r[k]) for k in ("x_m", "y_m", "z_m")]
        for r in csv.DictReader(fixture("dechorate", "source_positions.csv").open())
        if r["src_type"] == "directional"
    }
    err = []
    for r in csv.DictReader(fixture("dechorate", "echo_pickpeaking.csv").open()):
        i, j = int(float(r["mic"])), int(float(r["src"]))
        err.append(float(r["direct"]) * c - np.linalg.norm(np.subtract(mics[i], src[j])))
    assert len(err) == 120 and sorted(src) == [0, 1, 2, 3] and len(mics) == 30
    assert 0.015 < np.sqrt(np.mean(np.square(err))) < 0.035


def test_pyramic_delays_fit_the_calibrated_array():
    """Far field: delay_i = -(m_i - m_0) . u / c for each direction u; the calibrated
    positions explain the measured delays to under one 48 kHz sample (measured: median
    0.82 samples; the design positions 0.88), 0.02 % gross outliers."""
    p = json.loads(fixture("pyramic", "pyramic_tdoa.json").read_text())
    cal = json.loads(fixture("pyramic", "calibrated_locations.json").read_text())
    delays = np.asarray(p["delays"], float)  # (47, 180, 3)
    u = np.asarray(p["sources"], float)  # (3 coordinates, 180 angles, 3 speakers)
    m = np.asarray(cal["microphones"], float)  # (48, 3)
    assert delays.shape == (47, 180, 3) and m.shape == (48, 3)
    c = float(p["sound_speed_mps"])
    pred = -np.einsum("ik,kas->ias", m[1:] - m[0], u) / c
    res = np.abs(delays - pred)
    assert np.median(res) < 1 / 48000
    assert np.mean(res > 1e-4) < 0.01  # a handful of gross outliers


shared = pytest.mark.skipif(not SHARED.is_dir(), reason="no ../shared beside the checkout")


@shared
@pytest.mark.parametrize(
    "name",
    sorted(
        n for n in _sums() if n.split("/")[0] in ("dechorate", "pyramic") and not n.endswith(".npz")
    ),
)
def test_copies_equal_the_files_in_shared(name):
    assert fixture(name).read_bytes() == (SHARED / "data" / name).read_bytes()


@shared
def test_conversions_equal_the_authors_mat_files():
    import scipy.io as sio

    d = sio.loadmat(SHARED / "data" / "tdoa-chirps" / "data1.mat")
    with np.load(fixture("tdoa-chirps", "data1.npz")) as f:
        np.testing.assert_array_equal(f["z"], d["z"])
        np.testing.assert_array_equal(f["rgt"], d["rgt"])
        assert f["sound_speed"].item() == d["sound_speed"].item() == 343.27
    base = SHARED / "data" / "table-experiment"
    D1 = sio.loadmat(base / "TOAmeasurements4sounds7micsInPlane_experiment1.mat")["D"]
    v = sio.loadmat(base / "cvReconPoints.mat")["visPoints"]
    D2 = sio.loadmat(base / "DMatrix_7mics2D_4sounds3D_20140415.mat")["D"]
    name = "CVReconstructedCoords_First7Mics2D_Last4SOunds3D_20140415.mat"
    R2 = sio.loadmat(base / name)["CV_reconstructedPts"].T
    for k, D, R in ((1, D1.T, (v[:3] / v[3]).T), (2, D2, R2)):
        with np.load(fixture("table-experiment", f"experiment{k}.npz")) as f:
            np.testing.assert_array_equal(f["D"], D)
            np.testing.assert_allclose(f["reference"], R, rtol=1e-15)
    d = sio.loadmat(SHARED / "data" / "dechorate" / "data_rooge.mat")
    with np.load(fixture("dechorate", "rirs.npz")) as f:
        np.testing.assert_allclose(f["rirs"][:, 0, :], d["rirs"][:12000, :, 0].T, atol=1e-7)
        np.testing.assert_array_equal(f["mics"], d["mics"].T)
        np.testing.assert_array_equal(f["sources"], d["src"].T)
        np.testing.assert_array_equal(f["direct_s"][:, 0], d["T_direct"][0])
        np.testing.assert_array_equal(f["reflections_s"][:, 0, :], d["T_reflct"].T)
        assert f["fs"].item() == d["fs"].item() == 48000
        assert f["speed_of_sound"].item() == d["c"].item()
