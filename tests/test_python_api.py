"""The Python functions behind the CLI commands, and the top-level entry points."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import soundgeom
from soundgeom.errors import InputError
from soundgeom.pipeline.process import DEMO, from_arrays
from soundgeom.pipeline.recording import read_folder
from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare

FIX = Path(__file__).resolve().parents[1] / "fixtures"


def test_import_soundgeom_is_cheap_and_lazy():
    code = (
        "import sys, soundgeom; print('numpy' in sys.modules, 'soundgeom.pipeline' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
    assert soundgeom.calibrate is soundgeom.solvers.calibrate
    assert soundgeom.process.__module__ == "soundgeom.pipeline.process"
    assert soundgeom.solve is soundgeom.pipeline.solve
    with pytest.raises(AttributeError):
        soundgeom.nonexistent  # noqa: B018


def test_solve_an_array_chooses_and_names():
    D = np.load(FIX / "table-experiment" / "experiment2.npz")["D"]
    res = soundgeom.solve(D, "toa")
    g = res.geometry
    assert g.model == "toa-receivers-planar" and g.dim == 3
    assert g.receiver_names[0] == "mic1" and g.sender_names == ["spk1", "spk2", "spk3", "spk4"]
    assert "chosen by the information criterion" in res.solver
    assert "residual RMS" in res.summary() and res.out is None


def test_solve_a_labelled_csv_writes_the_cli_outputs(tmp_path):
    rng = np.random.default_rng(3)
    t = Geometry(rng.uniform(0, 4, (10, 3)), rng.uniform(0, 4, (20, 3)), rng.uniform(-1, 1, 20))
    lines = ["name," + ",".join(f"c{j}" for j in range(20))]
    lines += [f"m{i}," + ",".join(f"{v:.9f}" for v in row) for i, row in enumerate(t.tdoa())]
    (tmp_path / "z.csv").write_text("\n".join(lines) + "\n")
    res = soundgeom.solve(tmp_path / "z.csv", "tdoa", out=tmp_path / "o")
    assert res.geometry.model == "tdoa" and res.geometry.receiver_names[0] == "m0"
    assert compare(res.geometry, t).receiver_rmse < 1e-6
    rows = list(csv.DictReader(open(tmp_path / "o" / "positions.csv")))
    assert rows[0]["name"] == "m0" and rows[10]["name"] == "c0"
    # the command prints the same summary
    from soundgeom.pipeline.cli import main

    assert main(["solve", "tdoa", str(tmp_path / "z.csv"), "--out", str(tmp_path / "o2")]) == 0


def test_solve_warns_like_the_cli(tmp_path, caplog):
    rng = np.random.default_rng(3)
    r, s = rng.uniform(-1, 1, (9, 3)), rng.uniform(-3, 3, (30, 3))
    Z = np.linalg.norm(r[:, None] - s[None], axis=2) + rng.uniform(0, 2, 30)
    res = soundgeom.solve(Z + 1e-3 * rng.normal(size=Z.shape), "tdoa", dim=2)
    assert any("entries fit the model" in w for w in res.warnings)
    with pytest.raises(InputError, match="model"):
        soundgeom.solve(Z, "xyz")


@pytest.fixture(scope="module")
def demo_arrays():
    rec = read_folder(DEMO)
    text = (DEMO / "session.toml").read_text()
    signals = {s.signal: s.audio for s in rec.session.speakers}
    return rec.audio, rec.fs, text, signals, (DEMO / "reference.csv").read_text()


def test_process_arrays_equals_process_folder(demo_arrays, tmp_path):
    audio, fs, text, signals, ref = demo_arrays
    a = soundgeom.process(audio=audio, fs=fs, session=text, signals=signals, reference=ref,
                          out=tmp_path / "o")  # fmt: skip
    b = soundgeom.process(DEMO, plots=False)
    np.testing.assert_allclose(a.geometry.receivers, b.geometry.receivers, atol=1e-12)
    np.testing.assert_allclose(a.arrivals, b.arrivals, atol=1e-15)
    assert a.summary.rmse_all_m == b.summary.rmse_all_m
    assert (tmp_path / "o" / "report.html").exists()


def test_arrays_without_session_are_tdoa_with_every_channel_a_microphone():
    rec = from_arrays(np.zeros((8, 100)), 16000)
    assert rec.session.mode == "tdoa" and rec.mic_channels == list(range(8))
    assert rec.loaded and rec.read(10, 20).shape == (8, 10)


def test_process_arrays_bad_input():
    with pytest.raises(InputError, match="fs"):
        soundgeom.process(audio=np.zeros((8, 100)))
    with pytest.raises(InputError, match="shape"):
        from_arrays(np.zeros(100), 16000)
    with pytest.raises(InputError, match="not both"):
        soundgeom.process(DEMO, audio=np.zeros((8, 100)), fs=16000)
    x = np.zeros((8, 100))
    with pytest.raises(InputError, match="no signal for speaker"):
        from_arrays(x, 16000, (DEMO / "session.toml").read_text())
