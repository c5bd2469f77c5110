"""Posed hands as objects, so that the synthesis engine makes hand-on-hand interactions.

``cgen-tool synth --objects hands:300`` closes the grasp templates onto left hands in
varied poses and shapes: a wrap round the wrist, a hook under the fingers, a pinch of a
fingertip, a palm on the back of the hand. Those are the interactions a hand-on-hand model
learns from (objects are left hands, grasps right hands, as :mod:`cgen_tool.synth.interaction_data`
writes InterHand frames). Each object is rebuilt from its spec ``{"name": "hand/K", "kind":
"hand", "seed": K}``: the pose blends two of the pose presets with noise on every finger
angle inside the joint limits, the shape is a random phenotype, and the hand is centred.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cgen_tool.core.types import ObjectMesh
from cgen_tool.hand.model import HandModel
from cgen_tool.hand.presets import load_pose

POSES = ("relaxed", "flat", "fist", "pinch")
SPLITS = {"hands": 0, "hands_val": 1_000_000}     # split -> first seed: the two never share a hand
FINGER_NOISE_RAD = 0.15
PHENOTYPE_RANGE = (0.2, 0.8)


def hand_specs(split: str, count: int) -> list[dict[str, Any]]:
    """``count`` posed-hand object specs of ``split`` (``hands`` or ``hands_val``)."""
    first = SPLITS[split]
    return [{"name": f"{split}/{k}", "kind": "hand", "seed": first + k} for k in range(count)]


def posed_hand_object(spec: dict[str, Any]) -> ObjectMesh:
    """The posed left hand of a ``kind: hand`` spec, centred on its bounding box, in metres."""
    rng = np.random.default_rng(int(spec["seed"]))
    hand = HandModel.builtin("left")
    first, second = rng.choice(len(POSES), 2, replace=False)
    weight = rng.uniform(0.0, 1.0)
    pose = (1 - weight) * load_pose(POSES[first], hand) + weight * load_pose(POSES[second], hand)
    angles = hand.angles(pose) + torch.as_tensor(rng.normal(0, FINGER_NOISE_RAD, (1, 15, 3)), dtype=hand.dtype)
    pose = hand.pose_from_angles(torch.zeros(1, 3, dtype=hand.dtype), hand.limits.clamp(angles))
    shape = torch.as_tensor(rng.uniform(*PHENOTYPE_RANGE, (1, hand.shape_dim)), dtype=hand.dtype)
    with torch.no_grad():
        vertices = hand.skin(pose, shape).vertices[0].double().numpy()
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    return ObjectMesh(name=spec["name"], vertices=vertices - centre, faces=hand.faces.numpy().copy(),
                      source="posed hand")
