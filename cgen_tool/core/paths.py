"""Where things live: the shipped hand asset and model in ``model/``, presets in ``presets/``,
and the user's cache of recomputable results."""

from __future__ import annotations

import os
from pathlib import Path


def project_root() -> Path:
    """The folder holding ``model/`` and ``presets/``; ``CGEN_TOOL_ROOT`` overrides it.

    An installed wheel carries its copy of both in ``cgen_tool/data/`` (see ``pyproject.toml``),
    which a source checkout, editable installs included, never has: there they are found at the
    repository's top level, next to the ``cgen_tool`` package."""
    override = os.environ.get("CGEN_TOOL_ROOT")
    if override:
        return Path(override)
    package = Path(__file__).resolve().parents[1]
    packaged = package / "data"
    return packaged if (packaged / "model").is_dir() else package.parent


def model_dir() -> Path:
    return project_root() / "model"


def presets_dir() -> Path:
    return project_root() / "presets"


def cache_dir() -> Path:
    """Recomputable results kept between runs; ``CGEN_TOOL_CACHE`` overrides ``~/.cache/cgen-tool``."""
    override = os.environ.get("CGEN_TOOL_CACHE")
    return Path(override) if override else Path.home() / ".cache" / "cgen-tool"
