"""humanfield's own exception types, and which errors count as the user's input.

A job (:mod:`humanfield.jobs`) raises :class:`InputError` for input it refuses (a missing file,
an option out of range, a photo without a person); the library's lower rooms raise
``ValueError`` and the file errors for the same kind of problem. :func:`is_bad_input` says
whether an exception is one of these, and :func:`one_line` gives the message that the CLI
prints (``humanfield CMD: error: ...``, exit status 2), the web app shows and the batch logs.
Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class HumanfieldError(Exception):
    """Base class of humanfield's own errors."""


class InputError(HumanfieldError):
    """The input or an option was refused: reported in one line (exit status 2 at the CLI)."""


# The exceptions that mean "bad input" wherever they come from.
BAD_INPUT: tuple[type[BaseException], ...] = (HumanfieldError, ValueError, FileNotFoundError, PermissionError, IsADirectoryError)


def is_bad_input(exc: BaseException) -> bool:
    return isinstance(exc, BAD_INPUT)


def one_line(exc: BaseException) -> str:
    """The exception's first line, or its type's name when it has no message."""
    text = str(exc)
    return text.splitlines()[0] if text else type(exc).__name__
