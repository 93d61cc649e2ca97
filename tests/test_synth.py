"""Synthetic rooms: exact timing, SNR, clipping, scenarios, determinism, folders and CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import read_folder
from soundgeom.pipeline.synth import (
    build_scene,
    make_scenario,
    make_takes,
    rooms,
    signals,
    synthesize,
)
from soundgeom.solvers import Geometry


def subsample_delay(y: np.ndarray, s: np.ndarray, guess: float, *, fmax: float = 0.4) -> float:
    """Lag (samples) maximising the band-limited cross-correlation of ``y`` with ``s``.

    The cross-spectrum is kept below ``fmax`` cycles/sample and the correlation is
    evaluated at continuous lags (exact band-limited interpolation), within 2 samples of
    the best integer lag near ``guess``.
    """
    n = 1 << int(np.ceil(np.log2(len(y) + len(s))))
    f = np.fft.rfftfreq(n)
    C = np.fft.rfft(y, n) * np.conj(np.fft.rfft(s, n))
    C[f > fmax] = 0
    xc = np.fft.irfft(C, n)
    g = round(guess)
    k = g - 5 + int(np.argmax(xc[g - 5 : g + 6]))

    def neg(tau):
        return -float(np.real(np.sum(C * np.exp(2j * np.pi * f * tau))))

    return minimize_scalar(neg, bounds=(k - 2, k + 2), method="bounded", options={"xatol": 1e-7}).x


def test_delay_estimator_is_exact_on_an_ideal_fractional_delay(rng):
    s = signals.noise_burst(rng, 16000, 0.03, band=(100, 6000))
    n = 2048
    f = np.fft.rfftfreq(n)
    for tau in (100.0, 123.37, 200.5):
        y = np.fft.irfft(np.fft.rfft(s, n) * np.exp(-2j * np.pi * f * tau), n)
        assert abs(subsample_delay(y, s, tau) - tau) < 1e-4


# ------------------------------------------------------------- exact timing
@pytest.mark.parametrize("fs", [8000, 16000, 48000])
def test_anechoic_arrival_lands_on_the_geometric_time(rng, fs):
    """The 40-sample fractional-delay offset is compensated: error <= 0.01 sample."""
    sig = signals.noise_burst(rng, fs, 0.02, band=(100, 0.35 * fs))
    room = rooms.RoomSpec((5.0, 4.0, 3.0), rt60=0.0)
    mics = rng.uniform([0.5, 0.5, 0.5], [4.5, 3.5, 2.5], size=(5, 3))
    src = rng.uniform([0.5, 0.5, 0.5], [4.5, 3.5, 2.5], size=(2, 3))
    starts = [57, 1000]  # the first one closer to 0 than the 40-sample offset
    ems = [rooms.Emission(p, sig, st) for p, st in zip(src, starts, strict=True)]
    for j, e in enumerate(ems):
        out, info = rooms.render(room, mics, [e], fs)
        assert info["fd_offset"] == 40 and info["max_order"] == 0
        true = rooms.arrival_times(mics, src[j : j + 1], [starts[j] / fs], info["c"])[:, 0] * fs
        est = np.array([subsample_delay(y, sig, t) for y, t in zip(out, true, strict=True)])
        assert np.max(np.abs(est - true)) <= 0.01, est - true


def test_the_library_delays_impulse_responses_by_40_samples():
    """pyroomacoustics' raw RIR has its direct path fd_offset() samples late (hence the fix)."""
    import pyroomacoustics as pra

    fs = 16000
    room = pra.ShoeBox([5.0, 4.0, 3.0], fs=fs, max_order=0)
    src, mic = np.array([3.0, 2.5, 1.5]), np.array([1.0, 1.0, 1.0])
    room.add_source(src)
    room.add_microphone_array(mic[:, None])
    room.compute_rir()
    h = np.asarray(room.rir[0][0], dtype=float)
    geometric = np.linalg.norm(mic - src) / room.c * fs
    delta = np.zeros(8)
    delta[0] = 1.0
    est = subsample_delay(h, delta, geometric + rooms.fd_offset(), fmax=0.3)
    assert rooms.fd_offset() == 40
    assert abs(est - (geometric + 40)) <= 0.01


