"""The ``soundgeom`` command line.

Every command lives in its own module under :mod:`pipeline.commands` and exposes
``register(subparsers)``; the module names are listed in ``COMMANDS``. Errors are reported
as one line on stderr with exit code 2 (bad input) or 1 (failure to solve), never a
traceback (``-v`` shows it).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from soundgeom import __version__
from soundgeom.errors import MissingDependencyError
from soundgeom.solvers.errors import DegenerateError, InputError

from .errors import CLIError
from .recording import RecordingError

COMMANDS = [
    "soundgeom.pipeline.commands.process",
    "soundgeom.pipeline.commands.detect",
    "soundgeom.pipeline.commands.solve",
    "soundgeom.pipeline.commands.reproduce",
    "soundgeom.pipeline.commands.synth",
]

__all__ = ["CLIError", "build_parser", "main"]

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


_OURS = tuple(
    str(Path(__file__).resolve().parents[1] / pkg) for pkg in ("pipeline", "detectors", "solvers")
)


def _raised_by_us(exc: BaseException) -> bool:
    """True when the innermost frame that raised ``exc`` is soundgeom code (input checks),
    False when it comes from a library (numpy, scipy, ...): that is a bug, not bad input."""
    tb = exc.__traceback__
    last = None
    while tb is not None:
        last = tb.tb_frame.f_code.co_filename
        tb = tb.tb_next
    return last is not None and str(Path(last).resolve()).startswith(_OURS)


def _internal(exc: BaseException) -> str:
    return f"internal error: {type(exc).__name__}: {exc} (run with -v for details)"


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
    except CLIError as exc:
        code, msg, err = exc.code, str(exc), exc
    except MissingDependencyError as exc:  # an optional extra is not installed
        code, msg, err = 2, str(exc), exc
    except DegenerateError as exc:
        code, msg, err = 1, f"cannot solve: {exc}", exc
    except (InputError, RecordingError) as exc:
        code, msg, err = 2, str(exc), exc
    except ValueError as exc:  # our validation (e.g. detectors.DetectorError), or a bug
        code, msg, err = 2, str(exc), exc
        if not _raised_by_us(exc):
            code, msg = 1, _internal(exc)
    except FileNotFoundError as exc:
        code, msg, err = 2, f"not found: {exc.filename or exc}", exc
    except OSError as exc:
        code, msg, err = 2, str(exc), exc
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a bug: still one line (and the traceback with -v)
        code, msg, err = 1, _internal(exc), exc
    if args.verbose:
        log.error("details", exc_info=err)
    msg = " ".join(str(msg).split())  # always one line
    print(f"soundgeom: error: {msg}", file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
