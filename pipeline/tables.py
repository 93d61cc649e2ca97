"""Reading and writing the plain-text tables users edit: measurement matrices and positions.

Matrix CSV: rows = receivers, columns = senders, values in metres, an empty cell (or
``nan``) = missing. An optional header row and an optional first column of labels are
recognised when they are not numbers; :func:`write_matrix` writes them (microphone names
in the first column, sender names in the header). ``-`` as the path reads standard input.
Columns are separated by commas, or semicolons (then a decimal comma is allowed), tabs or
spaces: the separator is recognised.

``positions.csv``: ``name,kind,x,y,z`` and, where known, ``offset`` (TDOA, metres),
``emission_s`` (when each source emitted, seconds on the recording's clock) and the
1-σ uncertainties ``sx,sy,sz`` (metres).
"""

from __future__ import annotations

import csv
import io
import math
import sys
from pathlib import Path

import numpy as np

from soundgeom.errors import InputError
from soundgeom.solvers import Geometry

from .atomic import write_text
from .recording import POSITION_EXTRAS, json_text

__all__ = [
    "geometry_json",
    "markdown_table",
    "positions_table",
    "read_matrix",
    "write_matrix",
    "write_positions",
]


def _num(cell: str) -> float | None:
    c = cell.strip()
    if c == "" or c.lower() in ("nan", "na", "-"):
        return math.nan
    try:
        return float(c)
    except ValueError:
        return None


_SEPARATORS = "commas, semicolons, tabs or spaces"


def _split(text: str) -> list[list[str]]:
    """The non-empty rows of a matrix text, cells split at its column separator.

    The separator is the first of ``;``, tab and ``,`` found on every line (a semicolon
    first: with it a comma is a decimal comma, ``1,5;2,25``, read as ``1.5;2.25``), else
    runs of spaces, else a comma (one column).
    """
    lines = [ln for ln in text.splitlines() if ln.strip()]
    sep = next((d for d in (";", "\t", ",") if lines and all(d in ln for ln in lines)), None)
    if sep is None and any(len(ln.split()) > 1 for ln in lines):
        return [ln.split() for ln in lines]
    rows = csv.reader(io.StringIO("\n".join(lines)), delimiter=sep or ",")
    # a row of separators (",,,") is a node with no entries (a dead microphone): kept, so
    # that the nodes after it keep their numbers
    rows = [r for r in rows if len(r) > 1 or any(c.strip() for c in r)]
    if sep == ";":  # decimal commas
        dot = lambda c: c.replace(",", ".")  # noqa: E731
        rows = [[dot(c) if _num(c) is None and _num(dot(c)) is not None else c for c in r]
                for r in rows]  # fmt: skip
    return rows


def read_matrix(path: str | Path) -> tuple[np.ndarray, list[str] | None, list[str] | None]:
    """Read a measurement matrix CSV (``"-"``: from standard input).

    Empty cells are missing entries (NaN); a row of empty cells is a node without entries
    (kept, so the nodes keep their numbers); blank lines are skipped.

    Returns
    -------
    M : ndarray, shape (m, n)
        Values in metres (NaN where missing).
    row_names, col_names : list of str or None
        Labels from a first column / header row, when present.
    """
    if str(path) == "-":
        path = Path("<stdin>")
        text = sys.stdin.read().lstrip("\ufeff")
    else:
        path = Path(path)
        if path.is_dir():
            raise InputError(f"{path} is a folder: give the matrix CSV file")
        if not path.is_file():
            raise InputError(f"no such file: {path}")
        try:
            text = path.read_text(encoding="utf-8-sig")
        except UnicodeDecodeError as exc:
            raise InputError(f"{path} is not a text CSV file") from exc
    rows = _split(text)
    if not rows:
        raise InputError(f"{path} is empty")
    col_names = None
    head = [c for c in rows[0][1:] if c.strip()]
    if head and all(_num(c) is None for c in head):
        col_names = [c.strip() for c in rows[0]]
        rows = rows[1:]
    row_names = None
    if rows and all(_num(r[0]) is None for r in rows if r):
        row_names = [r[0].strip() for r in rows]
        rows = [r[1:] for r in rows]
        if col_names is not None and len(col_names) == len(rows[0]) + 1:
            col_names = col_names[1:]
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise InputError(f"{path}: rows have different numbers of columns {sorted(widths)}")
    vals = []
    for i, r in enumerate(rows):
        out = []
        for j, c in enumerate(r):
            v = _num(c)
            if v is None:
                hint = "" if len(r) > 1 else f" (columns are separated by {_SEPARATORS})"
                raise InputError(
                    f"{path}: row {i + 1}, column {j + 1}: {c!r} is not a number{hint}"
                )
            out.append(v)
        vals.append(out)
    M = np.array(vals, dtype=float)
    if M.size == 0:
        raise InputError(
            f"{path} holds no numbers, only labels (columns are separated by {_SEPARATORS})"
        )
    if col_names is not None and len(col_names) != M.shape[1]:
        col_names = None
    return M, row_names, col_names


