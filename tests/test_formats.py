"""Files and formats (issue 16, items 11 and 12): labelled matrices, positions.csv as
reference.csv, --json, matrices from stdin, compact geometry.json, more audio formats,
resampled speaker signals, humid-air speed of sound, emission times in seconds."""

from __future__ import annotations

import csv
import io
import json
import shutil

import numpy as np
import pytest

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.process import DEMO, detect, process
from soundgeom.pipeline.tables import geometry_json, read_matrix, write_matrix
from soundgeom.solvers import Geometry


def run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def rows_of(path):
    return list(csv.DictReader(open(path)))


@pytest.fixture(scope="module")
def demo_detection(tmp_path_factory):
    out = tmp_path_factory.mktemp("det") / "det"
    return detect(DEMO, out), out


# ------------------------------------------------------------------ labelled matrices
def test_detect_writes_labelled_matrices(demo_detection):
    det, out = demo_detection
    mics = [f"mic{i}" for i in range(1, 8)]
    spks = ["spk1", "spk2", "spk3", "spk4"]
    for name, values, tol in (
        ("toa.csv", det.matrix, 1e-10),
        ("arrivals.csv", det.arrivals, 1e-10),
        ("confidence.csv", det.confidence, 5e-5),
    ):
        lines = (out / name).read_text().splitlines()
        assert lines[0] == "mic," + ",".join(spks), name
        assert [ln.split(",")[0] for ln in lines[1:]] == mics, name
        M, rows, cols = read_matrix(out / name)
        assert rows == mics and cols == spks, name
        np.testing.assert_allclose(M, values, rtol=tol, atol=tol)


def test_labelled_matrix_round_trip_through_solve(demo_detection, tmp_path, capsys):
    det, out = demo_detection
    rc, _, err = run(["solve", "toa", str(out / "toa.csv"), "--receiver-dim", "2",
                           "--out", str(tmp_path / "sol"), "--json"], capsys)  # fmt: skip
    assert rc == 0, err
    rows = rows_of(tmp_path / "sol" / "positions.csv")
    assert [r["name"] for r in rows] == det.receiver_names + det.sender_names
    g = Geometry.from_dict(json.loads((tmp_path / "sol" / "geometry.json").read_text()))
    # the solver saw the same numbers: its residuals are those of the detected matrix
    np.testing.assert_allclose(det.matrix - g.distances(), g.residuals, atol=1e-9)
    # an unlabelled copy of the same matrix gives the same geometry, with default names
    write_matrix(tmp_path / "plain.csv", det.matrix)
    assert main(["solve", "toa", str(tmp_path / "plain.csv"), "--receiver-dim", "2",
                 "--out", str(tmp_path / "sol2"), "--json"]) == 0  # fmt: skip
    capsys.readouterr()
    g2 = Geometry.from_dict(json.loads((tmp_path / "sol2" / "geometry.json").read_text()))
    np.testing.assert_allclose(g2.receivers, g.receivers, atol=1e-9)
    assert g2.receiver_names[0] == g.receiver_names[0] == "mic1"  # default names


def test_write_matrix_refuses_labels_that_read_as_numbers(tmp_path):
    from soundgeom.errors import InputError as CLIError

    with pytest.raises(CLIError, match="looks like a number"):
        write_matrix(tmp_path / "m.csv", np.ones((2, 2)), row_names=["1", "2"])
    with pytest.raises(CLIError, match="3 column names for 2 columns"):
        write_matrix(tmp_path / "m.csv", np.ones((2, 2)), col_names=["a", "b", "c"])
    write_matrix(tmp_path / "m.csv", np.array([[1.0, np.nan]]), col_names=["a", "b"])
    M, rows, cols = read_matrix(tmp_path / "m.csv")
    assert rows is None and cols == ["a", "b"] and np.isnan(M[0, 1])


