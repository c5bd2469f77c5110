"""The one exception type users see: a one-line message naming the input and the problem."""


class CgenError(Exception):
    """A user-facing error; the CLI prints ``error: <message>`` and exits non-zero."""
