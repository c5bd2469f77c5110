"""Crash-safe file output shared by every writer in the project.

Batch runs are long and get interrupted; a half-written PNG, GLB or USD stage that
looks complete is worse than no file at all. Every writer therefore goes through
:func:`atomic_write`: the bytes land in a temporary file beside the target and only a
complete, fsynced file is renamed over it, so the target is always either the old
file or the whole new one.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from cgen_tool.core.errors import CgenError


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create the folder ``path`` (and its parents) and check that files can be made in it.

    Raises :class:`CgenError` naming the folder, so a bad ``--out`` fails before any
    work is spent rather than at the first write.
    """
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CgenError(f"{folder}: output folder is not writable ({exc.strerror or exc})") from exc
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CgenError(f"{folder}: output folder is not writable (permission denied)")
    return folder


def check_writable_dir(path: str | os.PathLike) -> Path:
    """Check, without creating anything, that the folder ``path`` exists or could be made.

    For commands that read and compute before they write: a bad ``--out`` fails before
    the work is spent, and a failure elsewhere leaves no empty output folder behind.
    Walks up to the nearest existing ancestor, which must be a writable folder.
    """
    folder = Path(path)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise CgenError(f"{folder}: output folder is not writable ({existing} is not a folder)")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise CgenError(f"{folder}: output folder is not writable (permission denied on {existing})")
    return folder


def check_replaceable_file(path: Path) -> None:
    """Refuse an output path that holds anything but a regular file: renaming over a device
    (``--json /dev/full``), a folder, a socket or a link would replace the user's thing."""
    try:
        mode = os.lstat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):   # nothing there (a bad folder is the folder check's to name)
        return
    if not stat.S_ISREG(mode):
        kind = ("a folder" if stat.S_ISDIR(mode) else "a link" if stat.S_ISLNK(mode)
                else "a device or special file")
        raise CgenError(f"{path}: is {kind}, not a file to write; choose another output path")


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success fsync it and rename it over ``path``.

    ``mode`` is ``"wb"`` (bytes) or ``"w"`` (UTF-8 text). If the body raises, the
    temporary file is removed and ``path`` is left untouched. The temporary file is
    created with mode 0o666 so the usual umask applies, as for a plain ``open``.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}")
    target = Path(path)
    check_replaceable_file(target)
    folder = ensure_writable_dir(target.parent)
    temp = folder / f".{target.name}.{secrets.token_hex(4)}.tmp"
    try:
        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise CgenError(f"{folder}: output folder is not writable ({exc.strerror or exc})") from exc
    try:
        with os.fdopen(fd, mode, **({} if mode == "wb" else {"encoding": "utf-8"})) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, target)
    except OSError as exc:   # disk full, quota, a read-only remount: the old file stays whole
        temp.unlink(missing_ok=True)
        raise CgenError(f"{target}: cannot write the file ({exc.strerror or exc}); any earlier file is "
                        "kept as it was") from None
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    _fsync_folder(folder)


def _fsync_folder(folder: Path) -> None:
    """Persist the rename itself; without this a power cut can still lose the new name."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
