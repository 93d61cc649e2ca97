"""Recordings on several recorders (issue 13): ``[[devices]]``, synth --devices, process."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile as sf
from conftest import FULL

from soundgeom import solvers
from soundgeom.pipeline import devices
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import (
    DeviceSpec,
    RecordingError,
    Session,
    parse_session,
    read_folder,
)

DEVICES_TOML = """
speed_of_sound = 343.0
[[devices]]
name = "phone1"
files = ["phone1.wav"]
[[devices]]
name = "rec2"
files = ["rec2_L.flac", "rec2_R.flac"]
"""


# ------------------------------------------------------------------ session.toml
def test_devices_parse_and_round_trip():
    s = parse_session("drift = true\n" + DEVICES_TOML)
    assert [d.name for d in s.devices] == ["phone1", "rec2"]
    assert s.devices[1].files == ["rec2_L.flac", "rec2_R.flac"]
    assert s.drift is True and s.mode == "tdoa"
    assert parse_session(s.to_toml()) == s
    assert parse_session("speed_of_sound = 340.0").devices == []


@pytest.mark.parametrize(
    "extra, match",
    [
        (
            '[[devices]]\nname = "x"\nfiles = ["phone1.wav"]\n',
            "phone1.wav is listed in devices 'phone1' and 'x'",
        ),
        (
            '[[devices]]\nname = "phone1"\nfiles = ["b.wav"]\n',
            "devices\\[2\\].name 'phone1' is used twice",
        ),
        ('[[devices]]\nname = "a:b"\nfiles = ["b.wav"]\n', "without ':'"),
        (
            '[[devices]]\nname = "b"\nfiles = "b.wav"\n',
            "devices\\[2\\].files must be a non-empty list",
        ),
        ('[[devices]]\nname = "b"\nfiles = ["sub/b.wav"]\n', "top level of the folder"),
        (
            '[[devices]]\nname = "b"\nfiles = ["b.wav"]\nclock = 1\n',
            "devices\\[2\\]: unknown key 'clock'",
        ),
        ('[[devices]]\nname = "b"\n', "devices\\[2\\].files is missing"),
        ('drift = "yes"\n', "drift must be true or false"),
    ],
)
def test_devices_bad_session(extra, match):
    top = extra.startswith("drift")  # a top-level key goes before the tables
    text = extra + DEVICES_TOML if top else DEVICES_TOML + extra
    with pytest.raises(RecordingError, match=match):
        parse_session(text)


def test_devices_exclusive_keys():
    with pytest.raises(RecordingError, match="drift is about device clocks"):
        parse_session("drift = false")
    with pytest.raises(RecordingError, match="loopback needs one clock"):
        parse_session("loopback = 1\n" + DEVICES_TOML)
    spk = '[[speakers]]\nname = "s"\nsignal = "signals/s.wav"\nstart_s = 0.5\n'
    with pytest.raises(RecordingError, match=r"\[\[speakers\]\] and \[\[devices\]\]"):
        parse_session(DEVICES_TOML + spk)


# --------------------------------------------------------------- folder on disk
def _folder(
    tmp_path, toml=DEVICES_TOML, rates=(48000, 44100, 44100), lengths=(4800, 4410, 4410), ch=2
):
    rng = np.random.default_rng(0)
    sf.write(tmp_path / "phone1.wav", 0.01 * rng.standard_normal((lengths[0], ch)), rates[0])
    sf.write(tmp_path / "rec2_L.flac", 0.01 * rng.standard_normal(lengths[1]), rates[1])
    sf.write(tmp_path / "rec2_R.flac", 0.01 * rng.standard_normal(lengths[2]), rates[2])
    (tmp_path / "session.toml").write_text(toml)
    return tmp_path


def test_read_folder_devices(tmp_path):
    rec = read_folder(_folder(tmp_path, lengths=(4800, 8820, 8820)))
    assert rec.channel_names == ["phone1:1", "phone1:2", "rec2:1", "rec2:2"]
    assert [(d.name, d.fs, d.frames, d.channels) for d in rec.devices] == [
        ("phone1", 48000, 4800, [0, 1]),
        ("rec2", 44100, 8820, [2, 3]),
    ]
    assert rec.fs == 48000 and rec.frames == 8820
    assert rec.mic_name(3) == "rec2:2" and rec.device_of(2) == 1
    x = rec.read(4000, 6000)
    assert x.shape == (4, 2000)
    assert np.all(x[:2, 800:] == 0) and np.all(np.abs(x[:2, :800]).max(axis=1) > 0)  # ends
    own = sf.read(tmp_path / "rec2_R.flac", start=4000, stop=6000)[0]
    assert np.allclose(x[3], own)  # each device on its own clock (sample indices)


def test_read_folder_parses_session_toml_once(tmp_path, monkeypatch):
    """With [[devices]] the session is read, parsed and validated once (it was twice)."""
    from soundgeom.pipeline import recording

    calls = {"loads": 0, "parse": 0}
    loads, parse = recording.tomllib.loads, recording.parse_session

    def count_loads(*a, **k):
        calls["loads"] += 1
        return loads(*a, **k)

    def count_parse(*a, **k):
        calls["parse"] += 1
        return parse(*a, **k)

    folder = _folder(tmp_path, toml="microphones = [0, 1, 2]\n" + DEVICES_TOML)
    monkeypatch.setattr(recording.tomllib, "loads", count_loads)
    monkeypatch.setattr(recording, "parse_session", count_parse)
    rec = read_folder(folder)
    assert [d.name for d in rec.devices] == ["phone1", "rec2"] and rec.mic_channels == [0, 1, 2]
    assert calls == {"loads": 1, "parse": 1}
    # the channel indices are still checked against the devices' channels
    (folder / "session.toml").write_text("microphones = [0, 4]\n" + DEVICES_TOML)
    with pytest.raises(RecordingError, match=r"microphones\[1\] = 4 but the recording has 4"):
        read_folder(folder)


@pytest.mark.parametrize(
    "change, match",
    [
        (
            {"rates": (48000, 44100, 48000)},
            "share one clock, but rec2_L.flac is 44100 Hz and rec2_R.flac is 48000 Hz",
        ),
        (
            {"lengths": (4800, 4410, 4000)},
            "same length, but rec2_L.flac has 4410 samples and rec2_R.flac has 4000",
        ),
        (
            {"toml": DEVICES_TOML.replace('"rec2_L.flac", ', "")},
            "audio file rec2_L.flac is in no \\[\\[devices\\]\\] entry",
        ),
        (
            {"toml": DEVICES_TOML.replace("rec2_R.flac", "rec2_X.flac")},
            "devices\\[1\\] \\(rec2\\): file not found: rec2_X.flac",
        ),
    ],
)
def test_read_folder_bad_devices(tmp_path, change, match):
    with pytest.raises(RecordingError, match=match):
        read_folder(_folder(tmp_path, **change))


def test_process_bad_device_folder_exit_2(tmp_path, capsys):
    (tmp_path / "rec").mkdir()
    folder = _folder(tmp_path / "rec", rates=(48000, 44100, 48000))
    rc = main(["process", str(folder), "--out", str(tmp_path / "out"), "--no-plots"])
    err = capsys.readouterr().err
    assert rc == 2 and "share one clock" in err
    # sounds a device cannot tie to the reference: a clear error, exit 2
    _folder(folder, ch=4)  # noise only
    rc = main(["process", str(folder), "--out", str(tmp_path / "out"), "--no-plots"])
    err = capsys.readouterr().err
    assert rc == 2 and "phone1 (the time reference)" in err, err


# ------------------------------------------------------------------ clock matching
def test_match_clock_irregular_events():
    rng = np.random.default_rng(3)
    t_ref = np.cumsum(rng.uniform(0.3, 1.0, 25))
    off, eps = 3.21, 40e-6
    t_dev = off + (1 + eps) * t_ref + rng.uniform(-3e-3, 3e-3, t_ref.size)  # TDOAs
    t_dev = np.sort(np.r_[np.delete(t_dev, [2, 9]), [0.4, 7.77]])  # 2 missed, 2 spurious
    o, e, n = devices.match_clock(t_dev, t_ref, 0.01)
    assert n == 23
    assert abs(o - off) < 3e-3 and abs(e - eps) * np.ptp(t_ref) < 3e-3  # within the TDOAs


def test_drift_chosen_by_evidence():
    """calibrate(devices=, drift=None) fits both and keeps drift only when it is there."""
    rng = np.random.default_rng(5)
    R, S = rng.uniform(-1.5, 1.5, (8, 3)), rng.uniform(-3, 3, (20, 3))
    o = np.sort(rng.uniform(0, 30 * 343, 20))
    dev = np.repeat(np.arange(4), 2)
    u = np.r_[0.0, 343 * rng.uniform(-5, 5, 3)]
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    noise = 1e-3 * rng.standard_normal(D.shape)
    for eps, model in (
        (np.zeros(4), "tdoa-async"),
        (np.r_[0, 30e-6, -20e-6, 45e-6], "tdoa-async-drift"),
    ):
        Z = (1 + eps[dev])[:, None] * (D + o) + u[dev][:, None] + noise
        g = solvers.calibrate(Z, "tdoa", devices=dev, drift=None)
        assert g.model == model
        assert np.abs(g.device_drift - eps).max() < 1e-6
        assert {c["model"] for c in g.metadata["model_choice"]["candidates"]} >= {
            "tdoa-async", "tdoa-async-drift"}  # fmt: skip


# ----------------------------------------------------------------- synthetic room
def test_drifted_resample_band_limited():
    pytest.importorskip("pyroomacoustics")
    from soundgeom.pipeline.synth.devices import drifted_resample

    fs, f = 48000, np.array([300.0, 2500.0, 9000.0, 14000.0])
    x = np.sin(2 * np.pi * f[:, None] * np.arange(fs) / fs).sum(0)[None]
    for fo, rate, start in ((48000, 1 + 50e-6, 0.1234567), (44100, 1 - 30e-6, 0.2)):
        y = drifted_resample(x, fs, start, rate, fo, 20000)[0]
        t = start + np.arange(20000) / (fo * rate)
        want = np.sin(2 * np.pi * f[:, None] * t).sum(0)
        assert np.abs(y - want)[1000:-1000].max() < 1e-3  # -72 dB of the signal's peak


def _synth_and_process(tmp_path, capsys, argv_synth, seed=0):
    pytest.importorskip("pyroomacoustics")
    rec = tmp_path / "rec"
    assert main(["synth", "claps", "--out", str(rec), "--seed", str(seed), *argv_synth]) == 0
    capsys.readouterr()
    rc = main(["process", str(rec), "--out", str(tmp_path / "out"), "--json", "--no-plots"])
    out = capsys.readouterr().out
    assert rc == 0
    return rec, json.loads(out), json.loads((rec / "truth.json").read_text())


def _errors(summary, truth):
    off = [abs(d["offset_s"] - t["offset_s"]) for d, t in zip(summary["devices"], truth["devices"])]
    drift = [
        abs(d["drift_ppm"] - t["drift_ppm"]) for d, t in zip(summary["devices"], truth["devices"])
    ]
    return summary["rmse_mics_m"], max(off), max(drift)


def test_synth_devices_truth_convention(tmp_path):
    """truth.json: per-device files, offsets, drift, and arrivals in the model's convention."""
    pytest.importorskip("pyroomacoustics")
    from soundgeom.pipeline.synth import make_scenario
    from soundgeom.solvers import Geometry

    out = make_scenario("claps", tmp_path / "r", devices=3, mics=6, sounds=8, duration=4.0,
                        fs=16000, device_fs=[16000, 22050, 16000], device_offset_s=2.0,
                        drift_ppm=80.0, per_channel=True, rt60=0.2, snr_db=np.inf)  # fmt: skip
    t = json.loads((out / "truth.json").read_text())
    sess = read_folder(out).session
    assert [d.files for d in sess.devices][1] == ["dev2_ch1.flac", "dev2_ch2.flac"]
    assert [d["fs"] for d in t["devices"]] == [16000, 22050, 16000]
    assert t["devices"][0]["offset_s"] == 0 and t["devices"][0]["drift"] == 0
    assert max(abs(d["drift_ppm"]) for d in t["devices"]) <= 80
    assert len({d["samples"] for d in t["devices"]}) == 3  # own lengths
    g = Geometry.from_dict(t["geometry"])
    dev = g.receiver_devices
    Z = (1 + g.device_drift[dev])[:, None] * (g.distances() + g.offsets) + g.device_offsets[dev][
        :, None
    ]
    assert np.allclose(Z / t["speed_of_sound"], t["arrival_s"], atol=1e-12)
    for d in t["devices"]:
        assert np.isclose(d["drift_ppm"], 1e6 * d["drift"])
    # the audio: the direct sound starts where truth says, on each device's own clock
    rec = read_folder(out)
    arr = np.asarray(t["arrival_s"])
    for i, ch in enumerate(rec.mic_channels):
        k = rec.device_of(ch)
        fs = rec.devices[k].fs
        x = rec.read(0, rec.devices[k].frames, [ch])[0]
        j = 3
        n0 = round(arr[i, j] * fs)
        assert np.abs(x[n0 - 40 : n0 - 3]).max() < 0.05 * np.abs(x[n0 : n0 + 40]).max()


