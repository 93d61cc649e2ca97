"""Messages, Python warnings and one vocabulary across commands (issue 12, items 12-14).

The CLI runs in-process (:func:`soundgeom.pipeline.cli.main`); each case asserts the exit
code and the one-line message naming the path, the value or the cause.
"""

from __future__ import annotations

import errno
import io
import logging
import warnings

import numpy as np
import pytest

from soundgeom import detectors
from soundgeom.errors import DegenerateError, InputError, SolveError
from soundgeom.pipeline import atomic
from soundgeom.pipeline.cli import exit_code, main
from soundgeom.pipeline.synth import make_scenario
from soundgeom.pipeline.tables import read_matrix, write_matrix
from soundgeom.solvers import Geometry
from soundgeom.solvers.synthetic import lower_dim_scene


def run(argv, capsys, caplog=None):
    """Exit code, stdout and stderr (plus the WARNING lines the run logged)."""
    if caplog is not None:
        caplog.clear()
    rc = main(argv)
    cap = capsys.readouterr()
    logged = ""
    if caplog is not None:
        logged = "".join(f"{r.getMessage()}\n" for r in caplog.records if r.levelname == "WARNING")
    return rc, cap.out, cap.err + logged


def error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("soundgeom: error: ")]
    assert len(lines) == 1, err
    return lines[0]


def scene(m: int, n: int, seed: int) -> Geometry:
    """Receivers and senders in general position in a 4 m room, with offsets (metres)."""
    rng = np.random.default_rng(seed)
    return Geometry(rng.uniform(0, 4, (m, 3)), rng.uniform(0, 4, (n, 3)), rng.uniform(-1, 1, n))


@pytest.fixture(scope="module")
def distances():
    """A 10 x 6 TOA matrix of a 3-D scene (metres) and its geometry."""
    g = scene(10, 6, seed=3)
    return g.distances(), g


# ------------------------------------------------------------ 12: matrix CSV files
@pytest.mark.parametrize("sep", [";", "\t", " ", "  "])
def test_a_matrix_with_another_separator_is_read(tmp_path, distances, sep):
    D, _ = distances
    f = tmp_path / "D.csv"
    f.write_text("\n".join(sep.join(f"{v:.12g}" for v in row) for row in D) + "\n")
    M, rows, cols = read_matrix(f)
    assert rows is None and cols is None
    np.testing.assert_allclose(M, D, rtol=1e-11)


def test_semicolons_with_decimal_commas_and_labels(tmp_path):
    f = tmp_path / "D.csv"
    f.write_text("mic;spk 1;spk 2\nm1;1,5;2\nm2;3,25;\nm3;0,5;1e-1\n")
    M, rows, cols = read_matrix(f)
    assert rows == ["m1", "m2", "m3"] and cols == ["spk 1", "spk 2"]
    np.testing.assert_array_equal(M, [[1.5, 2.0], [3.25, np.nan], [0.5, 0.1]])


def test_a_tab_separated_matrix_solves_like_the_comma_one(tmp_path, distances, capsys):
    D, _ = distances
    write_matrix(tmp_path / "comma.csv", D)
    (tmp_path / "tab.csv").write_text((tmp_path / "comma.csv").read_text().replace(",", "\t"))
    for name in ("comma", "tab"):
        rc, _, err = run(["solve", "toa", str(tmp_path / f"{name}.csv"), "-q",
                          "--out", str(tmp_path / name)], capsys)  # fmt: skip
        assert rc == 0, err
    assert (tmp_path / "tab" / "positions.csv").read_text() == (
        tmp_path / "comma" / "positions.csv"
    ).read_text()


def test_an_unknown_separator_names_the_ones_expected(tmp_path, capsys):
    f = tmp_path / "D.csv"
    f.write_text("1|2|3\n4|5|6\n7|8|9\n")
    rc, _, err = run(["solve", "toa", str(f)], capsys)
    line = error_line(err)
    assert rc == 2 and str(f) in line and "commas, semicolons, tabs or spaces" in line


