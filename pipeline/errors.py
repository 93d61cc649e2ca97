"""Errors the command line reports as one line with an exit code."""

from __future__ import annotations


class CLIError(Exception):
    """A failure to report as one line with an exit code (2 bad input, 1 cannot solve)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code
