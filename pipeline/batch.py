"""Many recording folders at once: each folder is a task on Dask distributed.

:func:`process_many` is the Python face of ``soundgeom batch``::

    OUT/
      index.csv            one row per recording (see INDEX_COLUMNS)
      NAME/                what ``soundgeom process`` writes, one folder per recording
        batch.json         this folder's index row; written last, marks the outputs complete

A folder argument that is not itself a recording (a folder with audio at its top level,
:func:`pipeline.recording.audio_files`) is searched for recordings below it; a recording's
own subfolders (``signals/``) are not searched. ``NAME`` is the recording's path relative
to the parent of the argument it was found under, separators replaced by ``__``
(``data/room1/take2`` -> ``data__room1__take2``); when two recordings would get the same
name, each gets the first 8 hex digits of the SHA-1 of its absolute path appended.

A folder that fails never stops the others: its row says ``failed`` and why. A folder
whose outputs are complete (``batch.json`` with status ok and every listed file present),
made with the same options and newer than every file of the recording, is ``skipped``
(its row repeats the earlier results); ``force=True`` processes it again.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import os
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from soundgeom.errors import InputError

from .atomic import write_text
from .engine import cluster, default_workers, map_tasks

__all__ = ["INDEX_COLUMNS", "MARKER", "find_recordings", "process_many"]

log = logging.getLogger("soundgeom")

#: Columns of ``OUT/index.csv``: the folder as given, its output folder (relative to OUT),
#: ok / skipped / failed, toa / tdoa, counts, inlier residual RMS (mm), RMSE against
#: ``reference.csv`` of the microphones and of all points (cm; empty without a reference),
#: processing wall time (s) and the one-line error of a failed folder.
INDEX_COLUMNS = (
    "folder", "output", "status", "mode", "microphones", "sources", "residual_mm",
    "rmse_mics_cm", "rmse_all_cm", "seconds", "error",
)  # fmt: skip
#: The file in each output folder that records its row (written after every other output).
MARKER = "batch.json"
#: What a task imports (:func:`pipeline.process.process` with its figures): the local
#: workers import these before their first task (:func:`pipeline.engine.cluster`). Not
#: ``pipeline.cli`` (small): ``python -m soundgeom.pipeline.cli`` runs it in each worker.
WARM = (
    "soundgeom.pipeline.batch", "soundgeom.pipeline.process",
    "soundgeom.solvers.toa", "soundgeom.solvers.tdoa", "soundgeom.solvers.refine",
    "soundgeom.pipeline.report", "soundgeom.pipeline.plots_refine",
    "soundgeom.pipeline.view3d", "matplotlib.figure", "matplotlib.backends.backend_agg",
)  # fmt: skip


# ------------------------------------------------------------------------ discovery
def _is_recording(folder: Path) -> bool:
    from .recording import audio_files

    return bool(audio_files(folder))


def _slug(parts: Sequence[str]) -> str:
    return "__".join(re.sub(r"[^A-Za-z0-9._-]+", "_", p) for p in parts) or "recording"


def find_recordings(
    folders: Sequence[str | Path], *, exclude: str | Path | None = None
) -> list[tuple[Path, str]]:
    """The recording folders given or found below the arguments, with their output names.

    Parameters
    ----------
    folders : sequence of paths
        Recording folders, or folders to search for recordings (hidden folders and
        ``exclude`` are not searched).
    exclude : path, optional
        A folder not to search (the batch's own output).

    Returns
    -------
    list of (Path, str)
        Each recording once, in argument order then sorted path order, with its name.

    Raises
    ------
    InputError
        An argument that does not exist, is not a folder, or holds no recording.
    """
    skip = Path(exclude).resolve() if exclude is not None else None
    found: list[tuple[Path, tuple[str, ...]]] = []
    seen: set[Path] = set()
    for arg in folders:
        root = Path(arg)
        if not root.exists():
            raise InputError(f"not found: {root}")
        if not root.is_dir():
            raise InputError(f"not a folder: {root} (give recording folders or folders of them)")
        base = root.resolve().name or "recording"
        hits: list[tuple[Path, tuple[str, ...]]] = []
        if _is_recording(root):
            hits.append((root, (base,)))
        else:
            for dirpath, dirnames, _ in os.walk(root):
                d = Path(dirpath)
                dirnames[:] = sorted(
                    n
                    for n in dirnames
                    if not n.startswith(".") and (skip is None or (d / n).resolve() != skip)
                )
                if d != root and _is_recording(d):
                    hits.append((d, (base, *d.relative_to(root).parts)))
                    dirnames[:] = []  # a recording's subfolders (signals/) are not recordings
        if not hits:
            raise InputError(f"no recording folders (audio files) in {root}")
        for folder, parts in hits:
            key = folder.resolve()
            if key not in seen:
                seen.add(key)
                found.append((folder, parts))
    names = [_slug(parts) for _, parts in found]
    out = []
    for (folder, _), name in zip(found, names, strict=True):
        if names.count(name) > 1:
            name += "-" + hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:8]
        out.append((folder, name))
    return out


# ----------------------------------------------------------------------- up to date
def _newest_input(folder: Path) -> float:
    newest = folder.stat().st_mtime
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = [n for n in dirnames if not n.startswith(".")]
        for n in filenames:
            if not n.startswith("."):
                newest = max(newest, (Path(dirpath) / n).stat().st_mtime)
    return newest


def _up_to_date(folder: Path, dest: Path, options: dict[str, Any]) -> dict[str, Any] | None:
    """The stored row when ``dest`` holds complete outputs newer than ``folder``, else None."""
    marker = dest / MARKER
    try:
        info = json.loads(marker.read_text())
        row, outputs = info["row"], info["outputs"]
        ok = (
            row["status"] == "ok"
            and info.get("options") == options
            and all((dest / f).is_file() for f in outputs)
            and marker.stat().st_mtime >= _newest_input(folder)
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return row if ok else None


# -------------------------------------------------------------------------- one task
def _row(folder: str, name: str, **values: Any) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(INDEX_COLUMNS, "")
    row.update(folder=folder, output=name, **values)
    return row


def _scaled(v: float | None, k: float) -> float | None:
    return None if v is None else k * v


def _num(v: Any, digits: int) -> Any:
    return "" if v is None or v != v else round(float(v), digits)


def process_one(
    folder: str, out: str, name: str, options: dict[str, Any], client_pid: int
) -> dict[str, Any]:
    """Process one recording into ``out/name`` and return its index row (never raises).

    Runs on a worker. ``options`` are keyword arguments of :func:`pipeline.process.process`;
    ``client_pid`` is the submitting process: in another process the progress bars and
    warnings of the single run are silenced (they are in the outputs and the index).
    """
    from . import progress
    from .cli import exit_code

    if os.getpid() != client_pid:
        progress.QUIET = True
        log.setLevel(logging.ERROR)
    dest = Path(out) / name
    t0 = time.perf_counter()
    try:
        from .process import process

        res = process(folder, dest, **options)
        s = res.summary
        row = _row(
            folder,
            name,
            status="ok",
            mode=res.mode,
            microphones=s.microphones,
            sources=s.sources,
            residual_mm=_num(_scaled(s.residual_rms_m, 1000), 4),
            rmse_mics_cm=_num(_scaled(s.rmse_mics_m, 100), 4),
            rmse_all_cm=_num(_scaled(s.rmse_all_m, 100), 4),
        )
    except Exception as exc:
        row = _row(folder, name, status="failed", error=exit_code(exc)[1])
    row["seconds"] = round(time.perf_counter() - t0, 3)
    if row["status"] == "ok":
        outputs = sorted(
            str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file() and p.name != MARKER
        )
        info = {"row": row, "options": options, "outputs": outputs}
        write_text(dest / MARKER, json.dumps(info, indent=2) + "\n")
    elif (dest / MARKER).exists():  # earlier outputs no longer stand for this recording
        info = {"row": row, "options": options, "outputs": []}
        write_text(dest / MARKER, json.dumps(info, indent=2) + "\n")
    return row


# ------------------------------------------------------------------------ the batch
def write_index(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write the rows to ``path`` (CSV with a header of INDEX_COLUMNS), atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(INDEX_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in INDEX_COLUMNS})
    write_text(path, buf.getvalue())


def process_many(
    folders: Sequence[str | Path],
    out: str | Path,
    *,
    client: Any = None,
    workers: int | None = None,
    force: bool = False,
    plots: bool = True,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Process many recording folders, each as a task on Dask distributed.

    Parameters
    ----------
    folders : sequence of paths
        Recording folders, or folders searched for recordings (:func:`find_recordings`).
    out : path
        Output folder: ``OUT/NAME/`` per recording and ``OUT/index.csv``.
    client : distributed.Client, optional
        Run on this client's cluster; default: a new ``LocalCluster`` of ``workers``
        processes with one thread each, started only when a folder needs processing.
    workers : int, optional
        Worker processes of that ``LocalCluster`` (default: one per core, at most one per
        folder). Not together with ``client``.
    force : bool
        Process folders whose outputs are already complete and up to date.
    plots : bool
        Write each recording's figures and ``report.html``.
    seed : int
        Randomness of each run's robust estimator (:func:`pipeline.process.process`).

    Returns
    -------
    list of dict
        The index rows (INDEX_COLUMNS), in the order of :func:`find_recordings`; status
        ``ok``, ``skipped`` (up to date) or ``failed`` (with ``error``).

    Raises
    ------
    InputError
        A folder argument that does not exist or holds no recording, an output that is
        not a folder, ``client`` together with ``workers``, or ``workers`` < 1.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"the output {out} exists and is not a folder")
    if client is not None and workers is not None:
        raise InputError("give either a client or a number of workers, not both")
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise InputError(f"the number of workers must be >= 1, got {workers}")
    recordings = find_recordings(folders, exclude=out)
    options: dict[str, Any] = {"plots": bool(plots)}
    if seed:  # the default seed keeps the options of earlier batches (still up to date)
        options["seed"] = int(seed)
    rows: list[dict[str, Any] | None] = []
    todo: list[int] = []
    for k, (folder, name) in enumerate(recordings):
        stored = None if force else _up_to_date(folder, out / name, options)
        if stored is not None:
            rows.append({**stored, "folder": str(folder), "output": name, "status": "skipped"})
        else:
            rows.append(None)
            todo.append(k)
    if todo:
        out.mkdir(parents=True, exist_ok=True)
        args = (
            [str(recordings[k][0]) for k in todo],
            [str(out)] * len(todo),
            [recordings[k][1] for k in todo],
            [options] * len(todo),
            [os.getpid()] * len(todo),
        )
        if client is None:
            n = workers if workers is not None else default_workers(len(todo))
            with cluster(workers=n, warm=WARM) as c:
                done = map_tasks(process_one, *args, client=c, desc="batch", errors="return")
        else:
            done = map_tasks(process_one, *args, client=client, desc="batch", errors="return")
        for k, r in zip(todo, done, strict=True):
            if isinstance(r, BaseException):  # the task itself failed (a worker died)
                from .cli import exit_code

                folder, name = recordings[k]
                r = _row(str(folder), name, status="failed", error=exit_code(r)[1])
            rows[k] = r
    final = [r for r in rows if r is not None]
    write_index(out / "index.csv", final)
    return final
