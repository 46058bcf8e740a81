"""What a command-line entry point reports as bad input: one line, exit status 2."""

from __future__ import annotations

# errors of the user's input (bad or missing files, refused resumes, locked stores): reported
# in one line, without a traceback
USER_ERRORS = (ValueError, OSError)
USER_ERROR_STATUS = 2


def error_line(err: BaseException) -> str:
    """A user error's message on one line (its type's name when it has none)."""
    return " ".join(str(err).split()) or type(err).__name__
