"""``soundgeom solve tdoa``."""

from __future__ import annotations

import csv

import numpy as np

from soundgeom.pipeline.cli import main
from soundgeom.solvers import Geometry


def _write(path, Z):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        for row in Z:
            w.writerow(["" if not np.isfinite(v) else f"{v:.9f}" for v in row])


def test_solve_tdoa_writes_positions_with_offsets(tmp_path, capsys):
    rng = np.random.default_rng(3)
    g = Geometry(rng.uniform(0, 4, (10, 3)), rng.uniform(0, 4, (25, 3)), rng.uniform(-1, 1, 25))
    Z = g.tdoa() + 1e-3 * rng.normal(size=(10, 25))
    Z[0, 0] = np.nan
    _write(tmp_path / "z.csv", Z)
    out = tmp_path / "out"
    assert main(["solve", "tdoa", str(tmp_path / "z.csv"), "--dim", "3", "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "positions.csv")))
    assert [r["kind"] for r in rows].count("mic") == 10
    sounds = [r for r in rows if r["kind"] != "mic"]
    assert len(sounds) == 25 and all(r["offset"] != "" for r in sounds)
    offs = np.array([float(r["offset"]) for r in sounds])
    assert np.abs(offs - g.offsets).max() < 0.05
    assert (out / "geometry.json").exists()
    assert "tdoa.calibrate" in capsys.readouterr().out


def test_solve_tdoa_errors_are_one_line(tmp_path, capsys):
    _write(tmp_path / "small.csv", np.ones((5, 5)))
    assert main(["solve", "tdoa", str(tmp_path / "small.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "too few receivers" in err and "Traceback" not in err
    assert main(["solve", "tdoa", str(tmp_path / "small.csv"), "--receiver-dim", "1"]) == 2
    assert main(["solve", "tdoa", str(tmp_path / "missing.csv")]) == 2
    assert not (tmp_path / "soundgeom-out").exists()


def test_warns_when_few_entries_fit(tmp_path, caplog):
    # 3-D microphones and claps solved as a 2-D problem: most entries do not fit
    rng = np.random.default_rng(3)
    r, s = rng.uniform(-1, 1, (9, 3)), rng.uniform(-3, 3, (30, 3))
    Z = np.linalg.norm(r[:, None] - s[None], axis=2) + rng.uniform(0, 2, 30)
    _write(tmp_path / "Z.csv", Z + 1e-3 * rng.normal(size=Z.shape))
    assert main(["solve", "tdoa", str(tmp_path / "Z.csv"), "--dim", "2",
                 "--out", str(tmp_path / "o")]) == 0  # fmt: skip
    assert "entries fit the model" in caplog.text
    caplog.clear()
    assert main(["solve", "tdoa", str(tmp_path / "Z.csv"), "--dim", "3",
                 "--out", str(tmp_path / "o3")]) == 0  # fmt: skip
    assert "entries fit the model" not in caplog.text
