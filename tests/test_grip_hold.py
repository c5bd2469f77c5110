"""bench/grip_hold.py's gripping hand: an articulated body that starts where the skinned hand is
and whose joints close the fingers the way the hand model flexes them."""

from pathlib import Path

import numpy as np
import pybullet
import pytest
import torch

from cgen_tool.core.hand_layout import NUM_JOINTS
from cgen_tool.core.types import Grasp
from cgen_tool.hand.model import HandModel


@pytest.fixture
def grip_hold(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "bench"))
    import grip_hold
    return grip_hold


def a_grasp(hand: HandModel, extra_flexion: dict[int, float] | None = None) -> Grasp:
    """A hand turned and moved away from the origin, its fingers half-way through their limits."""
    angles = 0.5 * (hand.limits.lower + hand.limits.upper)[None].clone()
    for joint, radians in (extra_flexion or {}).items():
        angles[0, joint - 1, 0] += radians
    pose = hand.pose_from_angles(torch.tensor([[0.4, -1.1, 0.7]], dtype=hand.dtype), angles)[0]
    return Grasp("right", pose.numpy().astype(np.float64), hand.default_shape()[0].numpy().astype(np.float64),
                 np.array([0.03, -0.02, 0.05]))


def test_the_gripping_hand_starts_at_the_skinned_pose_and_its_joints_flex_the_fingers(grip_hold):
    hand = HandModel.builtin("right")
    grasp = a_grasp(hand)
    posed = hand.skin_grasp(grasp)
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = grip_hold.gripping_hand(client, hand, posed, grip_hold.closing_axes(hand, grasp, posed))
        assert pybullet.getNumJoints(body, physicsClientId=client) == NUM_JOINTS - 1
        for j in range(1, NUM_JOINTS):
            frame = pybullet.getLinkState(body, j - 1, computeForwardKinematics=True, physicsClientId=client)
            np.testing.assert_allclose(frame[4], posed.joint_positions[0, j].numpy(), atol=1e-5)
            rotation = np.array(pybullet.getMatrixFromQuaternion(frame[5])).reshape(3, 3)
            np.testing.assert_allclose(rotation, posed.joint_rotations[0, j].numpy(), atol=1e-5)
        # 0.4 rad more flexion at the index finger's knuckle (joint 1): the same in the engine,
        # read at the finger's last joint, as in the hand model (up to abduction and twist)
        flexed = hand.skin_grasp(a_grasp(hand, {1: 0.4}))
        pybullet.resetJointState(body, 0, 0.4, physicsClientId=client)
        tip_joint = 3                                                    # index3, two links out
        moved = pybullet.getLinkState(body, tip_joint - 1, computeForwardKinematics=True, physicsClientId=client)[4]
        before = posed.joint_positions[0, tip_joint].numpy()
        after = flexed.joint_positions[0, tip_joint].numpy()
        assert np.linalg.norm(after - before) > 0.01                      # the knuckle's turn moves it
        np.testing.assert_allclose(moved, after, atol=1e-3)
    finally:
        pybullet.disconnect(physicsClientId=client)