def write_matrix(
    path: str | Path,
    M: np.ndarray,
    fmt: str = "%.12g",
    *,
    row_names: list[str] | None = None,
    col_names: list[str] | None = None,
    corner: str = "",
) -> None:
    """Write a matrix as CSV (empty cell for NaN), atomically.

    Parameters
    ----------
    path : path
    M : ndarray, shape (m, n)
    fmt : str
        printf-style format of each value.
    row_names : list of str, optional
        ``m`` labels written as the first column (receivers: microphone names).
    col_names : list of str, optional
        ``n`` labels written as a header row (senders: speaker or event names).
    corner : str
        The header's first cell when both kinds of label are written.

    Labels must not look like numbers (:func:`read_matrix` would read them as data).
    """
    M = np.asarray(M, dtype=float)
    if M.ndim != 2:
        raise InputError(f"a matrix must be 2-D, got shape {M.shape}")
    for what, names, k in (("row", row_names, M.shape[0]), ("column", col_names, M.shape[1])):
        if names is None:
            continue
        if len(names) != k:
            raise InputError(f"{len(names)} {what} names for {k} {what}s")
        bad = [n for n in names if _num(str(n)) is not None]
        if bad:
            raise InputError(f"{what} name {bad[0]!r} looks like a number")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if col_names is not None:
        w.writerow(([corner] if row_names is not None else []) + [str(c) for c in col_names])
    for i, row in enumerate(M):
        cells = ["" if not np.isfinite(v) else fmt % v for v in row]
        w.writerow(([str(row_names[i])] if row_names is not None else []) + cells)
    write_text(Path(path), buf.getvalue())


def positions_table(
    g: Geometry,
    *,
    receiver_kind: str = "mic",
    sender_kind: str = "speaker",
    emission_s: np.ndarray | None = None,
) -> list[dict[str, object]]:
    """Rows of ``positions.csv`` for a geometry (coordinates padded to x, y, z).

    ``emission_s`` (shape (n,), seconds on the recording's clock, NaN where unknown) fills
    the sources' ``emission_s`` column.
    """
    if g.dim > 3:
        raise InputError(f"cannot write {g.dim}-D positions as x,y,z")
    rnames = g.receiver_names or [f"mic{i + 1}" for i in range(g.m)]
    snames = g.sender_names or [
        f"{'spk' if sender_kind == 'speaker' else 'event'}{j + 1}" for j in range(g.n)
    ]

    if emission_s is not None:
        emission_s = np.asarray(emission_s, dtype=float).reshape(-1)
        if emission_s.shape != (g.n,):
            raise InputError(f"{emission_s.size} emission times for {g.n} senders")

    def std(cov: np.ndarray | None, k: int) -> list[float] | None:
        if cov is None:
            return None
        return [math.sqrt(max(float(cov[k, a, a]), 0.0)) for a in range(g.dim)]

    rows: list[dict[str, object]] = []
    for kind, names, pts, cov in (
        (receiver_kind, rnames, g.receivers, g.receiver_cov),
        (sender_kind, snames, g.senders, g.sender_cov),
    ):
        for k, name in enumerate(names):
            xyz = list(pts[k]) + [0.0] * (3 - g.dim)
            row: dict[str, object] = {"name": name, "kind": kind}
            row.update(dict(zip("xyz", xyz)))
            if g.offsets is not None:
                row["offset"] = float(g.offsets[k]) if kind == sender_kind else ""
            if emission_s is not None:
                row["emission_s"] = float(emission_s[k]) if kind == sender_kind else ""
            s = std(cov, k)
            if s is not None:
                s = s + [0.0] * (3 - g.dim)
                row.update({"sx": s[0], "sy": s[1], "sz": s[2]})
            rows.append(row)
    return rows


def write_positions(
    path: str | Path,
    g: Geometry,
    *,
    receiver_kind: str = "mic",
    sender_kind: str = "speaker",
    emission_s: np.ndarray | None = None,
) -> None:
    """Write ``positions.csv`` (name,kind,x,y,z[,offset][,emission_s][,sx,sy,sz]) atomically.

    Metres with 6 decimals, seconds with 9; a non-finite value (an undetermined node) is an
    empty cell. The file is accepted as a recording's ``reference.csv``.
    """
    rows = positions_table(
        g, receiver_kind=receiver_kind, sender_kind=sender_kind, emission_s=emission_s
    )
    fields = ["name", "kind", "x", "y", "z"]
    for extra in POSITION_EXTRAS:
        if any(extra in r for r in rows):
            fields.append(extra)

    def cell(k: str, v: object) -> object:
        if not isinstance(v, float):
            return v
        if not math.isfinite(v):
            return ""
        return f"{v:.9f}" if k == "emission_s" else f"{v:.6f}"

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", restval="")
    w.writeheader()
    for r in rows:
        w.writerow({k: cell(k, v) for k, v in r.items()})
    write_text(Path(path), buf.getvalue())


def geometry_json(g: Geometry, **extra: object) -> str:
    """The text of ``geometry.json``: :meth:`Geometry.to_dict` plus ``extra`` top-level keys.

    One matrix row per line (:func:`pipeline.recording.json_text`); still read by
    ``Geometry.from_dict(json.load(f))``, which ignores the extra keys (for example
    ``speed_of_sound``, ``speed_of_sound_source``, ``emission_s``).
    """
    d = g.to_dict()
    clash = [k for k in extra if k in d]
    if clash:
        raise InputError(f"geometry.json: {clash[0]!r} is a Geometry field")
    d.update(extra)
    return json_text(d) + "\n"


def markdown_table(headers: list[str] | tuple[str, ...], rows: list[list[object]]) -> str:
    """A Markdown table (the format of the experiments' printed results)."""
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)
