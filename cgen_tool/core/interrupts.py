"""Stop requests (Ctrl-C, ``kill PID``) that a library cannot swallow.

Long loops stop on a signal by letting ``KeyboardInterrupt`` unwind to a handler that
saves the manifest. Some libraries catch ``BaseException`` around an optional fast path
(trimesh does, when it builds vertex normals) and go on, so a Ctrl-C that lands there
is lost and a batch would run to its end. While a :class:`StopRequest` is active the
signal still raises ``KeyboardInterrupt`` where it lands, and it is also remembered:
the loop calls :meth:`StopRequest.raise_if_requested` between objects and stops there.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType, TracebackType


class StopRequest:
    """``with StopRequest(signal.SIGINT) as stop:`` ... ``stop.raise_if_requested()``.

    Handlers can only be set from the main thread; elsewhere (a library caller's worker
    thread) the context does nothing and the process keeps its own signal handling."""

    def __init__(self, *signals: signal.Signals) -> None:
        self.signals = signals
        self.requested: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for signum in self.signals:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.requested = signum
        raise KeyboardInterrupt(f"signal {signum}")

    def raise_if_requested(self) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt(f"signal {self.requested}")