@pytest.mark.slow
def test_process_devices_target(tmp_path, capsys):
    """Issue 13's target, end to end from audio with ``soundgeom process``: 4 devices x 2
    microphones, 30 claps, offsets up to 5 s, drift up to 50 ppm, RT60 0.4 s, 30 dB:
    microphones <= 1 cm RMS, offsets within 0.05 ms, drift within 1 ppm
    (SOUNDGEOM_FULL=1). Reduced: 12 claps over 8 s at 24 kHz, one device at 22.05 kHz
    (drift within 2 ppm: a third of the time span)."""
    size = (
        ["--claps", "30"]
        if FULL
        else ["--claps", "12", "--duration", "8", "--fs", "24000",
              "--device-fs", "24000,24000,22050,24000"]
    )  # fmt: skip
    _, s, t = _synth_and_process(tmp_path, capsys, [
        "--devices", "4", "--mics", "8", "--device-offset-s", "5", "--drift-ppm", "50",
        "--rt60", "0.4", "--snr", "30", *size,
    ])  # fmt: skip
    rms, off, drift = _errors(s, t)
    assert max(abs(d["offset_s"]) for d in t["devices"]) > 2  # seconds apart
    assert rms <= 0.01 and off <= 5e-5 and drift <= (1.0 if FULL else 2.0), (rms, off, drift)
    assert s["model"] == "tdoa-async-drift" and all(d["drift_estimated"] for d in s["devices"])
    assert all(np.isfinite(d["offset_std_s"]) for d in s["devices"][1:])
    geo = json.loads((tmp_path / "out" / "geometry.json").read_text())
    assert len(geo["device_offsets"]) == 4


