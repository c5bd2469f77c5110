"""From synthesised grasps (parameters) to the maps cache the CVAE trains on.

Grasps are stored as parameters; their maps (C, P, D on the object's 2048 points) are
recomputed here with the hand SDF, in batches, and written as one ``.npz``
(:class:`cgen_tool.learn.training.MapsCache`), with each object's points about the centre
generation takes them about (:func:`~cgen_tool.core.geometry.bounding_box_centre`): the maps do
not change when the whole scene moves, but the network's input does. Objects, not grasps,
are split into train and validation, so the validation loss is measured on objects the
model never saw. ``keep`` trains on a chosen part of the grasps only: ``maps --hold-labels``
keeps those that held in every direction (:mod:`cgen_tool.synth.hold_labels`).
"""

from __future__ import annotations

from pathlib import Path
from collections.abc import Callable, Iterator, Mapping

import zipfile

import numpy as np
import torch

from cgen_tool.contact.maps import compute_maps, compute_pair_maps
from cgen_tool.core.errors import CgenError, one_line
from cgen_tool.core.geometry import bounding_box_centre
from cgen_tool.core.hand_layout import MIRROR, POSE_DIM, mirror_pose
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.sdf import PiecewiseHandSDF
from cgen_tool.hand.sdf_cache import cached_hand_sdf
from cgen_tool.learn.training import MapsCache


OBJECT_KEYS = ("name", "points", "normals", "params")


def _object_files(folder: Path) -> list[Path]:
    files = sorted(p for p in Path(folder).glob("*.npz") if not p.name.startswith("."))
    if not files:
        raise CgenError(f"{folder}: no synthesised objects (*.npz) found")
    return files


