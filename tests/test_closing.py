"""Closing fingers onto an object: they flex until they touch, and never into it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from cgen_tool.contact.closing import CLOSE_DEGREES, FingerCloser
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.presets import load_pose
from cgen_tool.hand.sdf_cache import cached_hand_sdf
from cgen_tool.objects.sdf import ObjectSDF

FINGERS = {"index": 1, "middle": 4, "pinky": 7, "ring": 10}   # first part of each finger


@pytest.fixture(scope="module")
def closer():
    hand = HandModel.builtin("right")
    shape = hand.default_shape()
    return FingerCloser.for_hand(hand, shape, cached_hand_sdf(hand, shape))


def flat_hand(closer: FingerCloser, turn: float):
    """A flat hand turned ``turn`` radians about x, placed 3 cm off: (rot [1, 3], trans [1, 3], angles, vertices)."""
    hand = closer.hand
    angles = hand.angles(load_pose("flat", hand))
    rot = torch.tensor([[turn, 0.0, 0.0]], dtype=hand.dtype)
    trans = torch.tensor([[0.03, -0.02, 0.01]], dtype=hand.dtype)
    vertices = hand.skin(hand.pose_from_angles(rot, angles), closer.shape, trans).vertices[0]
    return rot, trans, angles, vertices


def finger_clearance_mm(closer, rot, trans, angles, sdf) -> dict[str, float]:
    """Nearest distance (mm) of each finger's skin to the object."""
    hand = closer.hand
    vertices = hand.skin(hand.pose_from_angles(rot, angles), closer.shape, trans).vertices
    distance = sdf(vertices)[0]
    labels = hand.part_labels
    return {name: float(distance[(labels >= first) & (labels < first + 3)].min()) * 1000.0
            for name, first in FINGERS.items()}


def test_hovering_fingers_close_until_they_touch_a_slab_and_never_enter_it(closer):
    """A slab 8 mm from a flat hand's nearest finger, on the palm side: each finger flexes
    onto it and stops within a sweep step of touching, outside it; the angles stay in the limits."""
    rot, trans, angles, vertices = flat_hand(closer, 0.4)
    posed = closer.hand.skin(closer.hand.pose_from_angles(rot, angles), closer.shape, trans)
    normal = (posed.joint_rotations[0, 0] @ torch.tensor([0.0, -1.0, 0.0], dtype=closer.hand.dtype)).numpy()
    fingers = vertices[closer.hand.part_labels > 0].numpy()

    def slab_sdf(gap_m: float) -> ObjectSDF:
        """A 2 cm slab facing the palm, its near face ``gap_m`` past the fingers' centre along the palm normal."""
        slab = trimesh.creation.box([0.4, 0.02, 0.4])
        slab.apply_transform(trimesh.geometry.align_vectors([0.0, 1.0, 0.0], -normal))
        slab.apply_translation(fingers.mean(0) + normal * (gap_m + 0.01))
        return ObjectSDF(np.asarray(slab.vertices), np.asarray(slab.faces))

    first = finger_clearance_mm(closer, rot, trans, angles, slab_sdf(0.03))
    sdf = slab_sdf(0.03 - (min(first.values()) - 8.0) / 1000.0)
    before = finger_clearance_mm(closer, rot, trans, angles, sdf)
    closed = closer.close(rot, trans, angles, sdf)
    after = finger_clearance_mm(closer, rot, trans, closed, sdf)
    assert all(value > 7.0 for value in before.values()), before
    assert all(0.0 <= value < 2.5 for value in after.values()), after
    assert closer.hand.limits.contains(closed, tol=1e-4).all()
    assert (closed[0, :, 0] >= angles[0, :, 0] - 1e-6).all()       # fingers only flex further


def test_with_nothing_in_reach_each_knuckle_flexes_the_full_sweep(closer):
    rot, trans, angles, _ = flat_hand(closer, 0.0)
    far = trimesh.creation.box([0.05, 0.05, 0.05])
    far.apply_translation([0.0, 1.0, 0.0])
    sdf = ObjectSDF(np.asarray(far.vertices), np.asarray(far.faces))
    closed = closer.close(rot, trans, angles, sdf)
    wanted = closer.hand.limits.clamp(angles + torch.tensor([np.radians(CLOSE_DEGREES), 0.0, 0.0],
                                                            dtype=angles.dtype))
    knuckles = slice(0, 12, 3)                                     # the four fingers' first joints
    torch.testing.assert_close(closed[0, knuckles], wanted[0, knuckles])