def test_session_device_spec_written_by_synth_parses():
    s = Session(speed_of_sound=343.0, devices=[DeviceSpec("a", ["a.flac"])], drift=False)
    assert parse_session(s.to_toml()).drift is False


def test_reference_matching_skips_undetermined_sources():
    """A source without a position (NaN, e.g. with a wrong clock model) is matched to no
    reference clap instead of failing the assignment (found with drift = false forced)."""
    from soundgeom.pipeline.process import _reference_arrays, from_arrays
    from soundgeom.solvers import Geometry

    rng = np.random.default_rng(2)
    R, S = rng.uniform(-1, 1, (6, 3)), rng.uniform(-2, 2, (4, 3))
    names = [f"mic{i + 1}" for i in range(6)]
    text = "name,kind,x,y,z\n" + "".join(
        f"{n},{k},{p[0]},{p[1]},{p[2]}\n"
        for n, k, p in zip(
            [*names, "c1", "c2", "c3", "c4"],
            ["mic"] * 6 + ["clap"] * 4,
            np.vstack([R, S]),
            strict=True,
        )
    )
    rec = from_arrays(np.zeros((6, 10)), 16000, reference=text)
    S_est = S.copy()
    S_est[1] = np.nan
    g = Geometry(R, S_est, np.zeros(4), receiver_names=names)
    ref_r, ref_s = _reference_arrays(rec, g, "tdoa")
    assert np.allclose(ref_r, R) and np.isnan(ref_s[1]).all()
    assert np.allclose(ref_s[[0, 2, 3]], S[[0, 2, 3]])


