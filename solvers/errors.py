"""Exception types raised by the solvers (one family, validated once at the boundary)."""

from __future__ import annotations

__all__ = ["DegenerateError", "InputError"]


class InputError(ValueError):
    """Invalid input: wrong shape, non-finite values, too few receivers or senders, ..."""


class DegenerateError(InputError):
    """The configuration is degenerate for the requested solver.

    The message names the cause (for example "receivers are collinear") and, when there
    is one, the solver setting that would work instead (for example "use p=1").
    """
