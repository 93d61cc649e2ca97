"""A notebook session, as a plain script: process the demo, show the reprs and a figure.

Run in a fresh interpreter whose matplotlib backend is set, as Jupyter does, to a
``module://`` backend, here one that does not exist: if soundgeom switched the backend or
touched pyplot, the name would change or pyplot would try to load that backend and fail.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

INLINE = "module://soundgeom_test_notebook_backend"

SCRIPT = textwrap.dedent(
    """
    import io, json, sys
    import matplotlib
    matplotlib.use({inline!r})
    from soundgeom.pipeline.process import process

    res = process(None, {out!r})            # cell 1: the bundled demo
    shown = {{"repr": repr(res), "html": res._repr_html_(),   # cell 2: what the notebook shows
             "geometry": repr(res.geometry), "geometry_html": res.geometry._repr_html_()}}
    fig = res.figure()                        # cell 3: a returned figure, displayed as PNG
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    shown["png_bytes"] = len(buf.getvalue())
    shown["axes"] = [a.name for a in fig.axes]
    shown["backend"] = matplotlib.get_backend()
    shown["pyplot"] = "matplotlib.pyplot" in sys.modules
    print(json.dumps(shown))
    """
)


def test_notebook_session_shows_reprs_and_a_figure_without_touching_the_backend(tmp_path):
    code = SCRIPT.format(inline=INLINE, out=str(tmp_path / "out"))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    shown = json.loads(p.stdout.strip().splitlines()[-1])
    assert shown["backend"] == INLINE and shown["pyplot"] is False
    assert shown["repr"].startswith("Result(TOA, 7 microphones, 4 sources")
    assert len(shown["repr"]) < 300 and len(shown["geometry"]) < 400
    assert "<table class='soundgeom-summary'>" in shown["html"]
    assert shown["geometry_html"].startswith("<table class='soundgeom-geometry'>")
    assert shown["axes"] == ["3d", "rectilinear"]  # coplanar microphones: 3-D and top view
    assert shown["png_bytes"] > 20_000
