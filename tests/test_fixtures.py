"""The product's bundled data equals the authors' files in ../shared."""

from __future__ import annotations

import numpy as np
import scipy.io as sio
from conftest import ROOT, shared_path


def test_chirp_fixture_matches_the_authors_file():
    d = sio.loadmat(shared_path("data", "tdoa-chirps", "data1.mat"))
    with np.load(ROOT / "fixtures" / "tdoa-chirps" / "data1.npz") as f:
        np.testing.assert_array_equal(f["z"], d["z"])
        np.testing.assert_array_equal(f["rgt"], d["rgt"])
        assert f["sound_speed"].item() == d["sound_speed"].item() == 343.27


def test_fixtures_are_small():
    total = sum(p.stat().st_size for p in (ROOT / "fixtures").rglob("*") if p.is_file())
    assert total < 2_000_000
