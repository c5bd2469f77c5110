"""Operators run for the desktop app in a worker process, so that the window never waits.

The solver and the drop test hold the interpreter for tens of seconds; run on a thread of
the window's process they would stall its redraws, and a Cancel could only stop them at
their next check. A worker process avoids both: the window only polls a pipe, and Cancel
ends the worker's process group (the worker and the solver processes it forked) at once.
The worker is a fresh interpreter (a fork of a process that runs a GUI toolkit's threads is
not safe, and multiprocessing's ``spawn`` would run the caller's main script again), in a
session of its own, kept for the next job and started again after a Cancel.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

CANCEL_GRACE_S = 0.5      # SIGTERM first, SIGKILL after this


class _PipeProgress:
    """A progress bar in the worker that reports to the window: tqdm's interface."""

    def __init__(self, conn: Connection, total: int | None = None, desc: str = "", initial: int = 0, **_: Any):
        self.conn, self.total, self.n, self.desc = conn, total, initial, desc
        self._send("")

    def _send(self, postfix: str) -> None:
        self.conn.send(("progress", self.n, self.total, f"{self.desc}: {postfix}" if postfix else self.desc))

    def update(self, n: int = 1) -> None:
        self.n += n
        self._send("")

    def set_postfix_str(self, text: str) -> None:
        self._send(text)

    def close(self) -> None:
        pass


def serve(fd: int) -> None:
    """The worker's loop on the socket ``fd``: run each ``(operator name, params)`` and send
    back what happens."""
    from cgen_tool.app.registry import Context, registry
    from cgen_tool.core.errors import error_line

    conn = Connection(fd)
    operators = registry()
    while True:
        try:
            name, params = conn.recv()
        except EOFError:
            return
        ctx = Context(progress=lambda **kw: _PipeProgress(conn, **kw),
                      log=lambda text: conn.send(("log", text)), warn=lambda text: conn.send(("warn", text)))
        try:
            conn.send(("done", operators[name](params, ctx)))
        except BaseException as exc:   # the window shows the line the CLI would print
            conn.send(("error", error_line(exc)))


@dataclass
class JobState:
    """What the window shows of the running job; the worker's messages update it."""

    name: str
    done: int = 0
    total: int | None = None
    text: str = ""
    lines: list[str] = field(default_factory=list)

    @property
    def fraction(self) -> float:
        return min(1.0, self.done / self.total) if self.total else 0.0


class OperatorWorker:
    """One operator at a time in a worker process: :meth:`start`, then :meth:`poll` from the
    window's ticks until it returns the outcome; :meth:`cancel` stops it at once."""

    def __init__(self) -> None:
        self._process: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self.job: JobState | None = None

    @property
    def busy(self) -> bool:
        return self.job is not None

    def start(self, name: str, params: Any) -> None:
        if self.busy:
            raise RuntimeError(f"a job is running ({self.job.name})")
        if self._process is None or self._process.poll() is not None:
            ours, theirs = socket.socketpair()
            code = f"from cgen_tool.app.desktop.jobs import serve; serve({theirs.fileno()})"
            # its own session: Cancel ends it and the solver processes it forks, as one group
            self._process = subprocess.Popen([sys.executable, "-c", code], pass_fds=[theirs.fileno()],
                                             start_new_session=True)
            theirs.close()
            self._conn = Connection(ours.detach())
        self.job = JobState(name)
        self._conn.send((name, params))

    def poll(self) -> tuple[str, Any] | None:
        """``("done", result)`` or ``("error", line)`` once the job ends, else None. Progress
        and log lines land in :attr:`job` meanwhile."""
        if self.job is None or self._conn is None:
            return None
        try:
            while self._conn.poll():
                message = self._conn.recv()
                kind = message[0]
                if kind == "progress":
                    _, self.job.done, self.job.total, self.job.text = message
                elif kind == "log":
                    self.job.lines.append(message[1])
                elif kind == "warn":
                    self.job.lines.append(f"warning: {message[1]}")
                else:
                    self.job = None
                    return kind, message[1]
        except (EOFError, OSError):
            self.job = None
            self._process = None
            return "error", "error: the worker process stopped unexpectedly; try again"
        return None

    def wait(self, timeout_s: float) -> tuple[str, Any] | None:
        """:meth:`poll` until the job ends or ``timeout_s`` passes (tests and scripts)."""
        import time

        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            outcome = self.poll()
            if outcome is not None:
                return outcome
            if self._conn is not None:
                self._conn.poll(0.05)
        return None

    def cancel(self) -> None:
        """Stop the job now: its process group ends, and the next job starts a new worker."""
        process, self._process, self.job = self._process, None, None
        if process is not None:
            try:
                os.killpg(process.pid, signal.SIGTERM)
                process.wait(CANCEL_GRACE_S)
            except subprocess.TimeoutExpired:
                pass
            except ProcessLookupError:
                process = None
            if process is not None:
                try:   # whatever of the group is left (a solver worker slow to go) ends now
                    os.killpg(process.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                process.wait()
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def close(self) -> None:
        self.cancel()
