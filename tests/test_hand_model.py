"""The built-in hand: asset integrity, agreement with anny, mirroring and joint limits."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import torch
import trimesh
from scipy.sparse.csgraph import connected_components

from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import JOINT_PARENTS, MIRROR
from cgen_tool.hand.asset import BUILTIN_ASSET, load_builtin_asset
from cgen_tool.hand.model import HandModel, hands_by_side
from cgen_tool.hand.limits import JOINT_KIND, RANGES_DEG
from cgen_tool.core.paths import model_dir
from cgen_tool.core.presets import preset_names
from cgen_tool.hand.presets import load_pose

POSE_PRESETS = ["flat", "relaxed", "fist", "pinch"]


@pytest.fixture(scope="module")
def asset():
    return load_builtin_asset()


@pytest.fixture(scope="module")
def right():
    return HandModel.builtin("right", dtype=torch.float64)


@pytest.fixture(scope="module")
def left():
    return HandModel.builtin("left", dtype=torch.float64)


def random_poses(hand: HandModel, n: int, scale: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return hand.project_to_limits(torch.randn(n, 48, generator=g, dtype=hand.dtype) * scale)


# -- the asset ------------------------------------------------------------------------

def test_asset_is_a_closed_labelled_hand(asset):
    assert len(asset.vertices) >= 1500
    mesh = trimesh.Trimesh(asset.vertices, asset.faces, process=False)
    assert mesh.is_watertight
    assert mesh.volume > 0  # outward winding
    assert set(np.unique(asset.part_labels)) == set(range(16))
    np.testing.assert_allclose(asset.weights.sum(1), 1.0, atol=1e-5)


def test_each_part_is_one_connected_region(asset):
    f = asset.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    lab = asset.part_labels
    for part in range(16):
        e = edges[(lab[edges[:, 0]] == part) & (lab[edges[:, 1]] == part)]
        verts = np.flatnonzero(lab == part)
        graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(lab), len(lab)))
        _, comp = connected_components(graph, directed=False)
        assert len(np.unique(comp[verts])) == 1, f"part {part} is split"


def test_joints_follow_the_fingers(asset):
    """Each child joint lies further from the wrist than its parent, and tips beyond the last joint."""
    dist = np.linalg.norm(asset.joints, axis=1)
    for child, parent in enumerate(JOINT_PARENTS):
        if parent > 0:
            assert dist[child] > dist[parent]
    distal = [15, 3, 6, 12, 9]
    tips = asset.vertices[asset.tip_vertices]
    assert (np.linalg.norm(tips, axis=1) > dist[distal]).all()


# -- agreement with anny --------------------------------------------------------------

def test_skinning_matches_anny(right):
    import anny   # a dev extra, installed by the README's set-up: missing, this fails rather than skips
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = anny.create_hand_model("R", triangulate_faces=True).double()
    data = np.load(model_dir() / "hand_anny.npz")
    rot = torch.as_tensor(data["anny_frame_rotation"])
    origin = torch.as_tensor(data["anny_frame_origin"])
    fold = torch.as_tensor(data["anny_bone_joint"]).long()
    b = 4
    pose = random_poses(right, b, 0.4, seed=1)
    pose[:, :3] = torch.randn(b, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    shape = torch.rand(b, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ours = right.skin(pose, shape)

    # Our skinning transform of each joint, carried into anny's frame, drives anny's bones.
    _, rest_joints = right.rest(shape, b)
    t = torch.zeros(b, 16, 4, 4, dtype=torch.float64)
    t[..., :3, :3] = ours.joint_rotations
    t[..., :3, 3] = ours.joint_positions - (ours.joint_rotations @ rest_joints[..., None])[..., 0]
    t[..., 3, 3] = 1
    frame = torch.eye(4, dtype=torch.float64)
    frame[:3, :3], frame[:3, 3] = rot, -rot @ origin
    no_extra = torch.zeros(b, 0, dtype=torch.float64)
    rest = ref.get_rest_model(ref._get_phenotype_blendshape_coefficients(shape, no_extra, no_extra))
    bone_poses = torch.linalg.inv(frame) @ t[:, fold] @ frame @ rest["rest_bone_poses"]
    theirs = ref(pose_parameters=bone_poses, phenotype_kwargs=shape, pose_parameterization="world")["vertices"]
    theirs = (theirs - origin) @ rot.T
    err = (theirs - ours.vertices[:, : theirs.shape[1]]).norm(dim=-1)
    assert err.max() < 1e-3


# -- mirroring ------------------------------------------------------------------------

def mirror_pose(pose: torch.Tensor) -> torch.Tensor:
    """Axis-angle under the reflection z -> -z: (x, y, z) -> (-x, -y, z)."""
    return pose * torch.tensor([-1.0, -1.0, 1.0], dtype=pose.dtype).repeat(16)


def test_left_hand_is_the_mirrored_right(right, left):
    pose = random_poses(right, 6, 0.5, seed=4)
    g = torch.Generator().manual_seed(4)
    pose[:, :3] = torch.randn(6, 3, dtype=torch.float64, generator=g)
    trans = torch.randn(6, 3, dtype=torch.float64, generator=g) * 0.1
    r = right.skin(pose, trans=trans)
    m = torch.as_tensor(MIRROR)
    l = left.skin(mirror_pose(pose), trans=trans @ m)
    assert (l.vertices - r.vertices @ m).abs().max() < 1e-6
    assert (l.keypoints - r.keypoints @ m).abs().max() < 1e-6
    # winding flips with the reflection so the left hand is still outward-facing
    assert trimesh.Trimesh(l.vertices[0].numpy(), left.faces.numpy(), process=False).volume > 0


# -- joint limits ---------------------------------------------------------------------

def test_projection_lands_inside_limits(right, left):
    for hand in (right, left):
        wild = torch.randn(64, 48, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 1.5
        assert not hand.limits.contains(hand.angles(wild)).all()
        projected = hand.project_to_limits(wild)
        assert hand.limits.contains(hand.angles(projected)).all()
        assert hand.limit_violation(projected).max() < 1e-10
        # projecting twice changes nothing
        again = hand.project_to_limits(projected)
        assert (hand.skin(again).vertices - hand.skin(projected).vertices).abs().max() < 1e-6


def test_pose_presets_are_inside_limits(right, left):
    assert set(POSE_PRESETS) <= set(preset_names("poses"))
    for hand in (right, left):
        for name in POSE_PRESETS:
            pose = load_pose(name, hand)
            assert hand.limits.contains(hand.angles(pose)).all(), name


def geometric_flexion(hand: HandModel, pose: torch.Tensor) -> torch.Tensor:
    """Signed bend of each finger joint measured on the posed skeleton, degrees ``[B, 15]``.

    The angle from the parent bone to the child bone about the joint's posed flexion axis:
    positive curls towards the palm, negative bends backwards. Bones are the posed bone
    axes (the knuckles' parent: wrist to knuckle), not the angle decomposition.
    """
    posed = hand.skin(pose)
    frames = torch.as_tensor(hand.asset.joint_frames, dtype=pose.dtype)
    bone = posed.joint_rotations @ frames[:, :, 1:2]                       # [B, 16, 3, 1]
    out = []
    for j in range(1, 16):
        p = JOINT_PARENTS[j]
        parent_dir = bone[:, p, :, 0] if p > 0 else posed.joint_positions[:, j] - posed.joint_positions[:, 0]
        child_dir = bone[:, j, :, 0]
        axis = (posed.joint_rotations[:, j] @ frames[j, :, 0:1])[..., 0]
        sin = (torch.cross(parent_dir, child_dir, dim=-1) * axis).sum(-1)
        cos = (parent_dir * child_dir).sum(-1)
        out.append(torch.rad2deg(torch.atan2(sin, cos)))
    return torch.stack(out, 1)


def test_no_finger_bends_backwards(right, left):
    """Measured on the skeleton, independently of the angle decomposition: no joint extends
    past its anatomical hyperextension. Tolerances: 3° for abduction cross-talk; knuckles
    are measured from the wrist-knuckle line, which differs from the metacarpal axis the
    limits use by up to 10°."""
    lower = torch.tensor([RANGES_DEG[kind][0][0] for kind in JOINT_KIND], dtype=torch.float64)
    tolerance = torch.tensor([{"mcp": 12.0, "thumb_mcp": 8.0}.get(kind, 3.0) for kind in JOINT_KIND])
    checked = [j for j, kind in enumerate(JOINT_KIND) if kind != "thumb_cmc"]
    pips = [j for j, kind in enumerate(JOINT_KIND) if kind == "pip"]
    for hand in (right, left):
        poses = torch.cat([load_pose(n, hand) for n in POSE_PRESETS] + [random_poses(hand, 32, 1.5, seed=6)])
        flex = geometric_flexion(hand, poses)
        assert (flex[:, checked] > (lower - tolerance)[checked]).all()
        assert (flex[:, pips] > -3.0).all()  # middle joints never bend backwards
    presets = geometric_flexion(right, torch.cat([load_pose(n, right) for n in POSE_PRESETS]))
    assert presets[2, :12].min() > 50.0  # the fist is closed


def test_bad_pose_shape_is_rejected(right):
    with pytest.raises(ValueError, match="48"):
        right.skin(torch.zeros(2, 45, dtype=torch.float64))


@pytest.mark.parametrize("case, needle", [
    ("missing", "built-in hand asset is missing"),
    ("corrupt", "cannot read the hand asset"),
    ("incomplete", "the hand asset is incomplete (rest_flexion"),
])
def test_a_broken_hand_asset_is_a_one_line_error(tmp_path, case, needle):
    path = tmp_path / "hand.npz"
    if case == "corrupt":
        path.write_bytes(b"PK\x03\x04 not really a zip")
    elif case == "incomplete":
        with np.load(model_dir() / BUILTIN_ASSET) as data:
            np.savez(path, **{k: data[k] for k in data.files if k != "rest_flexion"})
    with pytest.raises(CgenError, match=rf"^{path}: .*") as caught:
        load_builtin_asset(path)
    assert needle in str(caught.value) and "\n" not in str(caught.value)


def test_hands_by_side_mirrors_the_right_hand_once():
    right = HandModel.builtin("right")
    hand_for = hands_by_side(right)
    left = hand_for("left")
    assert hand_for("right") is right and hand_for("left") is left and left.side == "left"
    torch.testing.assert_close(left.rest_vertices, HandModel.builtin("left").rest_vertices)