# ------------------------------------------------------------------ stdin and --json
def test_solve_reads_the_matrix_from_stdin(demo_detection, tmp_path, capsys, monkeypatch):
    det, out = demo_detection
    monkeypatch.setattr("sys.stdin", io.StringIO((out / "toa.csv").read_text()))
    rc, stdout, err = run(["solve", "toa", "-", "--receiver-dim", "2",
                           "--out", str(tmp_path / "s"), "--json"], capsys)  # fmt: skip
    assert rc == 0, err
    s = json.loads(stdout)  # nothing but the JSON on stdout
    assert s["receivers"] == 7 and s["entries"] == 28 and s["residual RMS (mm)"] < 0.5
    g = Geometry.from_dict(json.loads((tmp_path / "s" / "geometry.json").read_text()))
    assert g.metadata["input"] == "<stdin>" and g.sender_names == det.sender_names


def test_empty_stdin_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    rc, stdout, err = run(["solve", "tdoa", "-", "--out", str(tmp_path / "s")], capsys)
    assert rc == 2 and stdout == "" and "<stdin> is empty" in err


def test_process_and_detect_json_only_json_on_stdout(tmp_path, capsys):
    rc, stdout, err = run(["process", str(DEMO), "--out", str(tmp_path / "o"), "--no-plots",
                           "--json"], capsys)  # fmt: skip
    assert rc == 0, err
    s = json.loads(stdout)
    assert s["mode"] == "toa" and s["microphones"] == 7 and s["inliers"] == 28
    assert s["emission_s"] == {"spk1": 0.3, "spk2": 1.9, "spk3": 3.5, "spk4": 5.1}
    assert s["speed_of_sound_source"] == "session.toml: speed_of_sound"
    assert s["out"] == str(tmp_path / "o")
    rc, stdout, err = run(["detect", str(DEMO), "--out", str(tmp_path / "d"), "--json",
                           "--speed-of-sound", "340"], capsys)  # fmt: skip
    assert rc == 0, err
    s = json.loads(stdout)
    assert s["microphones"][0] == "mic1" and s["speakers"][-1] == "spk4"
    assert s["speed of sound (m/s)"] == 340.0 and s["speed of sound from"] == "command line"


def test_solve_tdoa_json_and_emission_times(tmp_path, capsys):
    rng = np.random.default_rng(3)
    m, n, c = 9, 14, 343.0
    R = rng.uniform(-2, 2, (m, 3))
    S = rng.uniform(-2, 2, (n, 3))
    t0 = rng.uniform(0.5, 3.0, n)  # emission times, seconds
    Z = np.linalg.norm(R[:, None] - S[None], axis=2) + c * t0[None, :]
    write_matrix(tmp_path / "z.csv", Z)
    rc, stdout, err = run(["solve", "tdoa", str(tmp_path / "z.csv"), "--out",
                           str(tmp_path / "o"), "--json"], capsys)  # fmt: skip
    assert rc == 0, err
    s = json.loads(stdout)
    est = np.array(list(s["emission_s"].values()))
    # offsets are determined up to one common shift of the clock: compare differences
    np.testing.assert_allclose(est - est[0], t0 - t0[0], atol=1e-7)
    rows = rows_of(tmp_path / "o" / "positions.csv")
    col = [r["emission_s"] for r in rows]
    assert col[:m] == [""] * m
    np.testing.assert_allclose([float(v) for v in col[m:]], est, atol=1e-9)
    d = json.loads((tmp_path / "o" / "geometry.json").read_text())
    assert d["speed_of_sound"] == c and list(d["emission_s"].values()) == pytest.approx(est)


