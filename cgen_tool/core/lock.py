"""Exclusive output: one run at a time writes a given results folder.

Two runs writing the same folder interleave their renames and manifests and lose each
other's results, though each finishes "successfully". So every command that writes an
output (an object folder for ``generate``, a results folder for ``batch``, ``synth``,
``train``) holds :func:`output_lock` on it for its whole life.

The lock is an ``flock`` on a small file beside (or in) the output that records the
holder's PID and command. The kernel drops an ``flock`` when its process dies, however
it dies, so a lock left by a killed run is simply free: the next run takes it over, with
nothing to clean by hand. A second run either fails at once, naming the holder, or waits
for it (``wait=True``).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import stat
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from cgen_tool.core.errors import CgenError

LOCK_SUFFIX = ".lock"
POLL_S = 0.2


def lock_path(output: Path, inside: bool) -> Path:
    """The lock file of ``output``: ``output/.lock`` for a results folder that lives on
    (``inside``), ``parent/.name.lock`` for one that is replaced whole (an object folder)."""
    output = Path(output)
    return output / LOCK_SUFFIX if inside else output.parent / f".{output.name}{LOCK_SUFFIX}"


def _holder(fd: int) -> str:
    """Who holds the lock, from what it wrote into the file: 'PID 123 (cgen-tool batch ...)'."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 4096).decode("utf-8", "replace") or "{}")
        return f"PID {int(info['pid'])} ({info.get('command', '?')})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another run"


def _open_lock(path: Path) -> int:
    """Open (creating) the lock file, refusing anything that is not a plain file of ours."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise CgenError(f"{path}: is a symbolic link, not a cgen-tool lock file; move it away") from None
        raise CgenError(f"{path}: cannot create the lock file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise CgenError(f"{path}: is not a regular file, not a cgen-tool lock file; move it away")
    return fd


@contextmanager
def output_lock(output: Path, *, inside: bool, wait: bool = False, command: str | None = None,
                on_wait: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold the lock of ``output`` for the body; raise :class:`CgenError` naming the holder
    if another run has it (or, with ``wait``, block until it is free, calling ``on_wait``
    once with the holder). Released on every exit path, the lock file removed."""
    path = lock_path(output, inside)
    path.parent.mkdir(parents=True, exist_ok=True)
    said = False
    while True:
        fd = _open_lock(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            if not wait:
                raise CgenError(f"{output}: in use by {holder}; wait for it to finish, or add --wait") from None
            if on_wait is not None and not said:
                on_wait(f"{output}: waiting for {holder} to finish")
                said = True
            time.sleep(POLL_S)
            continue
        # The holder we waited for removes the file as it lets go: a lock on that old,
        # unlinked file would guard nothing, so take the file that now has the name.
        try:
            same = os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        record = {"pid": os.getpid(), "command": command or " ".join(["cgen-tool", *sys.argv[1:]]),
                  "since": time.strftime("%Y-%m-%dT%H:%M:%S")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        yield path
    finally:
        try:
            path.unlink()
        except FileNotFoundError:
            pass
        os.close(fd)
