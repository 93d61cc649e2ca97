"""A node its observations cannot place is named, never returned silently as NaN (issue 11)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import soundfile as sf

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.synth import make_scenario


@pytest.fixture(scope="module")
def dead_channel(tmp_path_factory):
    """8 microphones, 30 claps; channel 4 carries only a low noise (a dead microphone)."""
    base = tmp_path_factory.mktemp("dead")
    clean = make_scenario("claps", base / "clean", seed=0, fs=16000, max_order=3)
    rec = base / "rec"
    shutil.copytree(clean, rec)
    x, fs = sf.read(rec / "audio.flac")
    x[:, 3] = 1e-4 * np.random.default_rng(0).standard_normal(len(x))
    sf.write(rec / "audio.flac", x, fs, subtype="PCM_24")
    return rec


def test_dead_microphone_is_named_undetermined_everywhere(dead_channel, tmp_path, capsys, caplog):
    out = tmp_path / "o"
    rc = main(["process", str(dead_channel), "--out", str(out), "-q", "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    logged = " ".join(r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    assert "mic4 has no position" in cap.err + logged
    s = json.loads(cap.out)
    assert any(u.startswith("mic4: undetermined") for u in s["undetermined"])
    assert s["rmse_mics_m"] < 0.01  # the other seven microphones are right
    geo = json.loads((out / "geometry.json").read_text())
    assert geo["receivers"][3] == [None, None, None]
    assert geo["receiver_flags"][3].startswith("undetermined")
    html = (out / "report.html").read_text()
    section = html[html.index("<div id='undetermined'>") :]
    section = section[: section.index("</div>")]
    assert "<b>mic4</b>: undetermined" in section  # named in the report's own section