def test_a_folder_given_as_the_matrix(tmp_path, capsys):
    rc, _, err = run(["solve", "toa", str(tmp_path)], capsys)
    line = error_line(err)
    assert rc == 2 and f"{tmp_path} is a folder" in line and "no such file" not in line


# --------------------------------------------------------- 12: OSError as sentences
@pytest.mark.parametrize(
    ("exc", "words"),
    [
        (IsADirectoryError(errno.EISDIR, "Is a directory", "out/x.csv"), "out/x.csv is a folder"),
        (FileExistsError(errno.EEXIST, "File exists", "out"), "out already exists"),
        (NotADirectoryError(errno.ENOTDIR, "Not a directory", "f/x"), "f/x: a part of this"),
        (OSError(errno.EROFS, "Read-only file system", "/mnt/o"), "/mnt/o is on a read-only"),
        (FileNotFoundError(errno.ENOENT, "No such file", "a.csv"), "not found: a.csv"),
        (
            OSError(errno.ENOSPC, "No space left on device", "o/.soundgeom-stage-k2j/pos.csv"),
            "no space left on the disk while writing o/pos.csv",
        ),
        (
            PermissionError(errno.EACCES, "Permission denied", "soundgeom-out"),
            "no permission to write soundgeom-out (in the current folder): choose another "
            "output folder with --out",
        ),
    ],
)
def test_os_errors_become_sentences_with_the_path(exc, words):
    code, msg = exit_code(exc)
    assert code == 2 and words in msg and "Errno" not in msg and "\n" not in msg


def test_out_below_a_file(tmp_path, distances, capsys):
    D, _ = distances
    write_matrix(tmp_path / "D.csv", D)
    (tmp_path / "afile").write_text("mine")
    out = tmp_path / "afile" / "o"
    rc, _, err = run(["solve", "toa", str(tmp_path / "D.csv"), "-q", "--out", str(out)], capsys)
    line = error_line(err)
    assert rc == 2 and f"{out}: a part of this path is a file" in line and "Errno" not in line
    assert (tmp_path / "afile").read_text() == "mine"


def test_read_only_current_folder_says_use_out(tmp_path, distances, capsys, monkeypatch):
    D, _ = distances
    write_matrix(tmp_path / "D.csv", D)
    monkeypatch.chdir(tmp_path)

    real = atomic.Path.mkdir

    def denied(self, *a, **k):  # what making the staging folder raises where one cannot write
        if self.name.startswith(atomic._STAGE_PREFIX):
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(atomic.Path, "mkdir", denied)
    rc, _, err = run(["solve", "toa", "D.csv", "-q"], capsys)
    line = error_line(err)
    assert rc == 2 and "no permission to write soundgeom-out" in line and "--out" in line
    assert "stage" not in line and "Errno" not in line


def test_a_full_disk_names_the_file(tmp_path, distances, capsys, monkeypatch):
    D, _ = distances
    write_matrix(tmp_path / "D.csv", D)

    def full(*a, **k):  # a write() that fails carries no file name
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic, "_chmod_default", full)
    out = tmp_path / "o"
    rc, _, err = run(["solve", "toa", str(tmp_path / "D.csv"), "-q", "--out", str(out)], capsys)
    line = error_line(err)
    assert rc == 2 and f"no space left on the disk while writing {out}/positions.csv" in line
    assert not out.exists()


# --------------------------------------------------------------- 13: Python warnings
def _noisy_solve(monkeypatch):
    """Make ``solve toa`` emit a detector warning and a numpy RuntimeWarning."""
    from soundgeom.pipeline.commands import solve as cmd

    real = cmd.solve

    def solve(*a, **k):
        warnings.warn(detectors.ClippingWarning("channel 3 looks clipped"), stacklevel=1)
        np.float64(1e308) * np.float64(10.0)  # overflow encountered in scalar multiply
        warnings.warn("Mean of empty slice", RuntimeWarning, stacklevel=1)
        return real(*a, **k)

    monkeypatch.setattr(cmd, "solve", solve)


