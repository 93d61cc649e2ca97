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

from solvers.errors import DegenerateError, InputError

from . import __version__
from .errors import CLIError

COMMANDS = [
    "pipeline.commands.process",
    "pipeline.commands.detect",
    "pipeline.commands.solve",
    "pipeline.commands.reproduce",
    "pipeline.commands.synth",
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
    return parser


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
        code = exc.code
        msg = str(exc)
    except DegenerateError as exc:
        code, msg = 1, f"cannot solve: {exc}"
    except (InputError, ValueError) as exc:
        code, msg = 2, str(exc)
    except FileNotFoundError as exc:
        code, msg = 2, f"not found: {exc.filename or exc}"
    except OSError as exc:
        code, msg = 2, str(exc)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a bug: still one line (and the traceback with -v)
        code, msg = 1, f"internal error: {type(exc).__name__}: {exc} (run with -v for details)"
    if args.verbose:
        log.exception("details")
    msg = " ".join(str(msg).split())  # always one line
    print(f"soundgeom: error: {msg}", file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