@pytest.mark.parametrize(
    "argv, match",
    [
        (["claps", "--devices", "1"], "devices must be >= 2"),
        (["table", "--devices", "3"], "one sound card"),
        (["claps", "--device-fs", "44100"], "--device-fs goes with --devices"),
        (["claps", "--drift-ppm", "20"], "--drift-ppm goes with --devices"),
        (["talker", "--device-offset-s", "1"], "--device-offset-s goes with --devices"),
        (["music", "--drift-ppm", "50"], "--drift-ppm goes with --devices"),  # even a default
        (["claps", "--devices", "3", "--device-fs", "48k"], "--device-fs must be integers"),
        (["claps", "--devices", "3", "--device-fs", "48000,44100"], "2 sample rates for 3"),
        (["claps", "--devices", "3", "--drift-ppm", "-5"], "drift_ppm must be >= 0"),
        (["claps", "--devices", "9", "--mics", "8"], "9 devices for 8 microphones"),
    ],
)
def test_synth_devices_bad_options_exit_2(tmp_path, capsys, argv, match):
    pytest.importorskip("pyroomacoustics")
    rc = main(["synth", *argv, "--out", str(tmp_path / "r")])
    assert rc == 2 and match in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_summary_rows_and_json_devices():
    from soundgeom.pipeline.process import Summary

    dev = (
        {"name": "a", "offset_s": 0.0, "offset_std_s": 0.0, "drift_ppm": 0.0,
         "drift_std_ppm": 0.0, "drift_estimated": True},
        {"name": "b", "offset_s": -1.25, "offset_std_s": 2e-7, "drift_ppm": 31.5,
         "drift_std_ppm": 0.01, "drift_estimated": True},
    )  # fmt: skip
    s = Summary("tdoa", 4, 8, False, 32, 32, 32, 1e-4, 343.0, devices=dev)
    rows = dict(s.rows())
    assert rows["device a"].startswith("time reference")
    assert rows["device b: offset (s)"] == "-1.2500000 ± 2.0e-07"
    assert rows["device b: drift (ppm)"] == "+31.500 ± 0.010"
    assert s.to_dict()["devices"][1]["drift_ppm"] == 31.5
    plain = Summary("tdoa", 4, 8, False, 32, 32, 32, 1e-4, 343.0)
    assert "devices" not in plain.to_dict()  # one clock: as before
    nodrift = {**dev[1], "drift_estimated": False}
    assert dict(Summary("tdoa", 4, 8, False, 32, 32, 32, 1e-4, 343.0,
                        devices=(dev[0], nodrift)).rows())["device b: drift (ppm)"] == (
        "not estimated")  # fmt: skip