def test_written_folder_round_trips_with_exact_direct_paths(tmp_path):
    """table, anechoic, no noise: every channel's arrival of every speaker matches geometry."""
    fs = 16000
    out = make_scenario(
        "table",
        tmp_path / "t",
        seed=3,
        rt60=0.0,
        snr_db=float("inf"),
        fs=fs,
        audio_format="wav",
        subtype="FLOAT",
    )
    r = read_folder(out)
    assert r.fs == fs and r.audio.shape[0] == 7 and r.session.mode == "toa"
    assert r.session.receiver_dim == 2 and r.session.c() == 343.0
    assert r.audio.shape[1] == r.truth["n_samples"]
    names, mics = r.reference.select("mic")
    spk_names, spk = r.reference.select("speaker")
    assert names == [f"mic{i}" for i in range(1, 8)] and len(spk_names) == 4
    assert [s.name for s in r.session.speakers] == spk_names
    c = r.session.c()
    worst = 0.0
    for j, s in enumerate(r.session.speakers):
        assert s.audio is not None and len(s.audio) == fs  # 1 s sweep
        assert s.start_s * fs == pytest.approx(round(s.start_s * fs), abs=1e-9)
        for i in range(7):
            t = (s.start_s + np.linalg.norm(mics[i] - spk[j]) / c) * fs
            assert r.truth["arrival_s"][i][j] * fs == pytest.approx(t, abs=1e-6)
            a, b = int(t) - 2000, int(t) + len(s.audio) + 2000  # only this sweep in the window
            est = a + subsample_delay(r.audio[i, a:b], s.audio, t - a)
            worst = max(worst, abs(est - t))
    assert worst <= 0.01


def test_claps_arrivals_are_exact_in_the_anechoic_room():
    fs = 16000
    scene = build_scene("claps", seed=1, fs=fs, rt60=0.0)
    syn = synthesize(scene, snr_db=float("inf"))
    arr = np.array(syn.truth["arrival_s"]) * fs
    worst = 0.0
    for j in range(0, 30, 7):
        sig = scene.signals[scene.sources[j].signal]
        for i in range(8):
            a = int(arr[i, j]) - 300
            est = a + subsample_delay(syn.audio[i, a : a + 1500], sig, arr[i, j] - a)
            worst = max(worst, abs(est - arr[i, j]))
    assert worst <= 0.01


def test_arrivals_degrade_gracefully_with_reverberation_and_noise(rng):
    """Timing error grows with reverberation and noise but stays bounded (no blow-ups)."""
    fs = 16000
    sig = signals.noise_burst(rng, fs, 0.03, band=(200, 6000))
    mics = rng.uniform([1, 1, 1], [5, 4, 2], size=(6, 3))
    src = np.array([3.1, 2.2, 1.7])
    errs = []
    for rt60, snr in [(0.0, np.inf), (0.0, 10.0), (0.4, 10.0)]:
        room = rooms.RoomSpec((6.0, 5.0, 3.0), rt60=rt60, max_order=None if rt60 == 0 else 6)
        clean, info = rooms.render(room, mics, [rooms.Emission(src, sig, 300)], fs)
        y, _ = rooms.add_sensor_noise(clean, np.random.default_rng(0), snr_db=snr)
        true = 300 + np.linalg.norm(mics - src, axis=1) / info["c"] * fs
        est = np.array([subsample_delay(a, sig, t) for a, t in zip(y, true, strict=True)])
        errs.append(np.sqrt(np.mean((est - true) ** 2)))
    assert errs[0] < 0.01 < errs[2]
    assert errs[0] < errs[1] < 1.0 and errs[2] < 2.0


