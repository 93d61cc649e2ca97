"""The ``soundgeom`` command line.

Every command lives in its own module under :mod:`pipeline.commands` and exposes
``register(subparsers)``; the module names are listed in ``COMMANDS``. Errors are reported
as one line on stderr, never a traceback (``-v`` shows it); the exit code follows the
error's type (:func:`exit_code`): 2 bad input, 1 cannot solve or internal error.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from soundgeom.errors import InputError, MissingDependencyError, SolveError

from . import __version__
from .atomic import Terminated

COMMANDS = [
    "soundgeom.pipeline.commands.process",
    "soundgeom.pipeline.commands.detect",
    "soundgeom.pipeline.commands.solve",
    "soundgeom.pipeline.commands.reproduce",
    "soundgeom.pipeline.commands.synth",
]

__all__ = ["build_parser", "exit_code", "main"]

log = logging.getLogger("soundgeom")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="soundgeom",
        description="Microphone and sound-source geometry from multichannel recordings.",
    )
    parser.add_argument("--version", action="version", version=f"soundgeom {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more detail")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    _common_options(sub)
    return parser


def _common_options(sub: argparse._SubParsersAction) -> None:
    """Let ``-v`` and ``-q`` also follow the command (``soundgeom process -q``)."""
    for p in sub.choices.values():
        p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="more detail (-vv: debug)")  # fmt: skip
        p.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="no progress bars")  # fmt: skip
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                _common_options(action)


def exit_code(exc: BaseException) -> tuple[int, str]:
    """Exit code and one-line message for an error that ended a command.

    By type only: :class:`~soundgeom.errors.InputError`,
    :class:`~soundgeom.errors.MissingDependencyError` and :class:`OSError` (a file that
    cannot be read or written) are bad input, 2; :class:`~soundgeom.errors.SolveError`
    (including :class:`~soundgeom.errors.DegenerateError`) is "cannot solve: ...", 1;
    anything else, e.g. a plain ``ValueError`` from inside numpy, is a bug of soundgeom:
    "internal error: ...", 1.
    """
    if isinstance(exc, SolveError):
        return 1, f"cannot solve: {exc}"
    if isinstance(exc, (InputError, MissingDependencyError)):
        return 2, str(exc)
    if isinstance(exc, FileNotFoundError):
        return 2, f"not found: {exc.filename or exc}"
    if isinstance(exc, OSError):
        return 2, str(exc)
    return 1, f"internal error: {type(exc).__name__}: {exc} (run with -v for details)"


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
    msg = " ".join(str(msg).split())  # always one line
    print(f"soundgeom: error: {msg}", file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
