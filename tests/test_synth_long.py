"""Sized and long synthetic recordings: --mics/--sounds/--duration, block rendering, streaming.

The end-to-end test (``slow``) runs reduced by default (16 microphones, 60 claps over 60 s
at 16 kHz, image order 12); ``SOUNDGEOM_FULL=1`` runs it at 48 kHz with the Sabine order.
"""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest
from conftest import FULL

from soundgeom.errors import InputError
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import read_folder
from soundgeom.pipeline.synth import build_scene, make_scenario, rooms, scenarios, signals


def _pairwise(x):
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    return d[np.triu_indices(len(x), 1)]


@pytest.mark.parametrize("n_mics", [6, 16, 32])
def test_claps_geometry_scales_with_the_microphone_count(n_mics):
    sc = build_scene("claps", seed=1, fs=8000, mics=n_mics, sounds=50, duration=40.0)
    assert sc.mics.shape == (n_mics, 3) and _pairwise(sc.mics).min() >= 0.3
    assert np.linalg.svd(sc.mics - sc.mics.mean(0), compute_uv=False)[-1] > 0.25  # 3-D
    pos = np.array([s.position for s in sc.sources])
    emit = np.array([s.emit_s for s in sc.sources])
    assert len(pos) == 50 and np.all(np.diff(emit) > 0.5)
    assert emit[0] < 1.0 and 38.0 < emit[-1] < 39.5  # spread over the duration
    assert sc.n_samples == 40 * 8000
    assert np.ptp(pos, axis=0).min() > 1.5  # around the cluster, not in one spot
    for p in [*sc.mics, *pos]:
        assert np.all(p > 0) and np.all(p < sc.room.dims)
    assert sc.params["mics"] == n_mics and sc.params["sounds"] == 50


def test_default_claps_keep_their_geometry():
    """The sized builder draws the default scene exactly as before (8 mics, 30 claps)."""
    a = build_scene("claps", seed=3, take=1, fs=8000)
    b = build_scene("claps", seed=3, take=1, fs=8000, mics=8, sounds=30)
    assert np.array_equal(a.mics, b.mics) and a.n_samples is None
    assert [s.emit_s for s in a.sources] == [s.emit_s for s in b.sources]
    emit = np.array([s.emit_s for s in a.sources])
    assert len(emit) == 30 and 15 < emit[-1] - emit[0] < 21


@pytest.mark.parametrize("n_mics", [6, 12, 20])
def test_chirps_microphones(n_mics):
    base = build_scene("chirps", seed=2, fs=8000)
    sc = build_scene("chirps", seed=2, fs=8000, mics=n_mics, sounds=100, duration=30.0)
    k = min(n_mics, 12)
    assert np.array_equal(sc.mics[:k], base.mics[:k])  # the structured layout first
    assert sc.mics.shape == (n_mics, 3) and _pairwise(sc.mics).min() >= 0.3
    assert np.linalg.svd(sc.mics - sc.mics.mean(0), compute_uv=False)[-1] > 0.25
    emit = np.array([s.emit_s for s in sc.sources])
    assert len(emit) == 100 and emit[-1] < 30.0 and np.all(np.diff(emit) > 0.2)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(name="claps", mics=5), "at least 6 microphones"),
        (dict(name="chirps", sounds=0), "at least one sound"),
        (dict(name="claps", sounds=100, duration=10.0), "closer than 0.3 s"),
        (dict(name="claps", duration=-1.0), "duration must be positive"),
        (dict(name="table", mics=8), "claps and chirps"),
    ],
)
def test_bad_sizes(kwargs, message):
    with pytest.raises(InputError, match=message):
        build_scene(kwargs.pop("name"), fs=8000, **kwargs)


@pytest.mark.parametrize("block", [1, 777, 1 << 20])
def test_blocks_concatenate_to_the_render(rng, block):
    sig = signals.noise_burst(rng, 8000, 0.02)
    room = rooms.RoomSpec((4.0, 3.0, 2.5), rt60=0.2)
    mics = rng.uniform(0.5, 2.0, size=(3, 3))
    ems = [rooms.Emission(rng.uniform(0.5, 2.0, 3), sig, st) for st in (10, 900, 950, 3000)]
    whole, info = rooms.render(room, mics, ems, 8000)
    if block == 1:
        ems = ems[:2]  # one sample at a time: short
        whole, info = rooms.render(room, mics, ems, 8000)
    got: dict = {}
    parts = list(rooms.render_blocks(room, mics, ems, 8000, block=block, info=got))
    assert [a for a, _ in parts] == list(np.cumsum([0] + [x.shape[1] for _, x in parts[:-1]]))
    assert np.array_equal(np.concatenate([x for _, x in parts], axis=1), whole)  # bit for bit
    assert got == info and info["rir_samples"] > 0


