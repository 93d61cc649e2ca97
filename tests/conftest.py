"""Shared test configuration.

Tests may read the real data in ``../shared`` (never the product). ``SOUNDGEOM_FULL=1``
runs the ``slow`` experiments at full size; by default they run reduced.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
FULL = os.environ.get("SOUNDGEOM_FULL") == "1"


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)


def shared_path(*parts: str) -> Path:
    """Path in ../shared; the test fails (not skips) when the data is absent."""
    p = SHARED.joinpath(*parts)
    assert p.exists(), f"missing shared data {p}"
    return p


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
