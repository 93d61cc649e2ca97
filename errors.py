"""The one exception hierarchy of soundgeom.

Every error soundgeom raises on purpose derives from :class:`SoundgeomError`:

- :class:`InputError` (also a :class:`ValueError`): the input is invalid — wrong shape,
  non-finite or overflowing values, a bad ``session.toml`` key, no audio. The command line
  exits with code 2.
- :class:`SolveError`: valid input that cannot be solved — no sound events, no minimal
  sample with a real solution, too few observations. Exit code 1.
- :class:`DegenerateError` (a :class:`SolveError`, *not* an :class:`InputError`): the
  configuration is degenerate for the requested model; the message names the cause and,
  when there is one, the setting that works instead ("receivers are collinear: use p=1").
- :class:`MissingDependencyError` (also an :class:`ImportError`): an optional component is
  not installed; the message says what to install. Exit code 2.

Anything else escaping soundgeom is a bug, and the command line reports it as an
internal error (exit code 1).
"""

from __future__ import annotations

__all__ = [
    "DegenerateError",
    "InputError",
    "MissingDependencyError",
    "SolveError",
    "SoundgeomError",
]


class SoundgeomError(Exception):
    """Base of every error soundgeom raises on purpose."""


class InputError(SoundgeomError, ValueError):
    """Invalid input: wrong shape, non-finite values, too few receivers or senders, ..."""


class SolveError(SoundgeomError):
    """Valid input that cannot be solved (no events, no model found, too few observations)."""


class DegenerateError(SolveError):
    """The configuration is degenerate for the requested solver.

    The message names the cause (for example "receivers are collinear") and, when there
    is one, the solver setting that would work instead (for example "use p=1").
    """


class MissingDependencyError(SoundgeomError, ImportError):
    """An optional component is not installed; the message names the package to install."""
