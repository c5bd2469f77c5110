"""The MANO loader, on synthetic pickles in MANO's layout (no MANO data, no chumpy).

The synthetic hand is the built-in one with its wrist cap removed, placed like MANO's
right hand (fingers along -x, back of the hand +y, thumb on the +z side), with a sparse
joint regressor, linear shape directions and random pose correctives. Its left file is
made the way MANO made MANO_LEFT.pkl: the template reflected along x, the faces and
shapedirs copied unchanged.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import torch
import trimesh
from scipy.optimize import nnls
from scipy.spatial.transform import Rotation

from cgen_tool.errors import CgenError
from cgen_tool.hand_asset import MIRROR, load_builtin_asset
from cgen_tool.hand_model import HandModel
from cgen_tool.mano import load_mano_asset

# The built-in hand's canonical frame -> MANO's right-hand placement.
TO_MANO = np.diag([-1.0, 1.0, -1.0])
WRIST = np.array([0.09, 0.006, 0.006])
PALMAR = np.array([0.0, -1.0, 0.0])
KINTREE = np.array([[2**32 - 1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], list(range(16))], dtype=np.int64)
X_REFLECT = np.array([-1.0, 1.0, 1.0])


def _synthetic_right() -> dict:
    hand = load_builtin_asset()
    cap = len(hand.vertices) - 1  # the built-in hand's wrist cap is its last vertex
    faces = hand.faces[~(hand.faces == cap).any(1)]
    vertices = hand.vertices[:cap] @ TO_MANO + WRIST
    joints = hand.joints @ TO_MANO + WRIST
    # Each joint a non-negative blend of nearby vertices (as MANO's regressor), fitted to the rig.
    regressor = np.zeros((16, cap))
    for j in range(16):
        near = np.argsort(np.linalg.norm(vertices - joints[j], axis=1))[:30]
        system = np.vstack([vertices[near].T * 10.0, np.ones(len(near))])
        regressor[j, near], _ = nnls(system, np.append(joints[j] * 10.0, 1.0))
    weights = hand.weights[:cap] / hand.weights[:cap].sum(1, keepdims=True)
    rng = np.random.default_rng(7)
    centred = vertices - joints[0]
    shapedirs = np.stack([centred * 0.03] + [centred @ rng.normal(0, 0.03, (3, 3)) for _ in range(9)], -1)
    return {
        "v_template": vertices,
        "f": faces.astype(np.uint32),
        "weights": weights,
        "kintree_table": KINTREE,
        "J_regressor": scipy.sparse.csc_matrix(regressor),
        "J": regressor @ vertices,
        "shapedirs": shapedirs,
        "posedirs": rng.normal(0, 1e-3, (cap, 3, 135)),
        "hands_components": np.eye(45),
        "hands_mean": np.zeros(45),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def _mano_left(right: dict, copy_shapedirs: bool = True) -> dict:
    """The left file MANO's way: reflected along x; faces (and, as released, shapedirs) copied."""
    entry_sign = np.tile(np.outer(X_REFLECT, X_REFLECT).reshape(-1), 15)
    left = dict(right)
    left["v_template"] = right["v_template"] * X_REFLECT
    left["J"] = right["J"] * X_REFLECT
    left["posedirs"] = right["posedirs"] * X_REFLECT[None, :, None] * entry_sign
    if not copy_shapedirs:
        left["shapedirs"] = right["shapedirs"] * X_REFLECT[None, :, None]
    return left


@contextlib.contextmanager
def _fake_chumpy():
    """A module ``chumpy.ch`` with a class ``Ch``, so pickles reference it as MANO's do."""
    ch_module = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x: np.ndarray):
            self.x = x

        def __getstate__(self) -> dict:
            return {"x": self.x, "_depends_on_deps": {}, "_dirty_vars": set()}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch_module.Ch = Ch
    package = types.ModuleType("chumpy")
    package.ch = ch_module
    sys.modules.update({"chumpy": package, "chumpy.ch": ch_module})
    try:
        yield Ch
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def _write_mano(path: Path, data: dict, protocol: int = 2) -> Path:
    with _fake_chumpy() as Ch:
        raw = pickle.dumps({**data, "shapedirs": Ch(data["shapedirs"])}, protocol=protocol)
    # The module names MANO's Python 2 era files carry.
    for new, old in ((b"numpy._core.multiarray", b"numpy.core.multiarray"), (b"scipy.sparse._csc", b"scipy.sparse.csc")):
        raw = raw.replace(new, old)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(raw)
    return path


