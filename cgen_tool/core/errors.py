"""The one exception type users see (a one-line message naming the input and the problem), and
the warning for failures the tool recovers from."""

from __future__ import annotations

MAX_DETAIL = 160


class CgenError(Exception):
    """A user-facing error; the CLI prints ``error: <message>`` and exits non-zero."""


class CgenWarning(UserWarning):
    """Something went wrong and the tool went on with a stated fallback (a simulation that
    failed and counts as failed, a cache file that was unreadable and is rebuilt): never a
    silent default."""


def one_line(exc: BaseException) -> str:
    """A library's exception as a short detail for a :class:`CgenError`: its type and its
    message on one line, at most ``MAX_DETAIL`` characters.

    USD's messages (``Error in '<C++ function>' at line N in file F : '<text>'``) are cut
    to their text: the rest is of no use to an artist.
    """
    text = " ".join(str(exc).split())
    if text.startswith("Error in '") and " : '" in text:
        text = text.split(" : '", 1)[1].split("'", 1)[0]
    detail = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return detail if len(detail) <= MAX_DETAIL else detail[:MAX_DETAIL - 3] + "..."
