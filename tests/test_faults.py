"""Faults real set-ups have (issue 12): a real recording folder with one fault injected each.

Each case asserts the exit code, the one-line warning or error naming the channel, and that
the geometry is right where the fault allows it.
"""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest

from soundgeom import detectors
from soundgeom.detectors.gcc import channel_polarity
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.synth import make_scenario


@pytest.fixture(scope="module")
def claps(tmp_path_factory):
    """8 microphones, 30 claps, 16 kHz, a short reverberation (fast to render and solve)."""
    folder = tmp_path_factory.mktemp("claps") / "rec"
    make_scenario("claps", folder, seed=0, fs=16000, max_order=3)
    return folder


def _load_field_faults():
    """``scripts/field_faults.py``: its case builder is the one the docs table uses."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "field_faults.py"
    spec = importlib.util.spec_from_file_location("field_faults", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


copy_with = _load_field_faults().copy_with


def _with_audio(src, dest, change):
    return copy_with(src, dest, audio=change)


def _process(folder, out, capsys, caplog):
    """Run the CLI; returns (exit code, stdout, stderr plus the warnings it logged)."""
    caplog.clear()
    rc = main(["process", str(folder), "--out", str(out), "-q"])
    cap = capsys.readouterr()
    logged = "".join(f"{r.getMessage()}\n" for r in caplog.records if r.levelname == "WARNING")
    return rc, cap.out, cap.err + logged


def _rmse(stdout: str) -> float:
    for line in stdout.splitlines():
        if "RMSE vs reference, mics (cm)" in line:
            return float(line.split()[-1])
    raise AssertionError(stdout)


@pytest.fixture(scope="module")
def baseline(claps, tmp_path_factory):
    rc = main(["process", str(claps), "--out", str(tmp_path_factory.mktemp("b") / "o"), "-q"])
    assert rc == 0
    return claps


def test_channel_polarity_majority():
    m = 6
    ia, ib = np.triu_indices(m, 1)
    p_true = np.array([1, 1, -1, 1, 1, 1.0])
    vote = p_true[ia] * p_true[ib]
    assert np.array_equal(channel_polarity(m, ia, ib, vote, np.ones(ia.size)), p_true)
    vote[0] = -vote[0]  # one wrong vote does not change the answer
    assert np.array_equal(channel_polarity(m, ia, ib, vote, np.ones(ia.size)), p_true)
    # only the relative polarity is observable: the majority is normal
    p2 = np.array([-1, -1, -1, -1, 1, 1.0])
    got = channel_polarity(m, ia, ib, p2[ia] * p2[ib], np.ones(ia.size))
    assert np.array_equal(got, -p2)


def test_detector_times_do_not_depend_on_polarity():
    rng = np.random.default_rng(1)
    fs, m = 16000, 6
    x = np.zeros((m, fs))
    delays = rng.uniform(0, 40, m)
    for k in range(5):
        burst = rng.standard_normal(64) * np.hanning(64)
        for i in range(m):
            t0 = 2000 + 2500 * k + delays[i]
            n = np.arange(64)
            x[i] += np.interp(np.arange(fs) - t0, n, burst, left=0, right=0)
    x += 1e-4 * rng.standard_normal(x.shape)
    a = detectors.detect_events(x, fs, max_delay=0.005)
    y = x.copy()
    y[2] *= -1
    with pytest.warns(detectors.PolarityWarning, match=r"channel\(s\) \[2\]"):
        b = detectors.detect_events(y, fs, max_delay=0.005)
    assert a.times.shape == b.times.shape == (m, 5)
    np.testing.assert_allclose(b.times, a.times, atol=1e-9)
    assert b.inverted[2].all() and not np.delete(b.inverted, 2, axis=0).any()
    assert not a.inverted.any()


def test_polarity_inverted_microphone(baseline, tmp_path, capsys, caplog):
    def invert(x):
        x[:, 2] *= -1
        return x

    rec = _with_audio(baseline, tmp_path / "inv", invert)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "mic3 arrives with inverted polarity" in err and err.count("\n") == 1
    assert _rmse(out) <= 1.0


def test_silent_channel_is_left_out_and_names_stay_tied(baseline, tmp_path, capsys, caplog):
    def silence(x):
        x[:, 3] = 0.0
        return x

    rec = _with_audio(baseline, tmp_path / "sil", silence)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "mic4 silent (all samples zero): left out" in err
    assert "microphones                        7" in out
    names = [r["name"] for r in csv.DictReader(open(tmp_path / "o" / "positions.csv"))]
    assert "mic4" not in names and {"mic3", "mic5", "mic8"} <= set(names)
    assert _rmse(out) <= 1.0  # mic5..mic8 still matched to their reference rows


def test_excluding_a_channel_by_hand_keeps_the_reference_names(baseline, tmp_path, capsys, caplog):
    rec = tmp_path / "sub"
    shutil.copytree(baseline, rec)
    with open(rec / "session.toml", "a") as fh:
        fh.write("\nmicrophones = [0, 1, 2, 4, 5, 6, 7]\n")
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert _rmse(out) <= 1.0  # was 48 cm: every later name shifted by one


def test_duplicated_channel_is_named_and_left_out(baseline, tmp_path, capsys, caplog):
    def duplicate(x):
        x[:, 5] = x[:, 4]
        return x

    rec = _with_audio(baseline, tmp_path / "dup", duplicate)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "mic6 carries the same audio as mic5" in err
    assert _rmse(out) <= 1.0  # was 17-45 cm with no hint


def test_quiet_fixed_point_audio_is_not_called_clipped():
    from soundgeom.detectors._validate import warn_clipping

    t = np.arange(48000) / 48000
    quiet = np.round(3.4 * np.sin(2 * np.pi * 100 * t))[None] / 32768  # a few LSB: steps
    assert warn_clipping(quiet) == []
    loud = np.round(32767 * np.clip(1.5 * np.sin(2 * np.pi * 100 * t), -1, 1))[None] / 32768
    with pytest.warns(detectors.ClippingWarning):
        assert warn_clipping(loud) == [0]


def test_start_s_beyond_the_recording_names_the_speaker(tmp_path, capsys):
    from soundgeom.pipeline.process import DEMO

    rec = tmp_path / "late"
    shutil.copytree(DEMO, rec)
    toml = (rec / "session.toml").read_text().replace("start_s = 0.3", "start_s = 30.0", 1)
    (rec / "session.toml").write_text(toml)
    rc = main(["process", str(rec), "--out", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "speaker spk1: start_s = 30 s lies outside the recording" in err


def test_signal_file_at_the_top_level_is_explained(tmp_path, capsys):
    from soundgeom.pipeline.process import DEMO

    rec = tmp_path / "sig"
    shutil.copytree(DEMO, rec)
    shutil.copy(rec / "signals" / "sweep.wav", rec / "sweep.wav")
    rc = main(["process", str(rec), "--out", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "a speaker signal belongs in signals/" in err and "sweep.wav" in err


# ------------------------------------------- TOA speakers, physics, reference, solve
def _demo(tmp_path, name, session=None, reference=None):
    """A copy of the bundled demo (7 table microphones, 4 speakers, 16 kHz) with a fault."""
    from soundgeom.pipeline.process import DEMO

    return copy_with(DEMO, tmp_path / name, session=session, reference=reference)


def _positions(out):
    return {r["name"]: r for r in csv.DictReader(open(out / "positions.csv"))}


def _start(old, new):
    return lambda t: t.replace(f"start_s = {old}", f"start_s = {new}", 1)


def test_speaker_offsets_recover_one_offset_column():
    from soundgeom.pipeline.consistency import speaker_offsets
    from soundgeom.solvers.synthetic import lower_dim_scene

    g = lower_dim_scene(7, 5, 2, seed=3)
    D = g.distances()
    assert speaker_offsets(D, receiver_dim=2) == []  # exact, consistent data
    D[:, 3] += 0.5
    (o,) = speaker_offsets(D, receiver_dim=2)
    assert o.index == 3 and abs(o.offset_m - 0.5) < 1e-6 and o.large
    rng = np.random.default_rng(0)
    noisy = g.distances() + 1e-4 * rng.standard_normal(D.shape)
    assert speaker_offsets(noisy, receiver_dim=2) == []  # noise alone is not an offset


def test_start_s_early_is_named_and_corrected(tmp_path, capsys, caplog):
    rec = _demo(tmp_path, "early", session=_start(1.9, 1.89))  # was: exit 0, 34 cm off
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "spk2 sounded 10.00 ms later than its start_s = 1.89 s" in err
    assert "start_s early" in err and "corrected" in err
    assert _rmse(out) <= 0.5
    assert abs(float(_positions(tmp_path / "o")["spk2"]["emission_s"]) - 1.9) < 1e-4


def test_start_s_late_names_the_speaker_before_solving(tmp_path, capsys, caplog):
    rec = _demo(tmp_path, "late", session=_start(1.9, 1.95))  # was: "D has negative distances"
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "spk2: times of flight are negative" in err and "start_s too late" in err
    assert "spk2 sounded 50.00 ms earlier" in err
    assert _rmse(out) <= 0.5


def test_wrong_loopback_channel_is_named(tmp_path, capsys, caplog):
    rec = _demo(tmp_path, "loop", session=lambda t: "loopback = 6\n" + t)
    rc, _out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 2 and err.count("\n") == 1
    assert "negative for speaker(s) spk" in err and "loopback = 6 in session.toml" in err


def test_implausible_speed_of_sound(tmp_path, capsys, caplog):
    rec = _demo(tmp_path, "c9", session=lambda t: t.replace("343.0", "1e9"))
    rc, _, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 1 and "1e+09 m/s, which is implausible for air" in err
    assert "conic" not in err and "move one receiver" not in err
    rec = _demo(tmp_path, "c1", session=lambda t: t.replace("343.0", "1"))
    rc, _, err = _process(rec, tmp_path / "o1", capsys, caplog)
    assert rc == 0 and "speed of sound 1 m/s is implausible for air (300-400 m/s)" in err
    rec = _demo(
        tmp_path, "t", session=lambda t: t.replace("speed_of_sound = 343.0", "temperature_c = 68")
    )
    rc, _out, err = _process(rec, tmp_path / "o2", capsys, caplog)
    assert rc == 0 and "temperature_c = 68 °C in session.toml is implausible" in err


def test_robust_procrustes_names_wrong_and_swapped_rows():
    from soundgeom.solvers.align import robust_procrustes

    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (9, 3))
    Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    Y = X @ Q.T + [1.0, 2.0, 0.5]
    fit = robust_procrustes(X, Y, reflection=True)
    assert fit.inliers.all() and np.abs(fit.transform.apply(X) - Y).max() < 1e-9
    Y2 = Y.copy()
    Y2[4, 0] *= 100  # centimetres
    Y2[[1, 6]] = Y2[[6, 1]]  # swapped
    fit = robust_procrustes(X, Y2 + 1e-3 * rng.standard_normal(Y.shape), reflection=True)
    assert np.flatnonzero(~fit.inliers).tolist() == [1, 4, 6] and fit.swapped == ((1, 6),)
    assert fit.trusted and np.abs(fit.transform.apply(X[0]) - Y[0]).max() < 5e-3
    assert not robust_procrustes(X, 100 * Y, reflection=True).trusted


def _ref_x(name, value):
    def change(rows):
        for r in rows:
            if r["name"] == name:
                r["x"] = value(float(r["x"]))

    return change


def test_reference_row_in_centimetres_is_left_out(tmp_path, capsys, caplog):
    rec = _demo(tmp_path, "cm", reference=_ref_x("mic3", lambda x: 100 * x))
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err  # was: every position ~23 m off
    assert "reference.csv row(s) mic3 (off by 296 m) disagree" in err and "left out" in err
    assert _rmse(out) <= 0.5
    assert abs(float(_positions(tmp_path / "o")["mic3"]["x"]) - 2.9857) < 0.01


def test_reference_coordinate_1e300_is_left_out(tmp_path, capsys, caplog):
    rec = _demo(tmp_path, "huge", reference=_ref_x("mic1", lambda x: 1e300))
    rc, _out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err  # was: every x 9e298
    assert "mic1 (off by more than 1e300 m)" in err
    assert abs(float(_positions(tmp_path / "o")["mic1"]["x"]) - 2.8382) < 0.01


def test_swapped_reference_rows_are_named(tmp_path, capsys, caplog):
    def swap(rows):
        a, b = rows[2], rows[4]
        for k in "xyz":
            a[k], b[k] = b[k], a[k]

    rec = _demo(tmp_path, "swap", reference=swap)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "mic3 and mic5 look swapped" in err and _rmse(out) <= 0.5


def test_untrusted_reference_leaves_the_solver_frame(tmp_path, capsys, caplog):
    def scale(rows):
        for r in rows[:7]:
            r["x"] = str(100 * float(r["x"]))

    rec = _demo(tmp_path, "bad", reference=scale)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err
    assert "reference.csv is not used: only" in err and "solver's frame" in err
    assert "RMSE vs reference" not in out
    # the solver's gauge: one microphone (which one depends on the data's last digits) at
    # the origin
    pos = [r for r in _positions(tmp_path / "o").values() if r["kind"] == "mic"]
    assert min(max(abs(float(r["x"])), abs(float(r["y"]))) for r in pos) < 1e-3


def test_solve_keeps_an_empty_row_and_its_label(tmp_path, capsys, caplog):
    from soundgeom.solvers.synthetic import lower_dim_scene

    D = lower_dim_scene(7, 5, 2, seed=1).distances()
    lines = [",".join(f"{v:.9f}" for v in row) for row in D]
    lines[3] = ",,,,"  # what a dead microphone leaves
    (tmp_path / "toa.csv").write_text("\n".join(lines) + "\n")
    caplog.clear()
    rc = main(["solve", "toa", str(tmp_path / "toa.csv"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err + "".join(r.getMessage() for r in caplog.records)
    assert rc == 0, err
    pos = _positions(tmp_path / "o")
    assert [n for n in pos if n.startswith("mic")] == [f"mic{i}" for i in range(1, 8)]
    assert pos["mic4"]["x"] == "" and pos["mic5"]["x"] != ""
    assert "mic4 has no position (undetermined: no entries" in err


def test_swapped_channels_are_named(baseline, tmp_path, capsys, caplog):
    def swap(x):
        x[:, [2, 4]] = x[:, [4, 2]]
        return x

    rec = _with_audio(baseline, tmp_path / "swapch", swap)
    rc, out, err = _process(rec, tmp_path / "o", capsys, caplog)
    assert rc == 0, err  # was: 28-45 cm error and no hint
    assert "mic3 and mic5 look swapped" in err
    assert _rmse(out) <= 1.0  # the other microphones, aligned without the two rows
