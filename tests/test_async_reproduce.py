"""``soundgeom reproduce async`` (issue 13): the Monte Carlo against the CRLB, reduced."""

from __future__ import annotations

import json

import numpy as np

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.experiments.async_devices import measure, montecarlo, scene


def test_async_montecarlo_same_on_a_cluster_and_near_the_bound(dask_client):
    serial = montecarlo(6, trials=2, seed=4)
    dist = montecarlo(6, trials=2, seed=4, client=dask_client)
    assert np.array_equal(serial.errors, dist.errors, equal_nan=True)
    assert serial.pos == dist.pos and serial.failed == 0
    # fewer trials repeat the first ones
    assert np.array_equal(montecarlo(6, trials=1, seed=4).errors, serial.errors[:1])
    # two trials: only loosely near the bound (the slow test checks 10 %)
    for got, bound in (
        (serial.pos["BA"], serial.bound_pos),
        (serial.off["BA"], serial.bound_off),
        (serial.drift["BA"], serial.bound_drift),
        (serial.pos["calibrate"], serial.bound_pos),
    ):
        assert 0.1 < got / bound < 4, (got, bound)


def test_scene_is_the_model():
    truth = scene(3, np.random.default_rng(0))
    Z = measure(truth)
    dev = truth.receiver_devices
    i, j = 4, 7
    d = np.linalg.norm(truth.receivers[i] - truth.senders[j])
    want = (1 + truth.device_drift[dev[i]]) * (d + truth.offsets[j])
    assert abs(Z[i, j] - want - truth.device_offsets[dev[i]]) < 1e-9
    assert truth.device_offsets[0] == 0 and truth.device_drift[0] == 0


def test_reproduce_async_command(tmp_path, monkeypatch):
    from soundgeom.pipeline.experiments import async_devices

    monkeypatch.setattr(async_devices, "DEVICES", (6,))
    monkeypatch.setattr(
        async_devices, "montecarlo", lambda K, trials, seed, client=None: montecarlo(K, 1, seed)
    )
    assert main(["reproduce", "async", "--quick", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "async" / "results.json").read_text())
    assert data["rows"][0][:3] == ["6 x 2", "12x30", "calibrate"]
    assert "CRLB" in (tmp_path / "async" / "table.md").read_text()
