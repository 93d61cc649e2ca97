"""``view3d.html``: an interactive 3-D view of a result, one small self-contained page.

Drag to rotate, wheel to zoom, hover a marker for its name, position, 1-sigma and error;
grey lines join each estimate to its reference position. The page is plain SVG drawn by a
short script of our own (a few KB, no network, no dependency): measured against plotly's
``write_html`` with plotly.js embedded (see ``docs/report.md``), which is three orders of
magnitude larger for the same scene and would be one more optional dependency.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .atomic import write_text
from .plots import MIC_COLOR, REF_COLOR, SOURCE_COLOR
from .report import node_rows

if TYPE_CHECKING:
    from .process import Result

__all__ = ["view3d_html", "write_view3d"]

_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>soundgeom 3-D view: __TITLE__</title>
<style>
body { font-family: system-ui, sans-serif; margin: 0; color: #222; background: #fff; }
header { padding: 8px 14px; border-bottom: 1px solid #ddd; }
h1 { font-size: 1.1em; margin: 0 0 4px 0; } .hint { font-size: 0.85em; color: #666; }
#view { width: 100%; height: calc(100vh - 120px); min-height: 420px; display: block;
        cursor: grab; user-select: none; }
#tip { position: fixed; pointer-events: none; background: #fffbe6; border: 1px solid #bbb;
       padding: 3px 6px; font-size: 12px; display: none; white-space: pre; }
button { font-size: 0.85em; margin-right: 4px; }
.legend span { margin-right: 14px; font-size: 0.9em; }
#missing { font-size: 0.85em; color: #a33; padding: 0 14px; }
</style></head><body>
<header><h1>__TITLE__</h1>
<div class="legend"><span style="color:__MIC__">&#9650; microphones</span>
<span style="color:__SRC__">&#9679; __SRCLABEL__</span>
<span style="color:__REF__">&#9675; reference</span><span style="color:#888">— error</span>
<span style="color:#888">faint: flagged (hover for why)</span>
<button data-view="persp">reset</button><button data-view="top">top</button>
<button data-view="front">front</button><button data-view="side">side</button>
<span class="hint">drag to rotate, wheel to zoom, hover a marker; 1 m is the same length
on every axis</span></div></header>
<svg id="view" xmlns="http://www.w3.org/2000/svg"></svg>
<div id="missing">__MISSING__</div><div id="tip"></div>
<script id="scene-data" type="application/json">__DATA__</script>
<script>
(function () {
  "use strict";
  var D = JSON.parse(document.getElementById("scene-data").textContent);
  var svg = document.getElementById("view"), tip = document.getElementById("tip");
  var NS = "http://www.w3.org/2000/svg";
  var az = -0.7, el = 0.45, zoom = 1.0;
  var pts = [];
  D.nodes.forEach(function (n) { pts.push(n.p); if (n.ref) pts.push(n.ref); });
  function coord(k) { return pts.map(function (p) { return p[k]; }); }
  var lo = [0, 1, 2].map(function (k) { return Math.min.apply(null, coord(k)); });
  var hi = [0, 1, 2].map(function (k) { return Math.max.apply(null, coord(k)); });
  var mid = [0, 1, 2].map(function (k) { return (lo[k] + hi[k]) / 2; });
  // the bounding box's diagonal fits the view whatever the rotation
  var size = Math.sqrt([0, 1, 2].reduce(function (a, k) {
    return a + (hi[k] - lo[k]) * (hi[k] - lo[k]); }, 0)) || 1;
  function el_(tag, attrs, parent) {
    var e = document.createElementNS(NS, tag);
    for (var k in attrs) e.setAttribute(k, attrs[k]);
    (parent || svg).appendChild(e);
    return e;
  }
  function project(p, W, H) {
    var x = p[0] - mid[0], y = p[1] - mid[1], z = p[2] - mid[2];
    var ca = Math.cos(az), sa = Math.sin(az), ce = Math.cos(el), se = Math.sin(el);
    var xr = ca * x - sa * y, yr = sa * x + ca * y;      // rotate about z
    var up = ce * z + se * yr, depth = ce * yr - se * z; // tilt
    var s = zoom * 0.92 * Math.min(W, H) / size;
    return [W / 2 + s * xr, H / 2 - s * up, depth];
  }
  function draw() {
    var W = svg.clientWidth || 1000, H = svg.clientHeight || 700;
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    // the bounding box, equal scale on every axis
    var c = [lo, hi], edges = [];
    for (var i = 0; i < 8; i++) {
      var a = [c[i & 1][0], c[(i >> 1) & 1][1], c[(i >> 2) & 1][2]];
      for (var b = 0; b < 3; b++) if (!(i & (1 << b))) {
        var q = a.slice(); q[b] = c[1][b]; edges.push([a, q, b]);
      }
    }
    var g0 = el_("g", {id: "box"});
    edges.forEach(function (e) {
      var p = project(e[0], W, H), q = project(e[1], W, H);
      el_("line", {x1: p[0], y1: p[1], x2: q[0], y2: q[1], stroke: "#ccc", "stroke-width": 1}, g0);
    });
    ["x", "y", "z"].forEach(function (name, k) {
      var q = lo.slice(); q[k] = hi[k];
      var p = project(q, W, H);
      var t = el_("text", {x: p[0] + 4, y: p[1] - 4, fill: "#888", "font-size": 12}, g0);
      t.textContent = name + " " + hi[k].toFixed(2) + " m";
    });
    var items = [];
    D.nodes.forEach(function (n) {
      var p = project(n.p, W, H);
      if (n.ref) {
        var r = project(n.ref, W, H);
        items.push({d: (p[2] + r[2]) / 2 + 1e-6, f: function () {
          el_("line", {x1: p[0], y1: p[1], x2: r[0], y2: r[1], stroke: "#888",
                       "stroke-width": 1.2, "class": "error-line"});
          el_("circle", {cx: r[0], cy: r[1], r: n.kind === "mic" ? 7 : 5, fill: "none",
                         stroke: D.colors.ref, "stroke-width": 1, "class": "reference"});
        }});
      }
      items.push({d: p[2], f: function () {
        var g = el_("g", {"class": "node " + n.kind, "data-name": n.name});
        if (n.flag) g.setAttribute("opacity", 0.45);  // placed, but weakly determined
        var m;
        if (n.kind === "mic") {
          m = el_("path", {d: "M" + p[0] + "," + (p[1] - 8) + "l7,12h-14z", fill: D.colors.mic,
                           stroke: "#fff", "stroke-width": 0.8}, g);
        } else {
          m = el_("circle", {cx: p[0], cy: p[1], r: 5.5, fill: D.colors.src, stroke: "#fff",
                             "stroke-width": 0.8}, g);
        }
        var lab = el_("text", {x: p[0] + 8, y: p[1] - 6, "font-size": 11,
                               fill: n.kind === "mic" ? D.colors.mic : D.colors.src}, g);
        lab.textContent = n.name;
        var title = el_("title", {}, g);
        title.textContent = n.info;
        g.addEventListener("mousemove", function (ev) {
          tip.style.display = "block"; tip.textContent = n.info;
          tip.style.left = (ev.clientX + 12) + "px"; tip.style.top = (ev.clientY + 12) + "px";
        });
        g.addEventListener("mouseleave", function () { tip.style.display = "none"; });
      }});
    });
    items.sort(function (a, b) { return b.d - a.d; });  // far first
    items.forEach(function (it) { it.f(); });
  }
  var drag = null;
  svg.addEventListener("pointerdown", function (ev) {
    drag = [ev.clientX, ev.clientY, az, el]; svg.setPointerCapture(ev.pointerId);
  });
  svg.addEventListener("pointermove", function (ev) {
    if (!drag) return;
    az = drag[2] + (ev.clientX - drag[0]) * 0.01;
    el = Math.max(-1.57, Math.min(1.57, drag[3] + (ev.clientY - drag[1]) * 0.01));
    draw();
  });
  svg.addEventListener("pointerup", function () { drag = null; });
  svg.addEventListener("wheel", function (ev) {
    ev.preventDefault(); zoom *= ev.deltaY < 0 ? 1.1 : 1 / 1.1; draw();
  }, {passive: false});
  var views = {persp: [-0.7, 0.45], top: [0, 1.5707], front: [0, 0], side: [1.5708, 0]};
  Array.prototype.forEach.call(document.querySelectorAll("button[data-view]"), function (b) {
    b.addEventListener("click", function () {
      var v = views[b.getAttribute("data-view")]; az = v[0]; el = v[1]; zoom = 1; draw();
    });
  });
  window.addEventListener("resize", draw);
  draw();
})();
</script></body></html>
"""


