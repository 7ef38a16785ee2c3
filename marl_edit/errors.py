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


def short_repr(v, limit: int = 200) -> str:
    """``repr(v)`` cut to ``limit`` characters (an error line never carries a huge value);
    containers are abbreviated while the text is made (``reprlib``), so a huge value costs
    little."""
    import reprlib

    r = reprlib.Repr()
    r.maxstring = r.maxother = r.maxlong = limit
    r.maxlist = r.maxtuple = r.maxdict = r.maxset = 12
    r.maxlevel = 4
    text = r.repr(v)
    return text if len(text) <= limit else f"{text[:limit]}..."
