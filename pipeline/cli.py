"""The ``soundgeom`` command line.

Every command lives in its own module under :mod:`pipeline.commands` and exposes
``register(subparsers)``; ``COMMANDS`` maps each name to its module and one-line help.
A command's module (and what it imports: numpy, scipy, matplotlib, ...) is imported only
when that command runs, so ``soundgeom --help`` and ``--version`` start fast. Errors are
reported as one line on stderr with exit code 2 (bad input) or 1 (failure to solve),
never a traceback (``-v`` shows it).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from soundgeom.errors import InputError, MissingDependencyError, SolveError

from . import __version__
from .errors import CLIError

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

__all__ = ["COMMANDS", "CLIError", "build_parser", "describe_error", "main"]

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


def describe_error(exc: BaseException) -> tuple[int, str]:
    """Exit code and one-line message for an exception escaping a command.

    2 for bad input (:class:`~soundgeom.errors.InputError`, a recording or file problem,
    a missing optional dependency), 1 for data that cannot be solved and for bugs
    ("internal error: ..."). Used by :func:`main` and by ``soundgeom batch`` for each folder.
    """
    from .recording import RecordingError  # only on the error path (numpy, soundfile)

    if isinstance(exc, CLIError):
        code, msg = exc.code, str(exc)
    elif isinstance(exc, SolveError):  # DegenerateError names the cause
        code, msg = 1, f"cannot solve: {exc}"
    elif isinstance(exc, (InputError, RecordingError, MissingDependencyError)):
        code, msg = 2, str(exc)
    elif isinstance(exc, ValueError):  # our validation (e.g. detectors.DetectorError), or a bug
        code, msg = (2, str(exc)) if _raised_by_us(exc) else (1, _internal(exc))
    elif isinstance(exc, FileNotFoundError):
        code, msg = 2, f"not found: {exc.filename or exc}"
    elif isinstance(exc, OSError):
        code, msg = 2, str(exc)
    else:  # a bug: still one line (and the traceback with -v)
        code, msg = 1, _internal(exc)
    return code, " ".join(str(msg).split())  # always one line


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
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        code, msg = describe_error(exc)
        if args.verbose:
            log.error("details", exc_info=exc)
    print(f"soundgeom: error: {msg}", file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
