"""MANO's hand layout, which every hand model, file and exporter shares: 16 joints in a
fixed tree, a part per joint, and a pose vector of 16 axis-angle rotations.

Canonical frame: metres, wrist at the origin, +x towards the middle finger, palm facing
-y; the right thumb lies on -z. A left hand is the right one mirrored in z.
"""

from __future__ import annotations

import numpy as np

PART_NAMES = (
    "palm",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
)
NUM_JOINTS = 16
JOINT_PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
TIP_NAMES = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip")
KEYPOINT_NAMES = PART_NAMES + TIP_NAMES
# Reflection that turns a right hand into a left one in the canonical frame (z runs thumb to pinky).
MIRROR = np.diag([1.0, 1.0, -1.0])


def mirror_pose(pose: np.ndarray) -> np.ndarray:
    """``[..., 48]`` axis-angle pose of a right hand -> the pose of its mirror image, the
    left hand (and back): reflecting through z flips the x and y rotation components."""
    return pose * np.tile([-1.0, -1.0, 1.0], NUM_JOINTS)


POSE_DIM = 3 * NUM_JOINTS   # global rotation + 15 finger joints, axis-angle (radians)
# What a pose file may hold. Far beyond any real grasp, and far below the values whose squares
# overflow float32 in the skinning (a rotation of 1e20 rad skins to NaN).
MAX_ANGLE_RAD = 100.0        # an axis-angle's size: sixteen turns
MAX_TRANSLATION_M = 100.0    # the hand's root from the object's origin
MAX_SHAPE = 100.0            # a shape coefficient (MANO's betas lie within about ±5)
