"""Cancellation that any thread can ask for and long loops honour between items.

A :class:`CancelToken` is set by a GUI's Cancel button (another thread), by the CLI's
Ctrl-C or ``kill PID`` (:func:`cancel_on_signals`), or by a caller's own code; loops call
:meth:`CancelToken.raise_if_cancelled` between objects and stop there.

Signals need one more step. Some libraries catch ``BaseException`` around an optional
fast path (trimesh does, when it builds vertex normals) and go on, so a Ctrl-C's
``KeyboardInterrupt`` that lands there is lost. The signal handler therefore both raises
where it lands and sets the token, which the next check between objects sees.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType


class Cancelled(KeyboardInterrupt):
    """Raised where a cancelled loop stops. A ``KeyboardInterrupt``, so that code which
    cleans up after Ctrl-C cleans up after a Cancel button the same way."""


class CancelToken:
    """``token.cancel()`` from anywhere; ``token.raise_if_cancelled()`` where work may stop."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def cancel(self, reason: str = "cancelled") -> None:
        self.reason = self.reason or reason
        self._event.set()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``, waking early when cancelled; whether it was."""
        return self._event.wait(seconds)

    def raise_if_cancelled(self) -> None:
        if self._event.is_set():
            raise Cancelled(self.reason)


@contextmanager
def cancel_on_signals(token: CancelToken, *signals: signal.Signals) -> Iterator[CancelToken]:
    """While active, each of ``signals`` cancels ``token`` and raises :class:`Cancelled`
    where it lands. Handlers can only be set from the main thread; elsewhere this does
    nothing and the process keeps its own signal handling."""
    previous: dict[int, object] = {}

    def handle(signum: int, frame: FrameType | None) -> None:
        token.cancel(f"signal {signum}")
        raise Cancelled(f"signal {signum}")

    if threading.current_thread() is threading.main_thread():
        for signum in signals:
            previous[signum] = signal.signal(signum, handle)
    try:
        yield token
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
