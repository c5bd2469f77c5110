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
        raise CgenError(f"{path}: {what} file not found") from None
    except IsADirectoryError:
        raise CgenError(f"{path}: is a folder, not a {what} file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CgenError(f"{path}: {what} file is not valid JSON ({exc})") from None
    except RecursionError:
        raise CgenError(f"{path}: {what} file is nested too deeply to be a {what} file") from None
    except ValueError as exc:   # an integer of more digits than Python converts
        raise CgenError(f"{path}: {what} file holds an unreadable number ({' '.join(str(exc).split())[:80]})") from None
    except OSError as exc:
        raise CgenError(f"{path}: cannot read the {what} file ({exc.strerror or exc})") from None
    if not isinstance(data, dict):
        raise CgenError(f"{path}: {what} file must hold a JSON object")
    return data


def check_header(document: dict[str, Any], source: str, format: str, version: int, what: str) -> None:
    """A cgen-tool file's ``format`` and ``version`` fields, or a one-line error naming ``source``."""
    if document.get("format") != format:
        raise CgenError(f"{source}: not a cgen-tool {what} file (format {document.get('format')!r}, expected {format!r})")
    if document.get("version") != version:
        raise CgenError(f"{source}: {what} file version {document.get('version')!r} is not supported "
                        f"(this cgen-tool reads version {version})")


_SINGULAR = {"poses": "pose", "hands": "hand", "solver": "solver", "export": "export", "grasps": "grasp"}


def load_preset(kind: str, name: str) -> dict[str, Any]:
    path = presets_dir() / kind / f"{name}.json"
    what = f"{_SINGULAR.get(kind, kind)} preset"
    if not path.exists():
        known = ", ".join(preset_names(kind)) or "none"
        raise CgenError(f"unknown {what} '{name}' (known: {known})")
    return read_json(path, what)


def finite_numbers(value: Any, where: str, size: int | None = None, bound: float | None = None) -> np.ndarray:
    """``value`` (read from a file) as a flat float64 array of finite numbers, of ``size``
    values if given and each within ``±bound`` if given, or a one-line error starting ``where``.

    The bound is for values whose squares overflow float32 on their way through the hand
    model (a rotation of 1e20 rad skins to NaN): refused here, with the file named."""
    import numpy as np   # here, so that listing presets (every command's --help) needs no numpy

    try:
        values = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise CgenError(f"{where} must be a list of numbers, got {_excerpt(value)}") from None
    if size is not None and values.size != size:
        raise CgenError(f"{where} must have {size} values, got {values.size}")
    if not np.isfinite(values).all():
        raise CgenError(f"{where} contains NaN or infinite values")
    if bound is not None and values.size and np.abs(values).max() > bound:
        raise CgenError(f"{where}: {np.abs(values).max():.3g} is out of range (at most {bound:g} in size)")
    return values


def _excerpt(value: Any) -> str:
    try:
        return json.dumps(value)[:60]
    except (TypeError, ValueError, RecursionError):
        return type(value).__name__
