"""Safe output: every run writes all of its files or none, and never touches files it did not write.

- :func:`write_text` writes one file atomically (a temporary sibling renamed into place).
- :func:`staged_dir` stages a whole run *inside* the output folder (so it works at the root
  of a mount point: a rename never crosses file systems), holds a lock so that two runs
  cannot write into one folder at once, and on success moves the staged files into place
  with SIGINT and SIGTERM held back, so an interrupt cannot leave half a run. It keeps a
  manifest (``.soundgeom-manifest.json``) of the files it wrote: files of the previous run
  that this run did not write again are removed, and nothing else is — a file soundgeom did
  not write is never deleted or overwritten (the run is refused instead).
- Files get the permissions the umask allows (``0666 & ~umask``), like any other program's.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from soundgeom.errors import InputError

__all__ = [
    "MANIFEST",
    "OutputError",
    "foreign_files",
    "output_path",
    "staged_dir",
    "write_text",
    "written_files",
]

#: The list of files the last soundgeom run wrote into a folder (relative paths).
MANIFEST = ".soundgeom-manifest.json"
_STAGE_PREFIX = ".soundgeom-stage-"


class OutputError(InputError):
    """The output folder cannot be used: not a folder, busy, or holds files not ours."""


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived while a run was writing (cleaned up like an interrupt)."""


def output_path(text: str) -> Path:
    """An ``--out`` argument: refuse an empty path (an unset variable), which means "here"."""
    if not str(text).strip():
        raise OutputError("the output path is empty (an unset variable?): give a folder")
    return Path(text)


def _umask() -> int:
    with _UMASK_LOCK:
        old = os.umask(0)
        os.umask(old)
    return old


_UMASK_LOCK = threading.Lock()


def _chmod_default(path: Path, mode: int = 0o666) -> None:
    """Give a file made with mode 0600 the permissions the umask allows."""
    os.chmod(path, mode & ~_umask())


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a reader sees the old or the new file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The name is chosen first and the file created inside the ``try``: an interrupt that
    # lands just after the file appears still removes it (``mkstemp`` before the ``try``
    # would leave it behind).
    tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        _chmod_default(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        if not (isinstance(exc, FileExistsError) and exc.filename == str(tmp)):
            with contextlib.suppress(FileNotFoundError):  # not when the name was taken
                os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(path)  # a full disk fails in write(): name the file
        raise


def foreign_files(folder: Path, names: list[str]) -> list[str]:
    """Those of ``names`` (relative paths) that exist in ``folder`` but soundgeom did not write."""
    previous = written_files(folder)
    return [n for n in names if (Path(folder) / n).exists() and n not in previous]


def written_files(folder: Path) -> set[str]:
    """Relative paths of the files the last soundgeom run wrote into ``folder`` (its manifest)."""
    try:
        data = json.loads((Path(folder) / MANIFEST).read_text(encoding="utf-8"))
        return {str(p) for p in data.get("files", [])}
    except (OSError, ValueError, AttributeError):
        return set()


@contextlib.contextmanager
def _lock(folder: Path) -> Iterator[None]:
    import fcntl

    fd = os.open(folder, os.O_RDONLY)  # the folder itself is the lock: no file left behind
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise OutputError(
                    f"another soundgeom run is writing to {folder}: "
                    "wait for it or use another --out"
                ) from None
            raise
        yield
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """In the main thread, turn SIGTERM into :class:`Terminated` so ``finally`` clean-up runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back (delivered afterwards) while the run's files move into place."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@contextlib.contextmanager
def staged_dir(out: Path, *, owned: tuple[str, ...] = ()) -> Iterator[Path]:
    """Yield a staging folder inside ``out``; on success its files move into ``out``.

    Nothing changes in ``out`` when the body raises or is interrupted: a run either writes
    all its outputs or none (a folder this call created is removed again). Files the
    previous run wrote (its manifest) and this one does not are removed, so no stale result
    stays beside the new ones; every other file in ``out`` is kept.

    Parameters
    ----------
    out : Path
        The output folder (created when missing).
    owned : tuple of str
        Names this run may write. A file of such a name that soundgeom did not write (no
        manifest lists it) makes the run refuse with :class:`OutputError` before any work,
        instead of overwriting someone's file.

    Raises
    ------
    OutputError
        ``out`` is a file, is being written by another run, or holds a file of an output
        name that soundgeom did not write.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"output folder {out} exists and is not a folder")
    created = not out.exists()
    # Every folder is made inside the ``try`` that removes it, its name chosen first: an
    # interrupt that lands just after a folder appears still removes it again.
    try:
        out.mkdir(parents=True, exist_ok=True)
        with _lock(out), _terminate_as_interrupt():
            previous = written_files(out)
            _refuse_foreign(out, owned, previous)  # before any work
            tmp = out / f"{_STAGE_PREFIX}{secrets.token_hex(8)}"
            try:
                # under the lock no other run stages here: a folder of this name can only
                # be one left by a killed run, and removing it in ``finally`` is right
                tmp.mkdir(mode=0o700)
                yield tmp
                new = _files(tmp)
                _refuse_foreign(out, new, previous)
                with _signals_held():
                    for rel in sorted(previous - set(new)):
                        with contextlib.suppress(FileNotFoundError, IsADirectoryError):
                            (out / rel).unlink()
                    for rel in new:
                        src, dest = tmp / rel, out / rel
                        dest.parent.mkdir(parents=True, exist_ok=True)
                        if src.stat().st_mode & 0o777 == 0o600:
                            _chmod_default(src)
                        os.replace(src, dest)
                    _remove_empty_dirs(out, previous - set(new))
                    write_text(out / MANIFEST, json.dumps({"files": new}, indent=1) + "\n")
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()  # only when empty: nothing of a failed first run stays
        raise


def _refuse_foreign(out: Path, names, previous: set[str]) -> None:
    """Refuse to replace a file of ``names`` in ``out`` that no soundgeom run wrote."""
    foreign = [n for n in names if (out / n).is_file() and n not in previous]
    if foreign:
        raise OutputError(
            f"{out / foreign[0]} exists and was not written by soundgeom: "
            "remove it or choose another --out"
        )


def _remove_empty_dirs(out: Path, removed: set[str]) -> None:
    dirs = {Path(rel).parent for rel in removed} - {Path(".")}
    for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
        with contextlib.suppress(OSError):
            (out / d).rmdir()
