"""Batched forward kinematics and linear blend skinning of an articulated hand.

Shapes used throughout: ``B`` hands, ``V`` vertices, ``S`` shape parameters.
A pose is ``[B, 48]``: global axis-angle (3) then 15 joints × 3 axis-angle in MANO's
joint order (index 1-3, middle 1-3, pinky 1-3, ring 1-3, thumb 1-3), each relative to
its parent in world-aligned rest axes, exactly MANO's layout.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from cgen_tool.hand import limits as joint_limits
from cgen_tool.core.errors import CgenError
from cgen_tool.core.hand_layout import JOINT_PARENTS, MIRROR, NUM_JOINTS, POSE_DIM
from cgen_tool.hand.asset import HandAsset, load_builtin_asset
from cgen_tool.core.rotations import axis_angle_to_matrix
from cgen_tool.core.sampling import farthest_point_sample

if TYPE_CHECKING:
    from cgen_tool.core.types import Grasp

# Joints grouped by depth in the kinematic tree, so FK takes one batched product per level.
_LEVELS = ((1, 4, 7, 10, 13), (2, 5, 8, 11, 14), (3, 6, 9, 12, 15))


@dataclass
class HandPose:
    """A batch of posed hands. All positions in metres, world frame."""

    vertices: torch.Tensor          # [B, V, 3]
    joint_rotations: torch.Tensor   # [B, 16, 3, 3] world rotation of each joint (rest = identity)
    joint_positions: torch.Tensor   # [B, 16, 3]
    keypoints: torch.Tensor         # [B, 21, 3] 16 joints then 5 fingertips (MANO keypoint order)

    @property
    def transforms(self) -> torch.Tensor:
        """``[B, 16, 4, 4]`` world transforms of the joints (rotation, joint position)."""
        b = self.joint_rotations.shape[0]
        out = torch.zeros(b, NUM_JOINTS, 4, 4, dtype=self.vertices.dtype, device=self.vertices.device)
        out[..., :3, :3] = self.joint_rotations
        out[..., :3, 3] = self.joint_positions
        out[..., 3, 3] = 1.0
        return out


class HandModel:
    """A right or left hand, ready to pose: ``hand.skin(pose, shape, trans)``."""

    def __init__(self, asset: HandAsset, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"):
        self.asset = asset
        self.side = asset.side
        self.dtype, self.device = dtype, torch.device(device)
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=self.device)  # noqa: E731
        self.rest_vertices = t(asset.vertices)
        self.rest_joints = t(asset.joints)
        self.weights = t(asset.weights)
        self.faces = torch.as_tensor(asset.faces, dtype=torch.long, device=self.device)
        self.part_labels = torch.as_tensor(asset.part_labels, dtype=torch.long, device=self.device)
        self.tip_vertices = torch.as_tensor(asset.tip_vertices, dtype=torch.long, device=self.device)
        self.joint_frames = t(asset.joint_frames)
        self.pose_blendshapes = None if asset.pose_blendshapes is None else t(asset.pose_blendshapes.reshape(135, -1))
        self.limits = joint_limits.limits_for(asset, dtype=dtype, device=self.device)

    # -- construction -----------------------------------------------------------------
    @classmethod
    def builtin(cls, side: str = "right", **kwargs) -> "HandModel":
        asset = load_builtin_asset()
        return cls(asset if side == "right" else asset.mirrored(), **kwargs)

    def mirrored(self) -> "HandModel":
        return HandModel(self.asset.mirrored(), dtype=self.dtype, device=self.device)

    @property
    def shape_dim(self) -> int:
        return len(self.asset.shape_space.names)

    def check_fits(self, grasp: "Grasp", where: str) -> None:
        """Refuse, with a one-line error starting ``where``, a grasp this hand cannot pose:
        another side, another hand model (MANO values read as this hand's would pose the
        wrong hand) or parameters of the wrong size or not finite."""
        if grasp.side != self.side:
            raise CgenError(f"{where}: a {grasp.side} grasp was given a {self.side} hand model")
        if grasp.hand != self.asset.name:
            raise CgenError(f"{where}: posed for the {grasp.hand} hand, not the {self.asset.name} one used here")
        for field, size in (("pose", POSE_DIM), ("shape", self.shape_dim), ("trans", 3)):
            values = np.asarray(getattr(grasp, field), np.float64)
            if values.size != size:
                raise CgenError(f"{where}: {field} must have {size} values, got {values.size}")
            if not np.isfinite(values).all():
                raise CgenError(f"{where}: {field} contains NaN or infinite values")

    def spread_vertices(self, per_part: int, shape: torch.Tensor | None = None) -> torch.Tensor:
        """Up to ``per_part`` vertex indices of each part, spread evenly over it (farthest
        point sampling at rest, so no stretch of a finger goes unwatched): ``[<= 16 per_part]``
        long, part by part. Penetration terms watch these instead of every vertex."""
        rest = self.rest(shape)[0][0].detach()
        chosen = []
        for part in range(NUM_JOINTS):
            index = torch.nonzero(self.part_labels == part)[:, 0]
            chosen.append(index[farthest_point_sample(rest[index][None], min(per_part, len(index)))[0]])
        return torch.cat(chosen)

    def default_shape(self, batch: int = 1) -> torch.Tensor:
        return torch.as_tensor(self.asset.shape_space.default, dtype=self.dtype, device=self.device).expand(batch, -1).clone()

    def zero_pose(self, batch: int = 1) -> torch.Tensor:
        return torch.zeros(batch, POSE_DIM, dtype=self.dtype, device=self.device)

    # -- kinematics -------------------------------------------------------------------
    def rest(self, shape: torch.Tensor | None, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices ``[B, V, 3]`` and joints ``[B, 16, 3]`` for a shape (None: default)."""
        if shape is None:
            return self.rest_vertices.expand(batch, -1, -1), self.rest_joints.expand(batch, -1, -1)
        dv, dj = self.asset.shape_space.offsets(shape)
        return self.rest_vertices + dv.to(self.dtype), self.rest_joints + dj.to(self.dtype)

    def skin_grasp(self, grasp: Grasp) -> HandPose:
        """``grasp``'s hand, skinned (batch of one, no gradients): what exporters, previews and
        metrics draw and measure."""
        def batch(values: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(values, dtype=self.dtype)[None]

        with torch.no_grad():
            return self.skin(batch(grasp.pose), batch(grasp.shape), batch(grasp.trans))

    def skin(self, pose: torch.Tensor, shape: torch.Tensor | None = None, trans: torch.Tensor | None = None,
             only: torch.Tensor | None = None) -> HandPose:
        """Pose the hand: ``pose [B, 48]``, ``shape [B, S]`` (or ``[1, S]`` for all) or None, ``trans [B, 3]`` or None.

        With ``only`` (vertex indices ``[K]``), just those vertices are skinned and returned
        (``vertices [B, K, 3]``; the keypoints are complete): an optimiser that watches a few
        hundred vertices then pays for those alone."""
        if pose.ndim != 2 or pose.shape[1] != POSE_DIM:
            raise ValueError(f"pose must be [B, {POSE_DIM}], got {tuple(pose.shape)}")
        pose = pose.to(self.dtype)
        trans = None if trans is None else trans.to(self.dtype)
        b = pose.shape[0]
        verts, joints = self.rest(shape, b)
        verts, joints = verts.expand(b, -1, -1), joints.expand(b, -1, -1)
        local = axis_angle_to_matrix(pose.reshape(b, NUM_JOINTS, 3))

        if self.pose_blendshapes is not None:
            eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
            feature = (local[:, 1:] - eye).reshape(b, -1)
            verts = verts + (feature @ self.pose_blendshapes).reshape(b, -1, 3)
        weights, tips = self.weights, self.tip_vertices
        if only is not None:   # the tips are skinned too, for the keypoints, after the chosen ones
            chosen = torch.cat([only, self.tip_vertices])
            verts, weights = verts[:, chosen], weights[chosen]
            tips = torch.arange(len(only), len(chosen), device=chosen.device)

        rot_of = {0: local[:, 0]}
        pos_of = {0: joints[:, 0]}
        for level in _LEVELS:
            parents = [JOINT_PARENTS[j] for j in level]
            parent_rot = torch.stack([rot_of[p] for p in parents], 1)               # [B, n, 3, 3]
            parent_pos = torch.stack([pos_of[p] for p in parents], 1)
            offset = joints[:, list(level)] - joints[:, parents]
            r = parent_rot @ local[:, list(level)]
            p = parent_pos + (parent_rot @ offset[..., None])[..., 0]
            for k, j in enumerate(level):
                rot_of[j], pos_of[j] = r[:, k], p[:, k]
        rot = torch.stack([rot_of[j] for j in range(NUM_JOINTS)], 1)
        pos = torch.stack([pos_of[j] for j in range(NUM_JOINTS)], 1)

        # Skinning transform of joint j: x -> R_j (x - J_j) + P_j; blend the 3x4 matrices.
        shift = pos - (rot @ joints[..., None])[..., 0]
        affine = torch.cat([rot.reshape(b, NUM_JOINTS, 9), shift], -1)            # [B, 16, 12]
        blended = (weights @ affine).reshape(b, -1, 12)                           # [B, V, 12]
        lin = blended[..., :9].reshape(b, -1, 3, 3)
        vertices = (lin @ verts[..., None])[..., 0] + blended[..., 9:]
        if trans is not None:
            vertices = vertices + trans[:, None]
            pos = pos + trans[:, None]
        keypoints = torch.cat([pos, vertices[:, tips]], 1)
        if only is not None:
            vertices = vertices[:, :len(only)]
        return HandPose(vertices=vertices, joint_rotations=rot, joint_positions=pos, keypoints=keypoints)

    __call__ = skin

    # -- anatomy ----------------------------------------------------------------------
    def angles(self, pose: torch.Tensor) -> torch.Tensor:
        """``[B, 48] -> [B, 15, 3]`` anatomical (flexion, abduction, twist) per finger joint, radians."""
        return joint_limits.pose_to_angles(pose, self.joint_frames)

    def pose_from_angles(self, global_rotation: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
        """``([B, 3], [B, 15, 3]) -> [B, 48]``."""
        return joint_limits.angles_to_pose(global_rotation, angles, self.joint_frames)

    def project_to_limits(self, pose: torch.Tensor) -> torch.Tensor:
        """The nearest pose (per joint angle) inside the anatomical limits; differentiable."""
        angles = self.limits.clamp(self.angles(pose))
        return self.pose_from_angles(pose[:, :3], angles)

    def limit_violation(self, pose: torch.Tensor) -> torch.Tensor:
        """``[B]`` sum of squared radians outside the limits: a penalty for optimisers."""
        return self.limits.violation(self.angles(pose))


def hands_by_side(right: HandModel) -> Callable[[str], HandModel]:
    """``hand_for(side)``: ``right``, or its mirror image, made once when first asked for.

    The one way a pipeline gets its hands, so that a run holds one left hand, not one per step.
    """
    hands = {"right": right}

    def hand_for(side: str) -> HandModel:
        if side not in hands:
            hands[side] = right.mirrored()
        return hands[side]

    return hand_for


def right_hand_keypoints(posed: HandPose, side: str) -> np.ndarray:
    """``[21, 3]`` keypoints of a one-hand ``posed``, a left hand mirrored: the diversity
    metric compares hand poses as right hands, whichever hand made them."""
    keypoints = posed.keypoints[0].numpy().astype(np.float64)
    return keypoints @ MIRROR if side == "left" else keypoints
