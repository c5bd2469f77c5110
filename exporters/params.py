"""Grasp parameters as a small, versioned JSON file in MANO's layout.

Parameters are what research code and other tools exchange (and all a grasp needs to be
rebuilt): per grasp the side, the hand model, ``pose`` (48 values: global axis-angle then
15 joints x 3), ``shape``, ``trans`` (3 values, metres) and the scores. Contact maps are
not stored in results folders. A working file (the desktop app's session) may keep each
grasp's maps as ``"maps"``: a base64 ``.npz`` of their arrays, exact to the bit, so
that what is exported from it shows the same predicted contact. The file::

    {"format": "cgen-tool.grasps", "version": 1, "layout": "mano",
     "grasps": [{"sample": 0, "side": "right", "hand": "builtin", "pose": [...48], "shape": [...],
                 "trans": [x, y, z], "scores": {"name": value}}],
     "extra": {...}}                      # optional, the caller's own metadata

``sample`` numbers the samples as the stage's variants and the files do: the two hands of a
two-hand pair (a right record, then a left one) share it, and it is their pair id.

Numbers are written with Python's shortest round-trip repr, so reading gives back the same
floats. Strict JSON has no NaN: a score that is not finite is written as null and read
back as NaN; a non-finite pose, shape or translation is refused either way.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import math
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ContactMaps, Grasp, sample_groups
from cgen_tool.core.hand_layout import NUM_JOINTS, MAX_ANGLE_RAD, MAX_SHAPE, MAX_TRANSLATION_M, POSE_DIM
from cgen_tool.core.presets import check_header, finite_numbers, read_json

FORMAT = "cgen-tool.grasps"
VERSION = 1
LAYOUT = "mano"
SIDES = ("right", "left")
MAP_ARRAYS = ("points", "normals", "contact", "part", "direction")


def _grasp_record(index: int, sample: int, grasp: Grasp) -> dict[str, Any]:
    where = f"grasp {index}"
    if grasp.side not in SIDES:
        raise CgenError(f"{where}: side must be 'right' or 'left', got {grasp.side!r}")
    return {
        "sample": sample,
        "side": grasp.side,
        "hand": grasp.hand,
        "pose": finite_numbers(grasp.pose, f"{where}: pose", POSE_DIM, MAX_ANGLE_RAD).tolist(),
        "shape": finite_numbers(grasp.shape, f"{where}: shape", bound=MAX_SHAPE).tolist(),
        "trans": finite_numbers(grasp.trans, f"{where}: trans", 3, MAX_TRANSLATION_M).tolist(),
        "scores": {str(k): (float(v) if math.isfinite(float(v)) else None) for k, v in grasp.scores.items()},
    }


def _maps_text(maps: ContactMaps) -> str:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **{name: np.asarray(getattr(maps, name)) for name in MAP_ARRAYS})
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _maps_from_text(text: Any, where: str) -> ContactMaps:
    try:
        with np.load(io.BytesIO(base64.b64decode(str(text), validate=True)), allow_pickle=False) as data:
            arrays = {name: data[name] for name in MAP_ARRAYS}
    except (binascii.Error, ValueError, KeyError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise CgenError(f"{where}: maps are not a readable array archive ({exc})") from None
    n = len(arrays["points"])
    shapes = {"points": (n, 3), "normals": (n, 3), "contact": (n,), "part": (n,), "direction": (n, 3)}
    for name, shape in shapes.items():
        value = arrays[name]
        if value.shape != shape or value.dtype.kind not in "fiu" or not np.isfinite(value).all():
            raise CgenError(f"{where}: maps {name} must be {shape} finite numbers, got {value.shape} {value.dtype}")
    if arrays["part"].dtype.kind not in "iu" or n == 0 or arrays["part"].min() < 0 or arrays["part"].max() >= NUM_JOINTS:
        raise CgenError(f"{where}: maps part must hold part numbers 0 to {NUM_JOINTS - 1} for at least one point")
    return ContactMaps(**arrays)


def write_params(path: str | os.PathLike, grasps: Sequence[Grasp], extra: dict[str, Any] | None = None,
                 with_maps: bool = False) -> Path:
    """Write ``grasps`` (and the caller's ``extra`` metadata) to ``path`` atomically;
    ``with_maps``: each grasp's contact maps too, where it has them."""
    sample_of = {i: k for k, group in enumerate(sample_groups(grasps)) for i in group}
    records = [_grasp_record(i, sample_of[i], g) for i, g in enumerate(grasps)]
    if with_maps:
        for record, grasp in zip(records, grasps):
            if grasp.maps is not None:
                record["maps"] = _maps_text(grasp.maps)
    document: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "layout": LAYOUT,
        "grasps": records,
    }
    if extra:
        document["extra"] = extra
    try:
        text = json.dumps(document, indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise CgenError(f"{path}: extra metadata is not plain JSON ({exc})") from exc
    with atomic_write(path, "w") as handle:
        handle.write(text + "\n")
    return Path(path)


def _check_header(data: dict[str, Any], source: str) -> list[Any]:
    check_header(data, source, FORMAT, VERSION, "grasp")
    if data.get("layout") != LAYOUT:
        raise CgenError(f"{source}: pose layout {data.get('layout')!r} is not supported (expected {LAYOUT!r})")
    records = data.get("grasps")
    if not isinstance(records, list):
        raise CgenError(f"{source}: 'grasps' must be a list")
    return records


def _scores(values: Any, where: str) -> dict[str, float]:
    if not isinstance(values, dict):
        raise CgenError(f"{where}: scores must be an object of name: number")
    scores = {}
    for name, value in values.items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise CgenError(f"{where}: score {name!r} must be a number or null")
        scores[name] = math.nan if value is None else float(value)
    return scores


def _grasp_from_record(record: Any, where: str) -> Grasp:
    if not isinstance(record, dict):
        raise CgenError(f"{where}: must be a JSON object")
    missing = [k for k in ("side", "pose", "shape", "trans") if k not in record]
    if missing:
        raise CgenError(f"{where}: missing {', '.join(missing)}")
    if record["side"] not in SIDES:
        raise CgenError(f"{where}: side must be 'right' or 'left', got {record['side']!r}")
    hand = record.get("hand", "builtin")
    if not isinstance(hand, str):
        raise CgenError(f"{where}: hand must be a name such as 'builtin' or 'mano'")
    return Grasp(
        side=record["side"],
        pose=finite_numbers(record["pose"], f"{where}: pose", POSE_DIM, MAX_ANGLE_RAD),
        shape=finite_numbers(record["shape"], f"{where}: shape", bound=MAX_SHAPE),
        trans=finite_numbers(record["trans"], f"{where}: trans", 3, MAX_TRANSLATION_M),
        hand=hand,
        maps=_maps_from_text(record["maps"], where) if "maps" in record else None,
        scores=_scores(record.get("scores", {}), where),
    )


def _read_document(path: str | os.PathLike) -> dict[str, Any]:
    return read_json(Path(path), "grasp parameters")


def read_params(path: str | os.PathLike) -> list[Grasp]:
    """The grasps of a file written by :func:`write_params`; any problem is one CgenError line."""
    records = _check_header(_read_document(path), str(path))
    grasps = [_grasp_from_record(r, f"{path}: grasp {i}") for i, r in enumerate(records)]
    # a right and a left record of one sample number are a pair again
    for i in range(1, len(grasps)):
        a, b = records[i - 1], records[i]
        if (isinstance(a, dict) and isinstance(b, dict) and isinstance(a.get("sample"), int)
                and a.get("sample") == b.get("sample") and (a["side"], b["side"]) == ("right", "left")):
            grasps[i - 1].sample = grasps[i].sample = a["sample"]
    return grasps


def read_extra(path: str | os.PathLike) -> dict[str, Any]:
    """The caller's ``extra`` metadata of a grasp file (empty when none was written)."""
    data = _read_document(path)
    _check_header(data, str(path))
    extra = data.get("extra", {})
    return extra if isinstance(extra, dict) else {}
