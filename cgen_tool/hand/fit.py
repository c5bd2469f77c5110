"""Fitting the hand to 3D keypoints: for data that gives a hand's joints but no MANO parameters.

InterHand2.6M's ``joint_3d.json`` (and any motion capture of 21 hand points) says where the
joints are, not how a particular hand model is posed. This fits the hand to them in two steps:

1. **Shape**, once per subject: the shape parameters whose rest bone lengths (the 20
   parent-to-child keypoint distances) match the median observed ones;
2. **Pose**, all frames at once: per frame the global rotation (started by a Kabsch fit of
   the palm's five points), the translation and the 15 finger joints' anatomical angles,
   minimising the keypoint error, with the joint limits as a penalty (and clamped at the
   end) and a smoothness term between neighbouring frames, so the fit does not flip from
   frame to frame.

Keypoints are ``[F, 21, 3]`` in metres in MANO's keypoint order (16 joints, then the thumb,
index, middle, ring and pinky tips; :data:`cgen_tool.core.hand_layout.KEYPOINT_NAMES`), with
a ``[F, 21]`` validity mask. Pure torch; a fit is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cgen_tool.core.hand_layout import JOINT_PARENTS
from cgen_tool.core.rotations import matrix_to_axis_angle
from cgen_tool.hand.model import HandModel

# Each keypoint's parent: the 16 joints' tree, then each tip below its finger's last joint.
KEYPOINT_PARENTS = JOINT_PARENTS + (15, 3, 6, 12, 9)
PALM = (0, 1, 4, 7, 10)        # wrist and the four knuckles: rigid enough to start the rotation from
SHAPE_STEPS = 150
POSE_STEPS = 300
LIMIT_WEIGHT = 1e-3            # m² of keypoint error one rad² outside the limits costs
SMOOTH_WEIGHT = 1e-4           # ... one rad² of angle change between neighbouring frames


@dataclass(frozen=True)
class KeypointFit:
    pose: np.ndarray        # [F, 48] MANO layout, inside the joint limits
    shape: np.ndarray       # [S] the subject's
    trans: np.ndarray       # [F, 3] metres
    error_m: np.ndarray     # [F] mean distance of the valid keypoints to the fitted ones


def bone_lengths(keypoints: torch.Tensor) -> torch.Tensor:
    """``[..., 21, 3] -> [..., 20]`` parent-to-child distances."""
    children = torch.arange(1, len(KEYPOINT_PARENTS))
    parents = torch.tensor(KEYPOINT_PARENTS[1:])
    return (keypoints[..., children, :] - keypoints[..., parents, :]).norm(dim=-1)


def _rest_keypoints(hand: HandModel, shape: torch.Tensor) -> torch.Tensor:
    vertices, joints = hand.rest(shape)
    return torch.cat([joints, vertices[:, hand.tip_vertices]], 1)


def fit_shape(hand: HandModel, keypoints: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[1, S]`` the shape whose rest bone lengths best match the median observed ones."""
    observed = bone_lengths(keypoints)
    both = valid[:, 1:] & valid[:, torch.tensor(KEYPOINT_PARENTS[1:])]
    target = torch.stack([observed[both[:, b], b].median() if both[:, b].any() else torch.tensor(float("nan"))
                          for b in range(observed.shape[1])]).to(hand.dtype)
    known = ~torch.isnan(target)
    shape = hand.default_shape().clone().requires_grad_(True)
    optimiser = torch.optim.Adam([shape], lr=0.02)
    for _ in range(SHAPE_STEPS):
        optimiser.zero_grad()
        lengths = bone_lengths(_rest_keypoints(hand, shape))[0]
        loss = ((lengths - target)[known] ** 2).mean()
        loss.backward()
        optimiser.step()
    return shape.detach()


def _kabsch(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``[F, P, 3]`` centred point sets -> ``[F, 3, 3]`` the rotations taking source onto target."""
    u, _, vt = torch.linalg.svd(source.transpose(1, 2) @ target)
    d = torch.sign(torch.linalg.det(vt.transpose(1, 2) @ u.transpose(1, 2)))
    fix = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    return vt.transpose(1, 2) @ fix @ u.transpose(1, 2)


def fit_keypoints(hand: HandModel, keypoints: np.ndarray, valid: np.ndarray | None = None,
                  shape: np.ndarray | None = None) -> KeypointFit:
    """Fit ``hand`` to ``keypoints [F, 21, 3]`` (metres, MANO keypoint order), ``valid [F, 21]``
    (default: all), with the subject's ``shape`` when known (else fitted to the bone lengths)."""
    target = torch.as_tensor(np.asarray(keypoints, np.float64), dtype=hand.dtype)
    mask = torch.ones(target.shape[:2], dtype=torch.bool) if valid is None else torch.as_tensor(valid).bool()
    frames = target.shape[0]
    with torch.enable_grad():
        fitted_shape = (fit_shape(hand, target, mask) if shape is None
                        else torch.as_tensor(shape, dtype=hand.dtype)[None])
    rest = _rest_keypoints(hand, fitted_shape)[0]
    palm = list(PALM)
    observed = torch.where(mask[..., None], target, torch.nan)[:, palm]
    centre = torch.nan_to_num(observed).sum(1) / mask[:, palm].sum(1, keepdim=True).clamp(min=1)
    weights = mask[:, palm].to(hand.dtype)[..., None]
    source = (rest[palm] - rest[palm].mean(0))[None].expand(frames, -1, -1) * weights
    rotation = _kabsch(source, (torch.nan_to_num(observed) - centre[:, None]) * weights)
    global_rotation = matrix_to_axis_angle(rotation)
    # The root pivots at the wrist: the wrist's position is rest[0] + trans; without a wrist, the
    # palm's centre places it.
    from_centre = centre - (rotation @ (rest[palm].mean(0) - rest[0])[:, None])[..., 0] - rest[0]
    trans0 = torch.where(mask[:, :1], torch.nan_to_num(target[:, 0]) - rest[0], from_centre)

    zero = hand.zero_pose(frames)
    angles = hand.angles(zero).clone().requires_grad_(True)
    global_rotation = global_rotation.clone().requires_grad_(True)
    trans = trans0.clone().requires_grad_(True)
    optimiser = torch.optim.Adam([angles, global_rotation, trans], lr=0.02)
    weight = mask.to(hand.dtype)
    no_vertices = torch.zeros(0, dtype=torch.long)   # keypoints are all the fit looks at
    with torch.enable_grad():
        for _ in range(POSE_STEPS):
            optimiser.zero_grad()
            posed = hand.skin(hand.pose_from_angles(global_rotation, angles), fitted_shape, trans,
                              only=no_vertices).keypoints
            error = (((posed - torch.nan_to_num(target)) ** 2).sum(-1) * weight).sum() / weight.sum().clamp(min=1)
            loss = error + LIMIT_WEIGHT * hand.limits.violation(angles).mean()
            if frames > 1:
                loss = loss + SMOOTH_WEIGHT * ((angles[1:] - angles[:-1]) ** 2).sum((-1, -2)).mean()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        pose = hand.pose_from_angles(global_rotation, hand.limits.clamp(angles))
        posed = hand.skin(pose, fitted_shape, trans, only=no_vertices).keypoints
        distance = (posed - torch.nan_to_num(target)).norm(dim=-1)
        error_m = (distance * weight).sum(1) / weight.sum(1).clamp(min=1)
    return KeypointFit(pose.double().numpy(), fitted_shape[0].double().numpy(), trans.detach().double().numpy(),
                       error_m.double().numpy())

