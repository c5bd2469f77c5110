"""Anatomical joint limits: no finger bends backwards, sideways or twists beyond what a hand can.

Each finger joint's rotation is read in its anatomical frame (X flexion axis, Y along the
bone, Z out of the palm) as (flexion, abduction, twist), see
:func:`cgen_tool.core.rotations.anatomical_to_matrix`. Flexion limits are stated relative to a
straight finger and shifted by the rest pose's own curl; abduction and twist are relative
to rest. The figures follow the ranges of motion reported in the hand-biomechanics
literature (e.g. MCP 90° flexion, PIP 110°, DIP 90°), kept a little tighter for realism.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cgen_tool.core.rotations import anatomical_to_matrix, axis_angle_to_matrix, matrix_to_anatomical, matrix_to_axis_angle

# (flexion, abduction, twist) ranges in degrees, per kind of joint.
RANGES_DEG = {
    "mcp": ((-15.0, 90.0), (-20.0, 20.0), (-8.0, 8.0)),
    "pip": ((0.0, 110.0), (-3.0, 3.0), (-4.0, 4.0)),
    "dip": ((-5.0, 90.0), (-3.0, 3.0), (-4.0, 4.0)),
    "thumb_cmc": ((-25.0, 45.0), (-30.0, 35.0), (-30.0, 30.0)),
    "thumb_mcp": ((-10.0, 60.0), (-8.0, 8.0), (-12.0, 12.0)),
    "thumb_ip": ((-15.0, 85.0), (-3.0, 3.0), (-5.0, 5.0)),
}
JOINT_KIND = ["mcp", "pip", "dip"] * 4 + ["thumb_cmc", "thumb_mcp", "thumb_ip"]
# The thumb's base has no straight reference: its flexion range is about rest.
_FLEXION_ABOUT_REST = {"thumb_cmc"}


@dataclass(frozen=True)
class JointLimits:
    """Lower and upper bounds ``[15, 3]`` on (flexion, abduction, twist), radians, pose space."""

    lower: torch.Tensor
    upper: torch.Tensor

    def clamp(self, angles: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(angles, self.upper), self.lower)

    def violation(self, angles: torch.Tensor) -> torch.Tensor:
        """``[B, 15, 3] -> [B]`` summed squared excess in radians."""
        excess = torch.relu(self.lower - angles) + torch.relu(angles - self.upper)
        return (excess ** 2).sum((-1, -2))

    def contains(self, angles: torch.Tensor, tol: float = 1e-4) -> torch.Tensor:
        """``[B, 15, 3] -> [B]`` bool, every angle within bounds (plus a tolerance)."""
        inside = (angles >= self.lower - tol) & (angles <= self.upper + tol)
        return inside.all(-1).all(-1)


def limits_for(asset, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> JointLimits:
    """Limits of one hand asset: its rest curl shifts the flexion ranges; a left hand's
    mirrored frames flip the sign of abduction and twist."""
    ranges = np.radians(np.array([RANGES_DEG[k] for k in JOINT_KIND]))  # [15, 3, 2]
    lower, upper = ranges[..., 0].copy(), ranges[..., 1].copy()
    for j, kind in enumerate(JOINT_KIND):
        if kind not in _FLEXION_ABOUT_REST:
            lower[j, 0] -= asset.rest_flexion[j + 1]
            upper[j, 0] -= asset.rest_flexion[j + 1]
    if asset.side == "left":
        lower[:, 1:], upper[:, 1:] = -upper[:, 1:], -lower[:, 1:]
    t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
    return JointLimits(lower=t(lower), upper=t(upper))


def pose_to_angles(pose: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """``[B, 48] -> [B, 15, 3]``: each joint's rotation expressed in its anatomical frame."""
    local = axis_angle_to_matrix(pose[:, 3:].reshape(-1, 15, 3))
    a = frames[1:]
    return matrix_to_anatomical(a.transpose(-1, -2) @ local @ a)


def angles_to_pose(global_rotation: torch.Tensor, angles: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """``([B, 3], [B, 15, 3]) -> [B, 48]``, the inverse of :func:`pose_to_angles`."""
    a = frames[1:]
    local = a @ anatomical_to_matrix(angles) @ a.transpose(-1, -2)
    return torch.cat([global_rotation, matrix_to_axis_angle(local).reshape(-1, 45)], 1)
