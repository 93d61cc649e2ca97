"""A one-page HTML report of a processed recording (figures and tables, no scripts)."""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import TYPE_CHECKING

from .atomic import write_text
from .tables import positions_table

if TYPE_CHECKING:
    from .process import Result
    from .recording import Recording

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
table { border-collapse: collapse; font-size: 0.9em; }
td, th { border: 1px solid #ccc; padding: 2px 8px; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #eee; margin: 0.5em 0; }
code { background: #f6f6f6; padding: 0 3px; }
"""


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.4g}"
    return html.escape(str(v))


def _table(headers: list[str], rows: list[list[object]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def write_report(path: Path, res: Result, rec: Recording) -> None:
    """Write ``report.html`` next to the figures it shows (relative links)."""
    g = res.geometry
    out = Path(path).parent
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>soundgeom: {html.escape(rec.path.name)}</title><style>{CSS}</style></head><body>",
        f"<h1>soundgeom report: <code>{html.escape(str(rec.path))}</code></h1>",
        f"<p>{res.mode.upper()} mode, {g.m} microphones, {g.n} sources, "
        f"{rec.n_channels} channels at {rec.fs} Hz, {rec.duration:.1f} s. Solver chain: "
        + " &rarr; ".join(html.escape(c) for c in res.chain)
        + "</p>",
        "<h2>Summary</h2>",
        _table(
            ["quantity", "value"],
            [[k, v] for k, v in res.summary.items() if k != "warnings"],
        ),
        *(f"<p><b>Warning:</b> {html.escape(w)}</p>" for w in res.summary.get("warnings", [])),
    ]
    for name, title in (
        ("geometry.png", "Geometry (3-D and top view; hollow markers: reference)"),
        ("residuals.png", "Residuals"),
        ("uncertainty.png", "Uncertainty (top view, ellipses magnified)"),
        ("timeline.png", "Detections per channel"),
    ):
        if (out / name).exists():
            parts.append(f"<h2>{title}</h2><img src='{name}' alt='{name}'>")
    rows = positions_table(g, receiver_kind="mic", sender_kind="source")
    cols = [c for c in ("name", "kind", "x", "y", "z", "offset", "sx", "sy", "sz") if c in rows[0]]
    parts.append("<h2>Positions (metres)</h2>")
    parts.append(_table(cols, [[r.get(c, "") for c in cols] for r in rows]))
    parts.append(
        "<p>Files: <code>positions.csv</code>, <code>geometry.json</code>, "
        "<code>arrivals.csv</code>, "
        f"<code>{'toa' if res.mode == 'toa' else 'tdoa'}.csv</code>.</p></body></html>"
    )
    write_text(Path(path), "\n".join(parts) + "\n")
