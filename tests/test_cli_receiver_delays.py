"""``--receiver-delays auto|on|off`` on ``process`` and ``solve``; ``receiver_delays`` in
``session.toml``; the kept delays shown in the summaries."""

from __future__ import annotations

import json

import numpy as np
import pytest

from soundgeom.pipeline import process as proc
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.process import from_arrays
from soundgeom.pipeline.recording import RecordingError, parse_session
from soundgeom.pipeline.tables import write_matrix

C = 343.0


def _scene(delays: bool = True, m: int = 10, n: int = 30):
    """A TDOA matrix (metres) with a constant delay per receiver (receiver 0's is 0)."""
    rng = np.random.default_rng(7)
    R, S = rng.uniform(-1, 1, (m, 3)), rng.uniform(-3, 3, (n, 3))
    o = rng.uniform(0, 5, n)
    d = rng.uniform(-0.01, 0.01, m) if delays else np.zeros(m)
    d[0] = 0.0
    Z = np.linalg.norm(R[:, None] - S[None], axis=2) + d[:, None] + o[None]
    return Z + 1e-4 * rng.standard_normal(Z.shape), d


def _run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# -------------------------------------------------------------------------- solve
@pytest.mark.parametrize(("flag", "kept"), [(None, True), ("auto", True), ("on", True),
                                            ("off", False)])  # fmt: skip
def test_solve_receiver_delays_option(tmp_path, capsys, flag, kept):
    Z, d = _scene()
    write_matrix(tmp_path / "Z.csv", Z)
    out = tmp_path / "o"
    opt = [] if flag is None else ["--receiver-delays", flag]
    rc, text, _ = _run(["solve", "tdoa", str(tmp_path / "Z.csv"), "-q", "--out", str(out),
                        "--json", *opt], capsys)  # fmt: skip
    assert rc == 0
    s = json.loads(text)
    geo = json.loads((out / "geometry.json").read_text())
    if kept:
        got = np.array(list(s["receiver delays (m)"].values()))
        assert np.abs(got - d).max() < 1e-3 and "mic2" in s["receiver delays (m)"]
        assert len(s["receiver delays 1-sigma (m)"]) == len(d)
        assert "receiver_delays_m" in geo
        assert s["residual RMS (mm)"] < 0.5  # the delays are part of the model
    else:
        assert "receiver delays (m)" not in s and "receiver_delays_m" not in geo
        assert s["residual RMS (mm)"] > 1.0  # the plain model cannot absorb them


def test_solve_text_summary_shows_kept_delays(tmp_path, capsys):
    Z, _ = _scene()
    write_matrix(tmp_path / "Z.csv", Z)
    rc, text, _ = _run(["solve", "tdoa", str(tmp_path / "Z.csv"), "-q", "--out",
                        str(tmp_path / "o")], capsys)  # fmt: skip
    assert rc == 0 and "receiver delays" in text and "mic2" in text


def test_solve_bad_receiver_delays_value(tmp_path, capsys):
    Z, _ = _scene()
    write_matrix(tmp_path / "Z.csv", Z)
    with pytest.raises(SystemExit) as exc:
        main(["solve", "tdoa", str(tmp_path / "Z.csv"), "--receiver-delays", "yes"])
    assert exc.value.code == 2 and "--receiver-delays" in capsys.readouterr().err


def test_solve_toa_receiver_delays_and_latency_exclusive(tmp_path, capsys):
    rng = np.random.default_rng(1)
    D = np.linalg.norm(rng.uniform(-1, 1, (8, 1, 3)) - rng.uniform(-3, 3, (1, 40, 3)), axis=2)
    write_matrix(tmp_path / "D.csv", D)
    argv = ["solve", "toa", str(tmp_path / "D.csv"), "-q", "--latency", "--receiver-delays", "on"]
    rc, _, err = _run([*argv, "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "exclusive" in err


# ------------------------------------------------------------------------ process
def _fake_detection(monkeypatch, session: str = ""):
    """``process`` on a TDOA matrix with receiver delays (detection replaced)."""
    Z, d = _scene()
    rec = from_arrays(np.zeros((Z.shape[0], 100)), 16000, session or None)
    det = proc.Detection(rec, list(range(Z.shape[0])), "tdoa", C, Z / C,
                         np.ones_like(Z), {"speed_of_sound_source": "default"})  # fmt: skip
    monkeypatch.setattr(proc, "detect", lambda *a, **k: det)
    return d


@pytest.mark.parametrize(("flag", "kept"), [(None, True), ("on", True), ("off", False)])
def test_process_receiver_delays_option(tmp_path, capsys, monkeypatch, flag, kept):
    d = _fake_detection(monkeypatch)
    opt = [] if flag is None else ["--receiver-delays", flag]
    rc, text, err = _run(["process", "-q", "--no-plots", "--json", "--out", str(tmp_path / "o"),
                          *opt], capsys)  # fmt: skip
    assert rc == 0, err
    s = json.loads(text)
    if kept:
        got = np.array(s["receiver_delays_s"]) * C
        assert np.abs(got - d).max() < 1e-3
        assert len(s["receiver_delays_std_s"]) == len(d)
    else:
        assert "receiver_delays_s" not in s


def test_process_summary_shows_kept_delays(monkeypatch):
    d = _fake_detection(monkeypatch)
    res = proc.process(plots=False)
    rows = dict(res.summary.rows())
    assert "receiver delays (ms)" in rows and "mic1 +0.000, mic2 " in rows["receiver delays (ms)"]
    assert res.geometry.receiver_delays_m is not None
    assert any("receiver delays: estimated" in step for step in res.chain)
    res = proc.process(plots=False, receiver_delays=False)
    assert "receiver delays (ms)" not in dict(res.summary.rows())
    assert res.geometry.receiver_delays_m is None
    assert np.abs(d).max() > 0


@pytest.mark.parametrize(("toml", "cli", "kept"), [
    ("receiver_delays = false\n", None, False),
    ("receiver_delays = true\n", None, True),
    ('receiver_delays = "auto"\n', None, True),
    ("receiver_delays = false\n", "on", True),  # the command line overrides the session
])  # fmt: skip
def test_process_receiver_delays_from_session(tmp_path, capsys, monkeypatch, toml, cli, kept):
    _fake_detection(monkeypatch, toml)
    opt = [] if cli is None else ["--receiver-delays", cli]
    rc, text, err = _run(["process", "-q", "--no-plots", "--json", "--out", str(tmp_path / "o"),
                          *opt], capsys)  # fmt: skip
    assert rc == 0, err
    assert ("receiver_delays_s" in json.loads(text)) == kept


def test_session_receiver_delays_parse_and_round_trip():
    for text, want in (("receiver_delays = true", True), ("receiver_delays = false", False),
                       ('receiver_delays = "auto"', "auto")):  # fmt: skip
        s = parse_session(text)
        assert s.receiver_delays == want
        assert parse_session(s.to_toml()).receiver_delays == want
    assert parse_session("").receiver_delays is None
    with pytest.raises(RecordingError, match="receiver_delays must be true, false or 'auto'"):
        parse_session('receiver_delays = "yes"')