def test_air_absorption_keeps_the_direct_path_on_time(rng):
    fs = 16000
    sig = signals.noise_burst(rng, fs, 0.02, band=(100, 5000))
    mics = rng.uniform([0.5, 0.5, 0.5], [4.5, 3.5, 2.5], size=(3, 3))
    room = rooms.RoomSpec((5.0, 4.0, 3.0), rt60=0.0, air_absorption=True)
    src = np.array([2.0, 2.0, 1.5])
    out, info = rooms.render(room, mics, [rooms.Emission(src, sig, 400)], fs)
    true = 400 + np.linalg.norm(mics - src, axis=1) / info["c"] * fs
    est = np.array([subsample_delay(a, sig, t) for a, t in zip(out, true, strict=True)])
    assert np.max(np.abs(est - true)) <= 0.01


def test_ray_tracing_runs_and_adds_a_tail(rng):
    fs = 8000
    sig = signals.noise_burst(rng, fs, 0.01)
    mics = np.array([[1.0, 1.0, 1.2], [2.0, 1.5, 1.0]])
    e = [rooms.Emission(np.array([3.0, 2.5, 1.5]), sig, 100)]
    hyb, info = rooms.render(rooms.RoomSpec((5, 4, 3), rt60=0.5, ray_tracing=True), mics, e, fs)
    ane, _ = rooms.render(rooms.RoomSpec((5, 4, 3), rt60=0.0), mics, e, fs)
    assert info["max_order"] == 3 and hyb.shape[1] > 2 * ane.shape[1]
    tail = hyb[:, ane.shape[1] :]
    assert np.all(np.isfinite(hyb)) and np.sum(tail**2) > 1e-4 * np.sum(hyb**2)
    again, _ = rooms.render(rooms.RoomSpec((5, 4, 3), rt60=0.5, ray_tracing=True), mics, e, fs)
    assert np.array_equal(again, hyb)  # seeded: repeatable


def test_very_long_rt60_asks_for_ray_tracing(rng):
    e = [rooms.Emission(np.array([3.0, 2.5, 1.5]), signals.noise_burst(rng, 8000, 0.01), 0)]
    room = rooms.RoomSpec((6.0, 6.6, 2.7), rt60=2.0)
    with pytest.raises(ValueError, match=r"needs image order 278 .* use ray tracing"):
        rooms.render(room, np.ones((1, 3)), e, 8000)


# ------------------------------------------------------------- sensor model
def test_snr_is_as_requested_over_the_direct_sound():
    scene = build_scene("table", seed=0, fs=8000, rt60=0.0)
    clean = synthesize(scene, snr_db=np.inf, subtype="FLOAT")
    for snr in (40.0, 20.0, 5.0):
        noisy = synthesize(scene, snr_db=snr)
        noise = noisy.audio - clean.audio
        rms = noisy.truth["sensor"]["noise_rms"]
        assert np.std(noise) == pytest.approx(rms, rel=0.01)
        fs = 8000
        arr = np.array(clean.truth["arrival_s"]) * fs
        active = np.zeros(clean.audio.shape, bool)
        for i in range(7):
            for j in range(4):
                active[i, int(arr[i, j]) : int(arr[i, j]) + fs] = True
        p = np.mean(clean.audio[active] ** 2)
        assert 10 * np.log10(p / np.mean(noise**2)) == pytest.approx(snr, abs=0.1)


def test_level_and_clipping():
    scene = build_scene("claps", seed=0, fs=8000, rt60=0.0)
    quiet = synthesize(scene, snr_db=np.inf, level_dbfs=-12.0)
    assert np.max(np.abs(quiet.audio)) == pytest.approx(10 ** (-12 / 20))
    assert quiet.truth["sensor"]["clipped_fraction"] == 0
    loud = synthesize(scene, snr_db=np.inf, level_dbfs=12.0)
    assert np.max(np.abs(loud.audio)) == 1.0 and loud.truth["sensor"]["clipped_fraction"] > 0


