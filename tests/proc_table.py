"""The machine's processes as /proc tells them, for tests that check what a run left behind."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Process:
    pid: int
    state: str      # R, S, Z (exited, not yet reaped), ...
    parent: int
    group: int


def processes() -> list[Process]:
    """Every process readable in /proc now (one that ends while being read is left out)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()   # after the command name, which may hold spaces
        except OSError:
            continue
        found.append(Process(int(stat.parent.name), fields[0], int(fields[1]), int(fields[2])))
    return found
