"""Errors a user can cause.

Every exception here carries a message that says what to fix; the CLI prints it on
one line and exits with code 2.  Anything else escaping to the CLI is a bug (exit 1).
"""

from __future__ import annotations


class TracelabError(Exception):
    """Base class for errors caused by bad input or bad usage."""

    exit_code = 2


class InputError(TracelabError):
    """The data handed to tracelab is malformed (NaN positions, missing columns, ...)."""


class FormatError(TracelabError):
    """A file is empty, truncated, of an unknown format or cannot be decoded."""


class UsageError(TracelabError):
    """Bad arguments or parameter values."""


class ModelError(TracelabError):
    """A model file is missing, of the wrong version or inconsistent."""