def test_add_sensor_noise_rejects_silence(rng):
    with pytest.raises(ValueError, match="silent"):
        rooms.add_sensor_noise(np.zeros((2, 10)), rng, snr_db=10.0)


# ------------------------------------------------------------- scenarios
def _pairwise(x):
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    return d[np.triu_indices(len(x), 1)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scenario_geometry(seed):
    t = build_scene("table", seed=seed, fs=8000)
    assert t.mics.shape == (7, 3) and np.ptp(t.mics[:, 2]) == 0 and t.receiver_dim == 2
    assert len(t.sources) == 4 and t.mode == "toa"
    assert all(s.kind == "speaker" for s in t.sources)
    assert np.all(np.array([s.position[2] for s in t.sources]) > t.mics[0, 2] + 0.2)

    c = build_scene("claps", seed=seed, fs=8000)
    d = _pairwise(c.mics)
    assert c.mics.shape == (8, 3) and d.min() >= 0.3 and d.max() <= 1.5
    assert np.linalg.svd(c.mics - c.mics.mean(0), compute_uv=False)[-1] > 0.2  # non-planar
    pos = np.array([s.position for s in c.sources])
    r = np.linalg.norm(pos - c.mics.mean(0), axis=1)
    assert len(pos) == 30 and r.min() >= 1.0 - 1e-9 and r.max() <= 2.0 + 1e-9
    emit = np.array([s.emit_s for s in c.sources])
    assert np.all(np.diff(emit) > 0.4) and 15 < emit[-1] - emit[0] < 21 and c.mode == "tdoa"

    h = build_scene("chirps", seed=seed, fs=8000)
    span = np.ptp(h.mics, axis=0)
    assert h.mics.shape == (12, 3) and np.allclose(span, [4.0, 4.6, 1.5], atol=0.3)
    assert _pairwise(h.mics).min() > 0.5
    path = np.array([s.position for s in h.sources])
    assert np.max(np.linalg.norm(np.diff(path, axis=0), axis=1)) < 1.0  # a moving speaker
    assert np.ptp(path, axis=0).min() > 0.3 and h.mode == "tdoa"
    for sc in (t, c, h):
        lo, hi = np.zeros(3), np.array(sc.room.dims)
        for p in [*sc.mics, *(s.position for s in sc.sources)]:
            assert np.all(p > lo) and np.all(p < hi)


def test_scenarios_are_deterministic_and_takes_share_microphones():
    a = synthesize(build_scene("claps", seed=4, fs=8000, rt60=0.2, max_order=2))
    b = synthesize(build_scene("claps", seed=4, fs=8000, rt60=0.2, max_order=2))
    assert np.array_equal(a.audio, b.audio) and a.truth == b.truth
    takes = [build_scene("claps", seed=4, take=k, fs=8000) for k in range(5)]
    for k in range(1, 5):
        assert np.array_equal(takes[k].mics, takes[0].mics)
        assert not np.allclose(takes[k].sources[0].position, takes[0].sources[0].position)
    other = build_scene("claps", seed=5, fs=8000)
    assert not np.allclose(other.mics, takes[0].mics)
    ch = [build_scene("chirps", seed=0, take=k, fs=8000) for k in range(2)]
    assert np.array_equal(ch[0].mics, ch[1].mics)


def test_truth_geometry_matches_arrivals(tmp_path):
    out = make_scenario("chirps", tmp_path / "c", fs=8000, rt60=0.0, snr_db=40.0)
    r = read_folder(out)
    assert r.audio.shape[0] == 12 and len(list(out.glob("ch*.flac"))) == 12
    g = r.truth_geometry()
    assert isinstance(g, Geometry) and g.m == 12 and g.n == 40
    c = r.truth["speed_of_sound"]
    assert np.allclose(g.tdoa() / c, r.truth["arrival_s"], atol=1e-12, rtol=0)
    _, mics = r.reference.select("mic")
    assert np.array_equal(mics, g.receivers)
    assert np.allclose(r.reference.select("speaker")[1], g.senders)
    assert g.sender_names == [f"chirp{j:02d}" for j in range(1, 41)]
    assert (out / "signals" / "chirp.wav").exists()
    assert r.truth["mode"] == "tdoa" and r.session.mode == "tdoa"
    assert json.loads((out / "truth.json").read_text())["scenario"] == "chirps"


def test_loopback_channel(tmp_path):
    out = make_scenario("table", tmp_path / "t", fs=8000, rt60=0.0, loopback=True)
    r = read_folder(out)
    assert r.audio.shape[0] == 8 and r.session.loopback == 7 and r.mic_channels == list(range(7))
    for s in r.session.speakers:  # the loopback carries the sweep at exactly start_s
        k = round(s.start_s * r.fs)
        seg = r.audio[7, k : k + len(s.audio)]
        assert np.corrcoef(seg, s.audio)[0, 1] > 0.9999


def test_reverberant_48k_claps_render_in_seconds(tmp_path):
    """One full-realism render (48 kHz, Sabine image order) of a reduced claps scene."""

    scene = build_scene("claps", seed=0, fs=48000, rt60=0.3)
    scene.sources = scene.sources[:4]
    syn = synthesize(scene)  # (render times: scripts/bench_synth.py)
    assert syn.truth["room"]["max_order"] > 20 and syn.audio.shape[0] == 8
    assert np.all(np.abs(syn.audio) <= 1)


# ------------------------------------------------------------- signals
def test_clap_signals(rng):
    fs = 48000
    claps = [signals.clap(rng, fs) for _ in range(20)]
    for c in claps:
        assert np.max(np.abs(c)) == pytest.approx(1.0) and 0.01 < len(c) / fs < 0.06
        e = np.cumsum(c**2) / np.sum(c**2)
        assert e[int(0.012 * fs)] > 0.8  # energy concentrated in the first milliseconds
        spec = np.abs(np.fft.rfft(c, 4096))
        f = np.fft.rfftfreq(4096, 1 / fs)
        assert np.sum(spec[(f > 300) & (f < 10000)] ** 2) > 0.6 * np.sum(spec**2)  # broadband
    cents = [np.sum(np.fft.rfftfreq(4096, 1 / fs) * np.abs(np.fft.rfft(c, 4096))) for c in claps]
    assert np.std(cents) > 0  # random spectra
    assert not np.allclose(claps[0][:400], claps[1][:400])


def test_sweep_chirp_mls_noise():
    fs = 16000
    s = signals.sweep(fs, 0.5, 100.0, 6000.0)
    assert len(s) == 8000 and np.max(np.abs(s)) == pytest.approx(1.0)
    # log sweep: the first half covers 100 Hz..sqrt(100*6000) Hz
    spec1 = np.abs(np.fft.rfft(s[:4000]))
    f = np.fft.rfftfreq(4000, 1 / fs)
    assert np.sum(spec1[f < 900] ** 2) > 0.8 * np.sum(spec1**2)
    lin = signals.sweep(fs, 0.5, 100.0, 6000.0, kind="linear")
    assert not np.allclose(lin, s)
    c = signals.chirp(fs, 0.05, 2000.0, 6000.0)
    spec = np.abs(np.fft.rfft(c, 4096))
    f = np.fft.rfftfreq(4096, 1 / fs)
    assert np.sum(spec[(f > 1800) & (f < 6200)] ** 2) > 0.95 * np.sum(spec**2)
    m = signals.mls_burst(8)
    assert len(m) == 255 and set(np.unique(m)) == {-1.0, 1.0}
    ac = np.real(np.fft.ifft(np.abs(np.fft.fft(m)) ** 2))
    assert ac[0] == pytest.approx(255) and np.allclose(ac[1:], -1)
    n = signals.noise_burst(np.random.default_rng(0), fs, 0.5, band=(1000, 2000))
    spec = np.abs(np.fft.rfft(n))
    f = np.fft.rfftfreq(len(n), 1 / fs)
    assert np.sum(spec[(f > 800) & (f < 2400)] ** 2) > 0.97 * np.sum(spec**2)


def test_moving_path_stays_in_the_box(rng):
    low, high = np.array([1.0, 1.0, 0.5]), np.array([3.0, 4.0, 1.5])
    p = signals.moving_path(rng, 50, low, high)
    assert p.shape == (50, 3) and np.all(p > low) and np.all(p < high)
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) < 0.6


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: signals.sweep(16000, 0.5, 100.0, 9000.0), "f1 <= fs/2"),
        (lambda: signals.sweep(16000, 0.5, kind="cubic"), "kind must be"),
        (lambda: signals.sweep(16000, -1.0), "duration must be positive"),
        (lambda: signals.sweep(0, 1.0), "fs must be a positive"),
        (lambda: signals.chirp(16000, 1e-5), "shorter than 4 samples"),
        (lambda: signals.mls_burst(40), "nbits"),
        (lambda: signals.noise_burst(np.random.default_rng(), 8000, 0.1, band=(10, 5000)), "band"),
        (lambda: signals.moving_path(np.random.default_rng(), 5, [0, 0], [1, -1]), "high > low"),
        (lambda: rooms.RoomSpec((1.0, 2.0)), "3 positive lengths"),
        (lambda: rooms.RoomSpec((3, 3, 3), rt60=-1), "rt60 must be >= 0"),
        (lambda: rooms.acoustics((10, 10, 10), 0.01), "too short"),
        (lambda: build_scene("kitchen"), "unknown scenario 'kitchen'"),
        (lambda: build_scene("table", fs=100), "fs must lie in"),
        (lambda: build_scene("claps", take=-1), "take must be >= 0"),
        (lambda: synthesize(build_scene("table", fs=8000), snr_db=np.nan), "snr_db must be"),
        (lambda: synthesize(build_scene("table", fs=8000), level_dbfs=np.inf), "level_dbfs"),
    ],
)
def test_bad_parameters(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_sources_outside_the_room_are_refused(rng):
    sig = signals.noise_burst(rng, 8000, 0.01)
    room = rooms.RoomSpec((3.0, 3.0, 3.0), rt60=0.0)
    with pytest.raises(ValueError, match=r"source 0 at .* is outside the room"):
        rooms.render(room, np.ones((2, 3)), [rooms.Emission(np.array([1, 1, 4.0]), sig, 0)], 8000)
    with pytest.raises(ValueError, match=r"microphone 1 at .* is outside the room"):
        rooms.render(
            room, np.array([[1, 1, 1], [0, 1, 1.0]]), [rooms.Emission(np.ones(3), sig, 0)], 8000
        )


# ------------------------------------------------------------- CLI
def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "claps"
    args = ["-q", "synth", "claps", "--out", str(out), "--fs", "8000", "--rt60", "0"]
    assert main([*args, "--seed", "2", "--take", "1", "--snr", "25"]) == 0
    r = read_folder(out)
    assert r.truth["seed"] == 2 and r.truth["take"] == 1 and r.truth["sensor"]["snr_db"] == 25
    assert r.audio.shape[0] == 8 and r.fs == 8000 and r.session.speakers == []
    assert "wrote claps recording" in capsys.readouterr().out
    assert main(args) == 2 and "not empty" in capsys.readouterr().err
    assert main([*args, "--force", "--format", "wav", "--bit-depth", "16"]) == 0
    r2 = read_folder(out)
    assert r2.truth["seed"] == 0 and len(list(out.glob("*.flac"))) == 0
    hyb = ["-q", "synth", "table", "--out", str(tmp_path / "t"), "--fs", "8000", "--rt60"]
    assert main([*hyb, "0.5", "--ray-tracing", "--air-absorption", "--max-order", "2"]) == 0
    room = read_folder(tmp_path / "t").truth["room"]
    assert room["max_order"] == 2 and room["ray_tracing"] and room["air_absorption"]
    for bad, msg in [
        (["--bit-depth", "float"], "needs --format wav"),
        (["--rt60", "-1"], "--rt60 must be >= 0"),
        (["--take", "-2"], "--take must be >= 0"),
        (["--max-order", "-1"], "--max-order must be >= 0"),
        (["--rt60", "2.5"], "use ray tracing or set max_order"),
        (["--rt60", "0.001"], "too short"),
    ]:
        assert main([*args, "--force", *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and "\n" not in err


@pytest.mark.parametrize(("layout", "tol"), [("experiment1", 0.02), ("experiment2", 0.1)])
def test_table_layout_of_the_real_experiment(layout, tol):
    """The real experiment's reference, scaled to metres, reproduces its measured distances."""
    from soundgeom.pipeline.synth.scenarios import TABLE_FIXTURES

    scene = build_scene("table", layout=layout, fs=8000)
    D = np.load(TABLE_FIXTURES / f"{layout}.npz")["D"]
    pos = np.array([s.position for s in scene.sources])
    dist = np.linalg.norm(scene.mics[:, None] - pos[None], axis=2)
    assert np.max(np.abs(dist - D)) < tol  # the reference's own error against D
    assert np.ptp(scene.mics[:, 2]) == 0 and np.all(pos[:, 2] > scene.mics[0, 2])
    assert scene.params["layout"] == layout
    syn = synthesize(scene, snr_db=np.inf)
    assert syn.truth["params"]["layout"] == layout


def test_layout_only_for_table():
    with pytest.raises(ValueError, match="table scenario only"):
        build_scene("claps", layout="experiment1")
    with pytest.raises(ValueError, match="layout must be one of"):
        build_scene("table", layout="paper")


def test_demo_fixture_is_valid_and_reproducible(tmp_path):
    """fixtures/demo is what scripts/make_demo.py writes, and stays well under 2 MB."""
    import importlib.util
    from pathlib import Path

    from soundgeom._resources import fixture

    ROOT = Path(__file__).resolve().parents[1]
    demo = fixture("demo")
    size = sum(f.stat().st_size for f in demo.rglob("*") if f.is_file())
    assert size < 1.5e6
    r = read_folder(demo)
    assert r.fs == 16000 and r.audio.shape[0] == 7 and 5 < r.duration < 10
    assert r.session.mode == "toa" and len(r.session.speakers) == 4
    assert "synthetic" in (demo / "README.md").read_text().lower()
    spec = importlib.util.spec_from_file_location("make_demo", ROOT / "scripts" / "make_demo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = mod.SETTINGS
    again = read_folder(
        make_scenario(
            "table",
            tmp_path / "d",
            seed=s["seed"],
            fs=s["fs"],
            rt60=s["rt60"],
            snr_db=s["snr_db"],
            subtype=s["subtype"],
        )
    )
    assert again.truth == r.truth and again.session == r.session
    assert np.max(np.abs(again.audio - r.audio)) <= 2 * 2.0**-15


def test_make_takes_share_microphones(tmp_path):
    outs = make_takes("claps", tmp_path, takes=3, seed=7, fs=8000, rt60=0.0)
    assert [p.name for p in outs] == ["take-0", "take-1", "take-2"]
    recs = [read_folder(p) for p in outs]
    mics = [r.reference.select("mic")[1] for r in recs]
    claps = [r.reference.select("clap")[1] for r in recs]
    assert all(np.array_equal(m, mics[0]) for m in mics)
    assert not np.allclose(claps[0], claps[1]) and [r.truth["take"] for r in recs] == [0, 1, 2]
    with pytest.raises(ValueError, match="takes must be >= 1"):
        make_takes("claps", tmp_path / "x", takes=0)
