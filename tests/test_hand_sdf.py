"""The piecewise hand SDF against the exact signed distance to the skinned mesh."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import torch

from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.hand.sdf import PiecewiseHandSDF, pair_cutoffs
from cgen_tool.hand.presets import load_pose


@pytest.fixture(scope="module")
def hand():
    return HandModel.builtin("right")


@pytest.fixture(scope="module")
def sdf(hand):
    return PiecewiseHandSDF(hand)


def exact_signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def one(posed: HandPose, i: int) -> HandPose:
    return HandPose(*(t[i : i + 1] for t in (posed.vertices, posed.joint_rotations, posed.joint_positions, posed.keypoints)))


def test_sdf_matches_the_skinned_mesh(hand, sdf):
    g = torch.Generator().manual_seed(0)
    poses = torch.cat([load_pose(n, hand) for n in ("flat", "relaxed", "fist", "pinch")]
                      + [hand.project_to_limits(torch.randn(2, 48, generator=g) * 0.4)])
    poses[:, :3] = torch.randn(len(poses), 3, generator=g)
    posed = hand.skin(poses, trans=torch.randn(len(poses), 3, generator=g) * 0.1)
    errors, signs = [], []
    for i in range(len(poses)):
        verts = posed.vertices[i].numpy()
        rng = np.random.default_rng(i)
        points = rng.uniform(verts.min(0) - 0.02, verts.max(0) + 0.02, size=(60000, 3))
        true = exact_signed_distance(verts, hand.faces.numpy(), points)
        near = np.abs(true) <= 0.02
        pred = sdf(torch.as_tensor(points[near], dtype=torch.float32)[None], one(posed, i))[0].numpy()
        errors.append(np.abs(pred - true[near]))
        signs.append(np.sign(pred) == np.sign(true[near]))
    errors, signs = np.concatenate(errors), np.concatenate(signs)
    assert np.median(errors) <= 0.001
    assert np.percentile(errors, 95) <= 0.003
    assert signs.mean() >= 0.99


def test_no_gap_deep_inside_between_parts(hand, sdf):
    # Where two parts' regions meet inside the hand, interpolation must not open a positive seam.
    posed = hand.skin(hand.zero_pose())
    verts = posed.vertices[0].numpy()
    points = np.random.default_rng(5).uniform(verts.min(0), verts.max(0), size=(100000, 3))
    true = exact_signed_distance(verts, hand.faces.numpy(), points)
    deep = torch.as_tensor(points[true < -0.002], dtype=torch.float32)[None]
    assert deep.shape[1] > 1000 and (sdf(deep, posed) < 0).all()


def test_sdf_is_differentiable_in_points_and_pose(hand, sdf):
    pose = load_pose("relaxed", hand).double().requires_grad_(True)
    points = (torch.randn(1, 64, 3, generator=torch.Generator().manual_seed(1)) * 0.03
              + torch.tensor([0.09, -0.02, 0.0])).double().requires_grad_(True)
    hand64 = HandModel(hand.asset, dtype=torch.float64)
    sdf64 = PiecewiseHandSDF(hand64)

    def value(p, q):
        return sdf64(p, hand64.skin(q)).sum()

    value(points, pose).backward()
    assert points.grad.abs().sum() > 0 and pose.grad.abs().sum() > 0
    eps = 1e-6
    for k in range(3):  # finite differences along a few coordinates
        dp = torch.zeros_like(points)
        dp[0, k, k] = eps
        numeric = (value(points + dp, pose) - value(points - dp, pose)) / (2 * eps)
        assert abs(numeric.item() - points.grad[0, k, k].item()) < 1e-3
        dq = torch.zeros_like(pose)
        dq[0, 3 + 4 * k] = eps
        numeric = (value(points, pose + dq) - value(points, pose - dq)) / (2 * eps)
        assert abs(numeric.item() - pose.grad[0, 3 + 4 * k].item()) < 1e-2


def test_far_points_are_positive_and_grow(hand, sdf):
    posed = hand.skin(hand.zero_pose())
    far = torch.tensor([[[0.5, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    d = sdf(far, posed)[0]
    assert (d > 0.3).all() and d[1] > d[0] + 0.4


def hands_and_points_around(hand, g: torch.Generator, hands: int, points: int, spread: float):
    """Random hands within their limits, and points scattered around the hand's middle."""
    posed = hand.skin(hand.project_to_limits(torch.randn(hands, 48, generator=g) * 0.4))
    return posed, torch.randn(hands, points, 3, generator=g) * spread + torch.tensor([0.09, -0.02, 0.0])


def test_pruned_lookup_is_exact_near_the_hand_and_a_lower_bound_elsewhere(hand, sdf):
    posed, points = hands_and_points_around(hand, torch.Generator().manual_seed(2), 3, 500, 0.05)
    exact = sdf.part_distances(points, posed)
    pruned = sdf.part_distances(points, posed, cutoff=0.02)
    near = exact < 0.015
    assert near.float().mean() > 0.02
    assert (pruned - exact)[near].abs().max() < 1e-5
    assert (pruned <= exact + 1e-5).all() and (pruned[~near] > 0).all()


def test_per_pair_cutoff_keeps_depth_exact_and_skips_pairs(hand, sdf):
    g = torch.Generator().manual_seed(3)
    posed, points = hands_and_points_around(hand, g, 2, 400, 0.04)
    exact = sdf.part_distances(points, posed)
    depth_only = sdf.part_distances(points, posed, cutoff=0.0)
    assert (exact < 0).sum() > 30
    torch.testing.assert_close(torch.relu(-depth_only.amin(-1)), torch.relu(-exact.amin(-1)), atol=1e-6, rtol=0)
    # one part per point looked up near (the others skipped): exact there, a bound elsewhere
    part = torch.randint(0, 16, (2, 400), generator=g)
    own = torch.nn.functional.one_hot(part, 16).bool()
    chosen = sdf.part_distances(points, posed, cutoff=pair_cutoffs(own, 0.02))
    near = own & (exact < 0.015)
    assert near.sum() > 20
    assert (chosen - exact)[near].abs().max() < 1e-5
    outside = exact >= 0  # there the sphere distance bounds the part distance from below
    assert (chosen <= exact + 1e-5)[outside].all() and not torch.allclose(chosen[~own], exact[~own])
