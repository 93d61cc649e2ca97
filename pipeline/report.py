"""``report.html``: one self-contained page per processed recording, fit to be mailed.

Per-node tables in millimetres (position to 0.1 mm, 1-sigma, error against the reference,
residual RMS and inliers per node), the worst nodes and entries, the solver's steps in plain
words, what is undetermined, provenance (versions, the command, where the speed of sound
came from), and the figures embedded as base64 images; the other output files are linked.
"""

from __future__ import annotations

import base64
import html
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .atomic import write_text

if TYPE_CHECKING:
    from .process import Result
    from .recording import Recording

__all__ = ["NodeRow", "node_rows", "plain_words", "write_report"]

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222;
       padding: 0 1em; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
table { border-collapse: collapse; font-size: 0.88em; margin: 0.4em 0; }
td, th { border: 1px solid #ccc; padding: 2px 7px; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
#mic-table td:last-child, #source-table td:last-child { text-align: left; color: #a33; }
tr.undetermined td { background: #fdecea; }
img { max-width: 100%; border: 1px solid #eee; margin: 0.5em 0; }
code { background: #f6f6f6; padding: 0 3px; }
.warn { color: #8a4b00; } .mic { color: #d62728; } .src { color: #1f77b4; }
"""

#: Optimiser stopping messages (scipy.optimize.least_squares and ours) in plain words.
PLAIN = (
    (r"`?gtol`? termination condition is satisfied", "converged: the gradient is negligible"),
    (r"Both `?ftol`? and `?xtol`? termination conditions are satisfied",
     "converged: neither the cost nor the positions change any more"),
    (r"`?ftol`? termination condition is satisfied", "converged: the cost no longer decreases"),
    (r"`?xtol`? termination condition is satisfied", "converged: the positions no longer change"),
    (r"The maximum number of function evaluations is exceeded",
     "stopped at the iteration limit (not converged)"),
    (r"maximum number of iterations", "stopped at the iteration limit (not converged)"),
)  # fmt: skip


def plain_words(text: str) -> str:
    """Replace optimiser stopping messages in ``text`` by plain words.

    >>> plain_words("bundle_adjust: `gtol` termination condition is satisfied.")
    'bundle_adjust: converged: the gradient is negligible'
    """
    for pat, words in PLAIN:
        text = re.sub(pat + r"\.?", words, text, flags=re.IGNORECASE)
    return text


@dataclass(frozen=True)
class NodeRow:
    """One microphone or source of a result, lengths in metres (NaN where unknown)."""

    name: str
    kind: str  # "mic" or "source"
    position: np.ndarray  # (3,)
    sigma: float  # sqrt(trace(cov)), NaN without a covariance
    sigma_xyz: np.ndarray  # (3,) per-axis 1-sigma
    error: float  # distance to the reference after alignment
    residual_rms: float  # RMS of the node's inlier residuals
    inliers: int
    observed: int
    flag: str  # "" or the reason the node is (partly) undetermined
    reference: np.ndarray | None  # (3,) or None
    offset_s: float = math.nan  # TDOA: emission time on the recording clock, seconds

    @property
    def determined(self) -> bool:
        return bool(np.isfinite(self.position).all())


def node_rows(res: Result) -> list[NodeRow]:
    """Per-node statistics of a result: microphones first, then sources."""
    g = res.geometry
    c = res.summary.speed_of_sound_m_s
    obs = np.isfinite(res.matrix)
    inl = (g.inliers if g.inliers is not None else obs) & obs
    r = g.residuals if g.residuals is not None else np.full(res.matrix.shape, np.nan)
    r_in = np.where(inl & np.isfinite(r), r, np.nan)
    rows = []
    for side in ("mic", "source"):
        mic = side == "mic"
        P = g.receivers if mic else g.senders
        cov = g.receiver_cov if mic else g.sender_cov
        names = (g.receiver_names if mic else g.sender_names) or [
            f"{side}{i + 1}" for i in range(len(P))
        ]
        flags = (g.receiver_flags if mic else g.sender_flags) or [""] * len(P)
        ref = res.reference_receivers if mic else res.reference_senders
        axis = 1 if mic else 0
        cnt_in, cnt_obs = inl.sum(axis=axis), obs.sum(axis=axis)
        with np.errstate(invalid="ignore"), warnings_off():
            rms = np.sqrt(np.nanmean(r_in**2, axis=axis))
        for i in range(len(P)):
            pos = np.pad(P[i], (0, max(0, 3 - len(P[i]))))[:3]
            if cov is not None and np.isfinite(cov[i]).all():
                d = np.sqrt(np.maximum(np.diag(cov[i]), 0.0))
                sxyz = np.pad(d, (0, max(0, 3 - len(d))))[:3]
                sig = float(np.sqrt(np.trace(cov[i])))
            else:
                sxyz, sig = np.full(3, np.nan), math.nan
            rp = None if ref is None else np.asarray(ref[i], dtype=float)
            err = (
                float(np.linalg.norm(pos - rp))
                if rp is not None and np.isfinite(rp).all() and np.isfinite(pos).all()
                else math.nan
            )
            flag = flags[i] or ("" if np.isfinite(pos).all() else "undetermined (no position)")
            off = math.nan
            if not mic and g.offsets is not None and np.isfinite(g.offsets[i]):
                off = float(g.offsets[i]) / c
            rows.append(
                NodeRow(
                    names[i],
                    side,
                    pos,
                    sig,
                    sxyz,
                    err,
                    float(rms[i]),
                    int(cnt_in[i]),
                    int(cnt_obs[i]),
                    flag,
                    rp,
                    off,
                )
            )
    return rows


class warnings_off:
    """Silence numpy's 'mean of empty slice' for nodes without inliers."""

    def __enter__(self) -> None:
        import warnings

        self._c = warnings.catch_warnings()
        self._c.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc: object) -> None:
        self._c.__exit__(*exc)


# ------------------------------------------------------------------------ formatting
def _mm(x: float, digits: int = 1) -> str:
    return "" if not np.isfinite(x) else f"{1000 * x:.{digits}f}"


def _esc(v: object) -> str:
    return html.escape(str(v))


def _table(headers: list[str], rows: list[list[str]], row_class: list[str] | None = None,
           table_id: str = "") -> str:  # fmt: skip
    head = "".join(f"<th>{_esc(h)}</th>" for h in headers)
    body = []
    for k, r in enumerate(rows):
        cls = f" class='{row_class[k]}'" if row_class and row_class[k] else ""
        body.append(f"<tr{cls}>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>")
    tid = f" id='{table_id}'" if table_id else ""
    return f"<table{tid}><tr>{head}</tr>{''.join(body)}</table>"


def _node_table(rows: list[NodeRow], kind: str, tdoa: bool, has_ref: bool) -> str:
    heads = ["name", "x (mm)", "y (mm)", "z (mm)", "1-σ (mm)", "σx", "σy", "σz"]
    if has_ref:
        heads.append("error vs reference (mm)")
    heads += ["residual RMS (mm)", "inliers / observed"]
    if tdoa and kind == "source":
        heads.append("emission (s)")
    heads.append("note")
    out, cls = [], []
    for r in rows:
        cells = [f"<span class='{'mic' if kind == 'mic' else 'src'}'>{_esc(r.name)}</span>"]
        cells += [_mm(v) for v in r.position]
        cells += [_mm(r.sigma, 2)] + [_mm(v, 2) for v in r.sigma_xyz]
        if has_ref:
            cells.append(_mm(r.error))
        cells += [_mm(r.residual_rms, 3), f"{r.inliers} / {r.observed}"]
        if tdoa and kind == "source":
            cells.append("" if not np.isfinite(r.offset_s) else f"{r.offset_s:.6f}")
        cells.append(_esc(r.flag))
        out.append(cells)
        cls.append("undetermined" if r.flag or not r.determined else "")
    return _table(heads, out, cls, table_id=f"{kind}-table")


def _worst(rows: list[NodeRow], res: Result, k: int = 5) -> str:
    parts = []
    errs = [r for r in rows if np.isfinite(r.error)]
    if errs:
        top = sorted(errs, key=lambda r: -r.error)[:k]
        parts.append(
            "<p>Largest errors against the reference: "
            + ", ".join(f"<b>{_esc(r.name)}</b> {_mm(r.error)} mm" for r in top)
            + ".</p>"
        )
    res_rows = [r for r in rows if np.isfinite(r.residual_rms)]
    if res_rows:
        top = sorted(res_rows, key=lambda r: -r.residual_rms)[:k]
        parts.append(
            "<p>Largest residual RMS per node: "
            + ", ".join(f"<b>{_esc(r.name)}</b> {_mm(r.residual_rms, 3)} mm" for r in top)
            + ".</p>"
        )
    g = res.geometry
    if g.residuals is not None:
        R = np.where(np.isfinite(g.residuals), np.abs(g.residuals), -1.0)
        order = np.argsort(R, axis=None)[::-1][:k]
        rn = g.receiver_names or [f"mic{i + 1}" for i in range(g.m)]
        sn = g.sender_names or [f"source{j + 1}" for j in range(g.n)]
        inl = g.inliers
        ent = []
        for flat in order:
            i, j = np.unravel_index(flat, R.shape)
            if R[i, j] < 0:
                break
            tag = "" if inl is None or inl[i, j] else " (outlier, not used)"
            ent.append([_esc(rn[i]), _esc(sn[j]), _mm(float(g.residuals[i, j]), 3) + tag])
        if ent:
            parts.append("<p>Largest residual entries:</p>")
            parts.append(_table(["microphone", "source", "residual (mm)"], ent,
                                table_id="worst-entries"))  # fmt: skip
    return "".join(parts)


def _img(out: Path, name: str, title: str) -> str:
    p = out / name
    if not p.exists():
        return ""
    data = base64.b64encode(p.read_bytes()).decode("ascii")
    return (
        f"<h2>{_esc(title)}</h2><img id='img-{name.split('.')[0]}' alt='{name}' "
        f"src='data:image/png;base64,{data}'>"
    )


def _provenance(res: Result, rec: Recording) -> str:
    meta = res.geometry.metadata
    versions = meta.get("versions", {})
    rows = [
        ["command", f"<code>{_esc(res.command or '')}</code>"],
        ["recording", f"<code>{_esc(rec.path)}</code>"],
        ["speed of sound",
         f"{res.summary.speed_of_sound_m_s:.2f} m/s — {_esc(res.summary.speed_of_sound_source)}"],
        ["detector", _esc(res.detector.get("method", ""))],
    ] + [[_esc(k), _esc(v)] for k, v in versions.items()]  # fmt: skip
    return _table(["", ""], rows, table_id="provenance")


def write_report(path: Path, res: Result, rec: Recording) -> None:
    """Write ``report.html`` (self-contained: the figures beside it are embedded).

    Parameters
    ----------
    path : Path
        The page to write; the figures (``geometry.png`` ...) are read from its folder.
    res : Result
    rec : Recording
    """
    g = res.geometry
    out = Path(path).parent
    s = res.summary
    rows = node_rows(res)
    mics = [r for r in rows if r.kind == "mic"]
    srcs = [r for r in rows if r.kind == "source"]
    tdoa = res.mode == "tdoa"
    has_ref = res.reference_receivers is not None
    src_word = "speakers" if res.mode == "toa" else "claps / events"
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>soundgeom: {_esc(rec.path.name)}</title><style>{CSS}</style></head><body>",
        f"<h1>soundgeom report: <code>{_esc(rec.path.name)}</code></h1>",
        f"<p id='overview'>{res.mode.upper()} mode, {g.m} microphones, {g.n} {src_word}, "
        f"{rec.n_channels} channels at {rec.fs} Hz, {rec.duration:.1f} s.</p>",
        "<h2>Summary</h2>",
        _table(
            ["quantity", "value"], [[_esc(k), _esc(v)] for k, v in s.rows()], table_id="summary"
        ),
        *(f"<p class='warn'><b>Warning:</b> {_esc(w)}</p>" for w in s.warnings),
    ]
    und = [r for r in rows if r.flag or not r.determined]
    parts.append("<h2>Undetermined nodes</h2><div id='undetermined'>")
    if und:
        parts.append(
            "<ul>"
            + "".join(f"<li><b>{_esc(r.name)}</b>: {_esc(r.flag)}</li>" for r in und)
            + "</ul><p>A node without a position has too few usable observations; "
            "“range undetermined” means the direction is known but not the distance.</p>"
        )
    else:
        parts.append("<p>none: every node is determined by its observations.</p>")
    parts.append("</div>")
    parts.append("<h2>How it was solved</h2><ol id='steps'>")
    parts += [f"<li>{_esc(plain_words(c))}</li>" for c in res.chain]
    parts.append("</ol>")
    unc = "" if any(np.isfinite(r.sigma) for r in rows) else (
        " <span class='warn'>No position uncertainty is available for this run "
        "(the solver returned no covariance).</span>"
    )  # fmt: skip
    parts.append(
        "<h2>Microphones</h2><p>Positions in millimetres in the "
        + ("frame of <code>reference.csv</code>" if has_ref else "solver's own frame")
        + "; 1-σ is √trace of the position covariance."
        + unc
        + "</p>"
    )
    parts.append(_node_table(mics, "mic", tdoa, has_ref))
    parts.append(f"<h2>Sources ({_esc(src_word)})</h2>")
    parts.append(_node_table(srcs, "source", tdoa, has_ref and res.reference_senders is not None))
    parts.append("<h2>Worst entries</h2><div id='worst'>" + _worst(rows, res) + "</div>")
    if (out / "view3d.html").exists():
        parts.append(
            "<h2>Interactive 3-D view</h2><p><a id='view3d-link' href='view3d.html'>"
            "view3d.html</a>: drag to rotate, hover a marker for its name, grey lines to the "
            "reference.</p>"
        )
    for name, title in (
        ("geometry.png", "Geometry (hollow markers: reference, grey lines: errors)"),
        ("residuals.png", "Residuals"),
        ("uncertainty.png", "Uncertainty (top view, ellipses magnified)"),
        ("path.png", "Source path (ambient sound: frames coloured by time)"),
        ("tracks.png", "Delay tracks per microphone pair"),
        ("timeline.png", "Detections per channel"),
    ):
        parts.append(_img(out, name, title))
    files = [
        n
        for n in (
            "positions.csv",
            "geometry.json",
            "arrivals.csv",
            f"{res.mode}.csv",
            "confidence.csv",
            "view3d.html",
            "geometry.png",
            "residuals.png",
            "uncertainty.png",
            "timeline.png",
            "path.png",
            "tracks.png",
        )
        if (out / n).exists() or n in ("positions.csv", "geometry.json")
    ]
    parts.append(
        "<h2>Files</h2><p id='files'>"
        + " · ".join(f"<a href='{n}'>{n}</a>" for n in files)
        + "</p><h2>Provenance</h2>"
        + _provenance(res, rec)
        + "</body></html>"
    )
    write_text(Path(path), "\n".join(p for p in parts if p) + "\n")