def test_warnings_go_through_logging(tmp_path, distances, capsys, caplog, monkeypatch):
    D, _ = distances
    write_matrix(tmp_path / "D.csv", D)
    _noisy_solve(monkeypatch)
    caplog.set_level(logging.DEBUG, logger="soundgeom")
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        rc, _, err = run(["solve", "toa", str(tmp_path / "D.csv"), "-q",
                          "--out", str(tmp_path / "o")], capsys, caplog)  # fmt: skip
    assert rc == 0
    # ours: one "warning: ..." line; the library's: not on the terminal (logged as INFO: -v)
    assert "warning: channel 3 looks clipped\n" in err
    assert "overflow" not in err and "Mean of empty slice" not in err
    assert "RuntimeWarning" not in err and "Traceback" not in err
    info = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert any("overflow" in m and "RuntimeWarning" in m for m in info)
    assert any("Mean of empty slice" in m for m in info)


def test_the_warning_hook_is_removed_after_main(tmp_path, distances, capsys):
    D, _ = distances
    write_matrix(tmp_path / "D.csv", D)
    before = warnings.showwarning
    run(["solve", "toa", str(tmp_path / "D.csv"), "-q", "--out", str(tmp_path / "o")], capsys)
    assert warnings.showwarning is before


def test_a_plot_title_in_cjk_does_not_warn(tmp_path):
    from soundgeom.pipeline.plots import new_figure, plot_geometry

    def glyph_warnings(draw) -> list[str]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            draw()
        return [str(w.message) for w in caught if "Glyph" in str(w.message)]

    def plain():
        fig = new_figure()
        fig.suptitle("录音")
        fig.savefig(io.BytesIO(), format="png")

    if not glyph_warnings(plain):
        pytest.skip("the default font has CJK glyphs")
    g = lower_dim_scene(6, 4, 3, seed=0)
    assert glyph_warnings(lambda: plot_geometry(g, tmp_path / "g.png", title="录音 / rec")) == []
    assert (tmp_path / "g.png").stat().st_size > 0


@pytest.fixture(scope="module")
def claps_cjk(tmp_path_factory):
    """A claps recording (8 microphones, TDOA) in a folder with a CJK name."""
    folder = tmp_path_factory.mktemp("claps") / "录音"
    make_scenario("claps", folder, seed=0, fs=16000, max_order=3)
    return folder


def test_process_of_a_cjk_folder_prints_no_python_warning(claps_cjk, tmp_path, capsys, caplog):
    caplog.set_level(logging.DEBUG)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        rc, _, err = run(["process", str(claps_cjk), "--out", str(tmp_path / "o"), "-q"],
                           capsys, caplog)  # fmt: skip
    assert rc == 0, err
    assert (tmp_path / "o" / "geometry.png").exists()
    everything = err + "".join(r.getMessage() for r in caplog.records)
    assert "Glyph" not in everything and "Warning:" not in err


# ------------------------------------------------------ 14: one vocabulary, exit codes
def test_solve_toa_takes_receiver_dim_3(tmp_path, distances, capsys):
    D, _ = distances
    write_matrix(tmp_path / "D.csv", D)
    rc, out, err = run(["solve", "toa", str(tmp_path / "D.csv"), "--receiver-dim", "3", "-q",
                        "--out", str(tmp_path / "o"), "--json"], capsys)  # fmt: skip
    assert rc == 0, err
    assert '"model": "toa"' in out and '"residual RMS (mm)": ' in out


@pytest.mark.parametrize("argv", [["--receiver-dim", "1"], ["--dim", "2", "--receiver-dim", "1"]])
def test_tdoa_with_receivers_on_a_line_has_no_solver(tmp_path, capsys, argv):
    write_matrix(tmp_path / "Z.csv", scene(10, 12, seed=0).tdoa())
    rc, _, err = run(["solve", "tdoa", str(tmp_path / "Z.csv"), *argv, "-q"], capsys)
    line = error_line(err)
    assert rc == 2 and "no TDOA solver for receivers on a line" in line
    assert "receiver_dim=1" in line and "cannot solve" not in line


