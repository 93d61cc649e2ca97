"""Smoke test of scripts/bench_scale.py --quick: structure of its tables, never speed."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "bench_scale.py"


def test_quick_run_prints_both_tables_with_baselines():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT.parent), env.get("PYTHONPATH", "")])
    doc = ROOT / "docs" / "benchmarks.md"
    before = doc.read_text() if doc.exists() else None
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--no-batch", "--timeout", "300"],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    ).stdout
    rows = [line for line in out.splitlines() if line.startswith("| calibrate |")]
    rows += [line for line in out.splitlines() if line.startswith("| bundle adjustment")]
    assert len(rows) == 4  # 2 sizes x (calibrate, bundle adjustment), 1 microphone count
    for line in rows:
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == 10
        assert all(float(cells[k]) > 0 for k in (3, 4, 5))  # time, CPU, peak RSS measured
        assert np.isfinite(float(cells[6]))  # microphone error computed
        assert np.isfinite(float(cells[8]))  # ... and the baseline's, same problem
    # each solver's smallest size has its baseline and a speed-up
    first = [r for r in rows if re.search(r"\| 8 \| 60 \|", r)]
    assert len(first) == 2 and all(r.rstrip(" |").endswith("x") for r in first)
    assert "Growth exponents from 60 to 120 senders" in out
    grow = [line for line in out.splitlines() if line.startswith("| 8 |")]
    assert len(grow) == 1 and len(grow[0].strip("|").split("|")) == 5
    # the front end: detection and GCC-PHAT, each with its baseline of the same run
    for start in ("| detect_events (default", "| baseline: librosa", "| clap | gcc_phat"):
        line = next(x for x in out.splitlines() if x.startswith(start))
        assert re.search(r"\| \d+(\.\d+)?x \|", line), line  # a measured ratio
    assert "| clap | baseline: plain rfft GCC-PHAT" in out
    after = doc.read_text() if doc.exists() else None
    assert after == before  # --quick prints only
