"""Closing the fingers onto the object, as a hand does once it is in place.

Each finger flexes, joint by joint from the knuckle out, until it meets the object's surface,
the palm or another finger (GraspIt's "auto-grasp"). The synthesiser closes its templates'
hands this way. The contact solver closes the hands it has fitted: a fitted hand often leaves
fingers hovering millimetres off the surface, which touch nothing and hold nothing. A finger
stops as soon as it touches, so nothing presses in. Measured (`eval --hold`):

- closing the kept grasps of one object of each of six validation families (20 each)
  raised the share held in all six directions from 11.7 % to 18.3 %, held along down from
  29 % to 38 % and thumb opposition from 58 % to 75 %; penetration stayed at 0.56 cm³;
- in the solver, before the selection, on the first object of each of the 13 validation
  families (20 grasps each): all six 12.7 % -> 15.0 %, down 31 % -> 39 %, opposition 53 % ->
  72 %, resting on an open palm 3.8 % -> 0 %, penetration 0.50 -> 0.42 cm³, contact 0.99 ->
  0.985, entropy 2.91 -> 2.95.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from cgen_tool.core.rotations import axis_angle_to_matrix
from cgen_tool.hand.asset import parts_that_may_overlap
from cgen_tool.hand.model import HandModel, HandPose
from cgen_tool.hand.sdf import PiecewiseHandSDF, pair_cutoffs

# How far (degrees of flexion beyond the fitted pose, every finger joint) a solved hand's
# fingers may close. On the six objects above, 40° and 90° (clamped to the joint limits) gave
# the same holds (18 % and 17 % in all six directions): a finger meets the surface well before.
CLOSE_DEGREES = 40.0
SWEEP_STEPS = 24          # positions tried along each joint's path
SELF_DEPTH_M = 0.001      # a finger also stops this deep in the palm or another finger


@dataclass
class FingerCloser:
    """Sweeps fingers of one hand (right, at one shape) closed against an object's SDF."""

    hand: HandModel
    shape: torch.Tensor               # [1, S]
    hand_sdf: PiecewiseHandSDF
    watched: torch.Tensor             # [W] finger vertices checked against the other parts
    steps: int = SWEEP_STEPS
    self_depth_m: float = SELF_DEPTH_M

    @classmethod
    def for_hand(cls, hand: HandModel, shape: torch.Tensor, hand_sdf: PiecewiseHandSDF,
                 steps: int = SWEEP_STEPS, self_depth_m: float = SELF_DEPTH_M) -> "FingerCloser":
        """A closer that watches every third finger vertex for passing through other parts."""
        watched = torch.nonzero(hand.part_labels > 0)[:, 0][::3]
        return cls(hand, shape, hand_sdf, watched, steps, self_depth_m)

    def __post_init__(self) -> None:
        labels = self.hand.part_labels
        self.allowed = torch.as_tensor(parts_that_may_overlap())[labels[self.watched]]    # [W, 16]
        self.cutoff = pair_cutoffs(~self.allowed, dtype=self.hand.dtype)
        finger_of = torch.where(labels > 0, (labels - 1) // 3, torch.full_like(labels, -1))
        # The sweep skins the finger vertices alone (the palm's never move or stop a finger),
        # and the watched ones among them; a skinned vertex does not depend on the others.
        self.fingers = torch.nonzero(labels > 0)[:, 0]
        self.watched_in_fingers = torch.searchsorted(self.fingers, self.watched.contiguous())
        self.members = [finger_of[self.fingers] == f for f in range(5)]
        self.watched_members = [finger_of[self.watched] == f for f in range(5)]
        self.rest_wrist = self.hand.rest(self.shape)[1][0, 0]

    def local(self, angles: torch.Tensor, only: torch.Tensor | None = None) -> HandPose:
        """Hands posed by finger angles ``[B, 15, 3]`` only (the palm fixed in the canonical frame);
        with ``only`` (vertex indices), those vertices alone, as :meth:`HandModel.skin` takes it."""
        glob = torch.zeros(angles.shape[0], 3, dtype=self.hand.dtype)
        return self.hand.skin(self.hand.pose_from_angles(glob, angles), self.shape, only=only)

    def self_depths(self, posed: HandPose) -> torch.Tensor:
        """``[B, W]`` signed distance of each watched finger vertex (of hands skinned at
        :attr:`fingers` alone) to the nearest part it is not attached to: exact where negative
        (inside it), a lower bound elsewhere."""
        d = self.hand_sdf.part_distances(posed.vertices[:, self.watched_in_fingers], posed, cutoff=self.cutoff)
        return d.masked_fill(self.allowed, 1.0).amin(-1)

    def sweep(self, start: torch.Tensor, target: torch.Tensor, rows: torch.Tensor, rot: torch.Tensor,
              trans: torch.Tensor, sdf: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Per finger, the joints in ``rows`` ``[B, 15]`` moved from ``start`` towards ``target``
        (angles ``[B, 15, 3]``) and stopped just before any vertex of the finger enters the
        object (``sdf`` of world points, metres), the palm or another finger (a curl round a
        thin handle ends on the palm, not through it). The hand's world frame is
        ``x -> rot x + trans`` (``[B, 3, 3]``, ``[B, 3]``) of its canonical pose."""
        b = start.shape[0]
        ts = torch.linspace(0.0, 1.0, self.steps + 1, dtype=start.dtype)
        delta = torch.where(rows[..., None], target - start, torch.zeros_like(start))
        blocked = torch.zeros(b, 5, dtype=torch.bool)
        best = torch.zeros(b, 5, dtype=start.dtype)
        for t in ts[1:]:
            local = self.local(start + t * delta, self.fingers)
            s = sdf(local.vertices @ rot.transpose(1, 2) + trans[:, None])          # [B, F]
            inner = self.self_depths(local)                                        # [B, W]
            for f in range(5):
                hit = (s[:, self.members[f]].amin(1) < 0.0) | (inner[:, self.watched_members[f]].amin(1)
                                                               < -self.self_depth_m)
                blocked[:, f] |= hit
                best[:, f] = torch.where(blocked[:, f], best[:, f], t)
            if blocked.all():
                break
        return start + best.repeat_interleave(3, 1)[..., None] * delta

    def close(self, rot: torch.Tensor, trans: torch.Tensor, angles: torch.Tensor,
              sdf: Callable[[torch.Tensor], torch.Tensor], degrees: float = CLOSE_DEGREES) -> torch.Tensor:
        """Finger angles ``[B, 15, 3]`` of skinned hands (global rotation ``rot`` ``[B, 3]`` axis-angle,
        ``trans`` ``[B, 3]``, as :meth:`HandModel.skin` takes them) with every finger wrapped
        onto the object: the knuckles flex up to ``degrees`` further until the finger touches,
        then the middle joints, then the end joints. A finger with nothing in reach flexes the
        whole way, as the relaxed fingers of a real grasp curl: on the six objects above, leaving
        such fingers where they were gave back half the gain (15.8 % held in all six directions)."""
        with torch.no_grad():
            matrix = axis_angle_to_matrix(rot)
            # skin rotates about the wrist joint: x' = R (x - J0) + J0 + trans
            shift = trans + self.rest_wrist - (matrix @ self.rest_wrist[:, None])[..., 0]
            target = angles.clone()
            target[..., 0] += math.radians(degrees)
            target = self.hand.limits.clamp(target)
            for level in range(3):
                rows = torch.zeros(angles.shape[:2], dtype=torch.bool)
                rows[:, level::3] = True                       # this joint of every finger
                moved = self.sweep(angles, target, rows, matrix, shift, sdf)
                angles = torch.where(rows[..., None], moved, angles)
        return angles
