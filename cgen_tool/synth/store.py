"""Synthesised training data on disk: one ``.npz`` per object and a manifest, resumable.

Layout of a dataset folder (``cgen-tool synth --out DIR``)::

    DIR/manifest.json        what was asked for, and per object: done / failed, counts, timings
    DIR/<object>.npz         one per finished object (``/`` in library names becomes ``__``)

Each object file holds

    name          the object's name (str)
    spec          how to rebuild its mesh, JSON (library entry, file, ...)
    points        [2048, 3] float32  surface samples, metres, the object's own frame
    normals       [2048, 3] float32  their outward unit normals
    params        [K, 48 + S + 3] float32  per grasp: pose (MANO layout axis-angle), shape, translation
                  (a two-hand dataset, ``settings.side == "two"``: [K, 2 (48 + S + 3)], the right
                  hand's then the left hand's)
    templates     [K] str  the taxonomy template each grasp was closed from
    scores        [K, M] float32  quality scores, named by
    score_names   [M] str  (see :data:`cgen_tool.synth.synthesiser.SCORE_NAMES`)
    seed          the object's seed

Grasps are right hands stored as parameters only; maps and meshes are recomputed from
them (``cgen_tool.learn.maps_build``). Object files and the manifest are written
atomically; :mod:`cgen_tool.synth.runner` fills a folder, resumably.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cgen_tool.core import manifest as manifest_file
from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.errors import CgenError

if TYPE_CHECKING:
    from cgen_tool.core.types import Grasp, ObjectMesh

FORMAT = "cgen-synth/1"
MANIFEST = "manifest.json"
N_POINTS = 2048


# ------------------------------------------------------------------------- object specs

def file_name(name: str) -> str:
    """The object file of an object name: ``bottle/7`` -> ``bottle__7.npz``."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name.replace("/", "__"))
    return f"{safe}.npz"


def resolve_objects(items: list[str]) -> list[dict[str, Any]]:
    """Object specs from command-line items, in order, without duplicates.

    Each item is a library split (``train``, ``val``; ``two``, ``two_val`` for two hands), a
    split with a count spread over its families (``train:200``), a library entry (``bottle/7``, ``pybullet/mug``), a
    mesh file, a folder of mesh files, or posed hands (``hands:300``, ``hands_val:50``:
    :mod:`cgen_tool.synth.hand_objects`). A spec is a small JSON-able dict:
    ``{"name", "kind": "library" | "file" | "hand", ...}``.
    """
    from cgen_tool.objects import library as library_module
    from cgen_tool.objects.loading import SUPPORTED_SUFFIXES

    specs: list[dict[str, Any]] = []
    for item in items:
        split, _, count = item.partition(":")
        if split in ("hands", "hands_val"):
            from cgen_tool.synth.hand_objects import hand_specs

            if not count.isdigit():
                raise CgenError(f"--objects {item}: say how many posed hands, e.g. {split}:300")
            specs += hand_specs(split, int(count))
            continue
        if split in library_module.SPLITS:
            chosen = library_module.library(split)
            if count:
                try:
                    n = int(count)
                except ValueError:
                    raise CgenError(f"--objects {item}: the count after ':' must be a whole number")
                chosen = library_module.spread_over_families(chosen, n)
            specs += [{"name": s.name, "kind": "library"} for s in chosen]
            continue
        path = Path(item)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in SUPPORTED_SUFFIXES)
            if not files:
                raise CgenError(f"{path}: no mesh files ({', '.join(SUPPORTED_SUFFIXES)}) in this folder")
            specs += [{"name": p.stem, "kind": "file", "path": str(p.resolve())} for p in files]
        elif path.suffix.lower() in SUPPORTED_SUFFIXES or path.exists():
            specs.append({"name": path.stem, "kind": "file", "path": str(path.resolve())})
        elif library_module.library_entry(item) is not None:
            specs.append({"name": item, "kind": "library"})
        else:
            raise CgenError(f"--objects {item}: not a split ({', '.join(library_module.SPLITS)}), posed hands "
                            "(hands:N), a library entry or a mesh file")
    seen: set[str] = set()
    unique = []
    for spec in specs:
        if spec["name"] in seen:
            continue
        seen.add(spec["name"])
        unique.append(spec)
    return unique


