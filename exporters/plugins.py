"""Exporters that packages add: the ``cgen_tool.exporters`` entry-point group.

A studio adds an output format by installing a package whose ``pyproject.toml`` says::

    [project.entry-points."cgen_tool.exporters"]
    my-format = "my_package.module:export"

``export(folder, obj, grasps, hand_for) -> list[Path]`` writes its files into an object's
results folder while it is assembled (before it takes its final name), so they are part
of the folder or the folder is not written at all. ``hand_for(side)`` gives the hand model
the grasps were made with. ``generate --exporter my-format`` and ``batch --exporter
my-format`` call it; this package registers its own ``scene-glb`` the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from cgen_tool.core.errors import CgenError

if TYPE_CHECKING:
    from cgen_tool.core.types import Grasp, ObjectMesh

GROUP = "cgen_tool.exporters"


class Exporter(Protocol):
    def __call__(self, folder: Path, obj: ObjectMesh, grasps: Sequence[Grasp],
                 hand_for: Callable[[str], Any]) -> list[Path]: ...


def _entries() -> dict[str, EntryPoint]:
    return {entry.name: entry for entry in entry_points(group=GROUP)}


def exporter_names() -> list[str]:
    """The installed exporters' names."""
    return sorted(_entries())


def load_exporter(name: str) -> Exporter:
    """The exporter called ``name``; a one-line error naming the installed ones otherwise."""
    entries = _entries()
    if name not in entries:
        raise CgenError(f"unknown exporter '{name}' (installed: {', '.join(sorted(entries)) or 'none'})")
    try:
        return entries[name].load()
    except Exception as exc:
        raise CgenError(f"exporter '{name}' ({entries[name].value}) cannot be loaded: "
                        f"{exc.__class__.__name__}: {exc}") from None
