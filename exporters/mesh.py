"""Posed meshes for artists: OBJ, PLY and GLB, chosen by the file's suffix.

Formats and what they carry (positions in metres, as inside the tool):

- ``.obj``: positions (8 decimals), vertex normals, vertex colours as the common
  ``v x y z r g b`` extension (read by Blender 4.x, MeshLab and trimesh; other readers
  ignore the extra numbers), and the UV map when given (``vt``, per face corner, so seams
  need no split vertices). No material file is written.
- ``.ply``: binary little-endian; float32 positions, normals, 8-bit RGBA vertex colours. PLY
  and the posed-mesh GLB carry no UVs: they hold them per vertex, which would split the
  vertices at the seams and break the hand's vertex order that tools index by.
- ``.glb``: binary glTF 2.0; float32 positions, normals (glTF viewers would otherwise
  shade flat), ``COLOR_0`` vertex colours. glTF is y-up and in metres; no axis
  conversion is applied here.

Every file is written through :func:`cgen_tool.core.atomic.atomic_write`, so an interrupted
batch never leaves a truncated mesh behind.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import trimesh
from trimesh.exchange.gltf import export_glb
from trimesh.exchange.ply import export_ply

from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.errors import CgenError

MeshArrays = tuple[np.ndarray, np.ndarray, np.ndarray | None]   # (vertices [V, 3], faces [F, 3], colors or None)
UVMap = tuple[np.ndarray, np.ndarray]   # (coordinates [U, 2], corners [F, 3]: each face corner's coordinate)


def _obj_bytes(mesh: trimesh.Trimesh, uv: UVMap | None = None) -> bytes:
    """What trimesh's OBJ exporter writes for a coloured mesh with normals (and UVs), formatted
    in one pass (about half its time: a batch writes two meshes a grasp)."""
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    table = vertices
    if mesh.visual.kind == "vertex":
        table = np.hstack([vertices, np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0])
    text = ["# cgen-tool\n",
            ("v" + " %.8f" * table.shape[1] + "\n") * len(table) % tuple(table.ravel()),
            "vn %.8f %.8f %.8f\n" * len(vertices) % tuple(np.asarray(mesh.vertex_normals).ravel())]
    if uv is None:
        text.append("f %d//%d %d//%d %d//%d\n" * len(faces) % tuple(np.repeat(faces + 1, 2, axis=1).ravel()))
    else:
        coordinates, corners = uv
        text.append("vt %.6f %.6f\n" * len(coordinates) % tuple(np.asarray(coordinates, np.float64).ravel()))
        triples = np.stack([faces + 1, np.asarray(corners) + 1, faces + 1], axis=2)          # v/vt/vn per corner
        text.append("f %d/%d/%d %d/%d/%d %d/%d/%d\n" * len(faces) % tuple(triples.ravel()))
    return "".join(text).encode("utf-8")


def _ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    return export_ply(mesh, encoding="binary", vertex_normal=True)


def _glb_bytes(mesh: trimesh.Trimesh) -> bytes:
    return export_glb(trimesh.Scene(mesh), include_normals=True)


_WRITERS: dict[str, Callable[[trimesh.Trimesh], bytes]] = {".obj": _obj_bytes, ".ply": _ply_bytes, ".glb": _glb_bytes}
SUPPORTED_SUFFIXES = tuple(_WRITERS)


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
               uv: UVMap | None = None) -> None:
    """Write one triangle mesh; the format follows the suffix (see the module notes).

    ``vertices [V, 3]`` metres, ``faces [F, 3]`` vertex indices, ``colors [V, 3|4]``
    as floats in 0..1 or uint8, or None; ``uv`` the UV map, kept by OBJ. Unknown suffixes
    raise :class:`CgenError` before anything is written.
    """
    path = Path(path)
    writer = _WRITERS.get(path.suffix.lower())
    if writer is None:
        supported = ", ".join(SUPPORTED_SUFFIXES)
        raise CgenError(f"{path}: unsupported mesh format {path.suffix or '(no suffix)'!r}; use one of {supported}")
    mesh = _trimesh(vertices, faces, colors)
    if uv is not None and (np.shape(uv[1]) != np.shape(faces) or np.max(uv[1]) >= len(uv[0])):
        raise ValueError(f"uv corners must be [{len(faces)}, 3] indices into {len(uv[0])} coordinates")
    data = _obj_bytes(mesh, uv) if writer is _obj_bytes else writer(mesh)
    with atomic_write(path) as handle:
        handle.write(data)


def write_scene_glb(path: str | os.PathLike, named_meshes: Mapping[str, MeshArrays]) -> None:
    """Write several meshes (e.g. ``{"object": ..., "right_hand": ...}``) as named nodes of one GLB.

    One file keeps hand and object registered to each other when an artist imports them.
    """
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise CgenError(f"{path}: a scene is written as .glb, not {path.suffix or '(no suffix)'!r}")
    if not named_meshes:
        raise ValueError("write_scene_glb needs at least one mesh")
    scene = trimesh.Scene()
    for name, (vertices, faces, colors) in named_meshes.items():
        scene.add_geometry(_trimesh(vertices, faces, colors), node_name=name, geom_name=name)
    data = export_glb(scene, include_normals=True)
    with atomic_write(path) as handle:
        handle.write(data)


def _trimesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> trimesh.Trimesh:
    """A trimesh that keeps the given vertex order (no merging), so indices stay meaningful."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be [V, 3], got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be [F, 3], got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"faces index vertices outside 0..{len(vertices) - 1}")
    return trimesh.Trimesh(vertices, faces, vertex_colors=_rgba8(colors, len(vertices)), process=False)


def _rgba8(colors: np.ndarray | None, n: int) -> np.ndarray | None:
    """``[V, 3|4]`` floats in 0..1 or uint8 -> ``[V, 4]`` uint8, or None."""
    if colors is None:
        return None
    colors = np.asarray(colors)
    if colors.ndim != 2 or colors.shape[0] != n or colors.shape[1] not in (3, 4):
        raise ValueError(f"colors must be [{n}, 3] or [{n}, 4], got {colors.shape}")
    if colors.dtype != np.uint8:
        colors = np.round(np.clip(colors.astype(np.float64), 0.0, 1.0) * 255).astype(np.uint8)
    if colors.shape[1] == 3:
        colors = np.concatenate([colors, np.full((n, 1), 255, np.uint8)], axis=1)
    return colors


def export_scene_glb(folder: Path, obj, grasps, hand_for) -> list[Path]:
    """The ``scene-glb`` exporter (:mod:`exporters.plugins`): the object and every posed hand
    as named nodes of one ``scene.glb``, registered to each other."""
    meshes: dict[str, MeshArrays] = {"object": (obj.vertices, obj.faces, None)}
    for k, grasp in enumerate(grasps):
        hand = hand_for(grasp.side)
        posed = hand.skin_grasp(grasp)
        meshes[f"hand_{k:03d}_{grasp.side}"] = (posed.vertices[0].numpy(), hand.faces.numpy(), None)
    path = Path(folder) / "scene.glb"
    write_scene_glb(path, meshes)
    return [path]