def _mano_forward(
    m: dict, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """MANO's forward model written out from its definition: the reference for one hand."""
    parents = m["kintree_table"][0]
    regressor = m["J_regressor"].toarray()
    v_shaped = m["v_template"] + m["shapedirs"] @ betas
    joints = regressor @ v_shaped
    rot = Rotation.from_rotvec(pose.reshape(16, 3)).as_matrix()
    v_posed = v_shaped + m["posedirs"] @ (rot[1:] - np.eye(3)).reshape(-1)
    world = np.zeros((16, 4, 4))
    for j in range(16):
        local = np.eye(4)
        local[:3, :3] = rot[j]
        local[:3, 3] = joints[j] - (joints[parents[j]] if j else 0.0)
        world[j] = world[parents[j]] @ local if j else local
    skinning = world.copy()
    skinning[:, :3, 3] -= np.einsum("jab,jb->ja", world[:, :3, :3], joints)
    blended = np.einsum("vj,jab->vab", m["weights"], skinning)
    vertices = np.einsum("vab,vb->va", blended[:, :3, :3], v_posed) + blended[:, :3, 3]
    return vertices + trans, world[:, :3, 3] + trans


def _mirror_pose(pose: torch.Tensor) -> torch.Tensor:
    """Reflecting a rotation R -> M R M turns its axis-angle a into -M a."""
    flip = -torch.tensor(np.diag(MIRROR), dtype=pose.dtype)
    return (pose.reshape(len(pose), 16, 3) * flip).reshape(len(pose), 48)


@pytest.fixture(scope="module")
def right_data() -> dict:
    return _synthetic_right()


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory: pytest.TempPathFactory, right_data: dict) -> Path:
    folder = tmp_path_factory.mktemp("mano")
    _write_mano(folder / "MANO_RIGHT.pkl", right_data)
    _write_mano(folder / "MANO_LEFT.pkl", _mano_left(right_data))
    return folder


@pytest.fixture(scope="module")
def right(mano_dir: Path):
    return load_mano_asset(mano_dir, "right")


@pytest.mark.parametrize("protocol", [0, 2])
def test_loader_round_trips_the_arrays_without_chumpy(tmp_path: Path, right_data: dict, protocol: int):
    path = _write_mano(tmp_path / "MANO_RIGHT.pkl", right_data, protocol)
    assert "chumpy" not in sys.modules
    asset = load_mano_asset(tmp_path, "right")
    assert "chumpy" not in sys.modules
    n = len(right_data["v_template"])
    assert asset.name == "mano" and asset.side == "right" and str(path) in asset.provenance
    assert asset.vertices.shape == (n + 1, 3)
    np.testing.assert_array_equal(asset.vertices[:n], right_data["v_template"])
    np.testing.assert_array_equal(asset.weights[:n], right_data["weights"])
    np.testing.assert_array_equal(asset.faces[: len(right_data["f"])], right_data["f"])
    np.testing.assert_allclose(asset.joints, right_data["J_regressor"] @ right_data["v_template"], atol=1e-12)
    np.testing.assert_array_equal(asset.shape_space.shapedirs[:, :n], right_data["shapedirs"].transpose(2, 0, 1))
    np.testing.assert_array_equal(asset.pose_blendshapes[:, :n], right_data["posedirs"].transpose(2, 0, 1))
    assert asset.shape_space.names == tuple(f"beta{i}" for i in range(10))


