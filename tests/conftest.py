"""Shared test configuration.

Tests read real data from the bundled ``fixtures/`` (:func:`soundgeom._resources.fixture`),
never from ``../shared``: a clone without it passes the whole suite. ``SOUNDGEOM_FULL=1``
runs the ``slow`` experiments at full size; by default they run reduced.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import numpy as np
import pytest

from soundgeom._resources import fixture

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[1]
#: The project's real data beside the checkout, when there is one (only
#: tests/test_fixtures.py compares the bundled copies with it, and skips without it).
SHARED = ROOT.parent / "shared"
FULL = os.environ.get("SOUNDGEOM_FULL") == "1"


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def table_experiment(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Bundled table experiment ``k`` (1 or 2): D (7, 4) metres, rows = microphones, and the
    computer-vision reference (11, 3), rows 0-6 microphones, 7-10 speakers, up to scale."""
    with np.load(fixture("table-experiment", f"experiment{k}.npz")) as z:
        return np.asarray(z["D"], float), np.asarray(z["reference"], float)


def chirps_data1() -> tuple[np.ndarray, np.ndarray]:
    """Bundled tdoa-chirps data1: Z (12, 89) metres and motion-capture microphones (12, 3)."""
    with np.load(fixture("tdoa-chirps", "data1.npz")) as d:
        return np.asarray(d["z"], float), np.asarray(d["rgt"], float).T


@pytest.fixture(scope="session")
def dask_client():
    """A real in-process Dask cluster (one worker, two threads), shared by the tests."""
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            processes=False, n_workers=1, threads_per_worker=2, dashboard_address=":0"
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client
