"""Contact maps from a posed hand, and the contact solver that inverts them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from cgen_tool.contact.maps import contact_from_distance, maps_for_grasp
from cgen_tool.core.errors import CgenError
from cgen_tool.core.types import ContactMaps
from cgen_tool.core.hand_layout import MIRROR
from cgen_tool.hand.model import HandModel
from cgen_tool.measure.metrics import epe_cm
from cgen_tool.hand.presets import load_pose
from cgen_tool.core.rotations import axis_angle_to_matrix
from cgen_tool.contact.solver import OBJECT_DEPTH_ALLOWED, Adam, ContactSolver, _to_input, load_solver_preset


@pytest.fixture(scope="module")
def hand():
    return HandModel.builtin("right")


@pytest.fixture(scope="module")
def solver(hand):
    return ContactSolver(hand)


def palm_box_scene(hand: HandModel, solver: ContactSolver, seed: int):
    """A relaxed hand resting its palm on a box, placed at random: (ground-truth vertices, maps)."""
    g = torch.Generator().manual_seed(seed)
    pose = load_pose("relaxed", hand).clone()
    pose[:, :3] = torch.randn(1, 3, generator=g)
    trans = torch.randn(1, 3, generator=g) * 0.1
    canonical = hand.skin(load_pose("relaxed", hand)).vertices[0].numpy()
    palm = canonical[hand.part_labels.numpy() == 0]
    box = trimesh.creation.box([0.12, 0.03, 0.09])
    box.apply_translation([palm[:, 0].mean() + 0.02, palm[:, 1].min() - 0.015, palm[:, 2].mean()])
    points, face = trimesh.sample.sample_surface(box, 2048, seed=seed)
    normals = box.face_normals[face]
    rot = axis_angle_to_matrix(pose[:, :3])[0].numpy()
    gt = hand.skin(pose, trans=trans)
    points_w = (points @ rot.T + trans[0].numpy()).astype(np.float32)
    normals_w = (normals @ rot.T).astype(np.float32)
    return gt, maps_for_grasp(points_w, normals_w, gt, solver.sdf)


def test_the_solvers_adam_steps_as_torch_optim_adam_to_the_last_bit():
    """The solver's own Adam (which spares each process torch._dynamo's import) must leave every
    solved grasp as torch.optim.Adam did: the same values, bit for bit, over 200 steps of a loss
    that couples two groups with different learning rates (one tensor's gradient left out)."""
    start = torch.randn(5, 3, generator=torch.Generator().manual_seed(0)), torch.tensor([0.3, -1.2, 2.0, 0.7])

    def descend(make):
        a, b, idle = (t.clone().requires_grad_(True) for t in (*start, start[1]))
        opt = make(a, b, idle)
        for _ in range(200):
            opt.zero_grad()
            ((a.sin() ** 2).sum() + (b ** 3).abs().sum() + (a.sum() * b.sum()) ** 2).backward()
            opt.step()
        return a.detach(), b.detach(), idle.detach()

    ours = descend(lambda a, b, idle: Adam([([a], 0.05), ([b, idle], 0.005)]))
    theirs = descend(lambda a, b, idle: torch.optim.Adam([{"params": [a]}, {"params": [b, idle], "lr": 0.005}], lr=0.05))
    assert all(torch.equal(x, y) for x, y in zip(ours, theirs))
    assert not torch.equal(ours[0], start[0]) and torch.equal(ours[2], start[1])   # it moved; the idle one did not


def test_contact_definition():
    d = torch.tensor([-0.01, 0.0, 0.01, 0.02, 0.05])
    c = contact_from_distance(d)
    assert c[0] == 1.0 and c[1] == 1.0
    assert 0.5 < c[2] < 0.6 and 0.2 < c[3] < 0.3 and c[4] < 0.02  # about 0.54 at 1 cm, 0.24 at 2 cm
    assert (c[1:-1] > c[2:]).all()


def test_maps_are_invariant_to_moving_hand_and_object_together(hand, solver):
    gt, maps = palm_box_scene(hand, solver, seed=0)
    assert maps.contact.max() > 0.95 and (maps.contact > 0.5).sum() > 50
    np.testing.assert_allclose(np.linalg.norm(maps.direction, axis=1), 1.0, atol=1e-5)
    rot = axis_angle_to_matrix(torch.tensor([[0.3, -1.0, 0.5]]))[0]
    shift = torch.tensor([0.2, -0.1, 0.05])
    # rotate the whole scene: the wrist's world rotation and position change, the maps must not
    moved = type(gt)(gt.vertices @ rot.T + shift, rot @ gt.joint_rotations, gt.joint_positions @ rot.T + shift,
                     gt.keypoints @ rot.T + shift)
    points = (torch.as_tensor(maps.points) @ rot.T + shift).numpy()
    moved_maps = maps_for_grasp(points, maps.normals @ rot.numpy().T, moved, solver.sdf)
    np.testing.assert_allclose(moved_maps.contact, maps.contact, atol=2e-3)
    assert (moved_maps.part == maps.part)[maps.contact > 0.3].mean() > 0.99
    np.testing.assert_allclose(moved_maps.direction[maps.contact > 0.3], maps.direction[maps.contact > 0.3], atol=2e-3)


def test_first_start_reads_the_placement_off_the_maps(hand, solver):
    for seed in range(3):
        gt, maps = palm_box_scene(hand, solver, seed)
        rot, trans = solver.global_starts(_to_input([maps], hand.dtype), 2)
        pose = hand.pose_from_angles(rot[0, :1], solver.initial_angles[None])
        start = hand.skin(pose, trans=trans[0, :1]).vertices[0].numpy()
        assert epe_cm(start, gt.vertices[0].numpy()) < 1.5


def test_solver_recovers_a_grasp_within_limits(hand, solver):
    gt, maps = palm_box_scene(hand, solver, seed=3)
    grasp = solver.solve([maps], preset="fast", seed=0)[0]
    pose = torch.as_tensor(grasp.pose, dtype=hand.dtype)[None]
    assert hand.limits.contains(hand.angles(pose), tol=1e-3).all()
    posed = hand.skin(pose, trans=torch.as_tensor(grasp.trans, dtype=hand.dtype)[None])
    assert epe_cm(posed.vertices[0].numpy(), gt.vertices[0].numpy()) < 1.5
    assert grasp.scores["self"] < 0.01
    assert grasp.scores["self_depth_mm"] <= 2.0
    assert set(grasp.scores) >= {"contact", "direction", "penetration", "regular", "self", "loss"}


def test_self_penetration_depth_ignores_skin_that_overlaps_naturally(hand, solver):
    """Webbed proximal phalanges and the thenar bulge overlap in every pose; a finger bent
    through the palm does not. No pose preset, the fist included, clips through itself."""
    presets = torch.cat([load_pose(name, hand) for name in ("flat", "relaxed", "fist", "pinch")])
    depth = solver.self_penetration_depth(hand.skin(presets))
    assert (depth < 0.002).all(), depth
    angles = hand.angles(load_pose("fist", hand))
    angles[:, 0:3, 0] = 2.6                      # index joints flexed 150 degrees: through the palm
    through = hand.skin(hand.pose_from_angles(torch.zeros(1, 3, dtype=hand.dtype), angles))
    assert solver.self_penetration_depth(through)[0] > 0.005


def test_left_grasps_are_mirrored_right_ones(hand, solver):
    _, maps = palm_box_scene(hand, solver, seed=4)
    right = solver.solve([maps], "right", "fast", seed=0)[0]
    mirrored = ContactMaps(maps.points @ MIRROR, maps.normals @ MIRROR, maps.contact, maps.part, maps.direction @ MIRROR)
    left = solver.solve([mirrored], "left", "fast", seed=0)[0]
    assert left.side == "left"
    np.testing.assert_allclose(left.pose, right.pose * np.tile([-1.0, -1.0, 1.0], 16), atol=1e-4)
    np.testing.assert_allclose(left.trans, right.trans @ MIRROR, atol=1e-5)


def test_bad_maps_are_rejected(hand, solver):
    _, maps = palm_box_scene(hand, solver, seed=5)
    short = ContactMaps(maps.points[:-1], maps.normals, maps.contact, maps.part, maps.direction)
    with pytest.raises(CgenError, match="entries"):
        solver.solve([short])
    nan = ContactMaps(maps.points.copy(), maps.normals, maps.contact, maps.part, maps.direction)
    nan.points[3] = np.nan
    with pytest.raises(CgenError, match="NaN"):
        solver.solve([nan])
    empty = ContactMaps(maps.points, maps.normals, np.zeros_like(maps.contact), maps.part, maps.direction)
    with pytest.raises(CgenError, match="empty"):
        solver.solve([empty])
    with pytest.raises(CgenError, match="unknown solver preset"):
        load_solver_preset("ultra")
    with pytest.raises(CgenError, match="start_steps"):
        dataclasses.replace(load_solver_preset("fast"), start_steps=1000)


@pytest.mark.parametrize("side", ["right", "left"])
def test_given_the_object_the_hand_stays_out_of_a_large_one(hand, solver, side):
    from cgen_tool.generation.pipeline import load_generator, object_points, sample_maps
    from cgen_tool.core.types import ObjectMesh
    from cgen_tool.hand.model import hands_by_side
    from cgen_tool.objects.sdf import ObjectSDF

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.067)     # 13 cm: sparse map points
    obj = ObjectMesh("sphere", np.asarray(sphere.vertices), np.asarray(sphere.faces))
    points, normals, _ = object_points(obj, 0)
    maps = sample_maps(load_generator(), points.astype(np.float32), normals.astype(np.float32), 4, 0)
    sdf = ObjectSDF(obj.vertices, obj.faces)
    side_hand = hands_by_side(hand)(side)

    def deepest_mm(grasps) -> float:
        return max(float(-sdf(side_hand.skin_grasp(g).vertices).min()) for g in grasps) * 1000.0

    without = deepest_mm(solver.solve(maps, side, "fast", 0))
    given = deepest_mm(solver.solve(maps, side, "fast", 0, object_sdf=sdf))
    # Without it a hand sinks centimetres in (45-62 mm measured); with it hardly deeper than the
    # allowance: the term watches a sample of each part's vertices (3.6 and 6.2 mm measured).
    assert without > 20.0 and given < 1000.0 * OBJECT_DEPTH_ALLOWED + 4.0