def test_skinning_matches_mano_reference(right, right_data: dict):
    model = HandModel(right)
    gen = torch.Generator().manual_seed(3)
    pose = 0.4 * torch.randn(3, 48, generator=gen)
    betas = torch.randn(3, 10, generator=gen)
    trans = 0.05 * torch.randn(3, 3, generator=gen)
    posed = model.skin(pose, betas, trans)
    n = len(right_data["v_template"])
    for b in range(3):
        verts, joints = _mano_forward(right_data, *(x[b].double().numpy() for x in (pose, betas, trans)))
        np.testing.assert_allclose(posed.vertices[b, :n].numpy(), verts, atol=1e-5)
        np.testing.assert_allclose(posed.joint_positions[b].numpy(), joints, atol=1e-5)


@pytest.mark.parametrize("side", ["right", "left"])
def test_capped_mesh_is_closed_and_outward(mano_dir: Path, side: str):
    asset = load_mano_asset(mano_dir, side)
    mesh = trimesh.Trimesh(asset.vertices, asset.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    np.testing.assert_array_equal(asset.weights[-1], np.eye(16)[0])
    np.testing.assert_allclose(asset.weights.sum(1), 1.0, atol=1e-9)


def test_part_labels_are_the_dominant_joint(right):
    assert right.part_labels.shape == (len(right.vertices),)
    assert right.part_labels.min() >= 0 and right.part_labels.max() <= 15
    np.testing.assert_array_equal(right.part_labels, right.weights.argmax(1))
    assert set(right.part_labels.tolist()) == set(range(16))


def test_tips_follow_the_built_in_rule(right):
    np.testing.assert_array_equal(right.tip_vertices, load_builtin_asset().tip_vertices)


def test_frames_are_right_handed_and_agree_with_the_rig(right):
    frames = right.joint_frames
    np.testing.assert_allclose(frames.transpose(0, 2, 1) @ frames, np.broadcast_to(np.eye(3), (16, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-12)
    # The built-in rig's hand-authored frames, placed like the synthetic hand.
    rig = TO_MANO @ load_builtin_asset().joint_frames
    angle = np.degrees(np.arccos(np.clip(np.einsum("jak,jak->jk", frames, rig), -1.0, 1.0)))
    assert angle[1:, 1].max() < 10.0   # bone axes
    assert angle[1:, 2].max() < 25.0   # palmar axes, thumb included


@pytest.mark.parametrize("side", ["right", "left"])
def test_positive_flexion_curls_toward_the_palm(mano_dir: Path, side: str):
    model = HandModel(load_mano_asset(mano_dir, side), dtype=torch.float64)
    rest = model.skin(model.zero_pose())
    tip_of_finger = (1, 2, 4, 3, 0)  # index, middle, pinky, ring, thumb -> keypoint order
    for j in range(1, 16):
        angles = torch.zeros(1, 15, 3, dtype=torch.float64)
        angles[0, j - 1, 0] = 0.4
        posed = model.skin(model.pose_from_angles(torch.zeros(1, 3, dtype=torch.float64), angles))
        k = 16 + tip_of_finger[(j - 1) // 3]
        moved = (posed.keypoints[0, k] - rest.keypoints[0, k]).numpy()
        if j < 13:
            assert moved @ PALMAR > 0.003, j
        else:  # the thumb curls across the palm, toward the pinky's knuckle
            knuckle = rest.joint_positions[0, 7]
            assert (posed.keypoints[0, k] - knuckle).norm() < (rest.keypoints[0, k] - knuckle).norm() - 0.002, j


def test_rest_flexion_of_the_fingers_is_near_the_rigs(right):
    builtin = load_builtin_asset().rest_flexion
    inner = [2, 3, 5, 6, 8, 9, 11, 12, 14, 15]  # measured between two finger bones, as the rig's
    # Distal bones aim at the fingertip vertex, a few degrees off the rig's bone axis.
    assert np.abs(np.degrees(right.rest_flexion[inner] - builtin[inner])).max() < 8.0
    assert right.rest_flexion[0] == 0.0 and right.rest_flexion[13] == 0.0


@pytest.mark.parametrize("files", ["both", "left_only", "left_fixed", "right_only"])
def test_left_is_the_mirrored_right(tmp_path: Path, right_data: dict, right, files: str):
    if files != "left_only":
        _write_mano(tmp_path / "MANO_RIGHT.pkl", right_data)
    if files != "right_only":
        _write_mano(tmp_path / "MANO_LEFT.pkl", _mano_left(right_data, copy_shapedirs=files != "left_fixed"))
    left = load_mano_asset(tmp_path, "left")
    mirrored = right.mirrored()
    assert left.side == "left"
    np.testing.assert_allclose(np.linalg.det(left.joint_frames), 1.0, atol=1e-12)
    np.testing.assert_allclose(left.joint_frames, mirrored.joint_frames, atol=1e-9)
    np.testing.assert_allclose(left.rest_flexion, mirrored.rest_flexion, atol=1e-9)
    np.testing.assert_array_equal(left.tip_vertices, mirrored.tip_vertices)

    gen = torch.Generator().manual_seed(5)
    pose = 0.4 * torch.randn(2, 48, generator=gen, dtype=torch.float64)
    betas = 2.0 * torch.randn(2, 10, generator=gen, dtype=torch.float64)
    trans = 0.05 * torch.randn(2, 3, generator=gen, dtype=torch.float64)
    ours = HandModel(left, dtype=torch.float64).skin(_mirror_pose(pose), betas, trans @ torch.as_tensor(MIRROR))
    theirs = HandModel(right, dtype=torch.float64).skin(pose, betas, trans)
    np.testing.assert_allclose(ours.vertices.numpy(), theirs.vertices.numpy() @ MIRROR, atol=1e-9)
    np.testing.assert_allclose(ours.keypoints.numpy(), theirs.keypoints.numpy() @ MIRROR, atol=1e-9)


class _RunsShell:
    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickle_calling_other_code_is_refused(tmp_path: Path, right_data: dict):
    evil = _RunsShell()
    evil.marker = tmp_path / "ran"
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(pickle.dumps({**right_data, "v_template": evil}, protocol=2))
    with pytest.raises(CgenError, match=r"MANO_RIGHT\.pkl.*refusing.*system") as err:
        load_mano_asset(tmp_path, "right")
    assert "\n" not in str(err.value)
    assert not evil.marker.exists()


@pytest.mark.parametrize("case", ["missing_dir", "missing_file", "missing_left", "truncated", "not_a_pickle"])
def test_unreadable_input_names_the_file(tmp_path: Path, right_data: dict, case: str):
    folder, side, name = tmp_path, "right", "MANO_RIGHT.pkl"
    if case == "missing_dir":
        folder = tmp_path / "nowhere"
    elif case == "missing_left":
        side, name = "left", "MANO_LEFT.pkl"
    elif case == "truncated":
        path = _write_mano(tmp_path / name, right_data)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif case == "not_a_pickle":
        (tmp_path / name).write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(CgenError, match=name) as err:
        load_mano_asset(folder, side)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("change, expected", [
    ({"posedirs": None}, "missing posedirs"),
    ({"weights": np.full((1609, 15), 1 / 15)}, r"weights has shape \(1609, 15\)"),
    ({"J_regressor": scipy.sparse.csc_matrix((16, 700))}, "J_regressor has shape"),
    ({"kintree_table": KINTREE[:, [0, 2, 1, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]]}, "kintree_table"),
    ({"f": np.array([[0, 1, 5000]])}, "f refers to vertices"),
])
def test_malformed_content_is_refused(tmp_path: Path, right_data: dict, change: dict, expected: str):
    data = {**right_data, **change}
    data = {k: v for k, v in data.items() if v is not None}
    _write_mano(tmp_path / "MANO_RIGHT.pkl", data)
    with pytest.raises(CgenError, match=rf"MANO_RIGHT\.pkl: .*{expected}"):
        load_mano_asset(tmp_path, "right")


def test_unknown_side_is_refused(mano_dir: Path):
    with pytest.raises(CgenError, match="side"):
        load_mano_asset(mano_dir, "both")
