"""Plain-text presets (JSON files under ``presets/``): finding, reading and checking them.

What a preset means is its stage's business: hand poses and shapes in
:mod:`cgen_tool.hand.presets`, solver levels in the solver, export targets in the USD
exporter, grasp templates in the synthesiser.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

from cgen_tool.core.errors import CgenError
from cgen_tool.core.paths import presets_dir


def preset_names(kind: str) -> list[str]:
    """Names of the presets of one kind (``poses``, ``hands``, ``solver``, ``export``, ``grasps``)."""
    return sorted(p.stem for p in (presets_dir() / kind).glob("*.json"))


def read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CgenError(f"{path}: {what} file not found")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CgenError(f"{path}: {what} file is not valid JSON ({exc})")
    except OSError as exc:
        raise CgenError(f"{path}: cannot read the {what} file ({exc.strerror or exc})")
    if not isinstance(data, dict):
        raise CgenError(f"{path}: {what} file must hold a JSON object")
    return data


_SINGULAR = {"poses": "pose", "hands": "hand", "solver": "solver", "export": "export", "grasps": "grasp"}


def load_preset(kind: str, name: str) -> dict[str, Any]:
    path = presets_dir() / kind / f"{name}.json"
    what = f"{_SINGULAR.get(kind, kind)} preset"
    if not path.exists():
        known = ", ".join(preset_names(kind)) or "none"
        raise CgenError(f"unknown {what} '{name}' (known: {known})")
    return read_json(path, what)


def finite_numbers(value: Any, where: str, size: int | None = None) -> np.ndarray:
    """``value`` (read from a file) as a flat float64 array of finite numbers, of ``size``
    values if given, or a one-line error starting ``where``."""
    import numpy as np   # here, so that listing presets (every command's --help) needs no numpy

    try:
        values = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CgenError(f"{where} must be a list of numbers, got {json.dumps(value)[:60]}") from None
    if size is not None and values.size != size:
        raise CgenError(f"{where} must have {size} values, got {values.size}")
    if not np.isfinite(values).all():
        raise CgenError(f"{where} contains NaN or infinite values")
    return values