# ------------------------------------------------------------------ geometry.json
def test_geometry_json_one_row_per_line_and_round_trip():
    rng = np.random.default_rng(0)
    m, n = 8, 30
    g = Geometry(rng.normal(size=(m, 3)), rng.normal(size=(n, 3)), offsets=rng.normal(size=n))
    g.residuals = rng.normal(size=(m, n)) * 1e-3
    g.residuals[0, 0] = np.nan
    g.inliers = rng.random((m, n)) > 0.1
    g.receiver_cov = np.stack([np.eye(3) * 1e-6] * m)
    g.sender_cov = np.stack([np.eye(3) * 4e-6] * n)
    g.offset_std = np.full(n, 1e-3)
    g.receiver_names = [f"mic{i}" for i in range(m)]
    g.metadata = {"chain": ["a", "b"], "sigma": np.float64(1e-3), "nested": {"x": [1, 2]}}
    text = geometry_json(g, emission_s=dict(zip("ab", [0.5, np.nan])))
    lines = text.count("\n")
    # one line per matrix row (receivers, senders, residuals, inliers) and per 3x3
    # covariance, plus brackets and scalars: far from the 839 of json.dumps(indent=2)
    assert lines <= 4 * m + 2 * n + 40, lines
    assert len(json.dumps(g.to_dict(), indent=2).splitlines()) > 3 * lines
    d = json.loads(text)
    assert d["emission_s"] == {"a": 0.5, "b": None}
    back = Geometry.from_dict(d)
    for f in ("receivers", "senders", "offsets", "residuals", "receiver_cov", "sender_cov"):
        np.testing.assert_array_equal(getattr(back, f), getattr(g, f), err_msg=f)
    assert np.array_equal(back.inliers, g.inliers) and back.receiver_names == g.receiver_names
    assert back.metadata["nested"] == {"x": [1, 2]}


# ------------------------------------------------------------ positions.csv as reference
def test_positions_csv_is_accepted_as_reference(tmp_path):
    first = process(DEMO, tmp_path / "run1", plots=False)
    rec2 = tmp_path / "rec2"
    shutil.copytree(DEMO, rec2)
    shutil.copy(tmp_path / "run1" / "positions.csv", rec2 / "reference.csv")
    second = process(rec2, tmp_path / "run2", plots=False)
    s1, s2 = first.summary, second.summary
    assert s1.rmse_all_m > 1e-4  # the original reference differs
    # the same recording against its own result: zero up to the 1 um of positions.csv
    assert s2.rmse_mics_m < 1e-6
    assert s2.rmse_all_m < 1e-6
    np.testing.assert_allclose(second.geometry.points, first.geometry.points, atol=2e-6)


def test_reference_extra_columns_and_undetermined_rows():
    from soundgeom.pipeline.recording import RecordingError, parse_reference

    r = parse_reference(
        "name,kind,x,y,z,offset,emission_s,sx,sy,sz\n"
        "mic1,mic,1,2,3,,,0.1,0.1,0\n"
        "event1,clap,,,,12.0,0.035,,,\n"
        "event2,clap,4,5,6,13.0,0.038,0.2,0.2,0.2\n"
    )
    assert r.names == ["mic1", "event2"]
    np.testing.assert_array_equal(r.positions, [[1, 2, 3], [4, 5, 6]])
    with pytest.raises(RecordingError, match="header must be name,kind,x,y,z"):
        parse_reference("name,kind,x,y,z,colour\nm,mic,0,0,0,red\n")
    with pytest.raises(RecordingError, match="line 2: expected 6 fields, got 5"):
        parse_reference("name,kind,x,y,z,sx\nm,mic,0,0,0\n")
    with pytest.raises(RecordingError, match="line 3: name 'm' is used twice"):
        parse_reference("name,kind,x,y,z,sx\nm,mic,,,,\nm,mic,0,0,0,1\n")
    with pytest.raises(RecordingError, match="x, y, z must be numbers"):
        parse_reference("name,kind,x,y,z\nm,mic,0,,0\n")


