"""ContactGen's representation computed from a posed hand: contact, part and direction maps.

For object points ``o_i`` and a posed hand:
- contact ``C = 1 - 2 (sigmoid(k d) - 0.5)`` clipped to [0, 1], with ``d`` the signed
  distance from the point to the hand surface and ``k = 100 / m`` (ContactOpt's
  definition: 1 on contact, about 0.1 at 2 cm);
- part ``P``: the hand part nearest to the point (argmin of the per-part SDF);
- direction ``D``: the unit vector from that part's joint to the point, in the part's
  frame, so it does not change when hand and object move together.

Two hands on one object (:func:`compute_pair_maps`) give 32 part labels: the right hand's
16, then the left hand's 16. The left hand is measured as the right hand mirrored, on the
mirrored points (as the solver fits a left hand), so its directions live in the same part
frames as a right hand's and one direction decoder serves both.
"""

from __future__ import annotations

import numpy as np
import torch

from cgen_tool.core.hand_layout import MIRROR, NUM_JOINTS
from cgen_tool.core.types import ContactMaps
from cgen_tool.hand.model import HandPose
from cgen_tool.hand.sdf import PiecewiseHandSDF

CONTACT_SHARPNESS = 100.0  # k, per metre


def contact_from_distance(distance: torch.Tensor, k: float = CONTACT_SHARPNESS) -> torch.Tensor:
    return (1.0 - 2.0 * (torch.sigmoid(k * distance) - 0.5)).clamp(0.0, 1.0)


def part_directions(points: torch.Tensor, posed: HandPose, parts: torch.Tensor) -> torch.Tensor:
    """``[B, N, 3]`` points, ``[B, N]`` part ids -> ``[B, N, 3]`` unit directions in the part frames."""
    b = torch.arange(points.shape[0], device=points.device)[:, None]
    rot = posed.joint_rotations[b, parts]                    # [B, N, 3, 3]
    origin = posed.joint_positions[b, parts]                 # [B, N, 3]
    local = ((points - origin)[..., None, :] @ rot)[..., 0, :]  # R^T (o - p) as row vectors
    return local / local.norm(dim=-1, keepdim=True).clamp(min=1e-9)


def compute_maps(points: torch.Tensor, posed: HandPose, sdf: PiecewiseHandSDF) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``[B, N, 3]`` object points and B posed hands -> (contact [B, N], part [B, N], direction [B, N, 3])."""
    per_part = sdf.part_distances(points, posed, cutoff=0.05)  # [B, N, 16]; contact < 0.02 beyond 5 cm
    distance, part = per_part.min(-1)
    return contact_from_distance(distance), part, part_directions(points, posed, part)


def compute_pair_maps(points: torch.Tensor, right: HandPose, left_mirrored: HandPose, sdf: PiecewiseHandSDF
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``[B, N, 3]`` object points, the right hands and the left hands posed as mirrored right
    hands (``mirror_pose(pose)``, ``trans @ MIRROR``) -> (contact [B, N], part [B, N] in
    0..31, direction [B, N, 3]): each point's nearest part of either hand."""
    mirror = torch.as_tensor(MIRROR, dtype=points.dtype)
    mirrored = points @ mirror
    both = torch.cat([sdf.part_distances(points, right, cutoff=0.05),
                      sdf.part_distances(mirrored, left_mirrored, cutoff=0.05)], -1)   # [B, N, 32]
    distance, part = both.min(-1)
    on_left = part >= NUM_JOINTS
    direction = torch.where(on_left[..., None],
                            part_directions(mirrored, left_mirrored, (part - NUM_JOINTS).clamp(min=0)),
                            part_directions(points, right, part.clamp(max=NUM_JOINTS - 1)))
    return contact_from_distance(distance), part, direction


def maps_for_grasp(points: np.ndarray, normals: np.ndarray, posed: HandPose, sdf: PiecewiseHandSDF) -> ContactMaps:
    """The maps of one posed hand (batch of one) on one object's sampled points."""
    with torch.no_grad():
        contact, part, direction = compute_maps(torch.as_tensor(points, dtype=sdf.hand.dtype)[None], posed, sdf)
    return ContactMaps(points=points, normals=normals, contact=contact[0].numpy(),
                       part=part[0].numpy(), direction=direction[0].numpy())
