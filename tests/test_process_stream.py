"""Long recordings: process without reading the audio whole (lazy Recording, streaming)."""

from __future__ import annotations

import numpy as np
import pytest

import soundgeom.pipeline.process as proc
from soundgeom.pipeline.process import DEMO, process
from soundgeom.pipeline.recording import Recording, read_folder, write_folder


def test_toa_windows_give_the_same_result(tmp_path, monkeypatch):
    ref = process(DEMO, tmp_path / "a", plots=False)
    monkeypatch.setattr(proc, "STREAM_SAMPLES", 0)
    monkeypatch.setattr(Recording, "audio", property(lambda self: pytest.fail("whole read")))
    got = process(DEMO, tmp_path / "b", plots=True)
    assert np.nanmax(np.abs(got.arrivals - ref.arrivals)) < 1e-9  # seconds
    assert np.abs(got.geometry.receivers - ref.geometry.receivers).max() < 1e-6  # metres
    assert (tmp_path / "b" / "timeline.png").stat().st_size > 0


@pytest.mark.slow
def test_tdoa_blocks_give_the_same_result(tmp_path, monkeypatch):
    from soundgeom.pipeline.synth import make_scenario

    rec = make_scenario("claps", tmp_path / "claps", seed=0, fs=16000)
    ref = process(rec, plots=False)
    monkeypatch.setattr(proc, "STREAM_SAMPLES", 0)
    monkeypatch.setattr(Recording, "audio", property(lambda self: pytest.fail("whole read")))
    got = process(rec, plots=False)
    assert np.array_equal(got.arrivals, ref.arrivals, equal_nan=True)  # bit for bit
    assert np.allclose(got.geometry.receivers, ref.geometry.receivers, atol=1e-9)


@pytest.mark.parametrize("per_channel", [False, True])
def test_recording_reads_pieces_lazily(tmp_path, rng, per_channel):
    audio = 0.1 * rng.standard_normal((3, 5000))
    write_folder(tmp_path / "r", audio, 8000, per_channel=per_channel)
    r = read_folder(tmp_path / "r")
    assert not r.loaded and r.n_channels == 3 and r.n_samples == 5000
    whole = read_folder(tmp_path / "r").audio
    assert np.array_equal(r.read(100, 300, [2, 0]), whole[[2, 0], 100:300])
    assert r.read(4990, 6000).shape == (3, 10)  # clipped to the recording
    blocks = list(r.blocks([1], 1024))
    assert [b.shape[1] for b in blocks] == [1024] * 4 + [904]
    assert np.array_equal(np.concatenate(blocks, axis=1), whole[[1]])
    with r.reader([2, 0]) as read:  # decoded into the caller's arrays, in order
        out = np.full((2, 3000), np.nan)
        assert read(out) == 3000 and np.array_equal(out, whole[[2, 0], :3000])
        assert read(out) == 2000 and np.array_equal(out[:, :2000], whole[[2, 0], 3000:])
        assert read(out) == 0
    assert not r.loaded  # pieces never load the whole file


def test_stream_read_block_counts_the_channels_a_file_decodes(tmp_path):
    """One 64-channel file decodes all 64 at every read, whichever 8 are used: the read
    block is sized by them (STREAM_READ samples in all), per-channel files by the 8."""
    x = np.zeros((64, 100))
    one = read_folder(write_folder(tmp_path / "one", x, 8000, audio_format="wav"))
    per = read_folder(write_folder(tmp_path / "per", x, 8000, audio_format="wav", per_channel=True))
    assert len(one.files) == 1 and len(per.files) == 64
    b1, b8 = proc.stream_read_block(one, 8), proc.stream_read_block(per, 8)
    assert b1 == max(proc.STREAM_BLOCK, proc.STREAM_READ // 64) < b8
    assert b8 == min(proc.STREAM_READ_CHANNEL, proc.STREAM_READ // 8)