def _info(r) -> str:
    pos = ", ".join(f"{1000 * v:.1f}" for v in r.position)
    lines = [r.name, f"position ({pos}) mm"]
    if math.isfinite(r.sigma):
        lines.append(f"1-sigma {1000 * r.sigma:.2f} mm")
    if math.isfinite(r.error):
        lines.append(f"error vs reference {1000 * r.error:.1f} mm")
    if math.isfinite(r.residual_rms):
        lines.append(f"residual RMS {1000 * r.residual_rms:.3f} mm ({r.inliers} inliers)")
    if r.flag:
        lines.append(r.flag)
    return "\n".join(lines)


def view3d_html(res: Result, *, title: str = "") -> str:
    """The page's text (HTML with the scene as JSON and the drawing script inline)."""
    nodes, missing = [], []
    for r in node_rows(res):
        if not r.determined:
            missing.append(f"{r.name} ({r.flag})")
            continue
        ref = None
        if r.reference is not None and np.isfinite(r.reference).all():
            ref = [round(float(v), 5) for v in r.reference]
        nodes.append({
            "name": r.name, "kind": r.kind, "p": [round(float(v), 5) for v in r.position],
            "ref": ref, "info": _info(r), "flag": r.flag,
        })  # fmt: skip
    data = {"nodes": nodes, "colors": {"mic": MIC_COLOR, "src": SOURCE_COLOR, "ref": REF_COLOR}}
    js = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    head = title or "soundgeom"
    t = html.escape(f"{head}: {res.mode.upper()}, {res.geometry.m} microphones, "
                    f"{res.geometry.n} sources")  # fmt: skip
    miss = "" if not missing else "not drawn (undetermined): " + html.escape("; ".join(missing))
    return (
        _PAGE.replace("__TITLE__", t)
        .replace("__MIC__", MIC_COLOR)
        .replace("__SRC__", SOURCE_COLOR)
        .replace("__REF__", REF_COLOR)
        .replace("__SRCLABEL__", "speakers" if res.mode == "toa" else "claps")
        .replace("__MISSING__", miss)
        .replace("__DATA__", js)
    )


def write_view3d(path: str | Path, res: Result, *, title: str = "") -> None:
    """Write ``view3d.html`` for a result (see :func:`view3d_html`)."""
    write_text(Path(path), view3d_html(res, title=title))
