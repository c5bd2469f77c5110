"""The ``manifest.json`` of a run over many objects (batch export, grasp synthesis).

It records every object's outcome and is rewritten atomically after each one, so a run
resumes where it stopped; reading it gives a one-line error for anything that is not
such a manifest, rather than a run that starts afresh over it or a traceback.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.errors import CgenError
from cgen_tool.core.presets import read_json


def read_manifest(path: Path, format: str, what: str) -> dict[str, Any] | None:
    """The manifest at ``path`` (of the given ``format``), or None when there is none yet."""
    if not path.exists():
        return None
    data = read_json(path, f"{what} manifest")
    if data.get("format") != format or not isinstance(data.get("objects"), dict):
        raise CgenError(f"{path}: not a cgen-tool {what} manifest; move it away to start afresh")
    return data


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Stamp ``manifest`` with the time and write it atomically."""
    manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    try:
        text = json.dumps(manifest, indent=1, allow_nan=False)   # a NaN would make it unreadable to strict readers
    except ValueError as exc:
        raise CgenError(f"{path}: the manifest holds a NaN or infinite value ({exc}); not written") from None
    with atomic_write(path, "w") as handle:
        handle.write(text + "\n")