def test_given_the_object_the_solved_fingers_are_closed_onto_it(hand, solver):
    """The same maps solved with and without the final closing: closed, more fingers end on
    the sphere's surface, none moves away from it (by more than a sweep step's wobble of the
    nearest point), and none sinks deeper than the solve allows."""
    from cgen_tool.generation.pipeline import load_generator, object_points, sample_maps
    from cgen_tool.core.types import ObjectMesh
    from cgen_tool.objects.sdf import ObjectSDF

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    obj = ObjectMesh("sphere", np.asarray(sphere.vertices), np.asarray(sphere.faces))
    points, normals, _ = object_points(obj, 0)
    maps = sample_maps(load_generator(), points.astype(np.float32), normals.astype(np.float32), 4, 1)
    sdf = ObjectSDF(obj.vertices, obj.faces)
    fast = load_solver_preset("fast")
    labels = hand.part_labels

    def finger_gaps_mm(grasps) -> np.ndarray:
        """``[grasps, 5]`` nearest distance of each finger's skin to the sphere (mm; negative: inside)."""
        rows = []
        for g in grasps:
            d = sdf(hand.skin_grasp(g).vertices)[0]
            rows.append([float(d[(labels > 3 * f) & (labels <= 3 * f + 3)].min()) * 1000.0 for f in range(5)])
        return np.array(rows)

    open_ = finger_gaps_mm(solver.solve(maps, "right", dataclasses.replace(fast, close_degrees=0.0), 0, sdf))
    closed = finger_gaps_mm(solver.solve(maps, "right", fast, 0, sdf))
    touching = lambda gaps: int((gaps < 2.5).sum())  # noqa: E731
    assert touching(closed) > touching(open_)
    assert (closed <= open_ + 0.5).all()                        # closing never lifts a finger off
    assert closed.min() > -1000.0 * fast.object_depth_m - 4.0   # and never pushes one through