def _read_object_file(path: Path, keys: tuple[str, ...] = OBJECT_KEYS) -> dict[str, np.ndarray]:
    """Those of ``keys`` that one object file of a dataset holds, or a one-line error naming it."""
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in OBJECT_KEYS if k not in data.files]
            if missing:
                raise CgenError(f"{path}: not an object file of a grasp dataset (no {', '.join(missing)})")
            return {k: data[k] for k in keys if k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise CgenError(f"{path}: cannot read this object file ({one_line(exc)})") from exc


def read_object_grasps(folder: Path) -> Iterator[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """``(name, points [N,3], normals [N,3], params [K, 48 + S + 3])`` for each object with grasps."""
    for path in _object_files(folder):
        data = _read_object_file(path)
        if len(data["params"]):
            yield str(data["name"]), data["points"], data["normals"], data["params"]


def dataset_hand(folder: Path, mano_dir: Path | None = None) -> HandModel:
    """The hand a folder's grasps are parameters of: the built-in one, or MANO for files
    marked ``hand = "mano"`` (:mod:`cgen_tool.synth.grab`). One kind per cache: direction maps
    live in the hand's rest axes, and the two hands' axes differ."""
    kinds = set()
    for path in _object_files(folder):
        data = _read_object_file(path, ("params", "hand"))
        if len(data["params"]):
            kinds.add(str(data["hand"]) if "hand" in data else "builtin")
    if not kinds:
        raise CgenError(f"{folder}: no object in this dataset has any grasps")
    if len(kinds) > 1:
        raise CgenError(f"{folder}: mixes grasps of different hands ({', '.join(sorted(kinds))}); build one cache per hand")
    if kinds == {"mano"}:
        if mano_dir is None:
            raise CgenError(f"{folder}: holds MANO grasps (grab-import); pass mano_dir, the folder with MANO_RIGHT.pkl")
        from cgen_tool.hand.mano import load_mano_asset

        return HandModel(load_mano_asset(Path(mano_dir), "right"))
    return HandModel.builtin("right")


def check_filter(folder: Path, keep: Mapping[str, np.ndarray]) -> tuple[int, int, int]:
    """``(kept, marked, unnamed)``: how many grasps ``keep`` (``{object name: [grasps] bool}``)
    keeps of those it marks, and how many objects with grasps it has no entry for. Checked
    before any map is computed, so labels of another dataset fail at once."""
    kept = marked = unnamed = 0
    for path in _object_files(folder):
        data = _read_object_file(path, ("name", "params"))
        name, count = str(data["name"]), len(data["params"])
        if name not in keep:
            unnamed += count > 0
            continue
        mask = np.asarray(keep[name], bool)
        if mask.shape != (count,):
            raise CgenError(f"{path}: {name}: {count} grasps, but the filter has {mask.size} "
                            "(labels of another dataset?)")
        marked += count
        kept += int(mask.sum())
    if not kept:
        raise CgenError(f"{folder}: the filter keeps no grasp of this dataset")
    return kept, marked, unnamed


def build_maps_cache(folder: Path, out_path: Path, val_fraction: float = 0.1, seed: int = 0,
                     batch: int = 16, mano_dir: Path | None = None, progress: bool = False,
                     keep: Mapping[str, np.ndarray] | None = None,
                     log: Callable[[str], None] | None = None) -> MapsCache:
    """Write the maps of every grasp in ``folder`` to ``out_path``; with ``keep``
    (``{object name: [grasps] bool}``) of its marked grasps only, objects it has no entry for left
    out, and ``log`` told how many (:func:`check_filter`)."""
    hand = dataset_hand(folder, mano_dir)
    if keep is not None:
        kept, marked, unnamed = check_filter(folder, keep)
        if log is not None:
            log(f"the filter keeps {kept} of the {marked} grasps it marks; "
                f"{unnamed} {'object' if unnamed == 1 else 'objects'} without an entry left out")
    s = hand.shape_dim
    default = hand.default_shape()[0].numpy()
    sdfs: dict[bytes, PiecewiseHandSDF] = {}

    def sdf_for(shape: np.ndarray) -> PiecewiseHandSDF:
        """The part SDFs at a grasp's own shape (imported hands differ per subject); a few kept."""
        key = shape.astype(np.float64).tobytes()
        if key not in sdfs:
            if len(sdfs) >= 16:
                sdfs.pop(next(iter(sdfs)))
            same = np.array_equal(shape, default)
            sdfs[key] = cached_hand_sdf(hand, None if same else torch.as_tensor(shape, dtype=hand.dtype)[None])
        return sdfs[key]

    arrays: dict[str, list[np.ndarray]] = {k: [] for k in ("points", "normals", "contact", "part", "direction", "object_id")}
    names = []
    objects = read_object_grasps(folder)
    total = len(_object_files(folder))
    if progress and total:
        from tqdm import tqdm

        objects = tqdm(objects, total=total, desc="maps", unit="object", dynamic_ncols=True)
    if keep is not None:
        objects = ((name, points, normals, params[np.asarray(keep[name], bool)])
                   for name, points, normals, params in objects if name in keep and np.any(keep[name]))
    width = POSE_DIM + s + 3
    pairs = None        # a two-hand dataset: each row the right hand's values, then the left's
    for obj_id, (name, points, normals, params) in enumerate(objects):
        names.append(name)
        if pairs is None:
            pairs = params.shape[1] == 2 * width
        if params.shape[1] != (2 if pairs else 1) * width:
            raise CgenError(f"{folder}: {name}: params have {params.shape[1]} columns, the hand needs {width}"
                            + (f" (a pair {2 * width})" if pairs else ""))
        shapes_of = (params[:, POSE_DIM:POSE_DIM + s], params[:, width + POSE_DIM:width + POSE_DIM + s])
        if pairs and not np.array_equal(*shapes_of):
            raise CgenError(f"{folder}: {name}: the two hands of a pair have different shapes; pairs need one")
        pts = torch.as_tensor(points, dtype=hand.dtype)
        centre = bounding_box_centre(points)
        shapes = params[:, POSE_DIM:POSE_DIM + s]
        start = 0   # batches end where the shape changes: one SDF per batch
        while start < len(params):
            same = (shapes[start:start + batch] == shapes[start]).all(1)
            stop = start + (len(same) if same.all() else int(same.argmin()))
            p = torch.as_tensor(params[start:stop], dtype=hand.dtype)
            with torch.no_grad():
                posed = hand.skin(p[:, :POSE_DIM], p[:, POSE_DIM:POSE_DIM + s], p[:, POSE_DIM + s:width])
                if pairs:
                    left = p[:, width:]
                    mirrored = hand.skin(torch.as_tensor(mirror_pose(left[:, :POSE_DIM].numpy()), dtype=hand.dtype),
                                         left[:, POSE_DIM:POSE_DIM + s],
                                         left[:, POSE_DIM + s:] @ torch.as_tensor(MIRROR, dtype=hand.dtype))
                    contact, part, direction = compute_pair_maps(pts.expand(len(p), -1, -1), posed, mirrored,
                                                                 sdf_for(shapes[start]))
                else:
                    contact, part, direction = compute_maps(pts.expand(len(p), -1, -1), posed, sdf_for(shapes[start]))
            start = stop
            k = len(p)
            arrays["points"].append(np.broadcast_to(points - centre, (k, *points.shape)))
            arrays["normals"].append(np.broadcast_to(normals, (k, *normals.shape)))
            arrays["contact"].append(contact.numpy())
            arrays["part"].append(part.numpy())
            arrays["direction"].append(direction.numpy())
            arrays["object_id"].append(np.full(k, obj_id))
    data = {k: np.concatenate(v) for k, v in arrays.items()}
    rng = np.random.default_rng(seed)
    val_objects = set(rng.permutation(len(names))[:validation_count(len(names), val_fraction)].tolist())
    split = np.array(["val" if o in val_objects else "train" for o in data["object_id"]])
    cache = MapsCache(**data, split=split, source=str(out_path), n_parts=32 if pairs else 16)
    cache.save(out_path)
    return cache


def validation_count(n_objects: int, val_fraction: float) -> int:
    """How many objects to hold out: at least one when asked for any, never all of them."""
    if val_fraction <= 0 or n_objects < 2:
        return 0
    return min(max(1, round(val_fraction * n_objects)), n_objects - 1)
