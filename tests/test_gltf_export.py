"""Animated GLB: the Khronos validator reports no errors, and the file read back with a glTF
reader (pygltflib) holds the rig, the skin and the animation's keyframes, whose skinning
reproduces the tool's hands at the first, arrival and last frames."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import torch
import trimesh

from cgen_tool.core.errors import CgenError
from cgen_tool.core.rotations import axis_angle_to_matrix
from cgen_tool.core.types import ContactMaps, Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel
from exporters.gltf import export_animated_glb
from exporters.rig import joint_names
from exporters.animation import APPROACH_DISTANCE, LIFT_DISTANCE, palm_normal

VALIDATOR = Path(__file__).parent / "tools" / "gltf_validate.js"
NODE_MODULES = Path(sys.prefix) / "node" / "node_modules"     # where `make` installs gltf-validator
MM = 1e-3
FPS, APPROACH, HOLD = 24, 24, 12
COMPONENTS = {5126: np.float32, 5123: np.uint16, 5125: np.uint32, 5121: np.uint8}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


@pytest.fixture(scope="module")
def hands() -> dict[str, HandModel]:
    return {side: HandModel.builtin(side) for side in ("right", "left")}


def _grasp(hand: HandModel, seed: int) -> Grasp:
    generator = torch.Generator().manual_seed(seed)
    raw = torch.randn(1, 48, generator=generator) * 0.4
    raw[0, :3] = torch.randn(3, generator=generator)
    pose = hand.project_to_limits(raw)[0].detach().double().numpy()
    return Grasp(hand.side, pose, hand.asset.shape_space.default.copy(), np.array([0.09, 0.01, -0.02]))


@pytest.fixture(scope="module")
def files(tmp_path_factory, hands) -> dict[str, tuple[Path, Grasp, ObjectMesh]]:
    """A right sample with the unreal names, a left one with a lift; a ball with a contact map."""
    folder = tmp_path_factory.mktemp("glb")
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    points = np.asarray(ball.vertices)
    obj = ObjectMesh("ball", points, np.asarray(ball.faces))
    written = {}
    for side, seed, options in (("right", 1, {"naming": "unreal"}), ("left", 2, {"lift_frames": 12})):
        grasp = _grasp(hands[side], seed)
        grasp.maps = ContactMaps(points, points / 0.04, np.clip(points[:, 0] / 0.04, 0, 1),
                                 np.zeros(len(points), int), points / 0.04)
        path = export_animated_glb(folder / f"{side}.glb", obj, grasp, hands[side], "maya", contact=[grasp], **options)
        written[side] = (path, grasp, obj)
    return written


def accessor(gltf: pygltflib.GLTF2, index: int) -> np.ndarray:
    a = gltf.accessors[index]
    view = gltf.bufferViews[a.bufferView]
    data = gltf.binary_blob()[view.byteOffset + (a.byteOffset or 0):][:a.count * WIDTH[a.type] * np.dtype(COMPONENTS[a.componentType]).itemsize]
    return np.frombuffer(data, COMPONENTS[a.componentType]).reshape(a.count, WIDTH[a.type]).astype(np.float64)


def quaternion_matrix(xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = xyzw / np.linalg.norm(xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_at(gltf: pygltflib.GLTF2, time: float) -> dict[int, np.ndarray]:
    """Every node's local matrix at ``time`` (linear keys; rotations renormalised lerps are
    enough between keys a frame apart, and the checked times are keys)."""
    local = {}
    for index, node in enumerate(gltf.nodes):
        m = np.eye(4)
        m[:3, :3] = quaternion_matrix(np.array(node.rotation or [0, 0, 0, 1.0]))
        m[:3, 3] = node.translation or [0.0, 0.0, 0.0]
        local[index] = m
    for channel in gltf.animations[0].channels:
        sampler = gltf.animations[0].samplers[channel.sampler]
        times, values = accessor(gltf, sampler.input)[:, 0], accessor(gltf, sampler.output)
        k = int(np.argmin(np.abs(times - time)))
        assert abs(times[k] - time) < 1e-6, "checked times are keyframes"
        node = local[channel.target.node]
        if channel.target.path == "rotation":
            node[:3, :3] = quaternion_matrix(values[k])
        else:
            node[:3, 3] = values[k]
    return local


def world_matrices(gltf: pygltflib.GLTF2, local: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    world = {}

    def visit(index: int, parent: np.ndarray) -> None:
        world[index] = parent @ local[index]
        for child in gltf.nodes[index].children or []:
            visit(child, world[index])

    for root in gltf.scenes[gltf.scene].nodes:
        visit(root, np.eye(4))
    return world


def skinned(gltf: pygltflib.GLTF2, time: float) -> np.ndarray:
    """glTF's linear blend skinning of the hand mesh at ``time``: sum_k w_k (world_j IBM_j) v."""
    world = world_matrices(gltf, pose_at(gltf, time))
    skin = gltf.skins[0]
    ibm = accessor(gltf, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    joint_matrices = np.stack([world[j] @ ibm[k] for k, j in enumerate(skin.joints)])
    primitive = gltf.meshes[gltf.nodes[2].mesh].primitives[0]
    rest = accessor(gltf, primitive.attributes.POSITION)
    joints = accessor(gltf, primitive.attributes.JOINTS_0).astype(int)
    weights = accessor(gltf, primitive.attributes.WEIGHTS_0)
    blended = np.einsum("vk,vkab->vab", weights, joint_matrices[joints])
    return np.einsum("vab,vb->va", blended[:, :3, :3], rest) + blended[:, :3, 3]


def reference(hand: HandModel, grasp: Grasp, fingers_open: bool = False, backed: float = 0.0) -> np.ndarray:
    pose = np.concatenate([grasp.pose[:3], np.zeros(45)]) if fingers_open else grasp.pose
    rotation = axis_angle_to_matrix(torch.as_tensor(grasp.pose[:3])).numpy()
    trans = grasp.trans - backed * (rotation @ palm_normal(hand))
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=hand.dtype)[None]  # noqa: E731
    return hand.skin(t(pose), t(grasp.shape), t(trans)).vertices[0].double().numpy()


