"""The package's errors: every error of teleop_vf derives from :class:`TeleopVFError`, and each
also from the built-in exception it has always been (a bad cloud is a ``ValueError``, say), so
``except TeleopVFError`` catches ours and ``except ValueError`` still works."""

from __future__ import annotations

__all__ = ["TeleopVFError", "first_line"]


class TeleopVFError(Exception):
    """The base of every error raised by teleop_vf."""


def first_line(error: BaseException) -> str:
    """The first non-empty line of an error's message, stripped; the error's type name when the
    message is empty. What a command line prints of an error (one line, no traceback)."""
    for line in str(error).splitlines():
        if line.strip():
            return line.strip()
    return type(error).__name__