# ------------------------------------------------------------------ audio formats
@pytest.mark.parametrize(
    ("suffix", "fmt", "subtype", "tol"),
    [
        (".aiff", "AIFF", "PCM_24", 2e-7),
        (".aif", "AIFF", "FLOAT", 1e-7),
        (".w64", "W64", "PCM_16", 4e-5),
        (".caf", "CAF", "PCM_24", 2e-7),
        (".ogg", "OGG", "VORBIS", 0.05),  # lossy
    ],
)
def test_folder_reads_other_audio_formats(tmp_path, suffix, fmt, subtype, tol):
    import soundfile as sf

    from soundgeom.pipeline.recording import AUDIO_SUFFIXES, read_folder

    if fmt not in sf.available_formats():
        pytest.skip(f"this libsndfile cannot write {fmt}")
    assert suffix in AUDIO_SUFFIXES
    fs = 16000
    t = np.arange(4000) / fs
    x = 0.4 * np.array([np.sin(2 * np.pi * f * t) for f in (440.0, 700.0, 1100.0)])
    one = tmp_path / "one"
    one.mkdir()
    sf.write(str(one / f"rec{suffix.upper()}"), x.T, fs, format=fmt, subtype=subtype)
    rec = read_folder(one)
    assert rec.fs == fs and rec.n_channels == 3 and rec.n_samples == x.shape[1]
    np.testing.assert_allclose(rec.audio, x, atol=tol)
    per = tmp_path / "per"
    per.mkdir()
    for k, ch in enumerate(x):  # one mono file per channel, formats mixed
        name = f"mic{k + 1}{suffix if k else '.wav'}"
        sf.write(str(per / name), ch, fs, format=fmt if k else "WAV",
                 subtype=subtype if k else "FLOAT")  # fmt: skip
    rec = read_folder(per)
    assert rec.channel_names == ["mic1", "mic2", "mic3"]
    np.testing.assert_allclose(rec.read(100, 200, [2]), x[2:, 100:200], atol=tol)


def test_no_audio_lists_the_accepted_formats(tmp_path):
    from soundgeom.pipeline.recording import RecordingError, read_folder

    (tmp_path / "x.mp3").write_bytes(b"")
    with pytest.raises(RecordingError, match=r"no audio \(\*\.wav, \*\.flac, \*\.aiff"):
        read_folder(tmp_path)


# -------------------------------------------------------- resampled speaker signals
def _sweep(t, dur=0.3, f0=200.0, f1=7000.0):
    """A log sweep as a function of continuous time (seconds), zero outside [0, dur]."""
    k = np.log(f1 / f0)
    tc = np.clip(t, 0.0, dur)
    w = np.where((t >= 0) & (t <= dur), np.sin(np.pi * tc / dur) ** 2, 0.0)
    return 0.5 * w * np.sin(2 * np.pi * f0 * dur / k * (np.exp(tc / dur * k) - 1))


def _sweep_folder(path, fs, fs_signal, tof, start=0.2):
    import soundfile as sf

    from soundgeom.pipeline.recording import Session, Speaker, write_folder

    t = np.arange(int(0.6 * fs)) / fs
    noise = 1e-4 * np.random.default_rng(0).standard_normal((len(tof), t.size))
    audio = np.array([_sweep(t - start - d) for d in tof]) + noise
    session = Session(speakers=[Speaker("spk1", "signals/sweep.wav", start)])
    write_folder(path, audio, fs, session=session, audio_format="wav", subtype="FLOAT")
    (path / "signals").mkdir()
    ts = np.arange(int(0.3 * fs_signal) + 1) / fs_signal
    sf.write(str(path / "signals" / "sweep.wav"), _sweep(ts), fs_signal, subtype="FLOAT")


def test_speaker_signal_at_another_rate_is_resampled(tmp_path):
    from soundgeom.pipeline.recording import read_folder

    fs = 48000
    tof = np.array([2.3456e-3, 4.01234e-3, 5.5e-3, 7.777e-3])  # seconds, off the grid
    errors = {}
    for fs_signal in (48000, 44100, 96000):  # native (baseline), 160/147, 1/2
        folder = tmp_path / str(fs_signal)
        _sweep_folder(folder, fs, fs_signal, tof)
        sig = read_folder(folder).session.speakers[0].audio
        assert sig.size == int(np.ceil((int(0.3 * fs_signal) + 1) * fs / fs_signal))
        det = detect(folder)
        errors[fs_signal] = np.abs(det.arrivals[:, 0] - tof) * fs  # samples
    assert errors[48000].max() < 1e-3
    for r in (44100, 96000):
        assert errors[r].max() < 1e-3, (r, errors[r])
        assert errors[r].max() < errors[48000].max() + 5e-4


