"""The recording folder: round trips, ordering, and one clear error per kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from soundgeom.pipeline import recording as rec
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import RecordingError, read_folder, write_folder

FS = 8000


def _audio(rng, channels=3, n=800, amp=0.5):
    return amp * rng.uniform(-1, 1, size=(channels, n))


def _reference():
    return rec.Reference(
        ["mic1", "mic2", "spk1"], ["mic", "mic", "speaker"], np.arange(9.0).reshape(3, 3) / 7
    )


# ------------------------------------------------------------------ round trips
@pytest.mark.parametrize(
    ("fmt", "subtype", "per_channel", "tol"),
    [
        ("wav", "FLOAT", False, 1e-7),
        ("wav", "PCM_16", True, 2.0**-15),
        ("flac", "PCM_24", False, 2.0**-23),
        ("flac", "PCM_16", True, 2.0**-15),
    ],
)
def test_round_trip(tmp_path, rng, fmt, subtype, per_channel, tol):
    audio = _audio(rng)
    sig = rng.uniform(-0.5, 0.5, 300)
    session = rec.Session(
        speed_of_sound=343.5,
        microphones=[0, 1],
        loopback=2,
        receiver_dim=2,
        speakers=[rec.Speaker("spk1", "signals/s.wav", 0.0125)],
    )
    truth = {"fs": FS, "arrival_s": [[0.1, 0.2]]}
    out = write_folder(
        tmp_path / "r",
        audio,
        FS,
        session=session,
        reference=_reference(),
        truth=truth,
        signals={"signals/s.wav": sig},
        audio_format=fmt,
        subtype=subtype,
        per_channel=per_channel,
    )
    r = read_folder(out)
    assert r.fs == FS and r.audio.shape == audio.shape
    assert np.max(np.abs(r.audio - audio)) <= tol
    assert r.session == session
    assert r.session.mode == "toa" and r.session.c() == 343.5
    assert np.allclose(r.session.speakers[0].audio, sig, atol=1e-7)
    assert r.mic_channels == [0, 1]
    assert r.reference.names == ["mic1", "mic2", "spk1"]
    assert np.array_equal(r.reference.positions, _reference().positions)  # repr() is exact
    names, pos = r.reference.select("mic")
    assert names == ["mic1", "mic2"] and pos.shape == (2, 3)
    assert r.truth == truth
    if per_channel:
        assert r.channel_names == ["ch01", "ch02", "ch03"]
    else:
        assert r.channel_names == ["ch0", "ch1", "ch2"]


def test_flac_over_8_channels_is_written_per_channel(tmp_path, rng):
    audio = _audio(rng, channels=10, n=100)
    write_folder(tmp_path / "r", audio, FS)
    files = sorted(p.name for p in (tmp_path / "r").glob("*.flac"))
    assert len(files) == 10
    r = read_folder(tmp_path / "r")
    assert np.max(np.abs(r.audio - audio)) < 2.0**-22  # and in channel order


def test_per_channel_files_in_natural_name_order(tmp_path, rng):
    d = tmp_path / "r"
    d.mkdir()
    chans = _audio(rng, channels=11, n=50)
    for k, ch in enumerate(chans):  # mic1 .. mic11: plain sorting would put mic10 second
        sf.write(str(d / f"mic{k + 1}.wav"), ch, FS, subtype="FLOAT")
    (d / ".hidden.wav").write_bytes(b"junk")  # ignored
    (d / "notes.txt").write_text("ignored")
    r = read_folder(d)
    assert r.channel_names == [f"mic{k + 1}" for k in range(11)]
    assert np.allclose(r.audio, chans, atol=1e-7)
    assert r.session == rec.Session() and r.reference is None and r.truth is None
    assert r.session.mode == "tdoa" and r.mic_channels == list(range(11))
    assert r.duration == pytest.approx(50 / FS)


def test_pcm_clips_instead_of_wrapping(tmp_path):
    x = np.array([[0.0, 1.5, -1.5, 0.999999, -1.0]])
    write_folder(tmp_path / "r", x, FS, audio_format="wav", subtype="PCM_16")
    y = read_folder(tmp_path / "r").audio[0]
    assert y[1] == pytest.approx(1 - 2.0**-15) and y[2] == -1.0 and y[4] == -1.0


def test_speed_of_sound_from_temperature():
    assert rec.speed_from_temperature(20.0) == pytest.approx(343.2, abs=0.05)
    assert rec.parse_session("temperature_c = 20.1").c() == pytest.approx(343.27, abs=0.05)
    assert rec.Session().c() == 343.0 and rec.Session().c(default=340.0) == 340.0


@settings(max_examples=40, deadline=None)
@given(
    c=st.floats(1.0, 2000.0),
    mics=st.lists(st.integers(0, 30), min_size=1, max_size=6, unique=True),
    dim=st.sampled_from([None, 1, 2, 3]),
    starts=st.lists(st.floats(0.0, 1e4), max_size=4),
    name=st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=1),
)
def test_session_toml_round_trip(c, mics, dim, starts, name):
    if not name.strip():
        name = "x" + name
    spk = [rec.Speaker(f"{name}{j}", f"signals/{j}.wav", s) for j, s in enumerate(starts)]
    s = rec.Session(speed_of_sound=c, microphones=mics, receiver_dim=dim, speakers=spk)
    assert rec.parse_session(s.to_toml()) == s


# ------------------------------------------------------------------ bad folders
def _write(d, name, audio, fs=FS):
    d.mkdir(exist_ok=True)
    sf.write(str(d / name), np.asarray(audio).T, fs)


def test_missing_folder_and_not_a_folder(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        read_folder(tmp_path / "nope")
    (tmp_path / "f.wav").write_bytes(b"")
    with pytest.raises(RecordingError, match="not a folder"):
        read_folder(tmp_path / "f.wav")


def test_no_audio(tmp_path):
    (tmp_path / "session.toml").write_text("")
    with pytest.raises(RecordingError, match=r"no audio \(\*\.wav, \*\.flac, "):
        read_folder(tmp_path)


def test_unreadable_audio_names_the_file(tmp_path):
    (tmp_path / "a.wav").write_bytes(b"RIFF not really a wav")
    with pytest.raises(RecordingError, match=r"cannot read audio file a\.wav"):
        read_folder(tmp_path)


def test_mismatched_rates_lengths_and_channels(tmp_path, rng):
    d = tmp_path / "rates"
    _write(d, "a.wav", rng.uniform(-0.5, 0.5, (1, 100)))
    _write(d, "b.wav", rng.uniform(-0.5, 0.5, (1, 100)), fs=16000)
    with pytest.raises(
        RecordingError, match=r"sample rates differ: a.wav is 8000 Hz, b.wav is 16000"
    ):
        read_folder(d)
    d = tmp_path / "lengths"
    _write(d, "a.wav", rng.uniform(-0.5, 0.5, (1, 100)))
    _write(d, "b.wav", rng.uniform(-0.5, 0.5, (1, 99)))
    with pytest.raises(
        RecordingError, match=r"lengths differ: a\.wav has 100 samples, b\.wav has 99"
    ):
        read_folder(d)
    d = tmp_path / "stereo"
    _write(d, "a.wav", rng.uniform(-0.5, 0.5, (1, 100)))
    _write(d, "b.wav", rng.uniform(-0.5, 0.5, (2, 100)))
    with pytest.raises(RecordingError, match=r"b\.wav has 2 channels"):
        read_folder(d)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("speed_of_sound = ", "invalid TOML"),
        ("speed_of_sond = 343.0", "unknown key 'speed_of_sond'"),
        ('speed_of_sound = "fast"', "speed_of_sound must be a number"),
        ("speed_of_sound = -3.0", "speed_of_sound must be positive"),
        ("speed_of_sound = nan", "speed_of_sound must be finite"),
        ("speed_of_sound = 343.0\ntemperature_c = 20.0", "not both"),
        ("temperature_c = 400", r"temperature_c must lie in \[-60, 100\]"),
        ("microphones = []", "microphones must be a non-empty list"),
        ("microphones = [0, 1.5]", r"microphones\[1\] must be a channel index"),
        ("microphones = [0, 0]", "lists a channel twice"),
        ("microphones = [0, 9]", r"microphones\[1\] = 9 but the recording has 2 channels"),
        ("loopback = 5", "loopback = 5 but the recording has 2 channels"),
        ("loopback = true", "loopback must be a channel index"),
        ("microphones = [0, 1]\nloopback = 1", "loopback channel 1 is also in microphones"),
        ("receiver_dim = 4", "receiver_dim must be 1, 2 or 3"),
        ("speakers = 3", r"speakers must be an array of tables"),
        ('[[speakers]]\nname = "a"\nsignal = "s/s.wav"', r"speakers\[0\].start_s is missing"),
        (
            '[[speakers]]\nname = "a"\nsignal = "s/s.wav"\nstart_s = 0\nstart = 1',
            r"speakers\[0\]: unknown key 'start'",
        ),
        ('[[speakers]]\nname = "a"\nsignal = "s/s.wav"\nstart_s = -1', r"start_s must be >= 0"),
        ('[[speakers]]\nname = ""\nsignal = "s/s.wav"\nstart_s = 0', r"name must be a non-empty"),
        (
            '[[speakers]]\nname = "a"\nsignal = "../s.wav"\nstart_s = 0',
            r"signal must be a path inside the folder",
        ),
        (
            '[[speakers]]\nname = "a"\nsignal = "s/s.wav"\nstart_s = 0\n'
            '[[speakers]]\nname = "a"\nsignal = "s/s.wav"\nstart_s = 1',
            r"speakers\[1\].name 'a' is used twice",
        ),
        ('[[speakers]]\nname = "a"\nsignal = "s/missing.wav"\nstart_s = 0', "file not found"),
        ('[[speakers]]\nname = "a"\nsignal = "s/stereo.wav"\nstart_s = 0', "must be mono"),
        ("humidity_pct = 50", "humidity_pct needs temperature_c"),
        ("temperature_c = 20\nhumidity_pct = 101", r"humidity_pct must lie in \[0, 100\]"),
        ('temperature_c = 20\nhumidity_pct = "wet"', "humidity_pct must be a number"),
        (
            "temperature_c = 35\nhumidity_pct = 50",
            r"humidity_pct: the humid-air formula \(Cramer 1993\) holds for temperature_c "
            r"in \[0, 30\] °C, got 35",
        ),
        ("speed_of_sound = 343.0\nhumidity_pct = 50", "humidity_pct needs temperature_c"),
    ],
)
def test_invalid_session_names_the_key(tmp_path, rng, text, message):
    _write(tmp_path, "rec.wav", rng.uniform(-0.5, 0.5, (2, 100)))
    (tmp_path / "s").mkdir()
    sf.write(str(tmp_path / "s" / "s.wav"), rng.uniform(-0.5, 0.5, 50), FS)
    sf.write(str(tmp_path / "s" / "stereo.wav"), rng.uniform(-0.5, 0.5, (50, 2)), FS)
    (tmp_path / "session.toml").write_text(text)
    with pytest.raises(RecordingError, match=message) as exc:
        read_folder(tmp_path)
    assert "\n" not in str(exc.value).strip() or "invalid TOML" in str(exc.value)
    assert str(exc.value).startswith("session.toml")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "reference.csv is empty"),
        ("name,kind,x,y\n", "header must be name,kind,x,y,z"),
        ("name,kind,x,y,z\nm1,mic,0,0\n", "line 2: expected 5 fields, got 4"),
        ("name,kind,x,y,z\nm1,microphone,0,0,0\n", "line 2: kind must be mic, speaker or clap"),
        ("name,kind,x,y,z\n\nm1,mic,0,a,0\n", "line 3: x, y, z must be numbers"),
        ("name,kind,x,y,z\nm1,mic,0,inf,0\n", "line 2: coordinates must be finite"),
        ("name,kind,x,y,z\nm1,mic,0,0,0\nm1,clap,1,1,1\n", "line 3: name 'm1' is used twice"),
        ("name,kind,x,y,z\n,mic,0,0,0\n", "line 2: empty name"),
    ],
)
def test_invalid_reference(tmp_path, rng, text, message):
    _write(tmp_path, "rec.wav", rng.uniform(-0.5, 0.5, (2, 100)))
    (tmp_path / "reference.csv").write_text(text)
    with pytest.raises(RecordingError, match=message):
        read_folder(tmp_path)


def test_reference_accepts_spaces_case_and_blank_lines():
    r = rec.parse_reference("Name, Kind ,X,Y,Z\n\nm1, MIC ,1,2,3\nc1,clap,-1e-3,0,4.5\n")
    assert r.names == ["m1", "c1"] and r.kinds == ["mic", "clap"]
    assert np.array_equal(r.positions, [[1, 2, 3], [-1e-3, 0, 4.5]])


def test_invalid_truth_json(tmp_path, rng):
    _write(tmp_path, "rec.wav", rng.uniform(-0.5, 0.5, (2, 100)))
    (tmp_path / "truth.json").write_text("{oops")
    with pytest.raises(RecordingError, match=r"truth\.json: invalid JSON"):
        read_folder(tmp_path)
    (tmp_path / "truth.json").write_text("[1, 2]")
    with pytest.raises(RecordingError, match="must hold a JSON object"):
        read_folder(tmp_path)


# ------------------------------------------------------------------ writing
def test_write_refuses_non_empty_and_force_replaces_the_recording(tmp_path, rng):
    out = tmp_path / "r"
    write_folder(out, _audio(rng, channels=3), FS, per_channel=True, truth={"a": 1})
    (out / "keep.txt").write_text("mine")
    with pytest.raises(RecordingError, match="is not empty"):
        write_folder(out, _audio(rng, channels=2), FS)
    new = _audio(rng, channels=2)
    write_folder(out, new, FS, force=True)  # stale ch01..ch03 and truth.json must go
    r = read_folder(out)
    assert r.audio.shape == (2, 800) and r.truth is None
    assert (out / "keep.txt").read_text() == "mine"


def test_write_is_atomic(tmp_path, rng, monkeypatch):
    out = tmp_path / "r"
    write_folder(out, _audio(rng), FS, truth={"old": True})
    calls = []

    def failing(*a, **k):
        calls.append(1)
        raise RecordingError("disk full")

    monkeypatch.setattr(rec, "write_audio", failing)
    with pytest.raises(RecordingError, match="disk full"):
        write_folder(out, _audio(rng), FS, force=True)
    assert calls and read_folder(out).truth == {"old": True}  # old recording intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]  # no staging left over


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"audio_format": "mp3"}, "audio format must be wav or flac"),
        ({"audio_format": "flac", "subtype": "FLOAT"}, "flac supports PCM_16, PCM_24"),
        ({"audio": np.zeros(10)}, r"shape \(channels, samples\)"),
        ({"audio": np.full((1, 3), np.nan)}, "NaN"),
        ({"signals": {"/abs.wav": np.zeros(3)}}, "relative"),
    ],
)
def test_write_bad_input(tmp_path, kwargs, message):
    kw = {"audio": np.zeros((1, 10))} | kwargs
    audio = kw.pop("audio")
    with pytest.raises(RecordingError, match=message):
        write_folder(tmp_path / "r", audio, FS, **kw)
    assert not (tmp_path / "r").exists()


def test_cli_reports_recording_errors_in_one_line(tmp_path, capsys):
    out = tmp_path / "r"
    out.mkdir()
    (out / "x").write_text("")
    assert main(["-q", "synth", "table", "--out", str(out), "--fs", "8000"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "is not empty" in err and "Traceback" not in err