@pytest.mark.parametrize(("fmt", "subtype"), [("flac", "PCM_24"), ("wav", "FLOAT")])
def test_streamed_recording_equals_the_in_memory_one(tmp_path, fmt, subtype):
    kw = dict(mics=10, sounds=6, duration=4.0, fs=8000, max_order=6)
    kw.update(audio_format=fmt, subtype=subtype)
    a = make_scenario("claps", tmp_path / "a", stream=False, **kw)
    b = make_scenario("claps", tmp_path / "b", stream=True, **kw)
    ra, rb = read_folder(a), read_folder(b)
    assert rb.audio.shape == (10, 32000) and np.array_equal(ra.audio, rb.audio)
    ta, tb = (json.loads((f / "truth.json").read_text()) for f in (a, b))
    assert tb["sensor"]["clipped_fraction"] == ta["sensor"]["clipped_fraction"]
    assert tb["sensor"]["noise_rms"] == pytest.approx(ta["sensor"]["noise_rms"], rel=1e-12)
    assert tb["arrival_s"] == ta["arrival_s"] and tb["n_samples"] == 32000
    if fmt == "flac":  # more than 8 channels: one file per channel, as write_folder does
        assert sorted(p.name for p in b.glob("*.flac")) == sorted(p.name for p in a.glob("*.flac"))
        assert (a / "ch07.flac").read_bytes() == (b / "ch07.flac").read_bytes()
    else:
        assert b"PEAK" not in (b / "audio.wav").read_bytes()[:200]  # no time stamp: repeatable


def test_streamed_synthesis_memory_does_not_grow_with_the_recording(tmp_path, monkeypatch):
    """A streamed 40 s, 8-channel recording peaks far below its 20 MB of float64 audio."""
    monkeypatch.setattr(scenarios.StreamedAudio, "BLOCK", 1 << 13)
    kw = dict(mics=8, sounds=8, fs=8000, max_order=4, stream=True)
    peaks = []
    for seconds in (10.0, 40.0):
        tracemalloc.start()
        make_scenario("claps", tmp_path / f"s{seconds:g}", duration=seconds, **kw)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    audio_bytes = 8 * 8 * 40 * 8000
    assert peaks[1] < audio_bytes / 4, peaks
    assert peaks[1] < 1.5 * peaks[0], peaks  # 4x the length, about the same memory


def test_stream_is_chosen_by_size(tmp_path, monkeypatch):
    seen = []
    real = scenarios.synthesize

    def spy(scene, **kw):
        seen.append(kw["stream"])
        return real(scene, **kw)

    monkeypatch.setattr(scenarios, "synthesize", spy)
    monkeypatch.setattr(scenarios, "STREAM_SAMPLES", 6 * 8000 * 3)
    kw = dict(mics=6, sounds=3, fs=8000, max_order=2)
    make_scenario("claps", tmp_path / "short", duration=2.0, **kw)
    make_scenario("claps", tmp_path / "long", duration=4.0, **kw)
    assert seen == [False, True]


def test_cli_sizes(tmp_path, capsys):
    out = tmp_path / "c"
    args = ["synth", "chirps", "--mics", "7", "--sounds", "5", "--duration", "2", "--fs", "8000"]
    assert main([*args, "--max-order", "2", "--out", str(out)]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert len(truth["microphones"]) == 7 and len(truth["sources"]) == 5
    assert truth["n_samples"] == 16000 and truth["params"]["duration_s"] == 2.0
    claps = ["synth", "claps", "--claps", "4", "--mics", "6", "--fs", "8000", "--max-order", "1"]
    assert main([*claps, "--out", str(tmp_path / "k")]) == 0
    assert len(json.loads((tmp_path / "k" / "truth.json").read_text())["sources"]) == 4
    assert main(["synth", "table", "--mics", "8", "--out", str(tmp_path / "t")]) == 2
    assert "claps and chirps" in capsys.readouterr().err
    assert main(["synth", "claps", "--mics", "3", "--out", str(tmp_path / "m")]) == 2


E2E = dict(fs=48000, max_order=None) if FULL else dict(fs=16000, max_order=12)


@pytest.mark.slow
def test_long_16_microphone_claps_end_to_end(tmp_path):
    """60 claps over 60 s, 16 microphones: `process` places them within 1 cm (issue 11)."""
    from soundgeom.pipeline.process import process
    from soundgeom.solvers.align import procrustes, rmse

    folder = make_scenario("claps", tmp_path / "rec", mics=16, sounds=60, duration=60.0, **E2E)
    truth = np.array(json.loads((folder / "truth.json").read_text())["geometry"]["receivers"])
    R = process(folder, plots=False).geometry.receivers
    assert R.shape == (16, 3) and np.all(np.isfinite(R))
    assert rmse(procrustes(R, truth, reflection=True).apply(R), truth) <= 0.01
