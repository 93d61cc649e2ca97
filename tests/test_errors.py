"""One error hierarchy: library functions raise soundgeom.errors types, the CLI maps by type."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from soundgeom import detectors
from soundgeom.errors import (
    DegenerateError,
    InputError,
    MissingDependencyError,
    SolveError,
    SoundgeomError,
)
from soundgeom.pipeline.cli import exit_code, main
from soundgeom.pipeline.process import detect, process
from soundgeom.pipeline.recording import RecordingError
from soundgeom.pipeline.tables import write_matrix
from soundgeom.solvers.synthetic import lower_dim_scene


def test_module_errors_join_the_hierarchy():
    assert issubclass(detectors.DetectorError, InputError)
    assert issubclass(RecordingError, InputError)
    assert issubclass(InputError, ValueError) and issubclass(InputError, SoundgeomError)
    assert not issubclass(DegenerateError, InputError)


@pytest.mark.parametrize(
    ("exc", "code", "start"),
    [
        (InputError("bad shape"), 2, "bad shape"),
        (RecordingError("no audio"), 2, "no audio"),
        (detectors.DetectorError("silent"), 2, "silent"),
        (MissingDependencyError("pip install x"), 2, "pip install x"),
        (FileNotFoundError(2, "No such file", "a.csv"), 2, "not found: a.csv"),
        (PermissionError("denied"), 2, "denied"),
        (SolveError("no events"), 1, "cannot solve: no events"),
        (DegenerateError("receivers are collinear"), 1, "cannot solve: receivers are collinear"),
        (ValueError("operands could not be broadcast"), 1, "internal error: ValueError"),
        (KeyError("x"), 1, "internal error: KeyError"),
    ],
)
def test_exit_code_by_type(exc, code, start):
    c, msg = exit_code(exc)
    assert c == code and msg.startswith(start)


def test_a_value_error_inside_numpy_is_an_internal_error(monkeypatch, tmp_path, capsys):
    from soundgeom.solvers import toa

    def broken(*a, **k):
        return np.reshape(np.ones(3), (2, 2))  # a plain ValueError raised by numpy

    monkeypatch.setattr(toa, "calibrate", broken)
    write_matrix(tmp_path / "D.csv", lower_dim_scene(8, 5, 2, seed=0).distances())
    rc = main(["solve", "toa", str(tmp_path / "D.csv"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "internal error: ValueError" in err and err.count("\n") == 1


def test_python_functions_raise_the_hierarchy_not_a_cli_type(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        process(tmp_path / "nope")
    rec = tmp_path / "rec"
    rec.mkdir()
    noise = np.random.default_rng(1).normal(0, 0.01, (8, 16000 * 2))
    sf.write(rec / "audio.flac", noise.T, 16000)
    with pytest.raises(SolveError, match="no events detected"):
        detect(rec)
    with pytest.raises(InputError, match="receiver_dim"):
        process(rec, receiver_dim=5)


def test_degenerate_is_cannot_solve_exit_1(tmp_path, capsys):
    t = lower_dim_scene(8, 4, 2, seed=1)
    t.receivers[:, 1] = 0.5 * t.receivers[:, 0]
    write_matrix(tmp_path / "D.csv", t.distances())
    rc = main(["solve", "toa", str(tmp_path / "D.csv"), "--receiver-dim", "2",
               "--out", str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1 and "error: cannot solve: " in err and "collinear" in err