def matched(gltf_vertices: np.ndarray, rest_gltf: np.ndarray, rest_tool: np.ndarray) -> np.ndarray:
    """The glTF vertices back in the tool's vertex order (copies at UV seams share a rest position)."""
    index = np.argmin(np.linalg.norm(rest_tool[:, None] - rest_gltf[None], axis=2), axis=1)
    return gltf_vertices[index]


@pytest.mark.parametrize("side", ["right", "left"])
def test_khronos_validator_reports_no_errors(files, side):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the Khronos glTF validator (npm gltf-validator) cannot run here")
    assert (NODE_MODULES / "gltf-validator").is_dir(), "gltf-validator missing: `make test` installs it with npm"
    result = subprocess.run([node, str(VALIDATOR), str(files[side][0])], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "NODE_PATH": str(NODE_MODULES)})
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"][:5]
    info = report["info"]
    assert info["animationCount"] == 1 and info["hasSkins"] and info["maxInfluences"] == 4


def test_the_validator_finds_errors_in_a_broken_file(files, tmp_path):
    """So that a clean report means something: a GLB whose accessor overruns its buffer."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the Khronos glTF validator (npm gltf-validator) cannot run here")
    gltf = pygltflib.GLTF2().load(str(files["right"][0]))
    gltf.accessors[0].count *= 1000
    broken = tmp_path / "broken.glb"
    gltf.save_binary(str(broken))
    result = subprocess.run([node, str(VALIDATOR), str(broken)], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "NODE_PATH": str(NODE_MODULES)})
    assert json.loads(result.stdout)["errors"] > 0


@pytest.mark.parametrize("side", ["right", "left"])
def test_read_back_the_rig_skin_and_keyframes_reproduce_the_hand(files, hands, side):
    path, grasp, _ = files[side]
    hand = hands[side]
    gltf = pygltflib.GLTF2().load(str(path))
    skin = gltf.skins[0]
    names = [gltf.nodes[j].name for j in skin.joints]
    assert names == joint_names(side, "unreal" if side == "right" else "cgen") and len(names) == 21
    lift = 12 if side == "left" else 0
    sampler = gltf.animations[0].samplers[0]
    times = accessor(gltf, sampler.input)[:, 0]
    assert len(times) == APPROACH + lift + 2                       # keyed frames, and the end of the hold
    assert times[-1] == pytest.approx((APPROACH + lift + HOLD) / FPS)
    primitive = gltf.meshes[gltf.nodes[2].mesh].primitives[0]
    rest = accessor(gltf, primitive.attributes.POSITION)
    tool_rest = hand.rest(None)[0][0].double().numpy()
    rise = np.array([0.0, LIFT_DISTANCE if lift else 0.0, 0.0])
    for time, expected in ((0.0, reference(hand, grasp, fingers_open=True, backed=APPROACH_DISTANCE)),
                           (APPROACH / FPS, reference(hand, grasp)),
                           (times[-1], reference(hand, grasp) + rise)):
        got = matched(skinned(gltf, time), rest, tool_rest)
        assert np.abs(got - expected).max() < MM, (side, time)
    if lift:
        object_track = [c for c in gltf.animations[0].channels if c.target.node == 0]
        values = accessor(gltf, gltf.animations[0].samplers[object_track[0].sampler].output)
        assert np.allclose(values[-1], rise) and np.allclose(values[0], 0.0)


def test_object_carries_the_contact_colour_and_both_materials(files):
    path, _, obj = files["right"]
    gltf = pygltflib.GLTF2().load(str(path))
    primitive = gltf.meshes[gltf.nodes[0].mesh].primitives[0]
    colours = accessor(gltf, primitive.attributes.COLOR_0)
    hot = obj.vertices[:, 0] > 0.035
    assert colours[hot, 0].mean() > colours[hot, 1].mean() + 0.4 and np.allclose(colours[obj.vertices[:, 0] < 0, 0], 0.7)
    assert [m.name for m in gltf.materials] == ["ContactMaterial", "SkinMaterial"]
    hand = gltf.meshes[gltf.nodes[2].mesh].primitives[0]
    assert hand.attributes.TEXCOORD_0 is not None and hand.material == 1


def test_bad_suffix_writes_nothing(tmp_path, files, hands):
    _, grasp, obj = files["right"]
    with pytest.raises(CgenError, match="written as .glb"):
        export_animated_glb(tmp_path / "sample.gltf", obj, grasp, hands["right"])
    assert list(tmp_path.iterdir()) == []
