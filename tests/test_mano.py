"""The MANO loader, on synthetic pickles in MANO's layout (:mod:`synthetic_mano`)."""

from __future__ import annotations

import os
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import torch
import trimesh
from synthetic_mano import KINTREE, TO_MANO, mano_forward, mano_left, write_mano

from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import MIRROR
from cgen_tool.hand.asset import load_builtin_asset
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.mano import load_mano_asset

PALMAR = np.array([0.0, -1.0, 0.0])


def _mirror_pose(pose: torch.Tensor) -> torch.Tensor:
    """Reflecting a rotation R -> M R M turns its axis-angle a into -M a."""
    flip = -torch.tensor(np.diag(MIRROR), dtype=pose.dtype)
    return (pose.reshape(len(pose), 16, 3) * flip).reshape(len(pose), 48)


@pytest.fixture(scope="module")
def right(mano_dir: Path):
    return load_mano_asset(mano_dir, "right")


@pytest.mark.parametrize("protocol", [0, 2])
def test_loader_round_trips_the_arrays_without_chumpy(tmp_path: Path, mano_data: dict, protocol: int):
    path = write_mano(tmp_path / "MANO_RIGHT.pkl", mano_data, protocol)
    assert "chumpy" not in sys.modules
    asset = load_mano_asset(tmp_path, "right")
    assert "chumpy" not in sys.modules
    n = len(mano_data["v_template"])
    assert asset.name == "mano" and asset.side == "right" and str(path) in asset.provenance
    assert asset.vertices.shape == (n + 1, 3)
    np.testing.assert_array_equal(asset.vertices[:n], mano_data["v_template"])
    np.testing.assert_array_equal(asset.weights[:n], mano_data["weights"])
    np.testing.assert_array_equal(asset.faces[: len(mano_data["f"])], mano_data["f"])
    np.testing.assert_allclose(asset.joints, mano_data["J_regressor"] @ mano_data["v_template"], atol=1e-12)
    np.testing.assert_array_equal(asset.shape_space.shapedirs[:, :n], mano_data["shapedirs"].transpose(2, 0, 1))
    np.testing.assert_array_equal(asset.pose_blendshapes[:, :n], mano_data["posedirs"].transpose(2, 0, 1))
    assert asset.shape_space.names == tuple(f"beta{i}" for i in range(10))


def test_skinning_matches_mano_reference(right, mano_data: dict):
    model = HandModel(right)
    gen = torch.Generator().manual_seed(3)
    pose = 0.4 * torch.randn(3, 48, generator=gen)
    betas = torch.randn(3, 10, generator=gen)
    trans = 0.05 * torch.randn(3, 3, generator=gen)
    posed = model.skin(pose, betas, trans)
    n = len(mano_data["v_template"])
    for b in range(3):
        verts, joints = mano_forward(mano_data, *(x[b].double().numpy() for x in (pose, betas, trans)))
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
def test_left_is_the_mirrored_right(tmp_path: Path, mano_data: dict, right, files: str):
    if files != "left_only":
        write_mano(tmp_path / "MANO_RIGHT.pkl", mano_data)
    if files != "right_only":
        write_mano(tmp_path / "MANO_LEFT.pkl", mano_left(mano_data, copy_shapedirs=files != "left_fixed"))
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


def test_a_pickle_calling_other_code_is_refused(tmp_path: Path, mano_data: dict):
    evil = _RunsShell()
    evil.marker = tmp_path / "ran"
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(pickle.dumps({**mano_data, "v_template": evil}, protocol=2))
    with pytest.raises(CgenError, match=r"MANO_RIGHT\.pkl.*refusing.*system") as err:
        load_mano_asset(tmp_path, "right")
    assert "\n" not in str(err.value)
    assert not evil.marker.exists()


@pytest.mark.parametrize("case", ["missing_dir", "missing_file", "missing_left", "truncated", "not_a_pickle"])
def test_unreadable_input_names_the_file(tmp_path: Path, mano_data: dict, case: str):
    folder, side, name = tmp_path, "right", "MANO_RIGHT.pkl"
    if case == "missing_dir":
        folder = tmp_path / "nowhere"
    elif case == "missing_left":
        side, name = "left", "MANO_LEFT.pkl"
    elif case == "truncated":
        path = write_mano(tmp_path / name, mano_data)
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
def test_malformed_content_is_refused(tmp_path: Path, mano_data: dict, change: dict, expected: str):
    data = {**mano_data, **change}
    data = {k: v for k, v in data.items() if v is not None}
    write_mano(tmp_path / "MANO_RIGHT.pkl", data)
    with pytest.raises(CgenError, match=rf"MANO_RIGHT\.pkl: .*{expected}"):
        load_mano_asset(tmp_path, "right")


def test_unknown_side_is_refused(mano_dir: Path):
    with pytest.raises(CgenError, match="side"):
        load_mano_asset(mano_dir, "both")