def build_mesh(spec: dict[str, Any]) -> ObjectMesh:
    """The :class:`ObjectMesh` of a spec; :class:`CgenError` naming the object if it cannot be read."""
    if spec["kind"] == "library":
        from cgen_tool.objects.library import build_object, library_entry

        entry = library_entry(spec["name"])
        if entry is None:
            raise CgenError(f"{spec['name']}: not in the object library")
        mesh = build_object(entry)
        mesh.name = spec["name"]
        return mesh
    if spec["kind"] == "file":
        from cgen_tool.objects.loading import load_object

        loaded = load_object(spec["path"], units=spec.get("units"))
        return loaded.mesh
    if spec["kind"] == "hand":
        from cgen_tool.synth.hand_objects import posed_hand_object

        return posed_hand_object(spec)
    raise CgenError(f"{spec.get('name')}: unknown object kind {spec.get('kind')!r}")


def object_seed(seed: int, name: str) -> int:
    """The per-object seed: independent of the order objects run in."""
    return zlib.crc32(f"{seed}:{name}".encode())


def write_object(out_dir: Path, spec: dict[str, Any], mesh: ObjectMesh, own_seed: int, params: np.ndarray,
                 templates: list[str], scores: np.ndarray, hand: str = "builtin") -> Path:
    """One object file, atomically; its surface points are sampled here with the object's own
    seed, so a file rebuilt from a checkpoint has the points the synthesis run wrote. ``hand``
    names the model the grasps are parameters of (a file of MANO grasps says so)."""
    from cgen_tool.objects.loading import sample_surface
    from cgen_tool.synth.synthesiser import SCORE_NAMES

    points, normals = sample_surface(mesh, N_POINTS, seed=own_seed)
    target = out_dir / file_name(spec["name"])
    with atomic_write(target) as handle:
        np.savez_compressed(
            handle, name=np.array(spec["name"]), spec=np.array(json.dumps(spec)),
            points=points.astype(np.float32), normals=normals.astype(np.float32),
            params=np.asarray(params, np.float32), templates=np.array(templates, dtype=str),
            scores=np.asarray(scores, np.float32), score_names=np.array(SCORE_NAMES), seed=np.array(own_seed),
            **({} if hand == "builtin" else {"hand": np.array(hand)}),
        )
    return target


# ------------------------------------------------------------------------------ manifest

def params_width(settings: dict[str, Any]) -> int:
    """Values per stored row: a grasp's pose | shape | trans, or a pair's right hand's then its left's."""
    one = 48 + int(settings["shape_dim"]) + 3
    return 2 * one if settings.get("side") == "two" else one


def read_manifest(out_dir: Path) -> dict[str, Any] | None:
    """A dataset folder's manifest, or None for a folder that has none yet."""
    return manifest_file.read_manifest(Path(out_dir) / MANIFEST, FORMAT, "synthesis")


def write_manifest(out_dir: Path, manifest: dict[str, Any]) -> None:
    """The manifest with its totals brought up to date, written atomically."""
    done = [o for o in manifest["objects"].values() if o.get("status") == "done"]
    manifest["totals"] = {
        "objects": len(manifest["objects"]),
        "done": len(done),
        "failed": sum(o.get("status") == "failed" for o in manifest["objects"].values()),
        "grasps": sum(o.get("grasps", 0) for o in done),
        "seconds": round(sum(o.get("seconds", 0.0) for o in manifest["objects"].values()), 1),
    }
    manifest_file.write_manifest(Path(out_dir) / MANIFEST, manifest)


