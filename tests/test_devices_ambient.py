"""Continuous sound on several devices (issue 17, item 5): clock matching on the sound,
frames on the common clock, the device-offset model; ``synth talker|music --devices``.

The target (3 devices x 4 microphones, talker 60 s, RT60 0.4 s, 20 dB, offsets up to 2 s,
drift up to 20 ppm: microphone RMS <= 2 cm) runs with ``SOUNDGEOM_FULL=1``; by default the
slow test runs it on 8 s.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import FULL

from soundgeom.errors import InputError
from soundgeom.pipeline import ambient, devices_ambient
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import read_folder
from soundgeom.pipeline.synth import signals
from soundgeom.pipeline.synth.devices import drifted_resample

FS = devices_ambient.ANALYSIS_FS


def _device(x: np.ndarray, start: float, eps: float, n: int, rng, noise=0.01) -> np.ndarray:
    """``x`` (sample 0 at true time 0) as a device pressing record at ``start`` whose clock
    runs ``1 + eps`` times as fast, with its own noise: ``t_dev = (1 + eps)(t - start)``."""
    y = drifted_resample(x[None], FS, start, 1 + eps, FS, n)[0]
    return y + noise * np.std(x) * rng.standard_normal(n)


@pytest.fixture(scope="module")
def speech():
    rng = np.random.default_rng(4)
    return signals.speech(rng, FS, 20.0)


# ------------------------------------------------------------------ clock matching
@pytest.mark.parametrize("start, eps", [(1.37, 30e-6), (-2.61, -45e-6), (0.0, 0.0)])
def test_sound_clock_offset_and_drift(speech, start, eps):
    """A device that started ``start`` s after the reference (before it when negative),
    its clock ``eps`` fast: offset and drift from the sound alone."""
    rng = np.random.default_rng(1)
    ref = speech[round(3 * FS) :]  # the reference starts at true time 3 s
    ref = ref + 0.01 * np.std(ref) * rng.standard_normal(ref.size)
    dev = _device(speech, 3.0 + start, eps, 14 * FS, rng)
    off, drift, n, w, spread = devices_ambient.sound_clock(dev, ref, FS, 0.005, max_offset_s=4)
    want = -(1 + eps) * start  # t_dev = (1 + eps) t_ref + offset
    assert abs(off - want) < 1e-4, (off, want)
    assert abs(drift - eps) < 5e-6, (drift, eps)
    assert n >= 0.8 * w and w >= 10
    assert spread < 1e-4 + abs(eps) * 8  # pure clock: the lags follow the line


def test_sound_clock_rejects_windows_of_other_sound(speech):
    """Windows where the device hears something else (its own talker) are left out; a
    silent start (the failure of evenly spaced windows: an offset wrong by a hop lined up
    as many windows) does not move the clock."""
    rng = np.random.default_rng(2)
    ref = speech[3 * FS : 19 * FS]
    dev = _device(speech, 3.8, 10e-6, 15 * FS, rng)
    dev[: round(2.5 * FS)] = 0.0  # silent start
    other = signals.speech(np.random.default_rng(9), FS, 4.0)
    dev[8 * FS : 8 * FS + other.size] = other  # 4 s of a different sound
    t, lag, _ = devices_ambient.lag_track(dev, ref, FS, max_offset_s=4)
    assert t[0] == 1.0 and np.isnan(lag[0])  # a silent window gives no lag
    gaps = np.diff(t)
    assert gaps.min() > 0.5 and np.ptp(gaps) > 0.3  # irregular windows
    off, _, n, w, _ = devices_ambient.sound_clock(dev, ref, FS, 0.005, max_offset_s=4)
    assert abs(off + (1 + 10e-6) * 0.8) < 2e-4
    assert n <= w - 2  # the windows of the other sound are not explained


def test_sound_clock_unrelated_devices(speech):
    """Two devices hearing different sound: hardly any window lines up (the detector then
    refuses the device, naming the cause)."""
    other = signals.speech(np.random.default_rng(11), FS, 16.0)
    *_, n, w, _ = devices_ambient.sound_clock(other, speech[: 16 * FS], FS, 0.005, max_offset_s=4)
    assert w >= 10 and n < 0.3 * w


def test_lag_track_bad_input(speech):
    with pytest.raises(InputError, match="shorter than one clock matching window"):
        devices_ambient.lag_track(speech[:FS], speech, FS)
    with pytest.raises(InputError, match="window and hop"):
        devices_ambient.lag_track(speech, speech, FS, hop_s=0.0)
    with pytest.raises(InputError, match="max_offset_s"):
        devices_ambient.lag_track(speech, speech, FS, max_offset_s=-1.0)


# ------------------------------------------------------------- synthetic meeting
@pytest.fixture(scope="module")
def meeting(tmp_path_factory):
    """A small meeting on 2 devices (6 s, 16 kHz, 8 microphones) via the command line."""
    pytest.importorskip("pyroomacoustics")
    out = tmp_path_factory.mktemp("meeting") / "rec"
    argv = ["synth", "talker", "--out", str(out), "--devices", "2", "--mics", "8",
            "--duration", "6", "--fs", "16000", "--rt60", "0.2", "--snr", "30",
            "--device-offset-s", "2", "--drift-ppm", "20", "--seed", "3"]  # fmt: skip
    assert main(argv) == 0
    return out


def test_synth_talker_devices_truth(meeting):
    """truth.json of a continuous scene on devices: the clock model as for claps, the
    path on the reference clock, one file per device."""
    from soundgeom.solvers import Geometry

    t = json.loads((meeting / "truth.json").read_text())
    assert t["scenario"] == "talker" and len(t["devices"]) == 2
    assert t["devices"][0]["offset_s"] == 0 and abs(t["devices"][1]["drift_ppm"]) <= 20
    assert 0 < abs(t["devices"][1]["offset_s"]) <= 2
    g = Geometry.from_dict(t["geometry"])
    dev = g.receiver_devices
    Z = (1 + g.device_drift[dev])[:, None] * (g.distances() + g.offsets)
    Z = Z + g.device_offsets[dev][:, None]
    assert np.allclose(Z / t["speed_of_sound"], t["arrival_s"], atol=1e-12)
    # a segment starts half a segment before its centre, both on the reference clock
    emitted = np.flatnonzero(t["path"]["emitted"])
    first = t["sources"][0]["emission_s"]
    assert np.isclose(t["path"]["start_s"][emitted[0]], first, atol=1 / 16000)
    assert t["sensor"]["background"] == "diffuse"
    rec = read_folder(meeting)
    assert [d.name for d in rec.devices] == ["dev1", "dev2"]


def test_blocks_of_a_device_recording(meeting):
    """``Recording.blocks`` reads each channel on its own device's clock, as ``read`` does
    (it read the files as one clock before; the report's envelope of a long recording on
    devices failed)."""
    rec = read_folder(meeting)
    chans = rec.mic_channels[::3]
    got = np.concatenate(list(rec.blocks(chans, 4096)), axis=1)
    np.testing.assert_array_equal(got, rec.read(0, rec.frames, chans))


def test_detect_frames_on_device_clocks(meeting):
    """The frames' arrivals are on each device's own clock: a microphone's entry minus the
    reference microphone's is the true one (seconds apart across devices) within a
    fraction of a millisecond, and the coarse clocks are within a few ms."""
    rec = read_folder(meeting)
    t = rec.truth
    c = t["speed_of_sound"]
    arr, conf, s = devices_ambient.detect_devices_ambient(rec, rec.mic_channels, None)
    assert ambient.is_ambient(s) and s["frames"] == arr.shape[1] >= 20
    assert arr.shape == conf.shape == (8, s["frames"])
    d1 = s["devices"][1]
    true = t["devices"][1]
    assert d1["matched"] >= 0.7 * d1["windows"] and d1["windows"] >= 4
    assert abs(d1["coarse_offset_s"] - true["offset_s"]) < 5e-3
    # the truth: the segment heard in each frame (as pipeline.ambient.path_errors finds it)
    R = np.array([m["position"] for m in t["microphones"]])
    P, T = np.array(t["path"]["positions"]), np.array(t["path"]["times_s"])
    times = s["_ambient"].times
    k = np.argmin(np.abs(T[None] - times[:, None]), axis=1)
    emit = times - np.linalg.norm(P[k] - R[0], axis=1) / c
    k = np.argmin(np.abs(T[None] - emit[:, None]), axis=1)
    dist = np.linalg.norm(R[:, None] - P[k][None], axis=2) / c  # (m, n)
    devs = [0] * 4 + [1] * 4
    eps = np.array([t["devices"][d]["drift"] for d in devs])[:, None]
    off = np.array([t["devices"][d]["offset_s"] for d in devs])[:, None]
    # on the device clocks (emission on the reference clock cancels up to eps * ...)
    want = (1 + eps) * (emit[None] + dist) + off
    got = arr - arr[0]
    err = (got - (want - want[0]))[np.isfinite(got)]
    assert np.median(np.abs(err)) < 1e-4 and np.mean(np.abs(err) < 3e-4) > 0.9, err


@pytest.fixture(scope="module")
def meeting_rates(tmp_path_factory):
    """A meeting on 3 devices at 16, 12 and 16 kHz (6 s, 9 microphones)."""
    pytest.importorskip("pyroomacoustics")
    out = tmp_path_factory.mktemp("meeting_rates") / "rec"
    argv = ["synth", "talker", "--out", str(out), "--devices", "3", "--mics", "9",
            "--duration", "6", "--fs", "16000", "--device-fs", "16000,12000,16000",
            "--rt60", "0.2", "--snr", "30", "--device-offset-s", "1", "--drift-ppm", "20",
            "--seed", "3"]  # fmt: skip
    assert main(argv) == 0
    return out


def test_frames_without_the_first_device_at_another_rate(meeting_rates):
    """Device 0's channels left out, the devices used at 12 and 16 kHz: the frames are
    read at the rate of the channels used (dev2's 12 kHz, the common clock), not at the
    recording's (dev1's 16 kHz): their delays and times are the true ones."""
    rec = read_folder(meeting_rates)
    assert [d.fs for d in rec.devices] == [16000, 12000, 16000] and rec.fs == 16000
    t = rec.truth
    c = t["speed_of_sound"]
    mics = [ch for ch in rec.mic_channels if rec.device_of(ch) != 0]
    arr, _, s = devices_ambient.detect_devices_ambient(rec, mics, None)
    assert s["frames"] == arr.shape[1] >= 20 and s["fs"] == 12000
    assert [d["name"] for d in s["devices"]] == ["dev2", "dev3"]
    devs = np.array([rec.device_of(ch) for ch in mics])
    eps = np.array([t["devices"][d]["drift"] for d in devs])[:, None]
    off = np.array([t["devices"][d]["offset_s"] for d in devs])[:, None]
    # frame times are on dev2's clock: true time (on dev1's, the truth's reference)
    times = (s["_ambient"].times - off[0]) / (1 + eps[0])
    R = np.array([m["position"] for m in t["microphones"]])[mics]
    P, T = np.array(t["path"]["positions"]), np.array(t["path"]["times_s"])
    k = np.argmin(np.abs(T[None] - times[:, None]), axis=1)
    emit = times - np.linalg.norm(P[k] - R[0], axis=1) / c
    k = np.argmin(np.abs(T[None] - emit[:, None]), axis=1)
    dist = np.linalg.norm(R[:, None] - P[k][None], axis=2) / c
    want = (1 + eps) * (emit[None] + dist) + off
    got = arr - arr[0]
    err = (got - (want - want[0]))[np.isfinite(got)]
    # measured 9 us median (at 12 kHz read as 16 kHz: 72 us, the delays 3/4 of the truth)
    assert np.median(np.abs(err)) < 3e-5 and np.mean(np.abs(err) < 1e-4) > 0.9, err
    span = rec.devices[1].duration  # the frames lie over the whole recording (not 3/4 of it)
    assert 0.8 * span < s["_ambient"].times.max() < span


def test_sources_choice_on_devices(meeting, monkeypatch):
    """``sources = "auto"``: the sound when the onsets cannot tie the clocks; the onsets'
    error when neither can (the onset path's message names the reference device)."""
    from soundgeom.pipeline import devices

    rec = read_folder(meeting)
    mics = rec.mic_channels

    def no_onsets(*args, **kwargs):
        raise InputError("device dev1 (the time reference) has 2 sounds detected")

    monkeypatch.setattr(devices, "detect_devices", no_onsets)
    arr, _, s = devices_ambient.detect_devices_sources(rec, mics, None)
    assert ambient.is_ambient(s) and "cannot tie the devices' clocks" in s["reason"]
    assert arr.shape[1] == s["frames"]

    def no_sound(*args, **kwargs):
        raise InputError("device dev2: only 1 of its 5 windows of sound line up")

    monkeypatch.setattr(devices_ambient, "detect_devices_ambient", no_sound)
    with pytest.raises(InputError, match="the time reference"):
        devices_ambient.detect_devices_sources(rec, mics, None)
    rec.session.sources = "ambient"
    with pytest.raises(InputError, match="windows of sound"):
        devices_ambient.detect_devices_sources(rec, mics, None)


def test_sources_auto_reads_the_devices_once(meeting, monkeypatch):
    """``sources = "auto"`` falling back to the sound reads each device once (it read
    them again for the sound); the frames are those of ``sources = "ambient"``."""
    from soundgeom.pipeline import devices

    rec = read_folder(meeting)
    mics = rec.mic_channels
    want, _, ws = devices_ambient.detect_devices_ambient(rec, mics, None)
    reads = []
    real = devices._device_audio

    def spy(rec, k, chans):
        reads.append(k)
        return real(rec, k, chans)

    monkeypatch.setattr(devices, "_device_audio", spy)
    monkeypatch.setattr(ambient, "too_few_onsets", lambda arrivals: True)
    arr, _, s = devices_ambient.detect_devices_sources(rec, mics, None)
    assert ambient.is_ambient(s) and "onset events" in s["reason"]
    assert sorted(reads) == [0, 1]  # each device once
    np.testing.assert_array_equal(arr, want)
    assert s["devices"] == ws["devices"]


def test_frame_too_short_for_the_delays(meeting, monkeypatch):
    monkeypatch.setattr(ambient, "FRAME_S", 0.008)
    with pytest.raises(InputError, match="not shorter than the 8 ms frame"):
        devices_ambient.detect_devices_ambient(read_folder(meeting), list(range(8)), None)


# ------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_meeting_target(tmp_path, capsys):
    """3 devices x 4 microphones, talker, RT60 0.4 s, 20 dB, offsets up to 2 s, drift up to
    20 ppm, no clap: microphones <= 2 cm RMS over 60 s (SOUNDGEOM_FULL=1; measured 0.33 cm,
    offsets within 0.5 us); reduced: 8 s, RT60 0.2 s, 30 dB (measured 1.8 cm, offsets
    within 7 us), offsets within 0.1 ms."""
    pytest.importorskip("pyroomacoustics")
    rec = tmp_path / "rec"
    size = (["--duration", "60", "--rt60", "0.4", "--snr", "20"] if FULL
            else ["--duration", "8", "--rt60", "0.2", "--snr", "30"])  # fmt: skip
    argv = ["synth", "talker", "--out", str(rec), "--devices", "3", "--mics", "12",
            "--device-offset-s", "2", "--drift-ppm", "20", *size]  # fmt: skip
    assert main(argv) == 0
    (rec / "session.toml").write_text('sources = "ambient"\n' + (rec / "session.toml").read_text())
    capsys.readouterr()
    out = tmp_path / "out"
    assert main(["process", str(rec), "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    t = json.loads((rec / "truth.json").read_text())
    assert s["model"].startswith("tdoa-async") and s["frames"] >= 40
    assert s["rmse_mics_m"] <= (0.02 if FULL else 0.025), s["rmse_mics_m"]
    off = [abs(d["offset_s"] - e["offset_s"]) for d, e in zip(s["devices"], t["devices"])]
    assert max(off) < 1e-4, off
    html = (out / "report.html").read_text()
    assert "ambient frames used" in html and "device dev3: offset (s)" in html
    det = json.loads((out / "geometry.json").read_text())["metadata"]["detector"]
    assert [d["name"] for d in det["devices"]] == ["dev1", "dev2", "dev3"]
