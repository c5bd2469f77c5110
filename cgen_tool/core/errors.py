"""The one exception type users see (a one-line message naming the input and the problem), and
the warning for failures the tool recovers from."""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Iterator
from contextlib import contextmanager

MAX_DETAIL = 160
# A C++ diagnostic of USD (Tf): "Warning: in _ReportErrors at line 3326 of .../stage.cpp -- <text>".
_NATIVE_DIAGNOSTIC = re.compile(r"^(?:Warning|Coding Error|Runtime Error|Error|Fatal Error): in \S+ at line \d+ "
                                r"of \S+ -- (.*)$")
_NATIVE_CONTEXT = re.compile(r"\s*\(instantiating stage on stage @[^@]*@ <0x[0-9a-f]+>\)$")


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


def error_line(exc: BaseException) -> str:
    """The one line a user reads for a failure, the same in the CLI and the desktop app:
    ``error: FILE: problem`` for a :class:`CgenError` or an ``OSError`` (disk full, a bad
    name), an "internal error" line for anything else."""
    if isinstance(exc, CgenError):
        return f"error: {' '.join(str(exc).split())}"
    if isinstance(exc, OSError):
        return f"error: {exc.filename or 'output'}: {exc.strerror or one_line(exc)}"
    return (f"error: internal error ({one_line(exc)}); please report it, with the traceback that "
            "CGEN_TOOL_DEBUG=1 shows")


@contextmanager
def folded_native_warnings(where: str) -> Iterator[None]:
    """Turn what C++ libraries (USD) print to the process's stderr inside the body into one
    :class:`CgenWarning` line each, starting ``where`` and without the C++ function, line and
    source file: ``warning: mug.usda: In </box>: Could not open asset ...``.

    Redirects file descriptor 2 for the body, so keep the body to the library call."""
    import tempfile
    import warnings

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            text = capture.read().decode("utf-8", "replace")
    for line in text.splitlines():
        line = line.strip()
        if line:
            match = _NATIVE_DIAGNOSTIC.match(line)
            text = _NATIVE_CONTEXT.sub("", match.group(1) if match else line)
            warnings.warn(CgenWarning(f"{where}: {text}"), stacklevel=3)
