"""Animated glTF 2.0 (GLB): one sample as game engines and web viewers take it.

One file holds the object (``COLOR_0`` carries the contact colouring), the hand rigged as in
the USD stage (21 joint nodes along the fingers, named by the naming preset, the five tips
unweighted), skinned with four influences per vertex, its skin material, and one animation
"grasp": the open approach, the grasp, the optional lift (the object's node rises with the
hand) and the hold. glTF is Y-up and in metres, the tool's own frame, so no axis change is
applied whatever the export preset; the preset gives the timeline and the joint names.

glTF attributes are per vertex, so the hand's vertices are split where its UV map has a
seam; every copy keeps its original's position and weights. Written with
:func:`cgen_tool.core.atomic.atomic_write`; the file is checked by the Khronos validator in
the tests.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cgen_tool.core.atomic import atomic_write
from cgen_tool.core.errors import CgenError
from cgen_tool.core.geometry import vertex_normals
from cgen_tool.core.hand_layout import NUM_JOINTS
from cgen_tool.core.types import Grasp, ObjectMesh
from exporters.animation import (START_FRAME, check_open_pose, hand_sample, keyed_frames, lift_offsets, quaternions,
                                 resolve_settings)
from exporters.looks import OBJECT_GREY, SKIN_TONE, object_colors
from exporters.rig import RIG_PARENTS, joint_names, top_influences

if TYPE_CHECKING:
    from cgen_tool.hand.model import HandModel

_FLOAT, _UINT16, _UINT32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


class _Buffer:
    """The binary chunk and the accessors that view it."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def add(self, array: np.ndarray, component: int, target: int | None = None, bounds: bool = False) -> int:
        """``array [N, k]`` (or ``[N]``) appended 4-byte aligned; returns its accessor index."""
        array = np.ascontiguousarray(array, {_FLOAT: np.float32, _UINT16: np.uint16, _UINT32: np.uint32}[component])
        count, width = array.shape[0], int(np.prod(array.shape[1:])) if array.ndim > 1 else 1
        self.data += b"\0" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": array.nbytes}
        if target is not None:
            view["target"] = target
        self.data += array.tobytes()
        self.views.append(view)
        accessor = {"bufferView": len(self.views) - 1, "componentType": component, "count": count,
                    "type": _TYPES[width]}
        if bounds:
            flat = array.reshape(count, width)
            accessor["min"], accessor["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def _xyzw(quats_wxyz: np.ndarray) -> np.ndarray:
    return np.concatenate([quats_wxyz[..., 1:], quats_wxyz[..., :1]], -1)


def split_seams(faces: np.ndarray, face_uv: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """One glTF vertex per distinct (vertex, uv) corner: ``(source vertex [N], uv index [N])``
    and the new faces, as ``(corners, faces)`` where ``corners [N, 2]``."""
    if face_uv is None:
        return np.stack([np.arange(faces.max() + 1), np.zeros(faces.max() + 1, np.int64)], 1), faces
    pairs = np.stack([faces.reshape(-1), face_uv.reshape(-1)], 1)
    corners, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return corners, inverse.reshape(faces.shape)


def glb_bytes(document: dict[str, Any], binary: bytes) -> bytes:
    """The GLB container: header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
    text = json.dumps(document, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(text), 0x4E4F534A) + text
            + struct.pack("<II", len(binary), 0x004E4942) + binary)


def build_glb(obj: ObjectMesh, grasp: Grasp, hand: HandModel, preset: str | Mapping[str, Any] = "blender",
              fps: float | None = None, approach_frames: int | None = None, hold_frames: int | None = None,
              open_pose: np.ndarray | None = None, *, lift_frames: int | None = None, naming: str | None = None,
              contact: Sequence[Grasp] = ()) -> bytes:
    """The GLB of one sample (see the module notes); ``contact``: the grasps whose first
    contact map colours the object (as in the stage)."""
    settings = resolve_settings(preset, fps, approach_frames, hold_frames, lift_frames, naming)
    hand.check_fits(grasp, "grasp")
    sample = hand_sample(grasp, hand, check_open_pose(open_pose), settings)
    rig, buffer = sample.rig, _Buffer()
    title = "Right" if grasp.side == "right" else "Left"

    # the object
    object_faces = np.asarray(obj.faces, np.int64)
    object_vertices = np.asarray(obj.vertices, np.float64)
    colours = object_colors(obj, contact)
    if colours is None:
        colours = np.broadcast_to(OBJECT_GREY, object_vertices.shape)
    object_mesh = {"name": obj.name or "object", "primitives": [{
        "attributes": {"POSITION": buffer.add(object_vertices, _FLOAT, _ARRAY_BUFFER, bounds=True),
                       "NORMAL": buffer.add(vertex_normals(object_vertices, object_faces), _FLOAT, _ARRAY_BUFFER),
                       "COLOR_0": buffer.add(colours, _FLOAT, _ARRAY_BUFFER)},
        "indices": buffer.add(object_faces.reshape(-1), _UINT32, _ELEMENT_ARRAY_BUFFER), "material": 0}]}

    # the hand at rest, split at UV seams
    asset = hand.asset
    corners, faces = split_seams(np.asarray(asset.faces, np.int64), asset.face_uv)
    source = corners[:, 0]
    rest = sample.rest_vertices[source]
    indices, weights = top_influences(np.asarray(asset.weights, np.float64))
    indices = np.where(weights > 0, indices, 0)         # an unused influence names joint 0, as glTF asks
    attributes = {"POSITION": buffer.add(rest, _FLOAT, _ARRAY_BUFFER, bounds=True),
                  "NORMAL": buffer.add(vertex_normals(sample.rest_vertices, np.asarray(asset.faces))[source], _FLOAT,
                                       _ARRAY_BUFFER),
                  "JOINTS_0": buffer.add(indices[source], _UINT16, _ARRAY_BUFFER),
                  "WEIGHTS_0": buffer.add(weights[source], _FLOAT, _ARRAY_BUFFER)}
    if asset.uv is not None:
        uv = np.asarray(asset.uv, np.float64)[corners[:, 1]]
        attributes["TEXCOORD_0"] = buffer.add(np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1), _FLOAT, _ARRAY_BUFFER)
    hand_mesh = {"name": f"{title}HandMesh", "primitives": [{
        "attributes": attributes, "indices": buffer.add(faces.reshape(-1), _UINT32, _ELEMENT_ARRAY_BUFFER),
        "material": 1}]}

    # nodes: 0 the object, 1 the hand (its joints' root), 2 the skinned mesh (a root node, as glTF asks), 3.. the joints
    first_joint = 3
    names = joint_names(grasp.side, settings.naming)
    rest_rotations = rig.rest_rotations()
    offsets = rig.offsets
    nodes: list[dict[str, Any]] = [{"name": obj.name or "object", "mesh": 0},
                                   {"name": f"{title}Hand", "children": [first_joint]},
                                   {"name": f"{title}HandMesh", "mesh": 1, "skin": 0}]
    for j, name in enumerate(names):
        node = {"name": name, "translation": offsets[j].tolist(),
                "rotation": _xyzw(quaternions(rest_rotations[j])).tolist()}
        children = [first_joint + c for c, parent in enumerate(RIG_PARENTS) if parent == j]
        if children:
            node["children"] = children
        nodes.append(node)
    bind = np.tile(np.eye(4), (len(names), 1, 1))
    bind[:, :3, :3], bind[:, :3, 3] = rig.frames, rig.positions
    inverse_binds = np.linalg.inv(bind).transpose(0, 2, 1)          # glTF stores matrices column-major
    skin = {"joints": list(range(first_joint, first_joint + len(names))), "skeleton": first_joint,
            "inverseBindMatrices": buffer.add(inverse_binds.reshape(len(names), 16), _FLOAT)}

    # the animation: keyed frames, then one key at the end of the hold so players know the length
    frames = keyed_frames(settings).astype(np.float64)
    holds = settings.end_frame > frames[-1]
    times = (np.append(frames, settings.end_frame) if holds else frames) - START_FRAME
    times = times / settings.fps
    extend = (lambda a: np.concatenate([a, a[-1:]])) if holds else (lambda a: a)  # noqa: E731
    time_accessor = buffer.add(times, _FLOAT, bounds=True)
    local = rig.local_rotations(sample.rotations)
    samplers, channels = [], []

    def channel(node: int, path: str, values: np.ndarray) -> None:
        samplers.append({"input": time_accessor, "output": buffer.add(extend(values), _FLOAT), "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    for j in range(NUM_JOINTS):
        channel(first_joint + j, "rotation", _xyzw(quaternions(local[:, j])))
    channel(first_joint, "translation", sample.roots)
    if settings.lift_frames:
        channel(0, "translation", lift_offsets(settings))

    document = {
        "asset": {"version": "2.0", "generator": "cgen-tool"},
        "scene": 0, "scenes": [{"nodes": [0, 1, 2]}], "nodes": nodes, "meshes": [object_mesh, hand_mesh],
        "skins": [skin],
        "materials": [
            {"name": "ContactMaterial", "pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0.0,
                                                                 "roughnessFactor": 0.6}},
            {"name": "SkinMaterial", "pbrMetallicRoughness": {"baseColorFactor": [*SKIN_TONE, 1.0], "metallicFactor": 0.0,
                                                              "roughnessFactor": 0.55}}],
        "animations": [{"name": "grasp", "samplers": samplers, "channels": channels}],
        "accessors": buffer.accessors, "bufferViews": buffer.views, "buffers": [{"byteLength": len(buffer.data)}],
    }
    return glb_bytes(document, bytes(buffer.data))


def export_animated_glb(path: str | os.PathLike, obj: ObjectMesh, grasp: Grasp, hand: HandModel,
                        preset: str | Mapping[str, Any] = "blender", fps: float | None = None,
                        approach_frames: int | None = None, hold_frames: int | None = None,
                        open_pose: np.ndarray | None = None, **options: Any) -> Path:
    """Write :func:`build_glb`'s file to ``path`` (``.glb``); nothing is written on an error."""
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise CgenError(f"{path}: an animated glTF is written as .glb, not {path.suffix or '(no suffix)'!r}")
    data = build_glb(obj, grasp, hand, preset, fps, approach_frames, hold_frames, open_pose, **options)
    with atomic_write(path) as handle:
        handle.write(data)
    return path
