"""Exceptions that the command line reports as a one-line message."""

from __future__ import annotations


class LineBackendError(Exception):
    """Base class of the errors the CLI turns into a one-line message and exit code 2."""


class InputError(LineBackendError, ValueError):
    """Malformed input; the message names the place (file name and line number)."""


class InputWarning(UserWarning):
    """Input that is skipped and counted (e.g. segments far outside the image)."""
