"""``soundgeom solve toa`` and the command-line error contract."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.tables import read_matrix, write_matrix
from soundgeom.solvers import Geometry
from soundgeom.solvers.align import compare
from soundgeom.solvers.synthetic import lower_dim_scene


def run(argv, capsys):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("solve", "reproduce"):
        assert cmd in out


def test_solve_toa_writes_positions(tmp_path, capsys):
    truth = lower_dim_scene(8, 5, 2, seed=4)
    D = truth.distances()
    write_matrix(tmp_path / "D.csv", D)
    out = tmp_path / "out"
    rc, stdout, err = run(
        ["solve", "toa", str(tmp_path / "D.csv"), "--receiver-dim", "2", "--out", str(out)],
        capsys,
    )
    assert rc == 0, err
    assert "residual RMS" in stdout
    rows = list(csv.DictReader(open(out / "positions.csv")))
    assert [r["kind"] for r in rows] == ["mic"] * 8 + ["speaker"] * 5
    assert rows[0]["name"] == "mic1" and rows[8]["name"] == "spk1"
    pts = np.array([[float(r[k]) for k in "xyz"] for r in rows])
    est = Geometry(pts[:8], pts[8:], receiver_dim=2)
    assert compare(est, truth).rmse < 1e-5  # 6 decimals in the CSV
    assert (out / "geometry.json").exists()


def test_matrix_csv_with_labels_and_missing_cells(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("name,s1,s2\nmicA,1.0,\nmicB,2.5,3\n")
    M, rows, cols = read_matrix(p)
    assert rows == ["micA", "micB"] and cols == ["s1", "s2"]
    assert np.isnan(M[0, 1]) and M[1, 1] == 3.0


@pytest.mark.parametrize(
    ("content", "args", "code", "message"),
    [
        (None, [], 2, "no such file"),
        ("", [], 2, "is empty"),
        ("1,2,x\n", [], 2, "not a number"),
        ("1,2\n1\n", [], 2, "different numbers of columns"),
        ("1,2,3\n" * 6, ["--receiver-dim", "3"], 2, "TOA calibration in 3-D"),
        ("1,2,3\n" * 5, [], 2, "too few receivers"),
        ("1,,3\n" * 6, [], 1, "no solvable minimal problem"),
    ],
)
def test_solve_toa_bad_input_one_line_no_output(tmp_path, capsys, content, args, code, message):
    p = tmp_path / "D.csv"
    if content is not None:
        p.write_text(content)
    out = tmp_path / "out"
    argv = ["solve", "toa", str(p), "--out", str(out)]
    argv += args if args else ["--receiver-dim", "2"]
    rc, _, err = run(argv, capsys)
    assert rc == code
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_solve_toa_with_missing_entries_uses_the_robust_solver(tmp_path, capsys):
    truth = lower_dim_scene(9, 6, 2, seed=2)
    D = truth.distances()
    D[0, 1] = D[3, 4] = np.nan
    write_matrix(tmp_path / "D.csv", D)
    out = tmp_path / "out"
    rc, stdout, err = run(
        ["solve", "toa", str(tmp_path / "D.csv"), "--receiver-dim", "2", "--out", str(out)],
        capsys,
    )
    assert rc == 0, err
    assert "toa.calibrate" in stdout and "52 of 54" in stdout
    rows = list(csv.DictReader(open(out / "positions.csv")))
    pts = np.array([[float(r[k]) for k in "xyz"] for r in rows])
    assert compare(Geometry(pts[:9], pts[9:], receiver_dim=2), truth).rmse < 1e-5


def test_degenerate_geometry_exit_1(tmp_path, capsys):
    t = lower_dim_scene(8, 4, 2, seed=1)
    t.receivers[:, 1] = 0.5 * t.receivers[:, 0]  # collinear microphones
    write_matrix(tmp_path / "D.csv", t.distances())
    out = tmp_path / "out"
    rc, _, err = run(
        ["solve", "toa", str(tmp_path / "D.csv"), "--receiver-dim", "2", "--out", str(out)],
        capsys,
    )
    assert rc == 1 and "receivers are collinear" in err and "use p=1" in err
    assert not out.exists()


def test_a_library_error_is_an_internal_error_not_bad_input(monkeypatch, tmp_path, capsys):
    import numpy as np

    from soundgeom.solvers import toa

    def broken(*a, **k):
        return np.linalg.cholesky(-np.eye(2))  # raises inside numpy: a bug of ours

    monkeypatch.setattr(toa, "calibrate", broken)
    write_matrix(tmp_path / "D.csv", lower_dim_scene(6, 3, 2, seed=0).distances())
    rc, _, err = run(["solve", "toa", str(tmp_path / "D.csv"), "--receiver-dim", "2",
                      "--out", str(tmp_path / "o")], capsys)  # fmt: skip
    assert rc == 1 and "internal error" in err and err.count("\n") == 1