# ------------------------------------------------------------ speed of sound, humidity
def test_speed_in_humid_air_against_published_values():
    from soundgeom.pipeline.recording import speed_from_temperature, speed_in_humid_air

    # NPL's calculator (Cramer 1993 + Davis 1992, 400 ppm CO2): 343.99 m/s at 20 °C, 50 % RH,
    # 101.325 kPa
    assert speed_in_humid_air(20.0, 50.0) == pytest.approx(343.99, abs=0.005)
    # the dry-air formula is 0.23 % low there: ~9 mm over 4 m
    dry = speed_from_temperature(20.0)
    assert (speed_in_humid_air(20.0, 50.0) - dry) / dry == pytest.approx(0.0023, abs=2e-4)
    # dry air: Cramer and the ideal-gas formula agree to 0.05 % over the range
    for t in (0.0, 10.0, 20.0, 30.0):
        assert speed_in_humid_air(t, 0.0) == pytest.approx(speed_from_temperature(t), rel=5e-4)
    # more humidity, faster sound; lower pressure (more water per mole of air), faster too
    cs = [speed_in_humid_air(25.0, h) for h in (0, 25, 50, 75, 100)]
    assert all(np.diff(cs) > 0)
    assert speed_in_humid_air(25.0, 80.0, pressure_kpa=80.0) > speed_in_humid_air(25.0, 80.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"temperature_c": -5.0, "humidity_pct": 50.0}, r"0 to 30 °C, got temperature_c = -5"),
        ({"temperature_c": 20.0, "humidity_pct": 120.0}, r"humidity_pct must lie in \[0, 100\]"),
        ({"temperature_c": 20.0, "humidity_pct": 50.0, "pressure_kpa": 60.0}, "75 to 102 kPa"),
    ],
)
def test_speed_in_humid_air_range(kwargs, message):
    from soundgeom.pipeline.recording import RecordingError, speed_in_humid_air

    with pytest.raises(RecordingError, match=message):
        speed_in_humid_air(**kwargs)


@pytest.mark.parametrize(
    ("toml", "c", "source"),
    [
        ("speed_of_sound = 340.5", 340.5, "given"),
        ("temperature_c = 20.0", 343.2146, "temperature"),
        ("temperature_c = 20.0\nhumidity_pct = 50", 343.987, "temperature+humidity"),
        ("", 343.0, "default"),
    ],
)
def test_session_speed_of_sound_and_its_source(toml, c, source):
    from soundgeom.pipeline.recording import parse_session

    s = parse_session(toml)
    assert s.c() == pytest.approx(c, abs=1e-3) and s.c_source == source
    back = parse_session(s.to_toml())
    assert back.c() == s.c() and back.c_source == source


def test_process_records_where_c_came_from(tmp_path):
    folder = tmp_path / "rec"
    shutil.copytree(DEMO, folder)
    toml = (folder / "session.toml").read_text()
    toml = toml.replace("speed_of_sound = 343.0", "temperature_c = 19.2\nhumidity_pct = 55")
    (folder / "session.toml").write_text(toml)
    res = process(folder, tmp_path / "out", plots=False)
    from soundgeom.pipeline.recording import speed_in_humid_air

    c = speed_in_humid_air(19.2, 55.0)
    assert res.geometry.metadata["speed_of_sound"] == c
    assert res.geometry.metadata["speed_of_sound_source"] == "temperature+humidity"
    d = json.loads((tmp_path / "out" / "geometry.json").read_text())
    assert d["speed_of_sound"] == c and d["speed_of_sound_source"] == "temperature+humidity"
    assert d["emission_s"] == {"spk1": 0.3, "spk2": 1.9, "spk3": 3.5, "spk4": 5.1}
    rows = rows_of(tmp_path / "out" / "positions.csv")
    assert [r["emission_s"] for r in rows[7:]] == ["0.300000000", "1.900000000",
                                                  "3.500000000", "5.100000000"]  # fmt: skip
