"""report.html and view3d.html of the processed demo, rendered by a real headless Chromium.

The screenshots are inspected (not blank; the marker colours of microphones and speakers
present) and so is the DOM after the page's script ran (elements, node names, table rows).
Chromium comes from the system packages (``.ci/run`` installs it); without it these tests
fail with a message saying so: they are never skipped.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from soundgeom.pipeline.plots import MIC_COLOR, SOURCE_COLOR
from soundgeom.pipeline.process import DEMO, process

FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip


def chromium() -> str:
    for name in (os.environ.get("SOUNDGEOM_CHROMIUM", ""), "chromium", "chromium-browser"):
        if name and shutil.which(name):
            return shutil.which(name)
    pytest.fail(
        "headless Chromium is needed to check report.html and view3d.html and was not found: "
        "install it with `apt-get install -y chromium` (.ci/run does) or set SOUNDGEOM_CHROMIUM"
    )


def render(page: Path, tmp: Path, *, size: str = "1200,900") -> tuple[np.ndarray, str]:
    """Screenshot (RGB array) and DOM after scripts of ``page``."""
    from PIL import Image

    exe = chromium()
    shot = tmp / f"{page.stem}-{size.replace(',', 'x')}.png"
    common = [exe, *FLAGS, f"--user-data-dir={tmp / 'profile'}", f"--window-size={size}"]
    url = page.resolve().as_uri()
    p = subprocess.run([*common, f"--screenshot={shot}", url], capture_output=True, timeout=180)
    assert p.returncode == 0 and shot.exists(), p.stderr.decode(errors="replace")[-2000:]
    d = subprocess.run([*common, "--dump-dom", url], capture_output=True, timeout=180)
    assert d.returncode == 0, d.stderr.decode(errors="replace")[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    return img, d.stdout.decode()


def near(img: np.ndarray, color: str, tol: float = 40.0) -> int:
    """Number of pixels within ``tol`` (RGB distance) of a ``#rrggbb`` colour."""
    rgb = np.array([int(color[k : k + 2], 16) for k in (1, 3, 5)], dtype=float)
    return int((np.linalg.norm(img - rgb, axis=2) < tol).sum())


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("browser") / "out"
    process(DEMO, out)
    return out


def test_view3d_renders_rotatable_scene_in_chromium(demo_out, tmp_path):
    img, dom = render(demo_out / "view3d.html", tmp_path)
    assert img.shape == (900, 1200, 3)
    assert img.std() > 10, "blank screenshot"
    # the markers are drawn by the page's own script: their colours must be on screen
    assert near(img, MIC_COLOR) > 7 * 40, near(img, MIC_COLOR)
    assert near(img, SOURCE_COLOR) > 4 * 40, near(img, SOURCE_COLOR)
    # the DOM after the script ran: one group per node with its name, error lines, box
    names = re.findall(r'class="node (mic|source)" data-name="([^"]+)"', dom)
    assert sorted(n for _, n in names) == sorted(
        [f"mic{i}" for i in range(1, 8)] + ["spk1", "spk2", "spk3", "spk4"]
    )
    assert dom.count('class="error-line"') == 11 and dom.count('class="reference"') == 11
    assert '<g id="box">' in dom and dom.count("<title>") >= 1 + 11  # hover text per node
    assert "error vs reference" in dom


def test_report_renders_in_chromium(demo_out, tmp_path):
    img, dom = render(demo_out / "report.html", tmp_path)
    assert img.std() > 10, "blank screenshot"
    dark = (img.max(axis=2) < 90).sum()
    assert dark > 2000, dark  # text is drawn
    for elem in ("id=\"summary\"", "id=\"mic-table\"", "id=\"source-table\"",
                 "id=\"provenance\"", "id=\"undetermined\"", "id=\"view3d-link\""):  # fmt: skip
        assert elem in dom, elem
    mic = dom[dom.index('id="mic-table"') : dom.index('id="source-table"')]
    assert mic.count("<tr") == 1 + 7 and all(f">mic{i}<" in mic for i in range(1, 8))
    src = dom[dom.index('id="source-table"') : dom.index('id="worst')]
    assert src.count("<tr") == 1 + 4 and ">spk4<" in src
    for name in ("geometry", "residuals", "uncertainty", "timeline"):
        assert re.search(rf'id="img-{name}"[^>]*src="data:image/png;base64,', dom), name
    # the whole page, images included: the embedded geometry figure shows both marker colours
    tall, _ = render(demo_out / "report.html", tmp_path, size="1200,6000")
    assert near(tall, MIC_COLOR) > 200 and near(tall, SOURCE_COLOR) > 100
