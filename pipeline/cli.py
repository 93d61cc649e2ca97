"""The ``soundgeom`` command line.

Every command lives in its own module under :mod:`pipeline.commands` and exposes
``register(subparsers)``; ``COMMANDS`` maps each name to its module and one-line help.
A command's module (and what it imports: numpy, scipy, matplotlib, ...) is imported only
when that command runs, so ``soundgeom --help`` and ``--version`` start fast. Errors are
reported as one line on stderr, never a traceback (``-v`` shows it); the exit code follows
the error's type (:func:`exit_code`): 2 bad input, 1 cannot solve or internal error.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import re
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from soundgeom.errors import InputError, MissingDependencyError, SolveError

from . import __version__
from .atomic import _STAGE_PREFIX, Terminated

#: command name -> (module defining ``register(subparsers)``, help of ``soundgeom --help``);
#: each module registers its command with the same help (tests/test_cli_startup.py).
COMMANDS = {
    "process": (
        "soundgeom.pipeline.commands.process",
        "process a recording folder end to end (the bundled demo without FOLDER)",
    ),
    "batch": (
        "soundgeom.pipeline.commands.batch",
        "process many recording folders on a Dask cluster, with an index of the results",
    ),
    "detect": (
        "soundgeom.pipeline.commands.detect",
        "detect arrival times in a recording folder and write the matrices",
    ),
    "solve": (
        "soundgeom.pipeline.commands.solve",
        "solve a TOA or TDOA matrix (CSV, metres) for positions",
    ),
    "reproduce": (
        "soundgeom.pipeline.commands.reproduce",
        "reproduce a paper experiment (tables and figures)",
    ),
    "synth": (
        "soundgeom.pipeline.commands.synth",
        "write a synthetic recording folder (room simulation, known geometry)",
    ),
}

__all__ = ["COMMANDS", "build_parser", "exit_code", "main"]

log = logging.getLogger("soundgeom")


class _LazyCommands(argparse._SubParsersAction):
    """Sub-commands registered as placeholders (name and help) and built on first use.

    ``soundgeom --help`` lists every command from the placeholders; when a command is
    chosen its module is imported and its ``register`` replaces the placeholder.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._modules: dict[str, str] = {}

    def add_lazy(self, name: str, module: str, help: str) -> None:
        self.add_parser(name, help=help)
        self._modules[name] = module

    def load(self, name: str) -> argparse.ArgumentParser:
        """The full parser of command ``name`` (importing its module on first use)."""
        module = self._modules.pop(name, None)
        if module is not None:
            pos = next(i for i, a in enumerate(self._choices_actions) if a.dest == name)
            del self._choices_actions[pos]
            del self._name_parser_map[name]
            importlib.import_module(module).register(self)
            if name not in self._name_parser_map:
                raise RuntimeError(f"{module}.register did not add the command {name!r}")
            mine = next(i for i, a in enumerate(self._choices_actions) if a.dest == name)
            self._choices_actions.insert(pos, self._choices_actions.pop(mine))
            _common_options(self._name_parser_map[name])
        return self._name_parser_map[name]

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        if values and values[0] in self._modules:
            self.load(values[0])
        super().__call__(parser, namespace, values, option_string)


def build_parser(*, load: bool = False) -> argparse.ArgumentParser:
    """The ``soundgeom`` parser; ``load=True`` builds every command now (not on first use)."""
    parser = argparse.ArgumentParser(
        prog="soundgeom",
        description="Microphone and sound-source geometry from multichannel recordings.",
    )
    parser.add_argument("--version", action="version", version=f"soundgeom {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more detail")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", action=_LazyCommands)
    for name, (module, help_) in COMMANDS.items():
        sub.add_lazy(name, module, help_)
    if load:
        for name in COMMANDS:
            sub.load(name)
    return parser


def _common_options(p: argparse.ArgumentParser) -> None:
    """Let ``-v`` and ``-q`` also follow the command (``soundgeom process -q``), and its
    sub-commands (``soundgeom solve toa -q``)."""
    p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                   help="more detail (-vv: debug)")  # fmt: skip
    p.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                   help="no progress bars")  # fmt: skip
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _common_options(child)