def differing_settings(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The keys two runs' settings disagree on, for a message that says what to change."""
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


# ------------------------------------------------------------------------------- reading

def read_object(path: Path) -> dict[str, Any]:
    """One object file as a dict of arrays (``spec`` decoded)."""
    with np.load(path, allow_pickle=False) as data:
        out = {k: data[k] for k in data.files}
    out["name"] = str(out["name"])
    out["spec"] = json.loads(str(out["spec"])) if "spec" in out else {}
    out["templates"] = [str(t) for t in out["templates"]]
    out["score_names"] = [str(s) for s in out.get("score_names", [])]
    return out


def iter_objects(out_dir: Path) -> Iterator[dict[str, Any]]:
    """The finished objects of a dataset folder, in manifest order."""
    manifest = read_manifest(out_dir)
    if manifest is None:
        raise CgenError(f"{out_dir}: no {MANIFEST}; not a synthesis folder")
    for name, record in manifest["objects"].items():
        if record.get("status") == "done" and (Path(out_dir) / record["file"]).exists():
            yield read_object(Path(out_dir) / record["file"])


def write_grasp_arrays(path: Path, grasps: list["Grasp"], **extra: float) -> None:
    """Grasps as ``pose``, ``shape``, ``trans``, ``side`` and ``sample`` (-1: a sample alone)
    arrays (and ``extra`` values) in one ``.npz``, whole or not at all: how generated grasps,
    one-hand or two-hand pairs, are kept between runs."""
    with atomic_write(path) as handle:
        np.savez(handle, pose=np.stack([g.pose for g in grasps]), shape=np.stack([g.shape for g in grasps]),
                 trans=np.stack([g.trans for g in grasps]), side=np.array([g.side for g in grasps]),
                 sample=np.array([-1 if g.sample is None else g.sample for g in grasps]), **extra)


def read_grasp_arrays(path: Path) -> tuple[list["Grasp"], dict[str, np.ndarray]] | None:
    """The grasps :func:`write_grasp_arrays` stored at ``path`` and its extra values, or
    None when nothing is stored there. (Files from before sides were stored hold right hands.)"""
    from cgen_tool.core.types import Grasp

    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as data:
        n = len(data["pose"])
        sides = data["side"] if "side" in data.files else np.full(n, "right")
        samples = data["sample"] if "sample" in data.files else np.full(n, -1)
        grasps = [Grasp(str(side), p, s, t, sample=None if k < 0 else int(k))
                  for p, s, t, side, k in zip(data["pose"], data["shape"], data["trans"], sides, samples)]
        return grasps, {k: data[k] for k in data.files if k not in ("pose", "shape", "trans", "side", "sample")}


def row_grasps(row: np.ndarray, shape_dim: int, sample: int | None = None) -> list[Grasp]:
    """The grasps of one stored params row (:func:`params_width`): a right hand, or a two-hand
    pair's right then left hand (a row twice as wide), both numbered ``sample``."""
    from cgen_tool.core.types import Grasp
    from cgen_tool.core.hand_layout import POSE_DIM

    row = np.asarray(row, dtype=np.float64)
    width, s = POSE_DIM + shape_dim + 3, POSE_DIM + shape_dim
    if len(row) not in (width, 2 * width):
        raise CgenError(f"a stored grasp row has {len(row)} values, not {width} or {2 * width}")
    return [Grasp(side, p[:POSE_DIM], p[POSE_DIM:s], p[s:], sample=sample)
            for side, p in zip(("right", "left"), (row[:width], row[width:]) if len(row) > width else (row,))]


def _dataset_settings(out_dir: Path, two: bool) -> dict[str, Any]:
    """The settings of a finished dataset of one-hand grasps or (``two``) two-hand pairs."""
    manifest = read_manifest(out_dir)
    if manifest is None:
        raise CgenError(f"{out_dir}: no {MANIFEST}; not a synthesis folder")
    if (manifest["settings"].get("side") == "two") != two:
        raise CgenError(f"{out_dir}: a {'one' if two else 'two'}-hand dataset; this reads "
                        f"{'two-hand pairs' if two else 'one-hand grasps'}")
    return manifest["settings"]


def object_pairs(out_dir: Path, per_object: int | None = None
                 ) -> Iterator[tuple[str, ObjectMesh, list[tuple[Grasp, Grasp]]]]:
    """``(name, ObjectMesh, [(right Grasp, left Grasp)])`` per finished object of a two-hand
    dataset (``synth --hands two``): the object rebuilt from its spec and its first
    ``per_object`` pairs, each pair's two grasps numbered as its sample."""
    shape_dim = _dataset_settings(out_dir, two=True)["shape_dim"]
    for obj in iter_objects(out_dir):
        pairs = [tuple(row_grasps(row, shape_dim, k)) for k, row in enumerate(obj["params"][:per_object])]
        yield obj["name"], build_mesh(obj["spec"]), pairs


def object_grasps(out_dir: Path, per_object: int | None = None) -> Iterator[tuple[str, ObjectMesh, list[Grasp]]]:
    """``(name, ObjectMesh, [Grasp])`` per finished object, for :mod:`cgen_tool.evaluation.report`:
    the object rebuilt from its spec and its first ``per_object`` grasps (right hands)."""
    shape_dim = _dataset_settings(out_dir, two=False)["shape_dim"]
    for obj in iter_objects(out_dir):
        yield obj["name"], build_mesh(obj["spec"]), [row_grasps(row, shape_dim)[0] for row in obj["params"][:per_object]]


