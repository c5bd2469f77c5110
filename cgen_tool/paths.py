"""Where the shipped data lives: the hand asset and model in ``model/``, presets in ``presets/``."""

from __future__ import annotations

import os
from pathlib import Path


def project_root() -> Path:
    """The folder holding ``model/`` and ``presets/``; ``CGEN_TOOL_ROOT`` overrides it."""
    override = os.environ.get("CGEN_TOOL_ROOT")
    return Path(override) if override else Path(__file__).resolve().parent.parent


def model_dir() -> Path:
    return project_root() / "model"


def presets_dir() -> Path:
    return project_root() / "presets"