def test_solve_tdoa_receiver_dim_3_and_transpose(tmp_path, capsys):
    Z = scene(10, 14, seed=2).tdoa()
    write_matrix(tmp_path / "Z.csv", Z)
    write_matrix(tmp_path / "ZT.csv", Z.T)
    outs = []
    for name, extra in (("Z", []), ("ZT", ["--transpose"])):
        rc, out, err = run(["solve", "tdoa", str(tmp_path / f"{name}.csv"), "--receiver-dim",
                            "3", *extra, "-q", "--json", "--out", str(tmp_path / name)],
                           capsys)  # fmt: skip
        assert rc == 0, err
        outs.append((tmp_path / name / "positions.csv").read_text())
    assert outs[0] == outs[1] and '"model": "tdoa"' in out


def test_process_receiver_dim_1_for_claps(claps_cjk, tmp_path, capsys):
    rc, _, err = run(["process", str(claps_cjk), "--receiver-dim", "1", "-q", "--no-plots",
                      "--out", str(tmp_path / "o")], capsys)  # fmt: skip
    line = error_line(err)
    assert rc == 2 and "no TDOA solver for receivers on a line" in line
    assert not (tmp_path / "o").exists()


def test_session_receiver_dim_1_for_claps(claps_cjk, tmp_path, capsys):
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(claps_cjk, rec)
    (rec / "session.toml").write_text("receiver_dim = 1\nspeed_of_sound = 343.0\n")
    rc, _, err = run(["process", str(rec), "-q", "--no-plots", "--out", str(tmp_path / "o")],
                     capsys)  # fmt: skip
    assert rc == 2 and "receiver_dim=1" in error_line(err)


def test_seed_reaches_the_solver(tmp_path, distances, capsys, monkeypatch, claps_cjk):
    import soundgeom.solvers as solvers

    seen = []
    real = solvers.calibrate

    def calibrate(*a, **k):
        seen.append(k.get("seed"))
        return real(*a, **k)

    monkeypatch.setattr(solvers, "calibrate", calibrate)
    D, _ = distances
    write_matrix(tmp_path / "D.csv", D)
    Z = scene(10, 14, seed=2).tdoa()
    write_matrix(tmp_path / "Z.csv", Z)
    for k, argv in enumerate((
        ["solve", "toa", str(tmp_path / "D.csv"), "--seed", "7"],
        ["solve", "tdoa", str(tmp_path / "Z.csv"), "--seed", "8"],
        ["process", str(claps_cjk), "--seed", "9", "--no-plots"],
    )):  # fmt: skip
        rc, _, err = run([*argv, "-q", "--out", str(tmp_path / f"o{k}")], capsys)
        assert rc == 0, err
    assert seen == [7, 8, 9]


def test_batch_passes_the_seed_to_each_run(tmp_path, capsys, monkeypatch, claps_cjk):
    import contextlib

    from soundgeom.pipeline import batch, process

    seen = []

    def fake_process(folder, dest, **options):
        seen.append(options)
        raise SolveError("stop here")

    monkeypatch.setattr(process, "process", fake_process)
    monkeypatch.setattr(batch, "cluster", lambda **k: contextlib.nullcontext())
    monkeypatch.setattr(
        batch, "map_tasks", lambda f, *args, **k: [f(*a) for a in zip(*args, strict=True)]
    )
    rc, _, err = run(["batch", str(claps_cjk), "--seed", "5", "-q", "--no-plots",
                      "--out", str(tmp_path / "o")], capsys)  # fmt: skip
    assert rc == 1 and "cannot solve: stop here" in err
    assert seen == [{"plots": False, "seed": 5}]


@pytest.mark.parametrize(
    "exc",
    [
        SolveError("no events"),
        DegenerateError("receivers are collinear"),
        InputError("bad"),
        OSError(errno.EIO, "Input/output error", "x"),
    ],
)
def test_cannot_solve_is_exit_1_and_only_then(exc):
    code, msg = exit_code(exc)
    assert (code == 1) == msg.startswith("cannot solve: ")
    assert code == (1 if isinstance(exc, SolveError) else 2)
