"""The project's error base class.

Every expected failure (a bad value, a malformed file, a missing path, a device that is not
there) raises a subclass of :class:`MarlEditError` whose message names the file, field and value.
The CLI turns these into one line and exit code 2; anything else is a bug and keeps its traceback.
``MarlEditError`` derives from ``ValueError`` so callers that caught ``ValueError`` still do.
"""

from __future__ import annotations


class MarlEditError(ValueError):
    """An expected failure; the message names the input at fault."""


class InputError(MarlEditError):
    """A tensor or argument handed to a function is out of its domain (NaN, empty, out of range)."""