def exit_code(exc: BaseException) -> tuple[int, str]:
    """Exit code and one-line message for an error that ended a command.

    By type only: :class:`~soundgeom.errors.InputError`,
    :class:`~soundgeom.errors.MissingDependencyError` and :class:`OSError` (a file that
    cannot be read or written: a plain sentence naming the path, :func:`os_error_message`)
    are bad input, 2; :class:`~soundgeom.errors.SolveError` (including
    :class:`~soundgeom.errors.DegenerateError`) is "cannot solve: ...", 1; anything else,
    e.g. a plain ``ValueError`` from inside numpy, is a bug of soundgeom:
    "internal error: ...", 1.
    """
    if isinstance(exc, SolveError):
        code, msg = 1, f"cannot solve: {exc}"
    elif isinstance(exc, (InputError, MissingDependencyError)):
        code, msg = 2, str(exc)
    elif isinstance(exc, OSError):
        code, msg = 2, os_error_message(exc)
    else:
        code, msg = 1, f"internal error: {type(exc).__name__}: {exc} (run with -v for details)"
    return code, " ".join(str(msg).split())  # always one line


def _shown_path(name: object) -> str:
    """A path as the user gave it: without the staging folder a run writes into first."""
    text = os.fsdecode(name) if isinstance(name, (str, bytes, os.PathLike)) else str(name)
    return re.sub(rf"/?{re.escape(_STAGE_PREFIX)}[^/]*", "", text) or "."


def os_error_message(exc: OSError) -> str:
    """A plain sentence for an :class:`OSError`, naming the path, instead of "[Errno N] ...".

    The path is ``exc.filename`` (and ``exc.filename2`` for a rename), without the staging
    folder of :func:`pipeline.atomic.staged_dir`; where the cause is where the results go
    (no permission, read-only or full disk), the sentence says to choose another ``--out``.
    """
    if exc.filename is None:
        p = "a file"
    else:
        p = _shown_path(exc.filename)
    where = "choose another output folder with --out"
    num = exc.errno
    if num == errno.ENOENT:
        return f"not found: {p}"
    if num == errno.EISDIR:
        return f"{p} is a folder, not a file"
    if num == errno.ENOTDIR:
        return f"{p}: a part of this path is a file, not a folder"
    if num == errno.EEXIST:
        return f"{p} already exists"
    if num in (errno.EACCES, errno.EPERM):
        if exc.filename is None:
            return f"permission denied: {where}"
        if Path(p).is_file() and not os.access(p, os.R_OK):
            return f"no permission to read {p}"
        parent = Path(p).parent
        here = "the current folder" if parent == Path(".") else str(parent)
        return f"no permission to write {p} (in {here}): {where}"
    if num == errno.EROFS:
        return f"{p} is on a read-only file system: {where}"
    if num in (errno.ENOSPC, errno.EDQUOT):
        full = "no space left on the disk" if num == errno.ENOSPC else "disk quota exceeded"
        return f"{full} while writing {p}: free some space or {where}"
    if num == errno.ENAMETOOLONG:
        return f"the path is too long: {p}"
    if num == errno.EXDEV:
        q = _shown_path(exc.filename2) if exc.filename2 else "its destination"
        return f"cannot move {p} to {q} (another file system): {where}"
    reason = exc.strerror or str(exc)
    return f"{reason}: {p}" if exc.filename is not None else reason


#: Where soundgeom's own modules live: a warning raised from there is one of its own.
_PACKAGE = str(Path(__file__).resolve().parent.parent)


def _is_ours(category: type[Warning], filename: str) -> bool:
    """A soundgeom warning: its class is defined in soundgeom (the detectors'
    ``DetectorWarning``...), or a plain ``UserWarning`` raised from a soundgeom module."""
    if any(c.__module__.split(".")[0] == "soundgeom" for c in category.__mro__):
        return True
    if category is not UserWarning:
        return False
    try:
        return str(Path(filename).resolve()).startswith(_PACKAGE + os.sep)
    except (OSError, ValueError):
        return False


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` of the command line: soundgeom's warnings are one
    "warning: ..." line; any other (a library's RuntimeWarning) shows only with ``-v``."""
    text = " ".join(str(message).split())
    if _is_ours(category, filename):
        log.warning("warning: %s", text)
    else:
        log.info("warning (%s at %s:%s): %s", category.__name__, filename, lineno, text)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(message)s",
    )
    from . import progress

    progress.QUIET = bool(args.quiet)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with warnings.catch_warnings():  # the caller's warning state is restored on return
            warnings.showwarning = _show_warning
            rc = args.func(args)
        return int(rc or 0)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM while writing (staged files removed)
        terminated = isinstance(exc, Terminated)
        print(f"soundgeom: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return 143 if terminated else 130
    except Exception as exc:  # reported as one line (and the traceback with -v)
        code, msg = exit_code(exc)
        err = exc
    if args.verbose:
        log.error("details", exc_info=err)
    print(f"soundgeom: error: {msg}", file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
