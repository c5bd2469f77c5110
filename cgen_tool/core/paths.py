"""Where things live: the shipped hand asset and model in ``model/``, presets in ``presets/``,
and the user's cache of recomputable results."""

from __future__ import annotations

import os
from pathlib import Path


def project_root() -> Path:
    """The folder holding ``model/`` and ``presets/``; ``CGEN_TOOL_ROOT`` overrides it."""
    override = os.environ.get("CGEN_TOOL_ROOT")
    return Path(override) if override else Path(__file__).resolve().parents[2]


def model_dir() -> Path:
    return project_root() / "model"


def presets_dir() -> Path:
    return project_root() / "presets"


def cache_dir() -> Path:
    """Recomputable results kept between runs; ``CGEN_TOOL_CACHE`` overrides ``~/.cache/cgen-tool``."""
    override = os.environ.get("CGEN_TOOL_CACHE")
    return Path(override) if override else Path.home() / ".cache" / "cgen-tool"
